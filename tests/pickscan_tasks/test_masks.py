"""Hand-computed cases for pickscan_tasks/masks.py."""

from __future__ import annotations

import math

import numpy as np

from pickscan_tasks.masks import masks_iou


def test_masks_iou_is_nan_where_both_are_empty():
    a = np.zeros((2, 2, 2), bool)
    b = np.zeros((2, 2, 2), bool)
    a[0, 0, 0] = b[0, 0, 0] = b[0, 0, 1] = True
    iou = masks_iou(a, b)
    assert iou[0] == 0.5 and math.isnan(iou[1])
