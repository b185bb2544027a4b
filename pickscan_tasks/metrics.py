"""Accuracy measures shared by the benchmarks and the evaluation flow (pure functions)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from storage.geometry import nearest_rotation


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


def trajectory_errors(poses: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame (translation error in metres, rotation error in degrees) of camera-to-world poses against the
    truth, in the same world frame (no alignment)."""
    dt = np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1)
    rel = np.einsum("nji,njk->nik", truth[:, :3, :3], poses[:, :3, :3])
    dr = np.degrees(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1))
    return dt, dr


def canonical_triangles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,3,3) the mesh's triangles in an order fixed by their coordinates alone.

    Each triangle starts at its lexicographically smallest corner (the winding kept: a cyclic turn only) and the
    triangles are sorted lexicographically by their nine coordinates, so two meshes that hold the same triangles
    under any vertex numbering, face order or starting corner give the same array. Why: objects reconstruct on
    parallel threads, and the same mesh comes back with its rows in another order from one run to the next.

    Args:
        vertices: (V,3).
        faces: (F,3) vertex indices.
    """
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    if len(tri) == 0:
        return tri
    # the corner that sorts first (x, then y, then z) leads: order the corners by their lexicographic rank
    keys = tri.reshape(-1, 3)
    rank = np.empty(len(keys), np.int64)
    rank[np.lexsort(keys.T[::-1])] = np.arange(len(keys))
    first = rank.reshape(-1, 3).argmin(axis=1)
    turned = tri[np.arange(len(tri))[:, None], (first[:, None] + np.arange(3)) % 3]
    return turned[np.lexsort(turned.reshape(len(turned), 9).T[::-1])]


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int = 10_000, seed: int = 0) -> np.ndarray:
    """(count,3) points drawn uniformly by area from a triangle mesh's surface (seeded, reproducible).

    The draw depends on the triangles only, not on how the mesh numbers them (:func:`canonical_triangles`).

    Args:
        vertices: (V,3) metres.
        faces: (F,3) vertex indices.
    """
    tri = canonical_triangles(vertices, faces)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    which = rng.choice(len(tri), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    flip = r1 + r2 > 1  # fold the unit square onto the triangle so that the density stays uniform
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = tri[which]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])


def nearest_distances(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(N,) distance from each of ``points`` (N,3) to its nearest neighbour in ``reference`` (M,3)."""
    from scipy.spatial import cKDTree

    return cKDTree(reference).query(points, workers=-1)[0]


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Two-way mean chamfer distance, unsquared, in the points' unit: the mean of the two one-way mean
    nearest-neighbour distances (a to b and b to a), so both a missing part and a spurious part count."""
    return 0.5 * float(nearest_distances(a, b).mean() + nearest_distances(b, a).mean())


def f_score(predicted: np.ndarray, truth: np.ndarray, threshold: float) -> float:
    """F-score at ``threshold``: harmonic mean of precision (fraction of predicted points within ``threshold`` of
    the truth) and recall (fraction of true points within ``threshold`` of the prediction)."""
    precision = float((nearest_distances(predicted, truth) <= threshold).mean())
    recall = float((nearest_distances(truth, predicted) <= threshold).mean())
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def refine_alignment(source: np.ndarray, target: np.ndarray, init: np.ndarray, max_distance: float, iterations: int = 50) -> np.ndarray:
    """Point-to-point ICP (closed-form Kabsch per iteration) of ``source`` (N,3) to ``target`` (M,3) from ``init``.

    Returns:
        (4,4) transform mapping source points onto the target.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(target)
    T = np.asarray(init, np.float64).copy()
    for _ in range(iterations):
        moved = source @ T[:3, :3].T + T[:3, 3]
        dist, idx = tree.query(moved, distance_upper_bound=max_distance, workers=-1)
        ok = np.isfinite(dist)
        if ok.sum() < 3:
            break
        p, q = moved[ok], target[idx[ok]]
        pc, qc = p.mean(axis=0), q.mean(axis=0)
        u, _, vt = np.linalg.svd((p - pc).T @ (q - qc))
        d = np.sign(np.linalg.det(vt.T @ u.T))
        R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = R, qc - R @ pc
        T = step @ T
        if np.linalg.norm(step[:3, 3]) < 1e-7 and np.abs(R - np.eye(3)).max() < 1e-9:
            break
    return T


#: ICP's correspondence distances, coarse to fine (metres): the alignment at an estimate's best frame can be
#: centimetres off, and ICP within 1 cm alone then stops in a local minimum that depends on the samples drawn
#: (gt-arm paper-3 s2's banana at e90ba90: 1.43, 5.66, 5.64, 9.09 cm over sample seeds 0-3; coarse to fine
#: 0.70, 0.70, 0.71, 0.70 cm).
ICP_SCHEDULE_M = (0.04, 0.02, 0.01)


def mesh_accuracy(vertices: np.ndarray, faces: np.ndarray, true_vertices: np.ndarray, true_faces: np.ndarray, init: np.ndarray, *, samples: int = 10_000, seed: int = 0, icp_schedule_m: tuple[float, ...] = ICP_SCHEDULE_M, f_threshold_m: float = 0.005) -> dict:
    """Chamfer distance and F-score of a reconstructed mesh against the true one.

    Both meshes are sampled (``samples`` seeded points each); the reconstruction's samples are moved into the
    true mesh's frame by ``init`` (from the estimated pose), refined by point-to-point ICP run once per
    correspondence distance of ``icp_schedule_m`` (metres, coarse to fine), each from the last one's result.

    Returns:
        ``{"chamfer_m", "f_score", "alignment"}`` with the (4,4) reconstruction-to-truth transform.
    """
    est = sample_surface(vertices, faces, samples, seed)
    truth = sample_surface(true_vertices, true_faces, samples, seed + 1)
    T = np.asarray(init, np.float64)
    for max_distance in icp_schedule_m:
        T = refine_alignment(est, truth, T, max_distance)
    moved = est @ T[:3, :3].T + T[:3, 3]
    return {"chamfer_m": chamfer_distance(moved, truth), "f_score": f_score(moved, truth, f_threshold_m), "alignment": T}


def object_pose_errors(poses: np.ndarray, true_mesh_poses: np.ndarray, alignment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame (translation error m, rotation error deg) of estimated object-to-world poses after the one fixed
    alignment of the estimate's object frame to the true mesh frame.

    Args:
        poses: (T,4,4) estimated object-to-world, NaN where unknown.
        true_mesh_poses: (T,4,4) true mesh-to-world.
        alignment: (4,4) object frame -> mesh frame (``mesh_accuracy``'s ``alignment``).

    Returns:
        Both (T,) with NaN where either pose is unknown; the translation error is that of the object frame's
        origin (the object's centroid), so it does not depend on where the mesh's modeller put its origin.
    """
    truth = true_mesh_poses @ alignment
    known = np.isfinite(poses).all(axis=(1, 2)) & np.isfinite(truth).all(axis=(1, 2))
    dt, dr = np.full(len(poses), np.nan), np.full(len(poses), np.nan)
    if known.any():
        dt[known], dr[known] = trajectory_errors(poses[known], truth[known])
    return dt, dr


def fit_object_alignment(poses: np.ndarray, true_mesh_poses: np.ndarray) -> np.ndarray:
    """The one fixed object-frame -> mesh-frame transform that best explains every frame, (4,4).

    The estimate's object frame is its own (its origin the model's centroid, its axes those of the reference
    frame), so it differs from the true mesh's frame by a constant ``A`` with ``true_mesh_poses[i] @ A ==
    poses[i]`` for a perfect estimate. ``A``'s rotation is the chordal mean of the per-frame ``R_true^T R_est``;
    its translation the mean of the per-frame offsets ``R_true^T (t_est - t_true)``: the least-squares fit over
    all frames, so no single frame's error is carried into every other (as an alignment taken at one frame
    does). Frames where either pose is not finite are ignored.

    Args:
        poses: (T,4,4) estimated object-to-world.
        true_mesh_poses: (T,4,4) true mesh-to-world.

    Returns:
        (4,4) object frame -> mesh frame, for :func:`object_pose_errors`; identity when no frame has both.
    """
    ok = np.isfinite(poses).all(axis=(1, 2)) & np.isfinite(true_mesh_poses).all(axis=(1, 2))
    align = np.eye(4)
    if not ok.any():
        return align
    R_true, R_est = true_mesh_poses[ok, :3, :3], poses[ok, :3, :3]
    align[:3, :3] = nearest_rotation(np.einsum("nji,njk->ik", R_true, R_est))  # sum of R_true^T R_est
    align[:3, 3] = np.einsum("nji,nj->ni", R_true, poses[ok, :3, 3] - true_mesh_poses[ok, :3, 3]).mean(axis=0)
    return align


def align_trajectory(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``poses`` (T,4,4) camera-to-world in their own world, moved rigidly into the world of ``truth`` (T,4,4).

    For trajectories estimated in a world of their own (odometry starts at its first camera). The rotation is
    the chordal mean of the per-frame world rotations ``R_truth R_pose^T`` (well-defined even when the camera
    hardly moves, unlike a fit of camera centres); the translation then matches the mean camera centres. Frames
    with non-finite poses are ignored in the fit.
    """
    ok = np.isfinite(poses).all(axis=(1, 2)) & np.isfinite(truth).all(axis=(1, 2))
    W = nearest_rotation(np.einsum("nij,nkj->ik", truth[ok, :3, :3], poses[ok, :3, :3]))
    t = (truth[ok, :3, 3] - poses[ok, :3, 3] @ W.T).mean(axis=0)
    align = np.eye(4)
    align[:3, :3], align[:3, 3] = W, t
    return align @ poses
