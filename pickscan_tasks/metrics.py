"""Accuracy measures shared by the benchmarks and the evaluation flow (pure functions)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation


def temporal_iou(a: tuple[int, int], b: tuple[int, int]) -> float:
    """IoU of two inclusive frame intervals ``(first, last)``."""
    inter = min(a[1], b[1]) - max(a[0], b[0]) + 1
    union = max(a[1], b[1]) - min(a[0], b[0]) + 1
    return max(0, inter) / union


def match_one_to_one(score: np.ndarray, min_score: float) -> list[tuple[int, int]]:
    """One-to-one matching (Hungarian) of D detections to K true things on a (D,K) score, e.g. an IoU.

    Scores below ``min_score`` or not finite (NaN: the pair was never comparable) count as zero, so the
    assignment maximises the total score of the admissible pairs only and a sub-threshold pair never takes a
    detection away from an admissible one. Of tied assignments, scipy's deterministic choice is kept.

    Returns:
        The matched ``(detection index, truth index)`` pairs, each with ``score >= min_score``, by detection.
    """
    score = np.asarray(score, dtype=np.float64)
    if score.ndim != 2:
        raise ValueError(f"score must be (D,K), got shape {score.shape}")
    if score.size == 0:
        return []
    admissible = np.isfinite(score) & (score >= min_score)
    rows, cols = linear_sum_assignment(-np.where(admissible, score, 0.0))
    return [(int(r), int(c)) for r, c in zip(rows, cols) if admissible[r, c]]


def match_intervals(found: list[tuple[int, int]], truth: list[tuple[int, int]], min_iou: float = 0.5) -> tuple[list[float], int]:
    """One-to-one matching (:func:`match_one_to_one` on temporal IoU) of found intervals to true ones.

    Returns:
        (for each true interval the temporal IoU of its match, 0 when unmatched; the number of found intervals
        matched to nothing with IoU >= ``min_iou``, i.e. spurious detections).
    """
    iou = np.array([[temporal_iou(f, t) for t in truth] for f in found]).reshape(len(found), len(truth))
    per_truth = [0.0] * len(truth)
    pairs = match_one_to_one(iou, min_iou)
    for r, c in pairs:
        per_truth[c] = float(iou[r, c])
    return per_truth, len(found) - len(pairs)


def masks_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame IoU of (n,h,w) bool masks; NaN where both are empty."""
    inter = (a & b).reshape(len(a), -1).sum(axis=1)
    union = (a | b).reshape(len(a), -1).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.maximum(union, 1), np.nan)


def trajectory_errors(poses: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame (translation error in metres, rotation error in degrees) of camera-to-world poses against the
    truth, in the same world frame (no alignment)."""
    dt = np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1)
    rel = np.einsum("nji,njk->nik", truth[:, :3, :3], poses[:, :3, :3])
    dr = np.degrees(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1))
    return dt, dr
