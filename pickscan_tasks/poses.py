"""Step 4: camera pose refinement of the ``camera`` step's poses (device VIO or RGB-D odometry) against the initial scene.

One frame per ``keyframe_interval_s`` is aligned to the initial cloud by robust point-to-plane ICP (Gauss-Newton with a
Huber weight, correspondences within the gate from a cell grid built once, each step's normal equations in
one compiled pass: :class:`PointToPlaneTarget`); the correction ``T_refined @ T_vio^-1`` of the
frames in between is interpolated (slerp and linear), because VIO drift is slow. Moving pixels (the arm, a
held object) are outliers that the correspondence gate and the robust weight keep out.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from prefect import task
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

from pickscan_tasks.common import STEP_CACHE_POLICY, StoreRef, camera_poses, writing_step
from pickscan_tasks.config import PoseParams
from pickscan_tasks.kernels import point_to_plane_system_into
from pickscan_tasks.neighbours import NearestWithin
from storage.capture import default_workers

#: Huber threshold of the point-to-plane residual, metres (about twice the depth noise at arm's length).
HUBER_M = 0.005


def estimate_normals(points: np.ndarray, k: int = 12, tree: cKDTree | None = None) -> np.ndarray:
    """(N,3) points -> (N,3) unit normals from the smallest principal axis of each point's k neighbours.

    ``tree``: a KD-tree of ``points`` already built (else one is). The covariances and their eigenvectors are
    computed a half of the points per core (numpy's batched ``eigh`` holds no lock): 1.43 -> 0.95 s for
    paper-1 s0's 234 000 points, equal to the bit.
    """
    tree = cKDTree(points) if tree is None else tree
    _, idx = tree.query(points, k=k, workers=-1)

    def smallest_axes(rows: slice) -> np.ndarray:
        nb = points[idx[rows]]
        nb = nb - nb.mean(axis=1, keepdims=True)
        _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
        return vecs[:, :, 0].astype(np.float32)

    bounds = np.linspace(0, len(points), default_workers() + 1).astype(int)
    with ThreadPoolExecutor(default_workers(), thread_name_prefix="normals") as pool:
        parts = list(pool.map(smallest_axes, [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]))
    return np.concatenate(parts)


class PointToPlaneTarget:
    """The initial cloud as ICP's target: its points in a cell grid for correspondences within a fixed radius
    (:class:`pickscan_tasks.neighbours.NearestWithin`) and their normals in the grid's order.

    Args:
        points: (N,3) world points.
        normals: (N,3) their unit normals.
        radius: the correspondence distance, metres.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, radius: float) -> None:
        self.grid = NearestWithin(points, radius)
        self.normals = np.ascontiguousarray(np.asarray(normals, np.float32)[self.grid.order])

    def normal_equations(self, source: np.ndarray, pose: np.ndarray, huber: float) -> tuple[np.ndarray, np.ndarray, int]:
        """``(A (6,6), b (6,), matches)`` of one robust Gauss-Newton step for camera-frame ``source`` (N,3) at
        camera-to-world ``pose`` (:func:`pickscan_tasks.kernels.point_to_plane_system_into`)."""
        A, b = np.empty((6, 6)), np.empty(6)
        g = self.grid
        matches = point_to_plane_system_into(np.ascontiguousarray(source, np.float64), np.ascontiguousarray(pose, np.float64), g.sorted_points, self.normals, g.cell_start, g.dims, g.origin, g.cell, g.radius, huber, A, b)
        return A, b, matches


def icp_point_to_plane(source: np.ndarray, target: PointToPlaneTarget, init: np.ndarray, params: PoseParams) -> tuple[np.ndarray, float]:
    """Align camera-frame points ``source`` (N,3) to the target cloud, starting from camera-to-world ``init``.

    Returns:
        (refined camera-to-world (4,4), fraction of source points with a correspondence at the end).
    """
    T = init.copy()
    inlier_fraction = 0.0
    for _ in range(params.iterations):
        A, b, matches = target.normal_equations(source, T, HUBER_M)
        inlier_fraction = matches / len(source) if len(source) else 0.0
        if matches < 30:
            break
        try:
            x = np.linalg.solve(A + 1e-9 * np.eye(6), b)
        except np.linalg.LinAlgError:
            break
        dT = np.eye(4)
        dT[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        dT[:3, 3] = x[3:]
        T = dT @ T
        if np.linalg.norm(x[:3]) < 1e-5 and np.linalg.norm(x[3:]) < 1e-5:
            break
    return T, inlier_fraction


def smooth_corrections(corrections: np.ndarray, window: int) -> np.ndarray:
    """Running median (over ``window`` keyframes, odd) of the corrections' translations and rotation vectors.

    VIO drift changes slowly, while single-keyframe ICP errors (a big arm in view, a textureless frame) are
    spikes: a median keeps the first and removes the second.
    """
    from pickscan_tasks.interactions import nan_median_filter

    if window <= 1 or len(corrections) < 3:
        return corrections
    window = min(window, len(corrections) - (1 - len(corrections) % 2))
    out = corrections.copy()
    rotvec = Rotation.from_matrix(corrections[:, :3, :3]).as_rotvec()
    for d in range(3):
        out[:, d, 3] = nan_median_filter(corrections[:, d, 3], window)
        rotvec[:, d] = nan_median_filter(rotvec[:, d], window)
    out[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    return out


def interpolate_corrections(frames: np.ndarray, corrections: np.ndarray, num_frames: int) -> np.ndarray:
    """Corrections at keyframes -> (T,4,4) corrections for every frame (slerp + linear, held at the ends).

    Args:
        frames: (M,) increasing keyframe indices.
        corrections: (M,4,4) world-frame corrections (refined = correction @ vio).
    """
    out = np.tile(np.eye(4), (num_frames, 1, 1))
    if len(frames) == 0:
        return out
    if len(frames) == 1:
        out[:] = corrections[0]
        return out
    t = np.clip(np.arange(num_frames), frames[0], frames[-1])
    out[:, :3, :3] = Slerp(frames, Rotation.from_matrix(corrections[:, :3, :3]))(t).as_matrix()
    for d in range(3):
        out[:, d, 3] = np.interp(t, frames, corrections[:, d, 3])
    return out


def refine_keyframe(depth: np.ndarray, vio_pose: np.ndarray, K: np.ndarray, target: PointToPlaneTarget, params: PoseParams, depth_trunc: float, rng: np.random.Generator) -> tuple[np.ndarray, float] | None:
    """One keyframe's refined camera-to-world pose and inlier fraction; None when it has under 100 depth pixels.

    Args:
        depth: (h,w) metres, NaN where missing.
        vio_pose: (4,4) its ``camera`` step pose, the start.
        target: the initial cloud with its normals.
        rng: draws the ``params.sample_points`` pixels aligned.
    """
    depth = np.asarray(depth, np.float32)
    v, u = np.nonzero(np.isfinite(depth) & (depth <= depth_trunc))
    if len(v) < 100:
        return None
    pick = rng.choice(len(v), min(params.sample_points, len(v)), replace=False)
    z = depth[v[pick], u[pick]]
    src = np.stack([(u[pick] - K[0, 2]) / K[0, 0] * z, (v[pick] - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return icp_point_to_plane(src, target, vio_pose, params)


def refine_poses(depth, vio: np.ndarray, K: np.ndarray, cloud: np.ndarray, fps: float, params: PoseParams, depth_trunc: float, seed: int = 0, chunk: int = 32) -> tuple[np.ndarray, dict]:
    """Refined (T,4,4) camera-to-world poses and a summary (keyframes, inlier fraction, correction sizes).

    Keyframes are refined on a thread per core, a block of ``chunk`` frames at a time (read once: reading
    single frames from zarr decompresses their whole chunk each time); keyframe ``f`` samples its pixels
    with the generator seeded ``(seed, f)``, so the result does not depend on the threads.

    Args:
        depth: (T,h,w) depth in metres, NaN where missing, sliceable along frames (a zarr array or numpy).
        vio: (T,4,4) device poses.
        cloud: (N,3) initial cloud.
        chunk: frames read at a time (the store's frame chunk).
    """
    T = len(vio)
    if not params.refine or T == 0:
        return vio.copy(), {"refined": False}
    target = PointToPlaneTarget(cloud, estimate_normals(cloud), params.max_correspondence_m)
    stride = max(1, int(round(params.keyframe_interval_s * fps)))
    keyframes = np.unique(np.r_[np.arange(0, T, stride), T - 1])

    def block(start: int) -> list[tuple[int, tuple[np.ndarray, float] | None]]:
        frames = np.asarray(depth[start : start + chunk])
        return [
            (int(f), refine_keyframe(frames[f - start], vio[f], K, target, params, depth_trunc, np.random.default_rng([seed, int(f)])))
            for f in keyframes[(keyframes >= start) & (keyframes < start + chunk)]
        ]

    with ThreadPoolExecutor(default_workers(), thread_name_prefix="keyframes") as pool:
        results = [r for rs in pool.map(block, range(0, T, chunk)) for r in rs]
    corrections, inliers, used = [], [], []
    for f, result in results:
        if result is None or result[1] < 0.3:  # too little of the frame is the known scene: keep the device pose here
            continue
        corrections.append(result[0] @ np.linalg.inv(vio[f]))
        inliers.append(result[1])
        used.append(f)
    correction = interpolate_corrections(np.asarray(used, float), smooth_corrections(np.asarray(corrections).reshape(-1, 4, 4), params.smoothing_keyframes), T)
    refined = correction @ vio
    shift = np.linalg.norm(refined[:, :3, 3] - vio[:, :3, 3], axis=1)
    summary = {
        "refined": True,
        "keyframes": len(used),
        "keyframes_rejected": int(len(keyframes) - len(used)),
        "mean_inlier_fraction": round(float(np.mean(inliers)), 4) if inliers else None,
        "median_correction_m": round(float(np.median(shift)), 5),
    }
    return refined, summary


@task(name="refine-poses", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def refine_poses_task(cloud_ref: StoreRef, camera: StoreRef, params: PoseParams, depth_trunc: float, fingerprint: str) -> StoreRef:
    """``poses/refined`` (T,4,4) camera-to-world from the ``camera`` step's poses (the device's, or odometry's)
    and the initial cloud."""
    with writing_step(cloud_ref.store, "poses", params.model_dump(mode="json"), fingerprint) as (store, group, attrs):
        depth = store.input["depth"]
        cloud = np.asarray(store.root["initial_cloud"]["points"][...])
        refined, summary = refine_poses(depth, camera_poses(store), store.K, cloud, store.fps, params, depth_trunc, chunk=int(depth.chunks[0]))
        group.create_array("refined", data=refined)
        attrs.update(summary)
    return StoreRef(store=cloud_ref.store, group="poses", fingerprint=fingerprint)
