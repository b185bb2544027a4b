"""Per-frame mask operations shared by several steps: the overlap of masks (best-frame stability and the
evaluation alike), the arm's margin (candidates and tracking), the closing of a mask's narrow gaps and the
filling of its one-frame dropouts (tracking).

Its own module so that the processing steps that use it do not import the evaluation measures: a step's cache
fingerprint covers the code it imports (:func:`pickscan_tasks.common.code_fingerprint`).
"""

from __future__ import annotations

import cv2
import numpy as np


def masks_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame IoU of (n,h,w) bool masks; NaN where both are empty."""
    inter = (a & b).reshape(len(a), -1).sum(axis=1)
    union = (a | b).reshape(len(a), -1).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.maximum(union, 1), np.nan)


def dilate_square(mask: np.ndarray, px: int) -> np.ndarray:
    """(h,w) bool: ``mask`` grown by ``px`` pixels in every direction (a (2 px + 1)-square kernel); ``mask``
    itself when ``px`` <= 0."""
    if px <= 0:
        return mask
    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)


def close_square(mask: np.ndarray, px: int) -> np.ndarray:
    """(h,w) bool: ``mask`` closed by a (2 px + 1)-square (dilated, then eroded): gaps and holes narrower than
    the square are filled, the outline elsewhere stays where it is; ``mask`` itself when ``px`` <= 0. Outside
    the image is background: a slit between the mask and the image's edge stays open (OpenCV's default border
    would fill it), a mask touching the edge keeps its pixels there."""
    if px <= 0:
        return mask
    kernel = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    padded = cv2.copyMakeBorder(np.ascontiguousarray(mask, dtype=bool).view(np.uint8), px, px, px, px, cv2.BORDER_CONSTANT, value=0)
    return cv2.morphologyEx(padded, cv2.MORPH_CLOSE, kernel)[px:-px, px:-px].astype(bool)


def fill_dropouts(masks: np.ndarray, before: np.ndarray | None, after: np.ndarray | None) -> np.ndarray:
    """(n,h,w) bool: each frame of ``masks`` joined by the pixels that both its neighbours have (a pixel missing
    for one frame only). The first frame's earlier neighbour is ``before`` and the last's later one is ``after``
    ((h,w) bool, or None: that frame is not filled)."""
    prev = np.concatenate([masks[:1] if before is None else before[None], masks[:-1]])
    nxt = np.concatenate([masks[1:], masks[-1:] if after is None else after[None]])
    return masks | (prev & nxt)  # without a neighbour an end frame is its own: nothing joins it


#: Arm specks narrower than this square (pixels) take no margin (:func:`arm_margin`).
_ARM_BODY = np.ones((3, 3), np.uint8)


def arm_margin(arm: np.ndarray, px: int) -> np.ndarray:
    """(h,w) bool: the arm mask and the band of ``px`` pixels (a square's reach) around its body, the pixels
    whose depth the arm's outline mixes with what lies behind it.

    The band is drawn around the mask opened by a 3x3 square: specks of it narrower than 3 px, arm-coloured
    spots on a held object (the tuna can's blue label beside the blue sleeve, the sugar box), have no such
    outline. They stay in the result themselves but take no band: with a 3 px band the arm mask hid 17-26 % of
    the held objects while covering 1-5 % of them, 14-18 % with the specks unbanded (paper-1 s0, paper-2 s1,
    paper-3 s0).

    Args:
        arm: (h,w) bool arm mask.
        px: band width in pixels; 0 returns ``arm``.
    """
    arm = np.ascontiguousarray(arm, dtype=bool)
    if px <= 0:
        return arm
    return arm | dilate_square(cv2.morphologyEx(arm.view(np.uint8), cv2.MORPH_OPEN, _ARM_BODY), px)
