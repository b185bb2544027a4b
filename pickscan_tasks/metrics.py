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


def match_intervals(found: list[tuple[int, int]], truth: list[tuple[int, int]], min_iou: float = 0.5) -> tuple[list[float], int]:
    """One-to-one matching (Hungarian, on temporal IoU) of found intervals to true ones.

    Returns:
        (for each true interval the temporal IoU of its match, 0 when unmatched; the number of found intervals
        matched to nothing with IoU >= ``min_iou``, i.e. spurious detections).
    """
    if not truth:
        return [], len(found)
    if not found:
        return [0.0] * len(truth), 0
    iou = np.array([[temporal_iou(f, t) for t in truth] for f in found])
    rows, cols = linear_sum_assignment(-iou)
    per_truth = [0.0] * len(truth)
    matched = 0
    for r, c in zip(rows, cols):
        if iou[r, c] >= min_iou:
            per_truth[c] = float(iou[r, c])
            matched += 1
    return per_truth, len(found) - matched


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


def align_trajectory(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``poses`` (T,4,4) camera-to-world in their own world, moved rigidly into the world of ``truth`` (T,4,4).

    For trajectories estimated in a world of their own (odometry starts at its first camera). The rotation is
    the chordal mean of the per-frame world rotations ``R_truth R_pose^T`` (well-defined even when the camera
    hardly moves, unlike a fit of camera centres); the translation then matches the mean camera centres. Frames
    with non-finite poses are ignored in the fit.
    """
    ok = np.isfinite(poses).all(axis=(1, 2)) & np.isfinite(truth).all(axis=(1, 2))
    M = np.einsum("nij,nkj->ik", truth[ok, :3, :3], poses[ok, :3, :3])
    U, _, Vt = np.linalg.svd(M)
    W = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    t = (truth[ok, :3, 3] - poses[ok, :3, 3] @ W.T).mean(axis=0)
    align = np.eye(4)
    align[:3, :3], align[:3, 3] = W, t
    return align @ poses
