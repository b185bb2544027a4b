"""Duplicate suppression of tracked objects: non-maximum suppression by mask containment.

Pure functions on numpy arrays. Frame indices are positions in the capture; masks are (T, h, w) bool.

Departures from the research code (method reference §2, step 8b):
    * containment of j in i is averaged over the sampled frames where *both* masks are non-empty (the
      reference used every frame where j is non-empty), with a minimum number of such frames: a track that is
      empty while the object is out of its reach (before its first interaction, after it is moved again) then
      does not dilute the evidence that two tracks follow one object;
    * too little co-visibility gives NaN, and NaN never suppresses anything and never stops the loop (in the
      reference one NaN entry disabled the whole suppression);
    * of a duplicate pair the better-supported detection survives (stable best frame, then the longer
      interaction, then the larger best-frame IoU, then the lower id), not always the container.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Detection", "containment_matrix", "suppress_duplicates", "support_key"]


@dataclass(frozen=True)
class Detection:
    """What NMS knows of one tracked object besides its masks.

    Attributes:
        id: object id.
        start: first frame of its interaction (inclusive).
        end: last frame of its interaction (inclusive).
        stable: whether its best frame lies in a stable run of candidate masks.
        best_iou: consecutive-mask IoU at its best frame; NaN when unknown.
    """

    id: int
    start: int
    end: int
    stable: bool
    best_iou: float = float("nan")


def support_key(d: Detection) -> tuple:
    """Sort key, larger = better supported: stable best frame, then longer interaction, then best-frame IoU,
    then the lower id (so that ties have one answer)."""
    iou = d.best_iou if np.isfinite(d.best_iou) else -1.0
    return (bool(d.stable), d.end - d.start + 1, iou, -d.id)


def containment_matrix(areas: np.ndarray, intersections: np.ndarray, min_frames: int) -> np.ndarray:
    """Mean fraction of object j's mask inside object i's mask, over frames where both are non-empty.

    Args:
        areas: (n, F) pixel counts of each object's mask in F sampled frames.
        intersections: (n, n, F) pixel counts of ``mask_i & mask_j`` in those frames (symmetric in i, j).
        min_frames: fewer co-visible frames than this give NaN (no evidence either way).

    Returns:
        (n, n) float64 ``C[i, j]`` = mean over co-visible frames of ``|M_i ∩ M_j| / |M_j|``; NaN on the diagonal
        and where the objects are co-visible in fewer than ``min_frames`` frames.
    """
    areas = np.asarray(areas, dtype=np.float64)
    inter = np.asarray(intersections, dtype=np.float64)
    n = areas.shape[0]
    both = (areas[:, None, :] > 0) & (areas[None, :, :] > 0)  # (n, n, F)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(both, inter / np.where(areas[None, :, :] > 0, areas[None, :, :], 1.0), 0.0)
        counts = both.sum(axis=2)
        out = frac.sum(axis=2) / counts
    out[counts < max(1, min_frames)] = np.nan
    out[np.arange(n), np.arange(n)] = np.nan
    return out


def suppress_duplicates(contains: np.ndarray, detections: list[Detection], threshold: float) -> dict[int, int]:
    """Greedy NMS: while some pair has a containment above ``threshold`` (either way round), suppress the
    less-supported object of the pair with the largest containment (see :func:`support_key`).

    A suppressed object takes no further part (its row and column are cleared), so the survivor of a chain of
    duplicates is the best supported of them. NaN entries are ignored.

    Args:
        contains: (n, n) containment matrix (:func:`containment_matrix`), rows and columns in ``detections`` order.
        detections: the n objects.
        threshold: containment above which (strict) two objects are duplicates (reference: 0.6).

    Returns:
        ``{suppressed id: id of the surviving object it duplicates}``.
    """
    c = np.array(contains, dtype=np.float64, copy=True)
    n = len(detections)
    if c.shape != (n, n):
        raise ValueError(f"containment matrix {c.shape} does not match {n} detections")
    c[~np.isfinite(c)] = -np.inf
    np.fill_diagonal(c, -np.inf)
    suppressed: dict[int, int] = {}
    while n and c.max() > threshold:
        i, j = np.unravel_index(int(np.argmax(c)), c.shape)
        keep, drop = (i, j) if support_key(detections[i]) >= support_key(detections[j]) else (j, i)
        suppressed[detections[drop].id] = detections[keep].id
        c[drop, :] = -np.inf
        c[:, drop] = -np.inf
    for drop, keep in suppressed.items():  # a survivor may itself be suppressed later: point at the last one
        while keep in suppressed:
            keep = suppressed[keep]
        suppressed[drop] = keep
    return suppressed
