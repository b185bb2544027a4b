"""Hand-computed cases for pickscan_tasks/masks.py."""

from __future__ import annotations

import math

import numpy as np

from pickscan_tasks.masks import arm_margin, close_square, fill_dropouts, masks_iou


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


def test_close_square_fills_slits_narrower_than_its_square_and_keeps_wider_gaps():
    mask = np.zeros((12, 20), bool)
    mask[3:9, 2:6] = True
    mask[3:9, 7:11] = True  # a slit one pixel wide (column 6) between two pieces
    mask[3:9, 17:20] = True  # a gap six pixels wide (columns 11-16), the last piece touching the right edge
    mask[5, 3] = False  # a pin hole
    out = close_square(mask, 2)  # a 5x5 square
    expected = mask.copy()
    expected[3:9, 6] = True
    expected[5, 3] = True
    np.testing.assert_array_equal(out, expected)  # the pieces' outlines and the edge-touching piece unchanged
    np.testing.assert_array_equal(close_square(mask, 0), mask)


def test_close_square_treats_outside_the_image_as_background():
    mask = np.zeros((8, 8), bool)
    mask[2:6, 1:5] = True  # one column (0) between the mask and the image's left edge
    np.testing.assert_array_equal(close_square(mask, 2), mask)  # the slit at the edge stays open
    edge = np.zeros((8, 8), bool)
    edge[0:4, 0:4] = True  # the corner square touches two edges
    np.testing.assert_array_equal(close_square(edge, 2), edge)


def test_fill_dropouts_joins_what_both_neighbours_hold():
    masks = np.zeros((4, 1, 4), bool)
    masks[0, 0, :3] = True  # frame 0: pixels 0-2
    masks[1, 0, 0] = True  # frame 1 lost pixels 1 and 2 ...
    masks[2, 0, 1:3] = True  # ... frame 2 lost pixel 0
    masks[3, 0, 0] = True
    before = np.array([[False, False, True, True]])
    after = np.array([[True, False, False, False]])
    out = fill_dropouts(masks, before, after)
    expected = masks.copy()
    expected[1, 0, 1:3] = True  # frames 0 and 2 both hold pixels 1-2
    expected[2, 0, 0] = True  # frames 1 and 3 both hold pixel 0
    # frame 0 gains nothing (before holds pixel 3, frame 1 does not), nor frame 3 (frame 2 and after share nothing)
    np.testing.assert_array_equal(out, expected)
    # without neighbours the end frames stay as they are
    ends = fill_dropouts(masks, None, None)
    np.testing.assert_array_equal(ends[[0, 3]], masks[[0, 3]])
    np.testing.assert_array_equal(ends[1:3], expected[1:3])
