"""Overlap of per-frame masks, used by processing (best-frame stability) and by evaluation alike.

Its own module so that the processing steps that use it do not import the evaluation measures: a step's cache
fingerprint covers the code it imports (:func:`pickscan_tasks.common.code_fingerprint`).
"""

from __future__ import annotations

import numpy as np


def masks_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame IoU of (n,h,w) bool masks; NaN where both are empty."""
    inter = (a & b).reshape(len(a), -1).sum(axis=1)
    union = (a | b).reshape(len(a), -1).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.maximum(union, 1), np.nan)
