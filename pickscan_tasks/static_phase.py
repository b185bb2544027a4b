"""Step 3: the end of the static phase (the first frame with an arm in view)."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
from prefect import task

from pickscan_tasks.common import STEP_CACHE_POLICY, StoreRef, camera_poses, writing_step
from pickscan_tasks.config import InitialCloudParams, MovingParams, StaticParams
from pickscan_tasks.initial_cloud import DistanceGrid, VoxelAccumulator, world_points
from pickscan_tasks.moving import occluders

#: The bootstrap scene is coarser than the initial cloud: it only has to tell "in front of the known table"
#: from "on it", and it is rebuilt several times as the camera sweeps.
BOOTSTRAP_VOXEL_M = 0.02


def border_connected(mask: np.ndarray) -> np.ndarray:
    """The pixels of ``mask`` (h,w bool) in 8-connected components that touch the image border."""
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    keep = np.zeros(n, bool)
    keep[edge[edge > 0]] = True
    return keep[labels]


def find_static_end(
    read_depth: Callable[[int, int], np.ndarray],
    num_frames: int,
    poses: np.ndarray,
    K: np.ndarray,
    fps: float,
    params: StaticParams,
    cloud: InitialCloudParams,
    moving: MovingParams,
    subsample: int = 2,
) -> int:
    """First frame whose border-connected "in front of the known scene" area exceeds ``arm_area_fraction``.

    The known scene starts as the first ``bootstrap_s`` seconds, which are assumed arm-free, and grows: every
    ``bootstrap_s`` seconds it is rebuilt from all frames before the current window, so that parts of the room
    the camera sweeps to later are known before they are tested. Pixels are subsampled by ``subsample`` in
    both directions (the decision is about an area). The arm must be seen in ``min_consecutive`` frames.

    Args:
        read_depth: ``read_depth(start, stop)`` -> (n,h,w) float32 depth of those frames.
        num_frames: T.
        poses: (T,4,4) camera-to-world.
        K: (3,3) intrinsics.
        fps: frames per second.

    Returns:
        The frame index, or ``num_frames`` when no arm ever appears.
    """
    window = max(1, int(round(params.bootstrap_s * fps)))
    Ks = K.copy()
    Ks[:2] /= subsample  # pixel u of the subsampled image is pixel subsample*u of the full one
    accumulator = VoxelAccumulator(BOOTSTRAP_VOXEL_M)
    starts = list(range(0, num_frames, window))

    def read(k: int) -> np.ndarray:
        start = starts[k]
        return np.ascontiguousarray(read_depth(start, min(start + window, num_frames))[:, ::subsample, ::subsample])

    def grow_scene(k: int, depth: np.ndarray) -> DistanceGrid | None:
        """The bootstrap grid of every window up to and including window k (the accumulator grows in order)."""
        for i in range(0, len(depth), cloud.frame_stride(fps)):
            accumulator.add_frame(world_points(depth[i], Ks, poses[starts[k] + i], cloud.depth_trunc_m))
        points = accumulator.cloud(min_views=1)
        return DistanceGrid.build(points, BOOTSTRAP_VOXEL_M, cloud.grid_margin_m, cloud.max_grid_cells // 8) if len(points) else None

    # Window k is tested against the scene of windows < k while a helper thread reads window k+1 and grows the
    # scene by window k: the same computation in the same order, with the reads and the grid builds (half of
    # the step's time, paper-3 s0) off the testing thread. One helper, so the accumulator has one writer.
    helper = ThreadPoolExecutor(1, thread_name_prefix="static-scene")
    try:
        next_depth = helper.submit(read, 0)
        grid: DistanceGrid | None = None
        run = 0
        for k, start in enumerate(starts):
            depth = next_depth.result()
            next_grid = helper.submit(grow_scene, k, depth)
            if k + 1 < len(starts):
                next_depth = helper.submit(read, k + 1)
            if grid is not None:
                for i in range(len(depth)):
                    f = start + i
                    pts = world_points(depth[i], Ks, poses[f], moving.depth_trunc_m)
                    arm = border_connected(occluders(pts, poses[f][:3, 3], grid, moving.rho_m))
                    if arm.mean() > params.arm_area_fraction:
                        run += 1
                        if run >= params.min_consecutive:
                            return f - params.min_consecutive + 1
                    else:
                        run = 0
            grown = next_grid.result()
            if grown is not None:
                grid = grown
    finally:
        # found: the scene grown by the last window is not needed, and its build may finish on its own
        helper.shutdown(wait=False, cancel_futures=True)
    return num_frames


@task(name="static-end", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def static_end_task(camera: StoreRef, params: StaticParams, cloud: InitialCloudParams, moving: MovingParams, fingerprint: str) -> StoreRef:
    """Find the end of the static phase (with the ``camera`` step's poses); group ``static`` with attribute ``static_end_frame``."""
    with writing_step(camera.store, "static", params.model_dump(mode="json"), fingerprint) as (store, _, attrs):
        depth = store.input["depth"]
        attrs["static_end_frame"] = find_static_end(
            lambda a, b: depth[a:b], store.num_frames, camera_poses(store), store.K, store.fps, params, cloud, moving
        )
    return StoreRef(store=camera.store, group="static", fingerprint=fingerprint)
