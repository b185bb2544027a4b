"""Step 5: the initial (static-phase) point cloud, and the distance structure queried for every pixel.

The cloud is the voxel-centroid cloud of the static-phase frames (one point per voxel seen by at least
``min_views`` frames). Its distance structure is a dense grid over the cloud's bounding box (plus a margin)
holding the distance from each cell centre to the cloud (exact near the cloud, a Euclidean distance
transform beyond), built once and interpolated trilinearly per query.
"""

from __future__ import annotations

from dataclasses import dataclass

import edt
import numpy as np
from prefect import task
from scipy.spatial import cKDTree

from pickscan_tasks.common import CAMERA_GROUP, STEP_CACHE_POLICY, ComputedAhead, FramesInOrder, StoreRef, camera_poses, writing_step
from pickscan_tasks.config import InitialCloudParams
from pickscan_tasks.kernels import EMPTY_KEY, VOXEL_COLUMNS, VOXEL_KEY, VOXEL_POINTS, VOXEL_SUM_X, VOXEL_VIEWS, back_project_into, rehash_voxels_into, trilinear_distance_into, voxel_frame_into
from storage.capture import default_workers
from storage.errors import ScanInputError
from storage.store import ScanStore

_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


def world_points(depth: np.ndarray, K: np.ndarray, pose: np.ndarray, depth_trunc: float) -> np.ndarray:
    """Back-project one depth image to world points, NaN where there is no depth or depth > ``depth_trunc``.

    Args:
        depth: (h,w) metres, NaN where missing.
        K: (3,3) intrinsics (zero skew).
        pose: (4,4) camera-to-world (OpenCV axes).
        depth_trunc: metres.

    Returns:
        (h,w,3) float32 world points.
    """
    out = np.empty((*depth.shape, 3), np.float32)
    back_project_into(np.ascontiguousarray(depth, np.float32), np.asarray(K, np.float64), np.asarray(pose, np.float64), float(depth_trunc), out)
    return out


class VoxelAccumulator:
    """Streaming voxel fusion: per voxel, the sum and number of its points and the number of frames that saw it.

    The voxels live in a hash table (:func:`pickscan_tasks.kernels.voxel_frame_into`) that a frame's points go
    into in one pass; the sums are those of per-frame sorting and merging in frame order, to the bit, in a
    third of the time (clutter s0's 173 fused frames: 0.5-0.6 s against 1.35-1.6 s sorting).
    """

    def __init__(self, voxel: float) -> None:
        self.voxel = float(voxel)
        self._frames = 0
        self._used = 0
        self._table = self._empty(1 << 16)

    @staticmethod
    def _empty(rows: int) -> np.ndarray:
        table = np.zeros((rows, VOXEL_COLUMNS), np.int64)  # 0 is 0.0 in the statistics' float64 view too
        table[:, VOXEL_KEY] = EMPTY_KEY
        return table

    def _reserve(self, more: int) -> None:
        """Grow the table (doubling) until ``more`` new voxels keep its load at most one half."""
        rows = len(self._table)
        while 2 * (self._used + more) > rows:
            rows *= 2
        if rows > len(self._table):
            table = self._empty(rows)
            rehash_voxels_into(self._table, table)
            self._table = table

    def add_frame(self, points: np.ndarray) -> None:
        """Add one frame's points, (N,3) or (h,w,3) with NaN for pixels without a point.

        Raises:
            ValueError: a point lies too far from the origin for the voxel key range (the accumulator is then
                unusable).
        """
        pts = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        self._reserve(len(pts))
        scratch = np.empty(len(pts), np.int64), np.empty((len(pts), 4), np.float64)
        added = voxel_frame_into(pts, np.float32(self.voxel), _KEY_OFFSET, _KEY_BITS, self._frames, self._table, self._table.view(np.float64), *scratch)
        if added < 0:
            raise ValueError("points lie too far from the origin for the voxel key range")
        self._used += added
        self._frames += 1

    def cloud(self, min_views: int) -> np.ndarray:
        """(M,3) float32 centroids of the voxels seen in at least ``min_views`` frames, in voxel key order."""
        keys = self._table[:, VOXEL_KEY]
        used = np.flatnonzero(keys != EMPTY_KEY)
        values = self._table.view(np.float64)[used[np.argsort(keys[used])]]
        kept = values[values[:, VOXEL_VIEWS] >= min_views]
        return (kept[:, VOXEL_SUM_X : VOXEL_SUM_X + 3] / kept[:, VOXEL_POINTS, None]).astype(np.float32)


@dataclass(frozen=True)
class DistanceGrid:
    """Distance to a point cloud, sampled on a grid and interpolated trilinearly.

    Cell centres sit at ``origin + cell * (i, j, k)``. Within ``band`` metres of the cloud the stored values
    are exact distances from the cell centres to the nearest cloud point; beyond, they come from a Euclidean
    distance transform of the occupied cells (within a cell of the truth). Because distance is 1-Lipschitz,
    the interpolated value is within half a cell diagonal of the true distance, and much closer away from
    the surface itself.

    Attributes:
        values: (X,Y,Z) float32 distances in metres at the cell centres.
        origin: (3,) float64 world position of the centre of cell (0,0,0).
        cell: cell size in metres.
        num_points: size of the cloud the grid was built from.
    """

    values: np.ndarray
    origin: np.ndarray
    cell: float
    num_points: int

    @classmethod
    def build(cls, points: np.ndarray, voxel: float, margin: float, max_cells: int, band: float = 0.05) -> DistanceGrid:
        """Grid over the points' bounding box plus ``margin``, cells of ``voxel`` metres, coarsened by factors of
        2^(1/3) until it has at most ``max_cells`` cells."""
        points = np.ascontiguousarray(points, np.float32)
        if len(points) == 0:
            raise ValueError("cannot build a distance grid of an empty cloud")
        lo = points.min(axis=0).astype(np.float64) - margin
        hi = points.max(axis=0).astype(np.float64) + margin
        cell = float(voxel)
        while True:
            shape = np.ceil((hi - lo) / cell).astype(np.int64) + 1
            if int(np.prod(shape)) <= max_cells:
                break
            cell *= 2 ** (1 / 3)
        ijk = np.rint((points - lo) / cell).astype(np.int64)
        occupied = np.zeros(tuple(shape), bool)
        occupied[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
        values = edt.edt(~occupied, anisotropy=(cell, cell, cell), black_border=False, parallel=default_workers()).astype(np.float32, copy=False)
        near = np.flatnonzero(values.reshape(-1) <= band + cell)
        centres = np.stack(np.unravel_index(near, values.shape), axis=1) * cell + lo
        # A cloud point lies within half a cell diagonal of its occupied cell's centre, so these cells' nearest
        # points are all closer than band + 2 cells: the bound prunes the search without changing an answer.
        exact, _ = cKDTree(points).query(centres, workers=-1, distance_upper_bound=band + 2 * cell)
        values.reshape(-1)[near] = exact
        return cls(values=values, origin=lo, cell=cell, num_points=len(points))

    def distance(self, query: np.ndarray) -> np.ndarray:
        """Distance in metres from each query point (..., 3) to the cloud, float32 (...); NaN for NaN queries.

        Queries outside the grid get the interpolated value at the nearest grid point plus their distance to
        it, an upper bound of the true distance (they are at least ``margin`` from the cloud anyway).
        """
        q = np.ascontiguousarray(query, np.float32)
        out = np.empty(q.shape[:-1], np.float32)
        trilinear_distance_into(q.reshape(-1, 3), self.values, np.asarray(self.origin, np.float64), float(self.cell), out.reshape(-1))
        return out


#: Frames :func:`fuse_static_cloud`'s helper thread prepares ahead of the fusion (4 MB of points each at 192x256).
FUSE_AHEAD = 4

#: World up of the camera poses (gravity-aligned worlds are y up, like ARKit's).
WORLD_UP = np.array([0.0, 1.0, 0.0])


def dominant_plane(points: np.ndarray, tolerance: float, up: np.ndarray = WORLD_UP, max_tilt_deg: float = 10.0) -> np.ndarray | None:
    """The horizontal plane holding the most points (in a tabletop scan, the table top).

    The most populated height (a histogram of the points' heights along ``up``, bins of ``tolerance``, each
    bin counted with its two neighbours) gives a first plane; a least-squares plane through the points within
    twice ``tolerance`` of it, then through those within ``tolerance`` of that one, allows for a table a
    little off level. Walls cannot win, however many points they hold (clutter s0: a wall held more of the
    cloud than the table, and a RANSAC over all planes took it).

    Args:
        points: (N,3) world metres.
        tolerance: metres; about the cloud's voxel.
        up: (3,) unit vector, the world's up.
        max_tilt_deg: a fitted plane tilted more than this is not trusted; the level plane at the peak height
            is returned instead.

    Returns:
        (4,) float64 ``(a, b, c, d)`` with unit normal ``(a, b, c)`` pointing up: point p is on the plane when
        ``a*x + b*y + c*z + d = 0``; None with fewer than 3 points.
    """
    points = np.asarray(points, np.float64)
    up = np.asarray(up, np.float64)
    if len(points) < 3:
        return None
    height = points @ up
    lo = float(height.min())
    counts = np.bincount(((height - lo) / tolerance).astype(np.int64))
    smoothed = np.convolve(counts, np.ones(3), mode="same")
    peak = lo + (int(np.argmax(smoothed)) + 0.5) * tolerance
    plane = np.append(up, -peak)
    for band in (2 * tolerance, tolerance):
        inliers = points[np.abs(points @ plane[:3] + plane[3]) < band]
        if len(inliers) < 3:
            break
        centre = inliers.mean(axis=0)
        normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]  # smallest singular vector
        normal = normal if normal @ up >= 0 else -normal
        if normal @ up < np.cos(np.radians(max_tilt_deg)):
            break
        plane = np.append(normal, -float(normal @ centre))
    return plane


def fuse_static_cloud(read_depth, poses: np.ndarray, K: np.ndarray, stop: int, fps: float, params: InitialCloudParams, confidence=None) -> np.ndarray:
    """Fuse frames [0, stop) at the configured rate into the initial cloud, (N,3) float32 world points.

    A helper thread reads and back-projects the frames up to :data:`FUSE_AHEAD` ahead of the fusion, which
    adds them in frame order on this thread (one writer, the same cloud to the bit): reading and
    back-projecting were half of the fusion's time (paper-3 s0: 0.58 + 0.42 s against 0.88 s of adding).

    Args:
        read_depth: ``read_depth(i)`` -> (h,w) depth of frame i.
        confidence: optional ``confidence(i)`` -> (h,w) uint8; pixels below ``min_confidence`` are skipped.
    """

    def frame_points(f: int) -> np.ndarray:
        depth = read_depth(f)
        if confidence is not None:
            depth = np.where(confidence(f) >= params.min_confidence, depth, np.nan)
        return world_points(depth, K, poses[f], params.depth_trunc_m)

    frames = list(range(0, stop, params.frame_stride(fps)))
    acc = VoxelAccumulator(params.voxel_m)
    ahead = ComputedAhead(frame_points, frames, FUSE_AHEAD, "fuse-ahead")
    try:
        for f in frames:
            acc.add_frame(ahead.get(f))
    finally:
        ahead.close()
    return acc.cloud(params.min_views)


def load_grid(store: ScanStore) -> DistanceGrid:
    """The distance grid saved by :func:`initial_cloud_task`."""
    g = store.root["initial_cloud"]
    return DistanceGrid(values=np.asarray(g["grid"][...], np.float32), origin=np.asarray(g.attrs["grid_origin"]), cell=float(g.attrs["grid_cell"]), num_points=int(g["points"].shape[0]))


@task(name="initial-cloud", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def initial_cloud_task(static: StoreRef, camera: StoreRef, params: InitialCloudParams, guard_s: float, fingerprint: str) -> StoreRef:
    """Fuse the static phase (with the ``camera`` step's poses) into ``initial_cloud/points`` and save its distance
    grid ``initial_cloud/grid``; attribute ``table_plane`` is the cloud's :func:`dominant_plane` (None when the
    world is not gravity-aligned or has no horizontal plane)."""
    with writing_step(static.store, "initial_cloud", params.model_dump(mode="json"), fingerprint) as (store, group, attrs):
        end = int(store.root["static"].attrs["static_end_frame"])
        stop = max(1, end - int(round(guard_s * store.fps)))
        depth = FramesInOrder(store.input["depth"])
        conf = FramesInOrder(store.input["confidence"]) if "confidence" in store.input else None
        points = fuse_static_cloud(depth.__getitem__, camera_poses(store), store.K, stop, store.fps, params, conf.__getitem__ if conf is not None else None)
        if len(points) == 0:
            raise ScanInputError(store.path, "the static phase has no depth to build the initial cloud from", 0)
        grid = DistanceGrid.build(points, params.voxel_m, params.grid_margin_m, params.max_grid_cells)
        group.create_array("points", data=points)
        group.create_array("grid", data=grid.values.astype(np.float16), chunks=(min(64, grid.values.shape[0]), *grid.values.shape[1:]))
        # only a gravity-aligned world has a known up (odometry without an IMU keeps the first camera's frame)
        gravity_aligned = store.root[CAMERA_GROUP].attrs.get("world", "gravity-aligned") == "gravity-aligned"
        plane = dominant_plane(points, params.voxel_m) if gravity_aligned else None
        attrs.update(grid_origin=grid.origin.tolist(), grid_cell=grid.cell, fused_frames=stop, num_points=len(points), table_plane=None if plane is None else plane.tolist())
    return StoreRef(store=static.store, group="initial_cloud", fingerprint=fingerprint)
