"""Hand-computed cases for pickscan_tasks/masks.py."""

from __future__ import annotations

import math

import numpy as np

from pickscan_tasks.masks import arm_margin, masks_iou


def test_masks_iou_is_nan_where_both_are_empty():
    a = np.zeros((2, 2, 2), bool)
    b = np.zeros((2, 2, 2), bool)
    a[0, 0, 0] = b[0, 0, 0] = b[0, 0, 1] = True
    iou = masks_iou(a, b)
    assert iou[0] == 0.5 and math.isnan(iou[1])


def test_arm_margin_bands_the_arms_body_and_not_its_specks():
    arm = np.zeros((10, 12), bool)
    arm[0:4, 0:4] = True  # a 4x4 body: survives the 3x3 opening
    arm[8, 9] = True  # a one-pixel speck
    arm[5:7, 9] = True  # a stroke one pixel wide
    out = arm_margin(arm, 2)
    expected = arm.copy()
    expected[0:6, 0:6] = True  # the body's 2-px band (clipped by the image's edge)
    np.testing.assert_array_equal(out, expected)
    # no band: the mask itself
    np.testing.assert_array_equal(arm_margin(arm, 0), arm)


def test_arm_margin_of_an_empty_mask_is_empty():
    assert not arm_margin(np.zeros((5, 5), bool), 3).any()
