"""Step 6: every pixel's distance to the initial cloud (moving mask = distance >= rho)."""

from __future__ import annotations

import numpy as np
from prefect import task

from pickscan_tasks.common import STEP_CACHE_POLICY, StoreRef, for_each_chunk, to_float16, writing_step
from pickscan_tasks.config import MovingParams
from pickscan_tasks.initial_cloud import DistanceGrid, load_grid, world_points
from pickscan_tasks.progress import frame_progress


def moving_distance(depth: np.ndarray, poses: np.ndarray, K: np.ndarray, grid: DistanceGrid, depth_trunc: float) -> np.ndarray:
    """Distance of each pixel's 3D point to the initial cloud.

    Args:
        depth: (n,h,w) float32 metres, NaN where missing.
        poses: (n,4,4) camera-to-world (OpenCV axes).
        K: (3,3) intrinsics.
        grid: the initial cloud's distance grid.
        depth_trunc: pixels deeper than this have no point.

    Returns:
        (n,h,w) float16 metres; NaN where the pixel has no point (missing depth is never "moving").
    """
    out = np.empty(depth.shape, np.float16)
    for i in range(len(depth)):
        out[i] = to_float16(grid.distance(world_points(depth[i], K, poses[i], depth_trunc)))
    return out


def occluders(points: np.ndarray, camera_centre: np.ndarray, grid: DistanceGrid, rho: float, max_behind: float = 0.4, max_steps: int = 12) -> np.ndarray:
    """Pixels whose point is off the known scene but in front of it: something new between camera and scene.

    A pixel qualifies when its point is at least ``rho`` from the cloud and its viewing ray, continued beyond
    the point for up to ``max_behind`` metres, reaches the cloud (within ``rho``). The ray is sphere-traced:
    each step advances by the distance to the cloud, which never jumps over a surface. Surfaces that were
    simply never seen (new parts of the room) have nothing known behind them and do not qualify; a hand
    over the table does.

    Args:
        points: (h,w,3) float32 world points, NaN where there is none.
        camera_centre: (3,) world position of the camera.
        grid: distance grid of the known scene.
        rho: metres.

    Returns:
        (h,w) bool.
    """
    h, w, _ = points.shape
    flat = points.reshape(-1, 3)
    d = grid.distance(flat)
    far = np.flatnonzero(d >= rho)
    result = np.zeros(h * w, bool)
    if far.size == 0:
        return result.reshape(h, w)
    p = flat[far]
    ray = p - camera_centre.astype(np.float32)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    travelled = d[far].copy()
    known = np.zeros(far.size, bool)
    active = np.arange(far.size)
    for _ in range(max_steps):
        active = active[travelled[active] <= max_behind]
        if active.size == 0:
            break
        step = grid.distance(p[active] + travelled[active, None] * ray[active])
        hit = step < rho
        known[active[hit]] = True
        active = active[~hit]
        travelled[active] += step[~hit]
    result[far[known]] = True
    return result.reshape(h, w)


@task(name="moving-distance", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def moving_task(poses_ref: StoreRef, cloud_ref: StoreRef, params: MovingParams, fingerprint: str) -> StoreRef:
    """``moving/distance`` (T,h,w) float16: every pixel's distance to the initial cloud, NaN without a point."""
    with writing_step(poses_ref.store, "moving", params.model_dump(mode="json"), fingerprint) as (store, group, _):
        grid = load_grid(store)
        poses = np.asarray(store.root["poses"]["refined"][...])
        out = store.create_frame_array(group, "distance", "float16", store.frame_size, fill_value=np.nan)
        depth = store.input["depth"]
        with frame_progress("moving distance", store.num_frames) as advance:

            def work(a: int, b: int) -> None:
                out[a:b] = moving_distance(depth[a:b], poses[a:b], store.K, grid, params.depth_trunc_m)
                advance(b - a)

            for_each_chunk(store, work)
    return StoreRef(store=poses_ref.store, group="moving", fingerprint=fingerprint)
