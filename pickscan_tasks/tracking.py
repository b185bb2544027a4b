"""Step 10: each interaction's object tracked through the whole video, weight-free, from depth and camera poses.

The object is rigid, the camera poses are known and the object only moves while a hand touches it. So:

* **seed**: the seed mask (the best frame's candidate mask; the true mask for the ``oracle-mask`` baseline),
  lifted to world points, defines the object frame (origin at their centroid, axes parallel to the world's,
  metres: ``poses[best_frame]`` is a pure translation) and the first model (points in that frame, on a voxel
  grid);
* **interaction**: from the best frame forwards to the interaction's end and backwards to its start, the
  object's pose is tracked frame to frame by ICP of the model's visible points against the depth near the
  predicted silhouette (arm pixels excluded), depth-only, with a photometric residual beside it, or Open3D's
  coloured ICP (the texture holds the turns the depth cannot see), predicted with constant velocity; each
  frame's candidate mask near the predicted silhouette adds points (and their colours) to the model, so it
  covers the sides the hand turns into view;
* **rest**: outside the tracked span the first (last) tracked pose is held where the resting place before
  (after) it matches the model placed there, and unknown otherwise; a later handling of the same object is its
  own detection, merged by non-maximum suppression;
* **extension and resting places**: the in-hand track goes on past the detected span while ICP finds the
  object off the initial scene, until it rests (the detected span can start after the lift and end before the
  put-down). Where the object rested before is learnt from the frames before the span: points near where the
  track starts, last seen on and steady there, that the span's frames see through (vanished). Where it rests
  after: its old place if that is seen on again (put back), else the points off the initial scene, near where
  the track ends, that appear within seconds of it where the frames before saw room, and stay. A small
  object is low: the distances its height must exceed (off the initial scene, seen through, above the table)
  are capped at a fraction of its size once the interaction is tracked (:class:`HeightThresholds`);
* **mask**: per frame the final model is rendered at the pose (a z-buffer of its points); a pixel is the
  object's when its measured 3D point lies on the model's surface (within ``surface_tolerance_m``) near the
  silhouette and is not arm. Pixels where the depth lies behind the rendered surface are evidence that the
  object is not there; when they outweigh the surface pixels the mask is empty (the object was taken away,
  or the pose is lost), as it is when the silhouette leaves the image. A hand in front gives a partial mask.
* **boundary**: depth alone misses the outline (mixed depth at the silhouette), the parts close to the table
  and pixels without depth (dark or shiny surfaces); a colour model of the object against its surroundings,
  learnt at the best frame, adds the object-coloured pixels next to each mask, but not those well in front
  of it (something of the object's colour carried past), nor, while the object is in the hand and off its
  place, those where the initial scene was seen (what rests beside it); a moved object's mask is closed into
  the pixels off the initial scene (the slits between the mask's pieces).

Pure functions and small classes on numpy arrays; the store is read through :class:`VideoSource`.
Conventions: metres; OpenCV camera axes; poses are 4x4, camera-to-world for the camera and
object-to-world for the object; pixel (u, v) = (column, row).
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
from prefect import task
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pickscan_tasks.arm import ColourModel
from pickscan_tasks.candidates import fingertip_mask, on_plane
from pickscan_tasks.common import STEP_CACHE_POLICY, StoreRef, run_in_worker_process
from pickscan_tasks.config import TrackingParams
from pickscan_tasks.initial_cloud import DistanceGrid, load_grid
from pickscan_tasks.kernels import paired_icp_system_into, photometric_system_add, zbuffer_into
from pickscan_tasks.masks import arm_margin, close_square, dilate_square, fill_dropouts
from pickscan_tasks.nms import Detection, containment_matrix, suppress_duplicates
from pickscan_tasks.oracle import STEP as ORACLE_STEP
from storage.geometry import invert_rigid, nearest_pixels, unit_rays
from storage.store import ScanStore

__all__ = [
    "GeometricTracker",
    "MaskTracker",
    "ObjectModel",
    "TrackSeed",
    "VideoSource",
    "coloured_icp_to_segment",
    "image_normals",
    "icp_to_segment",
    "render_depth",
]

#: Frames per selection when :meth:`VideoSource.kept` reads its frames (one selection decodes its chunks together).
KEPT_BATCH = 64

#: Huber threshold of the ICP point-to-plane residual, metres (about twice the depth noise at arm's length).
HUBER_M = 0.005


@dataclass(frozen=True)
class TrackSeed:
    """Where an object is known: its interaction and best frame (capture indices, inclusive) and its (h,w) bool
    mask in that frame (discovery's candidate mask there, or the ``oracle-mask`` baseline's true mask)."""

    id: int
    start: int
    end: int
    best_frame: int
    mask: np.ndarray


@dataclass
class Frame:
    """One frame's inputs: (h,w) float32 depth (NaN = none), (h,w) bool arm and candidate masks, (h,w) float16
    distance to the initial cloud (metres, NaN = no point), (4,4) camera-to-world, (h,w,3) uint8 RGB."""

    depth: np.ndarray
    arm: np.ndarray
    candidate: np.ndarray
    distance: np.ndarray
    camera: np.ndarray
    rgb: np.ndarray


def _read_on_first_use(name: str) -> functools.cached_property:
    return functools.cached_property(lambda frame: frame.video.image(name, frame.t))


class StoredFrame(Frame):
    """A :class:`Frame` of a :class:`VideoSource` whose images are each read from the store when first used:
    most passes over the video need two or three of the five (a track of paper-1 s0 read every chunk of each
    5.8 times, 23 s of its 83, when frames were read whole)."""

    def __init__(self, video: VideoSource, t: int) -> None:  # not the dataclass's: the images come on demand
        self.video, self.t = video, t
        self.camera = video.cameras[t]

    depth = _read_on_first_use("depth")
    arm = _read_on_first_use("arm")
    candidate = _read_on_first_use("candidate")
    distance = _read_on_first_use("distance")
    rgb = _read_on_first_use("rgb")


class VideoSource:
    """Frame access to a scan store's depth, RGB, arm and candidate masks, distances to the initial cloud and
    refined camera poses, one cached chunk per array (tracking walks frames in order, forwards or backwards)."""

    def __init__(self, store: ScanStore) -> None:
        self.K = store.K
        self.num_frames = store.num_frames
        self.h, self.w = store.frame_size
        self.chunk = store.chunk_frames
        self.cameras = np.asarray(store.root["poses"]["refined"][...])
        self.fps = store.fps
        plane = store.root["initial_cloud"].attrs.get("table_plane")
        self.table_plane = None if plane is None else np.asarray(plane, np.float64)  # (4,) or None: no table found
        self._arrays = {"depth": store.input["depth"], "rgb": store.input["rgb"], "arm": store.root["arm"]["mask"], "candidate": store.root["candidates"]["mask"], "distance": store.root["moving"]["distance"]}
        self._cache: dict[str, tuple[int, np.ndarray]] = {}
        self._kept: dict[str, dict[int, np.ndarray]] = {}
        self._store = store
        self._scene: DistanceGrid | None = None
        arm = store.root["arm"]
        #: the arm step's colour model (arm against scene), None when its backend learns none
        self.arm_colours = ColourModel(np.asarray(arm["colour_log_odds"][...]), int(arm.attrs["params"]["color_bins"])) if "colour_log_odds" in arm else None

    def scene_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) metres from world ``points`` (N,3) to the initial cloud (its distance grid, loaded on first use)."""
        if self._scene is None:
            self._scene = load_grid(self._store)
        return self._scene.distance(points)

    def image(self, name: str, t: int) -> np.ndarray:
        """Frame ``t`` of the array ``name`` (``depth``, ``rgb``, ``arm``, ``candidate`` or ``distance``)."""
        kept = self._kept.get(name, {}).get(t)
        if kept is not None:
            return kept
        c = t // self.chunk
        hit = self._cache.get(name)
        if hit is None or hit[0] != c:
            hit = (c, np.asarray(self._arrays[name][c * self.chunk : (c + 1) * self.chunk]))
            self._cache[name] = hit
        return hit[1][t - c * self.chunk]

    def frame(self, t: int) -> Frame:
        return StoredFrame(self, t)

    @contextlib.contextmanager
    def kept(self, frames: Iterable[int], names: tuple[str, ...] = ("depth", "arm")) -> Iterator[None]:
        """Within the block, ``frames`` of the arrays ``names`` come from memory, read once on entry (each chunk
        decoded once, in selections of :data:`KEPT_BATCH` frames). For passes that visit the same sparse frames
        again and again: the resting-place passes sample a few frames of every chunk of their windows, and
        each of their five or six visits decoded the whole chunks again (paper-1 s0's brick: 792 of its 974
        depth chunk reads)."""
        wanted = sorted(set(frames))
        for name in names:
            kept = self._kept.setdefault(name, {})
            for i in range(0, len(wanted), KEPT_BATCH):
                batch = wanted[i : i + KEPT_BATCH]
                kept.update(zip(batch, self._arrays[name].get_orthogonal_selection((batch,))))
        try:
            yield
        finally:
            for name in names:
                self._kept.pop(name, None)


class MaskTracker(Protocol):
    """A tracker: from one seed, every frame's mask of the object (written chunk by chunk) and its poses.

    A learned video-object tracker (XMem, Cutie, SAM 2 with user-supplied weights) fits this interface with
    NaN poses; the geometric tracker below also returns object-to-world poses.
    """

    def track(self, video: VideoSource, seed: TrackSeed, write_masks: Callable[[int, np.ndarray], None]) -> np.ndarray:
        """Track ``seed`` through ``video``; call ``write_masks(start, masks)`` with (n,h,w) bool masks of frames
        ``start .. start+n-1`` for chunk-aligned, consecutive ranges covering the video; return (T,4,4)
        object-to-world poses, NaN where unknown."""
        ...


# ---------------------------------------------------------------------------------------------- geometry


def camera_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(h,w) metres -> (h,w,3) float32 camera-frame points, NaN where depth is NaN."""
    h, w = depth.shape
    return (unit_rays(K, h, w) * depth.reshape(-1, 1).astype(np.float32)).reshape(h, w, 3)


def image_normals(points: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    """Unit normals of an organised (h,w,3) point image from central differences, facing the camera.

    Args:
        points: (h,w,3) camera-frame points, NaN = none.
        where: (h,w) bool pixels to compute (all by default; the rest stay NaN, which saves time).

    Returns:
        (h,w,3) float32; NaN at the border, next to missing points and where the differences are degenerate.
    """
    h, w, _ = points.shape
    n = np.full(points.shape, np.nan, np.float32)
    inner = np.zeros((h, w), bool)
    inner[1:-1, 1:-1] = True
    r, c = np.nonzero(inner if where is None else inner & where)
    cross = np.cross(points[r, c + 1] - points[r, c - 1], points[r + 1, c] - points[r - 1, c])
    with np.errstate(invalid="ignore", divide="ignore"):
        cross /= np.linalg.norm(cross, axis=-1, keepdims=True)
    flip = (cross * points[r, c]).sum(axis=-1) > 0  # a surface facing the camera has n . p < 0
    cross[flip] *= -1
    n[r, c] = cross
    return n


def render_depth(points_cam: np.ndarray, K: np.ndarray, h: int, w: int, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer of a point model: per pixel the depth of the nearest point, splatted so that points
    ``spacing_m`` apart leave no holes.

    Args:
        points_cam: (N,3) model points in the camera frame.
        K: (3,3) intrinsics.
        h, w: image size.
        spacing_m: spacing of the model's points (its voxel size).

    Returns:
        ``(depth, raw)``: (h,w) float32 splatted depth and the unsplatted one (one pixel per point), inf where
        nothing renders.
    """
    raw = np.full(h * w, np.inf, np.float32)
    pixel = np.empty(len(points_cam), np.int64)
    zbuffer_into(np.ascontiguousarray(points_cam, np.float64), np.asarray(K, np.float64), w, raw, pixel)
    ok = pixel >= 0
    if not ok.any():
        return raw.reshape(h, w), raw.reshape(h, w)
    z = points_cam[ok, 2].astype(np.float32)
    raw = raw.reshape(h, w)
    radius = int(np.ceil(0.5 * K[0, 0] * spacing_m / max(float(np.median(z)), 0.05)))
    size = 2 * max(radius, 1) + 1
    splat = cv2.erode(raw, np.ones((size, size), np.uint8))  # erosion = min filter: the nearest point wins
    splat[splat > 1e30] = np.inf  # OpenCV pads with FLT_MAX, not inf
    return splat, raw


def _se3(x: np.ndarray) -> np.ndarray:
    d = np.eye(4)
    d[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
    d[:3, 3] = x[3:]
    return d


@dataclass(frozen=True)
class IcpResult:
    """Result of :func:`icp_to_segment`: the object-to-camera pose, the number of model points with a
    correspondence at the end, and the number of visible model points tried."""

    pose: np.ndarray
    inliers: int
    visible: int


def visible_points(model: np.ndarray, model_normals: np.ndarray, obj_to_cam: np.ndarray, K: np.ndarray, h: int, w: int, tolerance_m: float) -> np.ndarray:
    """Indices of the model points seen at ``obj_to_cam``: inside the image, facing the camera and not behind
    the model's own nearer surface (z within ``tolerance_m`` of the z-buffer at their pixel)."""
    cam = np.ascontiguousarray(model @ obj_to_cam[:3, :3].T + obj_to_cam[:3, 3], np.float64)
    facing = ((model_normals @ obj_to_cam[:3, :3].T) * cam).sum(axis=1) < 0
    zbuf = np.full(h * w, np.inf)
    pixel = np.empty(len(cam), np.int64)
    zbuffer_into(cam, np.asarray(K, np.float64), w, zbuf, pixel)
    ok = pixel >= 0
    front = cam[:, 2] <= zbuf[np.where(ok, pixel, 0)] + tolerance_m
    return np.flatnonzero(ok & facing & front)


@dataclass(frozen=True)
class IntensityImage:
    """A frame's intensity for :class:`Photometric`: ``image`` (h,w) float64, the mean of R, G and B in [0, 1]
    smoothed by a Gaussian, its gradients per pixel along columns (``grad_u``) and rows (``grad_v``), and the
    (3,3) intrinsics ``K`` of its pixels."""

    image: np.ndarray
    grad_u: np.ndarray
    grad_v: np.ndarray
    K: np.ndarray

    @classmethod
    def of(cls, rgb: np.ndarray, K: np.ndarray, blur_px: float) -> IntensityImage:
        """From (h,w,3) uint8 ``rgb`` at intrinsics ``K``, smoothed with a Gaussian of ``blur_px`` pixels (0: none):
        the model's colours are means over voxels, about one depth pixel wide."""
        image = rgb.astype(np.float64).mean(axis=2) / 255.0
        if blur_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), blur_px)
        grad_v, grad_u = np.gradient(image)
        return cls(image=image, grad_u=grad_u, grad_v=grad_v, K=np.asarray(K, np.float64))


@dataclass(frozen=True)
class Photometric:
    """The photometric residual of :func:`icp_to_segment` (``kernels.photometric_system_add``): the model points'
    ``intensity`` ((N,) float64, as the image's) against the frame's ``image``, Huber-weighted beyond ``huber``
    (intensity units), ``weight`` times (metres^2 per intensity^2) beside the geometric residuals."""

    intensity: np.ndarray
    image: IntensityImage
    weight: float
    huber: float


def icp_to_segment(
    model: np.ndarray,
    init: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    iterations: int,
    gate_m: float,
    point_weight: float,
    photometric: Photometric | None = None,
) -> IcpResult:
    """Align model points to the measured points of the object's segment by ICP with nearest-neighbour pairs.

    Each step pairs every model point with its nearest target point (pairs farther than ``gate_m`` dropped)
    and takes a Gauss-Newton step on the point-to-plane residual ``(x - y) . n_y`` (Huber-weighted) plus
    ``point_weight`` times the point-to-point residual ``x - y``: point-to-plane alone slides along a
    cylinder's axis or a box's face, the point term ties the segment's extent to the model's.

    Args:
        model: (N,3) visible model points, object frame.
        init: (4,4) initial object-to-camera pose.
        target: (M,3) measured camera-frame points of the segment.
        target_normals: (M,3) their unit normals (NaN rows allowed: point term only).
        iterations: Gauss-Newton steps.
        gate_m: correspondence distance, metres.
        point_weight: weight of the point-to-point residual relative to the point-to-plane one.
        photometric: the model points' intensities against the frame's image (its texture holds a turn about a
            symmetry axis, which the depth does not see), or None.

    Returns:
        :class:`IcpResult` with the refined object-to-camera pose.
    """
    T = init.copy()
    if len(model) < 3 or len(target) < 3:
        return IcpResult(pose=T, inliers=0, visible=len(model))
    tree = cKDTree(target, balanced_tree=False, compact_nodes=False)
    normals = np.ascontiguousarray(np.nan_to_num(target_normals.astype(np.float64)))
    A, b = np.empty((6, 6)), np.empty(6)
    inliers = 0
    for _ in range(iterations):
        x = model @ T[:3, :3].T + T[:3, 3]
        _, idx = tree.query(x, distance_upper_bound=gate_m)
        inliers = paired_icp_system_into(x, idx, target, normals, HUBER_M, point_weight, A, b)
        if inliers < 10:
            break
        if photometric is not None:
            image = photometric.image
            photometric_system_add(x, idx, len(target), photometric.intensity, image.image, image.grad_u, image.grad_v, image.K, photometric.huber, photometric.weight, A, b)
        try:
            step = np.linalg.solve(A + 1e-6 * np.eye(6), b)
        except np.linalg.LinAlgError:
            break
        T = _se3(step) @ T
        if np.linalg.norm(step[:3]) < 1e-4 and np.linalg.norm(step[3:]) < 1e-4:
            break
    return IcpResult(pose=T, inliers=inliers, visible=len(model))


def coloured_icp_to_segment(
    model: np.ndarray,
    init: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    colours: tuple[np.ndarray, np.ndarray],
    iterations: int,
    gate_m: float,
    lambda_geometric: float,
) -> IcpResult:
    """:func:`icp_to_segment`'s alignment by Open3D's coloured ICP (Park, Zhou and Koltun 2017): the point-to-plane
    residual plus a photometric one, the model points' intensities (the mean of R, G and B: hue alone counts for
    nothing) against the target's intensity gradient on its tangent planes, weighted ``lambda_geometric`` and
    ``1 - lambda_geometric``. A turn about a symmetry axis (a bottle's about its own) moves no surface but moves
    the texture. It has no point-to-point term: a flat face of one colour slides in its own plane.

    Args:
        model, init, target, target_normals, iterations, gate_m: as :func:`icp_to_segment` (target rows without a
            normal are left out).
        colours: (N,3) model and (M,3) target RGB in [0, 1].
        lambda_geometric: weight of the geometric residual, in [0, 1].

    Returns:
        :class:`IcpResult`; the inliers are the pairs within ``gate_m`` at the end (0 when there were none).
    """
    import open3d as o3d  # only this ICP method needs it

    ok = np.isfinite(target_normals).all(axis=1)
    if len(model) < 3 or ok.sum() < 3:
        return IcpResult(pose=init.copy(), inliers=0, visible=len(model))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(model, np.float64)))
    source.colors = o3d.utility.Vector3dVector(np.asarray(colours[0], np.float64))
    segment = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target[ok], np.float64)))
    segment.normals = o3d.utility.Vector3dVector(np.asarray(target_normals[ok], np.float64))
    segment.colors = o3d.utility.Vector3dVector(np.asarray(colours[1][ok], np.float64))
    registration = o3d.pipelines.registration
    try:
        result = registration.registration_colored_icp(
            source, segment, gate_m, np.asarray(init, np.float64),
            registration.TransformationEstimationForColoredICP(lambda_geometric=lambda_geometric),
            registration.ICPConvergenceCriteria(max_iteration=iterations),
        )
    except RuntimeError as exc:  # Open3D raises when no model point has a target within the gate
        if "No correspondences" not in str(exc):
            raise
        return IcpResult(pose=init.copy(), inliers=0, visible=len(model))
    return IcpResult(pose=np.asarray(result.transformation), inliers=len(result.correspondence_set), visible=len(model))


def clusters(points: np.ndarray, link_m: float) -> np.ndarray:
    """(N,) int labels of the groups of (N,3) points joined by chains of neighbours closer than ``link_m`` (metres)."""
    n = len(points)
    if n == 0:
        return np.zeros(0, np.int64)
    pairs = cKDTree(points).query_pairs(link_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def largest_cluster(points: np.ndarray, link_m: float) -> np.ndarray:
    """Indices of the largest group of (N,3) points joined by chains of neighbours closer than ``link_m``
    (metres); empty for no points."""
    labels = clusters(points, link_m)
    return np.flatnonzero(labels == np.bincount(labels).argmax()) if len(labels) else labels


# ---------------------------------------------------------------------------------------------- colour


def learn_object_colours(rgb: np.ndarray, mask: np.ndarray, excluded: np.ndarray, ring_px: tuple[int, int], bins: int) -> ColourModel | None:
    """Colour model of an object against its surroundings in one frame: the mask (eroded by a pixel, the
    mixed outline stays out) against the ring ``ring_px[0] .. ring_px[1]`` pixels around it. The hand is part
    of the surroundings (its shaded fingers, which the arm mask can miss, must not read as the object).

    Args:
        rgb: (h,w,3) uint8.
        mask: (h,w) bool the object.
        excluded: (h,w) bool pixels that are not the object's sample (the arm over the mask).
        ring_px: inner and outer distance of the surroundings' ring, pixels (square kernels).
        bins: chroma levels of :class:`~pickscan_tasks.arm.ColourModel`.

    Returns:
        The model (log-odds object vs surroundings), None when either sample is empty.
    """
    inside = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~excluded
    ring = (dilate_square(mask, ring_px[1]) & ~dilate_square(mask, ring_px[0])) | (excluded & dilate_square(mask, ring_px[1]))
    if not inside.any() or not ring.any():
        return None
    return ColourModel.learn(rgb[inside], rgb[ring], bins)


def grow_by_colour(mask: np.ndarray, rgb: np.ndarray, excluded: np.ndarray, colours: ColourModel, ring_px: int, min_log_odds: float) -> np.ndarray:
    """The mask grown into the object-coloured pixels around it: pixels within ``ring_px`` of it whose colour
    log-odds exceed ``min_log_odds`` join when they connect to it (8-connected); the mask's holes are filled.

    Args:
        mask: (h,w) bool.
        rgb: (h,w,3) uint8.
        excluded: (h,w) bool pixels that never join (the arm).
        colours: object-vs-surroundings model (:func:`learn_object_colours`).
        ring_px: how far the mask may grow, pixels (square kernel).
        min_log_odds: colour evidence needed to join.

    Returns:
        (h,w) bool, a superset of ``mask`` minus ``excluded``.
    """
    box = _bbox(mask, ring_px + 1)
    if box is None:
        return mask
    m = mask[box]
    out = mask.copy()
    join = dilate_square(m, ring_px) & ~m & ~excluded[box]
    if join.any():
        join[join] = colours.score(rgb[box][join]) > min_log_odds
    labels, _ = ndimage.label(m | join, structure=np.ones((3, 3), bool))
    touched = np.unique(labels[m])
    grown = np.isin(labels, touched[touched > 0])
    # holes of the mask before it grew (pixels without depth inside the object): holes closed by the growth
    # can be a neighbour whose outline the ring traced
    out[box] = grown | (ndimage.binary_fill_holes(m) & ~excluded[box])
    return out


def in_front_of(mask: np.ndarray, depth: np.ndarray, margin_m: float, bleed_px: int) -> np.ndarray:
    """(h,w) bool: pixels farther than ``bleed_px`` from ``mask`` whose depth is more than ``margin_m`` nearer
    than the mask's nearest (its 5th percentile, a few stray pixels aside): something standing in front of
    the object, not its outline. The pixels next to the mask are left out: at an occluder's edge the depth
    bleeds over the object's outline (paper-1 s0: the mustard bottle's pixels beside the mug carried in front
    of it measure the mug's depth). All False when the mask has no depth.

    Args:
        mask: (h,w) bool.
        depth: (h,w) float32 metres, NaN = none.
        margin_m: metres.
        bleed_px: pixels (square kernel).
    """
    own = depth[mask]
    own = own[np.isfinite(own)]
    if not own.size:
        return np.zeros(mask.shape, bool)
    with np.errstate(invalid="ignore"):
        return (depth < np.percentile(own, 5) - margin_m) & ~dilate_square(mask, bleed_px)


def occluder_holes(holes: np.ndarray, front: np.ndarray, own: np.ndarray) -> np.ndarray:
    """(h,w) bool: the pixels of ``holes`` in 8-connected pieces whose outline (the pixels 8-adjacent to them)
    touches more pixels of ``front`` than of ``own``: depth lost on something in front of the object, not on
    the object. An outline pixel beside two pieces counts for the one of the larger label.

    Args:
        holes: (h,w) bool pixels without depth.
        front: (h,w) bool pixels of what stands in front of the object.
        own: (h,w) bool the object's pixels.
    """
    if not front.any() or not holes.any():
        return np.zeros_like(holes)
    n, labels = cv2.connectedComponents(holes.astype(np.uint8), connectivity=8)
    ring = dilate_square(holes, 1) & ~holes
    grown = cv2.dilate(labels.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int64)  # an outline pixel's piece
    occluder = np.bincount(grown[ring & front], minlength=n) > np.bincount(grown[ring & own], minlength=n)
    occluder[0] = False
    return occluder[labels]


def held_by_colour(rgb: np.ndarray, moved: np.ndarray, arm: np.ndarray, hand: np.ndarray, colours: ColourModel, reach_px: int, min_log_odds: float) -> np.ndarray:
    """The object-coloured pieces off the initial scene that touch the hand: what a hand holds when neither
    the tracked pose nor the candidate shows it.

    Args:
        rgb: (h,w,3) uint8.
        moved: (h,w) bool pixels off the initial scene (distance to it >= rho).
        arm: (h,w) bool the (dilated) arm; never part of the result.
        hand: (h,w) bool the part of the arm a held piece must touch (not the forearm beside an object
            resting on the table).
        colours: object-vs-surroundings model (:func:`learn_object_colours`).
        reach_px: a piece belongs to the hand when it comes this close to the arm, pixels (square kernel).
        min_log_odds: colour evidence a pixel needs.

    Returns:
        (h,w) bool: the 8-connected pieces of object-coloured, moved, non-arm pixels within ``reach_px`` of
        the hand.
    """
    sel = moved & ~arm
    if sel.any():
        sel[sel] = colours.score(rgb[sel]) > min_log_odds
    labels, _ = ndimage.label(sel, structure=np.ones((3, 3), bool))
    touching = np.unique(labels[dilate_square(hand, reach_px) & sel])
    return np.isin(labels, touching[touching > 0])


# ---------------------------------------------------------------------------------------------- the model


#: Bits per axis of :func:`lexicographic_codes` (three fit in an int64).
_CODE_BITS = 21


def lexicographic_codes(keys: np.ndarray) -> np.ndarray | None:
    """(N,3) int64 voxel indices -> (N,) int64 codes whose numeric order is the rows' lexicographic order (equal
    rows, equal codes); None when the rows span 2**21 voxels or more along an axis.

    ``np.unique(keys, axis=0)`` sorts the rows as structured records, 14 ms a call for an object model's 10^5
    voxels (a seventh of a track's time, measured on paper-1 s0); sorting one int64 per row gives the same
    voxels in the same order several times faster."""
    if not len(keys):
        return None
    low = keys.min(axis=0)
    shifted = keys - low
    if (shifted.max(axis=0) >= 1 << _CODE_BITS).any():
        return None
    return (shifted[:, 0] << (2 * _CODE_BITS)) | (shifted[:, 1] << _CODE_BITS) | shifted[:, 2]


class ObjectModel:
    """An object's surface as voxel-centre points in its own frame, grown frame by frame.

    Each voxel keeps the number of observations that fell in it and the sum of their normals (each oriented
    towards the camera that saw it, so the mean normal points out of the surface even for a mug's inside). A
    voxel is part of the model once ``min_views`` observations fell in it (the seed counts for that many), so
    isolated noise and flying pixels stay out. A ``coloured`` model also keeps the sum of their colours.
    """

    def __init__(self, voxel_m: float, min_views: int, coloured: bool = False) -> None:
        self.voxel = float(voxel_m)
        self.min_views = int(min_views)
        self.coloured = coloured
        self._keys = np.zeros((0, 3), np.int64)
        self._counts = np.zeros(0, np.int64)
        self._normal_sums = np.zeros((0, 3), np.float64)
        self._colour_sums = np.zeros((0, 3), np.float64)
        self.points = np.zeros((0, 3), np.float64)
        self.normals = np.zeros((0, 3), np.float64)
        self.colours = np.zeros((0, 3), np.float64)
        self.tree: cKDTree | None = None

    def add(self, points: np.ndarray, normals: np.ndarray, weight: int = 1, colours: np.ndarray | None = None) -> None:
        """Add (N,3) object-frame points with (N,3) unit normals (rows with NaN ignored), each counting
        ``weight`` observations, and, if the model is ``coloured``, their (N,3) RGB colours in [0, 1] (required
        then, ignored otherwise)."""
        ok = np.isfinite(points).all(axis=1) & np.isfinite(normals).all(axis=1)
        if not ok.any():
            return
        keys = np.concatenate([self._keys, np.floor(points[ok] / self.voxel).astype(np.int64)])
        counts = np.concatenate([self._counts, np.full(int(ok.sum()), weight, np.int64)])
        sums = np.concatenate([self._normal_sums, normals[ok] * weight])
        codes = lexicographic_codes(keys)
        if codes is None:
            self._keys, inverse = np.unique(keys, axis=0, return_inverse=True)
        else:
            _, first, inverse = np.unique(codes, return_index=True, return_inverse=True)
            self._keys = keys[first]
        inverse = inverse.reshape(-1)
        self._counts = np.bincount(inverse, weights=counts, minlength=len(self._keys)).astype(np.int64)
        self._normal_sums = np.stack([np.bincount(inverse, weights=sums[:, k], minlength=len(self._keys)) for k in range(3)], axis=1)
        if self.coloured:
            colour_sums = np.concatenate([self._colour_sums, np.asarray(colours, np.float64)[ok] * weight])
            self._colour_sums = np.stack([np.bincount(inverse, weights=colour_sums[:, k], minlength=len(self._keys)) for k in range(3)], axis=1)

    def rebuild(self) -> None:
        """Refresh ``points``, ``normals``, ``colours`` (a coloured model's) and ``tree`` from the voxels seen often enough."""
        keep = self._counts >= self.min_views
        self.points = (self._keys[keep] + 0.5) * self.voxel
        n = self._normal_sums[keep]
        self.normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        if self.coloured:
            self.colours = self._colour_sums[keep] / self._counts[keep, None]
        self.tree = cKDTree(self.points) if len(self.points) else None

    def __len__(self) -> int:
        return len(self.points)


# ---------------------------------------------------------------------------------------------- the tracker


def _translation(t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def orthonormalised(pose: np.ndarray) -> np.ndarray:
    """(4,4) ``pose`` with its rotation replaced by the nearest proper rotation (SVD), translation kept.

    Poses chained frame to frame (ICP increments, constant-velocity prediction through ``invert_rigid``, which
    takes R^T for the inverse) drift off SO(3) a little each frame, and the drift compounds: on paper-2 s0 it
    reached rotation entries of 7304 after about a thousand frames and scipy refused the matrix."""
    out = np.array(pose, dtype=np.float64)
    u, _, vt = np.linalg.svd(out[:3, :3])
    out[:3, :3] = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    return out


def _motion(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation metres, rotation degrees) of the rigid motion between poses ``a`` and ``b``."""
    d = invert_rigid(a) @ b
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(np.linalg.norm(Rotation.from_matrix(d[:3, :3]).as_rotvec())))


def _bbox(mask: np.ndarray, margin: int) -> tuple[slice, slice] | None:
    rows = np.flatnonzero(mask.any(axis=1))
    if not rows.size:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return slice(max(0, rows[0] - margin), min(h, rows[-1] + margin + 1)), slice(max(0, cols[0] - margin), min(w, cols[-1] + margin + 1))


def _crop_K(K: np.ndarray, box: tuple[slice, slice]) -> np.ndarray:
    k = K.copy()
    k[0, 2] -= box[1].start
    k[1, 2] -= box[0].start
    return k


def _facing(points: np.ndarray, normals: np.ndarray, min_cos: float) -> np.ndarray:
    """(h,w) bool: pixels whose surface faces the camera at more than ``min_cos`` (flying pixels at depth
    edges and grazing surfaces are not)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = -(points * normals).sum(axis=-1) / np.linalg.norm(points, axis=-1)
    return cos > min_cos


@dataclass(frozen=True)
class HandColours:
    """What tells the pixels of the hand that the arm mask missed (its shaded fingers beside a held object) from
    the object's: the arm step's colour model (log-odds arm vs scene) and one of the hand against this object
    (log-odds hand vs object, :meth:`GeometricTracker._hand_colours`)."""

    arm: ColourModel
    hand_vs_object: ColourModel


@dataclass
class _View:
    """The model rendered in one frame, cropped to the silhouette's neighbourhood."""

    box: tuple[slice, slice]
    K: np.ndarray  # intrinsics of the crop
    rendered: np.ndarray  # (hc,wc) float32 rendered depth, inf outside the silhouette
    points: np.ndarray  # (hc,wc,3) measured camera-frame points
    arm: np.ndarray  # (hc,wc) bool, dilated
    candidate: np.ndarray  # (hc,wc) bool
    moved: np.ndarray  # (hc,wc) bool: the point is off the initial scene (distance >= rho)
    rgb: np.ndarray | None = None  # (hc,wc,3) float RGB in [0, 1] when the model is coloured, else None
    intensity: IntensityImage | None = None  # for the photometric residual (``icp_photometric_weight``), else None


def middle_extent(points: np.ndarray) -> float:
    """The middle principal extent of (N,3) points, metres: the spread between the 5th and 95th percentiles
    along their second principal axis (a box's second-longest edge; a partial view of one face still shows
    both of its edges, where the smallest extent would be its depth); 0.0 for fewer than 3 points."""
    if len(points) < 3:
        return 0.0
    centred = points - points.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    along = centred @ axes[1]
    return float(np.percentile(along, 95) - np.percentile(along, 5))


@dataclass(frozen=True)
class HeightThresholds:
    """The tracker's distances that an object's height must exceed, metres."""

    off_scene_m: float
    """A point this far from the initial cloud is off the scene (``moving.rho_m``)."""
    vanish_m: float
    """A resting place is seen through when the depth lies this far behind it (``tracking.vanish_margin_m``)."""
    table_m: float
    """Resting places hold no point this close to the table's plane (``tracking.place_table_m``)."""

    def capped(self, cap_m: float) -> HeightThresholds:
        """The thresholds, none above ``cap_m``."""
        return HeightThresholds(min(self.off_scene_m, cap_m), min(self.vanish_m, cap_m), min(self.table_m, cap_m))


#: The lowest cap of :class:`HeightThresholds`, metres: about twice the depth noise at arm's length.
MIN_HEIGHT_CAP_M = 0.005


@dataclass
class GeometricTracker:
    """The default, weight-free tracker (see the module docstring); implements :class:`MaskTracker`.

    Attributes:
        params: the tracking section of the configuration.
        rho_m: distance to the initial cloud from which a point is off the scene (``moving.rho_m``).
        stats: filled by :meth:`track`: frames, seconds, ICP frames, model points, mask frames, the capped
            off-scene distance.
        heights: the distances an object's height must exceed; :meth:`track` caps them at
            ``params.height_cap_fraction`` of the object's size once the hand has turned it.
    """

    params: TrackingParams
    rho_m: float
    stats: dict = field(default_factory=dict)
    heights: HeightThresholds = field(init=False)

    def __post_init__(self) -> None:
        self.heights = HeightThresholds(self.rho_m, self.params.vanish_margin_m, self.params.place_table_m)

    @property
    def _photometric(self) -> bool:
        """Whether the tracker's own ICP adds the photometric residual (its model then keeps colours)."""
        return self.params.icp_method == "point_to_plane" and self.params.icp_photometric_weight > 0

    @property
    def _coloured(self) -> bool:
        """Whether the model keeps its voxels' colours (for the coloured ICP or the photometric residual)."""
        return self.params.icp_method == "colored" or self._photometric

    # ---------------------------------------------------------------- per-frame pieces
    def _view(self, video: VideoSource, frame: Frame, model: ObjectModel, pose: np.ndarray) -> _View | None:
        p = self.params
        obj_to_cam = invert_rigid(frame.camera) @ pose
        cam = model.points @ obj_to_cam[:3, :3].T + obj_to_cam[:3, 3]
        rendered, _ = render_depth(cam, video.K, video.h, video.w, model.voxel)
        box = _bbox(np.isfinite(rendered), p.search_margin_px)
        if box is None:
            return None
        K = _crop_K(video.K, box)
        return _View(
            box=box,
            K=K,
            rendered=rendered[box],
            points=camera_points(frame.depth[box], K),
            arm=arm_margin(frame.arm[box], p.arm_dilation_px),
            candidate=frame.candidate[box],
            moved=np.asarray(frame.distance[box], np.float32) >= self.heights.off_scene_m,
            rgb=frame.rgb[box] / 255.0 if self._coloured else None,
            intensity=IntensityImage.of(frame.rgb[box], K, p.icp_intensity_blur_px) if self._photometric else None,
        )

    def _fit(self, video: VideoSource, frame: Frame, model: ObjectModel, pose: np.ndarray) -> np.ndarray | None:
        """ICP of the model's visible points at ``pose`` (object-to-world) against the frame's off-scene, non-arm
        points near the silhouette; the new pose, or None if it fails. Off-scene: an object still where the
        initial cloud saw it has not moved, and the table under an object must not hold it."""
        p = self.params
        view = self._view(video, frame, model, pose)
        if view is None:
            return None
        obj_to_cam = invert_rigid(frame.camera) @ pose
        hc, wc = view.rendered.shape
        seen = visible_points(model.points, model.normals, obj_to_cam, view.K, hc, wc, p.surface_tolerance_m)
        # points behind the hand are not expected to match: they do not count against the inlier fraction
        u, v, _ = nearest_pixels(model.points[seen] @ obj_to_cam[:3, :3].T + obj_to_cam[:3, 3], view.K, hc, wc)
        seen = seen[~view.arm[v, u]]
        if len(seen) > p.icp_points:
            seen = seen[:: int(np.ceil(len(seen) / p.icp_points))]
        sel = dilate_square(np.isfinite(view.rendered), p.search_margin_px) & ~view.arm & view.moved & np.isfinite(view.points[..., 2])
        normals = image_normals(view.points, sel)
        sel &= _facing(view.points, normals, p.min_facing_cos)
        if p.icp_target_candidate and (view.candidate & sel).sum() >= p.min_inliers:
            sel &= view.candidate
        idx = np.flatnonzero(sel)
        target = view.points.reshape(-1, 3)[idx]
        target_normals = normals.reshape(-1, 3)[idx]
        if p.icp_method == "point_to_plane":
            photometric = None
            if view.intensity is not None:
                intensity = np.ascontiguousarray(model.colours[seen].mean(axis=1))
                photometric = Photometric(intensity, view.intensity, p.icp_photometric_weight, p.icp_photometric_huber)
            res = icp_to_segment(model.points[seen], obj_to_cam, target, target_normals, p.icp_iterations, p.icp_gate_m, p.icp_point_weight, photometric)
        else:
            colours = (model.colours[seen], view.rgb.reshape(-1, 3)[idx])
            res = coloured_icp_to_segment(model.points[seen], obj_to_cam, target, target_normals, colours, p.icp_iterations, p.icp_gate_m, p.icp_lambda_geometric)
        self.stats["icp_frames"] = self.stats.get("icp_frames", 0) + 1
        if res.inliers < max(p.min_inliers, p.min_inlier_fraction * res.visible):
            return None
        step_m, step_deg = _motion(obj_to_cam, res.pose)
        if step_m > p.max_step_m or step_deg > p.max_step_deg:
            return None  # a jump no hand makes between frames: ICP fell into another minimum (a box's flip)
        return orthonormalised(frame.camera @ res.pose)

    def _surface(self, view: _View, model: ObjectModel, obj_to_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Crop pixels whose measured point lies on the model's surface near its silhouette (not arm), and those
        whose depth lies behind the rendered surface (evidence that the object is not there)."""
        p = self.params
        sil = np.isfinite(view.rendered)
        z = view.points[..., 2]
        valid = np.isfinite(z)
        region = dilate_square(sil, p.region_dilation_px) & ~view.arm & valid
        near = np.zeros_like(region)
        idx = np.flatnonzero(region)
        if idx.size and model.tree is not None:
            pts = view.points.reshape(-1, 3)[idx].astype(np.float64)
            obj = (pts - obj_to_cam[:3, 3]) @ obj_to_cam[:3, :3]  # camera -> object frame
            d, _ = model.tree.query(obj, distance_upper_bound=p.surface_tolerance_m)
            near.reshape(-1)[idx] = np.isfinite(d)
        with np.errstate(invalid="ignore"):
            behind = sil & valid & ~near & (z > view.rendered + p.surface_tolerance_m)
        return near, behind

    def _grow(self, view: _View, model: ObjectModel, obj_to_cam: np.ndarray) -> None:
        """Add the frame's candidate-mask points near the silhouette to the model, those within
        ``grow_adjacency_m`` of it: the surface grows as the hand turns new sides into view, but a wrong
        candidate (another object, an unsegmented hand) cannot jump in."""
        p = self.params
        sel = view.candidate & ~view.arm & dilate_square(np.isfinite(view.rendered), p.grow_dilation_px)
        idx = np.flatnonzero(sel)
        if not idx.size or model.tree is None:
            return
        normals = image_normals(view.points, sel).reshape(-1, 3)[idx].astype(np.float64)
        pts = view.points.reshape(-1, 3)[idx].astype(np.float64)
        R, t = obj_to_cam[:3, :3], obj_to_cam[:3, 3]
        obj, obj_n = (pts - t) @ R, normals @ R
        ok = np.isfinite(obj).all(axis=1)
        d = np.full(len(obj), np.inf)
        d[ok], _ = model.tree.query(obj[ok], distance_upper_bound=p.grow_adjacency_m)
        close = np.isfinite(d)
        model.add(obj[close], obj_n[close], colours=None if view.rgb is None else view.rgb.reshape(-1, 3)[idx][close])

    # ---------------------------------------------------------------- passes
    def _seed(self, video: VideoSource, seed: TrackSeed) -> tuple[ObjectModel, np.ndarray | None]:
        """Model and origin (world centroid of the seed mask's points in the best frame; None without any)."""
        p = self.params
        frame = video.frame(seed.best_frame)
        pts = camera_points(frame.depth, video.K)
        normals = image_normals(pts)
        sel = seed.mask & np.isfinite(pts[..., 2])
        model = ObjectModel(p.model_voxel_m, p.model_min_views, coloured=self._coloured)
        if sel.sum() < 3:
            return model, None
        R, t = frame.camera[:3, :3], frame.camera[:3, 3]
        world = pts[sel].astype(np.float64) @ R.T + t
        origin = world.mean(axis=0)
        obj = world - origin
        # flying pixels at the mask's edge stay out of the model (they still count for the centroid: the convention)
        core = cv2.erode(seed.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)[sel]
        model.add(obj[core], normals[sel][core].astype(np.float64) @ R.T, weight=p.model_min_views, colours=frame.rgb[sel][core] / 255.0 if model.coloured else None)
        model.rebuild()
        return model, origin

    def _reacquire(self, video: VideoSource, frame: Frame, model: ObjectModel, last: np.ndarray, colours: ColourModel | None) -> np.ndarray | None:
        """After a failed fit inside the interaction: ICP from the last pose moved so that the model's visible
        points' centroid lands on the centroid of the frame's candidate points (the hand moved the object on).
        None without a candidate: the off-scene points near the last pose are then whatever else is off the
        scene there (the hand's unmasked fringe, the table where the object stood), and ICP accepted poses on
        them (paper-1 s0's mug after its release: masks of 4000-7700 table pixels)."""
        p = self.params
        sel = self._own_candidate(frame, colours) & ~frame.arm & np.isfinite(frame.depth)
        if sel.sum() < p.min_inliers:
            return None
        obj_to_cam = invert_rigid(frame.camera) @ last
        target = camera_points(frame.depth, video.K)[sel].astype(np.float64).mean(axis=0)
        seen = visible_points(model.points, model.normals, obj_to_cam, video.K, video.h, video.w, p.surface_tolerance_m)
        if not len(seen):
            return None
        shift = target - (model.points[seen] @ obj_to_cam[:3, :3].T + obj_to_cam[:3, 3]).mean(axis=0)
        moved = invert_rigid(frame.camera) @ last
        moved[:3, 3] += shift
        self.stats["reacquired"] = self.stats.get("reacquired", 0) + 1
        return self._fit(video, frame, model, frame.camera @ moved)

    def _follow(self, video: VideoSource, model: ObjectModel, frames: range, poses: np.ndarray, start: np.ndarray, colours: ColourModel | None) -> None:
        """Track through ``frames`` (the interaction, in either direction) from pose ``start``, growing the model;
        a lost track is taken up again at the candidates of the object's ``colours`` (:meth:`_own_candidate`)."""
        p = self.params
        prev, before = start, None
        for i, t in enumerate(frames):
            frame = video.frame(t)
            predicted = prev if before is None else prev @ invert_rigid(before) @ prev  # constant velocity, world frame
            pose = self._fit(video, frame, model, predicted)
            if pose is None:
                pose = self._reacquire(video, frame, model, prev, colours)
            if pose is None:
                before = None
                continue
            poses[t] = pose
            before, prev = prev, pose
            view = self._view(video, frame, model, pose)
            if view is not None:
                self._grow(view, model, invert_rigid(frame.camera) @ pose)
            if (i + 1) % p.rebuild_every == 0:
                model.rebuild()
        model.rebuild()

    def _extend(self, video: VideoSource, model: ObjectModel, frames: range, poses: np.ndarray) -> int | None:
        """Go on tracking through ``frames`` (beyond the interaction, either direction) from the pose of the frame
        before the first, with constant velocity and without growing the model, up to the first frame where
        the fit fails or the object has come to rest (moved less than ``still_m`` and turned less than
        ``still_deg`` over ``still_s``); the last
        frame tracked (None if none). Stopping at rest leaves the windows that learn the resting places to
        the views of the object at rest."""
        p = self.params
        step = frames.step
        still = max(1, int(round(p.still_s * video.fps)))
        prev = poses[frames.start - step]
        before = poses[frames.start - 2 * step] if 0 <= frames.start - 2 * step < len(poses) else np.full((4, 4), np.nan)
        last = None
        for i, t in enumerate(frames):
            frame = video.frame(t)
            predicted = prev if not np.isfinite(before[0, 0]) else prev @ invert_rigid(before) @ prev
            pose = self._fit(video, frame, model, predicted)
            if pose is None:
                break
            poses[t] = pose
            before, prev, last = prev, pose, t
            if i >= still:
                moved_m, turned_deg = _motion(poses[t - still * step], pose)
                if moved_m < p.still_m and turned_deg < p.still_deg:
                    break
        return last

    def _candidate_centre(self, video: VideoSource, frames: range, colours: ColourModel | None) -> np.ndarray | None:
        """World centroid of the candidate points of the first frames of ``frames`` that have any of the object's
        ``colours`` (:meth:`_own_candidate`)."""
        found = []
        for t in frames:
            f = video.frame(t)
            sel = self._own_candidate(f, colours) & ~f.arm & np.isfinite(f.depth)
            if sel.sum() >= self.params.min_mask_px:
                found.append(camera_points(f.depth, video.K)[sel].astype(np.float64) @ f.camera[:3, :3].T + f.camera[:3, 3])
                if len(found) == self.params.centre_frames:
                    break
        return np.concatenate(found).mean(axis=0) if found else None

    def _place(self, video: VideoSource, frames: range, centre: np.ndarray, radius: float, off_scene: bool, coloured: bool = False) -> ObjectModel:
        """World points seen in ``frames`` (not arm, not the table) within ``radius`` of ``centre``, on voxels seen
        in at least ``place_min_views`` frames; with ``off_scene`` only points off the initial scene; with
        ``coloured`` each voxel's mean colour too."""
        p = self.params
        place = ObjectModel(p.place_voxel_m, p.place_min_views, coloured=coloured)
        for t in frames:
            f = video.frame(t)
            pts = camera_points(f.depth, video.K)
            R, t_ = f.camera[:3, :3], f.camera[:3, 3]
            rotated = pts @ R.T.astype(np.float32)  # world points are rotated + t_
            with np.errstate(invalid="ignore"):
                sel = ~arm_margin(f.arm, p.arm_dilation_px) & (np.linalg.norm(rotated + (t_ - centre).astype(np.float32), axis=-1) <= radius)
            if off_scene:
                sel &= np.asarray(f.distance, np.float32) >= self.heights.off_scene_m
            if video.table_plane is not None:
                sel &= ~on_plane(rotated + t_.astype(np.float32), video.table_plane, self.heights.table_m)
            normals = image_normals(pts, sel)
            sel &= _facing(pts, normals, p.min_facing_cos)
            place.add(pts[sel].astype(np.float64) @ R.T + t_, normals[sel].astype(np.float64) @ R.T, colours=f.rgb[sel] / 255.0 if coloured else None)
        place.rebuild()
        return place

    def _nearest_piece(self, places: list[tuple[ObjectModel, np.ndarray, np.ndarray | None]], fraction: float, colours: ColourModel | None = None) -> ObjectModel | None:
        """Of the pieces (:func:`clusters`) of each place (with the centre it was searched around and, or None,
        a strength per point), those with at least ``fraction`` of the largest one's points, and of those the one
        of the highest mean strength, then the one coming nearest to its centre (1: the largest); None when there
        is none with any point. A place is one piece: what else falls in its reach (a neighbour on the table,
        stray points) lies apart from it, and a neighbour can be the larger (paper-1 s0: the cracker box, 448
        points, beside the brick, 391) or nearer (clutter s0: the soup can, 11-13 cm from where the brick's
        track starts, the brick 16-17 cm: the detected interaction starts after the lift). With the object's
        ``colours`` (coloured places) only the pieces of which at least ``place_colour_fraction`` of the points
        are of the object's colour compete, if any are."""
        pieces = []
        for place, centre, strength in places:
            labels = clusters(place.points, self.params.place_link_m)
            for k in range(labels.max() + 1 if len(labels) else 0):
                keep = labels == k
                score = float(strength[keep].mean()) if strength is not None else 0.0
                pieces.append((int(keep.sum()), -score, float(np.linalg.norm(place.points[keep] - centre, axis=1).min()), place, keep))
        if colours is not None:
            own = [pc for pc in pieces if self._colour_fraction(np.round(pc[3].colours[pc[4]] * 255).astype(np.uint8), colours) >= self.params.place_colour_fraction]
            pieces = own or pieces
        if not pieces:
            return None
        biggest = max(n for n, *_ in pieces)
        _, _, _, place, keep = min((pc for pc in pieces if pc[0] >= fraction * biggest), key=lambda pc: (pc[1], pc[2]))
        return self._subset(place, keep)

    def _states(self, video: VideoSource, place: ObjectModel, frames: range) -> np.ndarray:
        """(len(frames), N) int8: how each frame sees each of the place's N world points: 1 on it (depth within
        ``surface_tolerance_m``), -1 through it (depth more than ``heights.vanish_m`` behind), 0 neither (out of
        view, behind the arm, no depth, or something in front)."""
        p = self.params
        out = np.zeros((len(frames), len(place)), np.int8)
        for i, t in enumerate(frames):
            f = video.frame(t)
            w2c = invert_rigid(f.camera)
            cam = place.points @ w2c[:3, :3].T + w2c[:3, 3]
            u, v, ok = nearest_pixels(cam, video.K, video.h, video.w)
            ok &= ~f.arm[v, u]
            d = f.depth[v, u].astype(np.float64)
            with np.errstate(invalid="ignore"):
                out[i] = np.where(ok & (d > cam[:, 2] + self.heights.vanish_m), -1, np.where(ok & (np.abs(d - cam[:, 2]) <= p.surface_tolerance_m), 1, 0))
        return out

    def _vanishing(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) bool and (N,) float: the points that the frames of ``states`` (time order, :meth:`_states`) see
        through often enough once they were first seen through, where the object stood before the hand took it
        away, and for each point the fraction of its views seeing through it from its first one on (its
        strength). The place stays empty once the object has left it, while the table around it is seen on,
        and through only now and then (where the depth jumps at a grazing angle or the camera pose is off by a
        pixel); counting from the first time a point is seen through lets an object that leaves its place late
        still vanish."""
        p = self.params
        through = (states == -1).sum(axis=0)
        on_after = ((states == 1) & (np.cumsum(states == -1, axis=0) > 0)).sum(axis=0)
        strength = through / np.maximum(through + on_after, 1)
        return (through >= p.vanish_min_frames) & (strength >= p.vanish_fraction), strength

    def _still_there(self, states: np.ndarray, settle: int, off_scene: np.ndarray) -> np.ndarray:
        """(N,) bool: the last frame of ``states`` (time order, the window before the interaction) that sees the
        point at all sees it on the surface (an object taken earlier from beside it left a place last seen
        through), and at most ``flicker_fraction`` of the frames that see it see through it (the outline of a
        neighbour, where the depth steps to the background behind it and a pixel of pose error sees past it).
        A point off the initial scene (``off_scene``, (N,) bool) seen through before it is first seen on was
        put down in the window (twice s0's mug, handled twice): only its views from then on count, and it
        must have stood there for the last ``settle`` frames of ``states`` at least (not the hand reaching for
        the object, when the detected interaction starts after the lift: clutter s0's brick). A point of the
        initial scene first seen through was not put down: its outline seen from new angles (clutter s0's
        soup can, beside the brick)."""
        seen = states != 0
        rows = np.arange(states.shape[1])
        last = len(states) - 1 - np.argmax(seen[::-1], axis=0)
        on = states == 1
        first_on = np.where(on.any(axis=0), np.argmax(on, axis=0), len(states))
        since_on = np.arange(len(states))[:, None] >= first_on
        put_down = off_scene & ((states == -1) & ~since_on).any(axis=0)
        counted = since_on | ~put_down
        through = ((states == -1) & counted).sum(axis=0)
        steady = through <= self.params.flicker_fraction * (seen & counted).sum(axis=0)
        settled = ~put_down | (len(states) - first_on >= settle)
        return seen.any(axis=0) & (states[last, rows] == 1) & steady & settled

    def _arrived(self, states_after: np.ndarray, states_before: np.ndarray, within: int) -> np.ndarray:
        """(N,) bool: points of the window after the interaction (``states_after``, time order) that are seen
        on there and not seen through after its first ``within`` frames before they are first seen on, and
        that ``states_before`` saw through but never on: the object put down at the interaction's end where
        there was room before. Not an object that rested there already (moved earlier) or arrived later (put
        down, or held up, by a later interaction: the place is seen empty first), nor scenery first seen after
        the interaction (off the initial scene, never seen before). Whether it stays does not matter: the
        same object handled again within the window leaves its place again (twice s0's mug)."""
        on, through = states_after == 1, states_after == -1
        first_on = np.where(on.any(axis=0), np.argmax(on, axis=0), len(on))
        frame = np.arange(len(states_after))[:, None]
        empty_late = (through & (frame >= within) & (frame < first_on)).any(axis=0)
        return on.any(axis=0) & ~empty_late & (states_before == -1).any(axis=0) & ~(states_before == 1).any(axis=0)

    def _place_before(self, video: VideoSource, centres: list, frames: range, during: range, reach: float) -> tuple[ObjectModel | None, ObjectModel | None]:
        """Where the object rested before the interaction, and what rests beside it then.

        The place: points within ``reach`` of each of ``centres`` (world, None = unknown) seen in ``frames``
        (before the interaction), still there at the end of them (:meth:`_still_there`) and vanishing in
        ``during`` (:meth:`_vanishing`); of the large pieces over the centres the one vanishing most clearly, then
        the nearest (:meth:`_nearest_piece`). Beside it: the points among them off the initial scene, still there
        and not vanishing, apart from the place (farther than ``place_link_m``): objects put down there by
        earlier interactions, which the hand's reach can take for the held object (paper-1 s2's mug, dark red
        like the foam brick lifted from beside it); None when there are none."""
        p = self.params
        places, others = [], []
        for c in centres:
            if c is not None:
                place = self._place(video, frames, c, reach, off_scene=False)
                settle = int(np.ceil(p.settle_s * video.fps / max(frames.step, 1)))
                off_scene = video.scene_distance(place.points) >= self.heights.off_scene_m
                vanished, strength = self._vanishing(self._states(video, place, during))
                still = self._still_there(self._states(video, place, frames), settle, off_scene)
                places.append((self._subset(place, still & vanished), c, strength[still & vanished]))
                beside = still & off_scene & ~vanished
                others.append((place.points[beside], place.normals[beside]))
        before = self._nearest_piece(places, p.place_piece_fraction)
        points = np.concatenate([pts for pts, _ in others]) if others else np.zeros((0, 3))
        normals = np.concatenate([n for _, n in others]) if others else np.zeros((0, 3))
        if before is not None and len(points) and before.tree is not None:
            d, _ = before.tree.query(points, distance_upper_bound=p.place_link_m)
            points, normals = points[~np.isfinite(d)], normals[~np.isfinite(d)]
        if not len(points):
            return before, None
        resting = ObjectModel(p.place_voxel_m, 1)
        resting.add(points, normals)
        resting.rebuild()
        return before, resting

    def _place_after(self, video: VideoSource, centres: list, frames: range, frames_before: range, reach: float, colours: ColourModel | None) -> ObjectModel | None:
        """Where the object rests after the interaction, put down off the initial scene: points within ``reach``
        of each of ``centres`` seen in ``frames`` (after the interaction) that arrived with it (:meth:`_arrived`,
        against ``frames_before``); the largest piece over the centres (:meth:`_nearest_piece`) of those of the
        object's ``colours`` (None: of any)."""
        within = int(np.ceil(self.params.arrive_s * video.fps / max(frames.step, 1)))
        places = []
        for c in centres:
            if c is not None:
                place = self._place(video, frames, c, reach, off_scene=True, coloured=colours is not None)
                places.append((self._subset(place, self._arrived(self._states(video, place, frames), self._states(video, place, frames_before), within)), c, None))
        # the largest piece: the track can end in the hand, and a hand holding the object still for a few seconds
        # leaves a piece there that arrived too (paper-1 s0's brick)
        return self._nearest_piece(places, 1.0, colours)

    def _returned(self, video: VideoSource, before: ObjectModel | None, frames: range) -> ObjectModel | None:
        """The place before the interaction when the object was put back there: its points on in at least
        ``stay_fraction`` of the views of ``frames`` (the window after) that see onto or through them, if they
        are at least ``return_fraction`` of the place; else None. A place put back is part of the initial scene
        again, so the search for points that arrive off it finds nothing (paper-2 puts every object back)."""
        if before is None or not len(before):
            return None
        states = self._states(video, before, frames)
        on, through = states == 1, states == -1
        back = on.any(axis=0) & (on.sum(axis=0) >= self.params.stay_fraction * (on | through).sum(axis=0))
        return self._subset(before, back) if back.sum() >= self.params.return_fraction * len(before) else None

    @staticmethod
    def _subset(place: ObjectModel, keep: np.ndarray) -> ObjectModel:
        """The points of ``place`` selected by ``keep`` (bool mask or indices), as a model of their own (with
        their colours if ``place`` is coloured)."""
        out = ObjectModel(place.voxel, 1, coloured=place.coloured)
        out.add(place.points[keep], place.normals[keep], colours=place.colours[keep] if place.coloured else None)
        out.rebuild()
        return out

    def _with_candidate(self, frame: Frame, mask: np.ndarray | None, colours: ColourModel | None) -> np.ndarray | None:
        """An interaction frame's mask: the candidate (the moving blob at the fingertips, arm removed) if it is of
        the object's ``colours`` (:meth:`_own_candidate`), joined by the tracked model's mask where the two agree
        (it covers what the candidate misses: parts resting on the hand, missing depth). They disagree when
        tracking drifted; the candidate is then kept alone."""
        p = self.params
        arm = arm_margin(frame.arm, p.arm_dilation_px)
        cand = self._own_candidate(frame, colours) & ~arm
        at_hand = self._at_hand_depth(frame, fingertip_mask(arm, p.hand_band))
        if at_hand is not None:
            cand &= at_hand
        n = int(cand.sum())
        if mask is None:
            return cand if n >= p.min_mask_px else None
        if n < p.min_mask_px:
            return mask
        return cand | mask if (mask & cand).sum() >= p.candidate_agreement * n else cand

    def _mask(self, video: VideoSource, frame: Frame, model: ObjectModel, pose: np.ndarray, presence_fraction: float | None = None) -> tuple[np.ndarray | None, bool]:
        """The mask of ``model`` at ``pose`` in ``frame`` (None when it is empty: its surface pixels fewer than
        ``presence_fraction``, default ``params.presence_fraction``, of surface and seen-through pixels) and
        whether the depth sees through where it should be (the object is not there)."""
        p = self.params
        presence = p.presence_fraction if presence_fraction is None else presence_fraction
        view = self._view(video, frame, model, pose)
        if view is None:
            return None, False
        near, behind = self._surface(view, model, invert_rigid(frame.camera) @ pose)
        n_near, n_behind = int(near.sum()), int(behind.sum())
        if n_near < p.min_mask_px or n_near < presence * (n_near + n_behind):
            return None, n_behind >= p.min_mask_px
        # missing depth (dark, shiny or grazing surfaces) inside the silhouette or enclosed by the mask is the
        # object's, unless it is a hole in something standing in front of it: bordered more by that than by the object
        no_depth = ~np.isfinite(view.points[..., 2]) & ~view.arm
        filled = ndimage.binary_fill_holes(near)
        holes = no_depth & (np.isfinite(view.rendered) | filled)
        out = np.zeros((video.h, video.w), bool)
        out[view.box] = near | (holes & ~self._occluder_holes(view, holes, near))
        return out, False

    def _occluder_holes(self, view: _View, holes: np.ndarray, near: np.ndarray) -> np.ndarray:
        """The pixels of ``holes`` (crop, bool: no depth within the silhouette) lost on an occluder
        (:func:`occluder_holes`): the silhouette's pixels in front of the rendered surface (by more than
        ``surface_tolerance_m``, not arm) against the object's surface ``near`` (clutter s0's soup can, in
        front of the brick resting behind it, whose silhouette spans the can's dark print)."""
        z = view.points[..., 2]
        with np.errstate(invalid="ignore"):
            front = np.isfinite(view.rendered) & np.isfinite(z) & ~view.arm & (z < view.rendered - self.params.surface_tolerance_m)
        return occluder_holes(holes, front, near)

    def _at_hand_depth(self, frame: Frame, hand: np.ndarray) -> np.ndarray | None:
        """(h,w) bool: pixels within ``held_depth_m`` in depth of the median depth of the ``hand`` pixels (what the
        hand holds is at its depth; the wall behind it is off the initial scene too); None when the hand has no
        depth."""
        depth = frame.depth[hand & np.isfinite(frame.depth)]
        if not depth.size:
            return None
        with np.errstate(invalid="ignore"):
            return np.abs(frame.depth - np.median(depth)) <= self.params.held_depth_m

    def _held(self, video: VideoSource, frame: Frame, colours: ColourModel, beside: ObjectModel | None) -> np.ndarray | None:
        """An interaction frame's mask from colour alone (:func:`held_by_colour`), without the pieces lying
        mostly on what rests ``beside`` the object (world points, :meth:`_place_before`); None when it is too
        small."""
        p = self.params
        arm = arm_margin(frame.arm, p.arm_dilation_px)
        hand = fingertip_mask(arm, p.hand_band)
        with np.errstate(invalid="ignore"):
            moved = np.asarray(frame.distance, np.float32) >= self.heights.off_scene_m
        at_hand = self._at_hand_depth(frame, hand)
        if at_hand is not None:
            moved &= at_hand
        mask = held_by_colour(frame.rgb, moved, arm, hand, colours, p.held_reach_px, p.colour_min_log_odds)
        if beside is not None and mask.any():
            mask &= ~self._pieces_on(video, frame, mask, beside, p.held_beside_fraction)
        return mask if mask.sum() >= p.min_mask_px else None

    def _pieces_on(self, video: VideoSource, frame: Frame, mask: np.ndarray, resting: ObjectModel, fraction: float) -> np.ndarray:
        """(h,w) bool: the 8-connected pieces of ``mask`` of which at least ``fraction`` of the pixels have their
        measured point within ``surface_tolerance_m`` of a point of ``resting`` (world)."""
        v, u = np.nonzero(mask)
        depth = frame.depth[v, u].astype(np.float32)
        cam = unit_rays(video.K, video.h, video.w)[v * video.w + u] * depth[:, None]
        ok = np.isfinite(depth)
        on = np.zeros(len(v), bool)
        if ok.any() and resting.tree is not None:
            world = cam[ok].astype(np.float64) @ frame.camera[:3, :3].T + frame.camera[:3, 3]
            d, _ = resting.tree.query(world, distance_upper_bound=self.params.surface_tolerance_m)
            on[ok] = np.isfinite(d)
        labels, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
        pieces = labels[v, u]
        lying = np.bincount(pieces[on], minlength=n + 1) >= fraction * np.maximum(np.bincount(pieces, minlength=n + 1), 1)
        lying[0] = False
        return lying[labels]

    def _carried(self, video: VideoSource, frame: Frame, colours: ColourModel, beside: ObjectModel | None) -> np.ndarray | None:
        """The mask of an object carried outside the detected span: what the hand holds of its colour
        (:meth:`_held`, ``beside`` as there), joined by the candidate at the fingertips when most of that is of
        its colour too (the held pieces can miss it where the fingers part it from the hand's reach); None when
        neither shows it."""
        held = self._held(video, frame, colours, beside)
        cand = self._with_candidate(frame, None, colours)
        if cand is None or self._colour_fraction(frame.rgb[cand], colours) < 0.5:
            return held
        return cand if held is None else cand | held

    def _own_candidate(self, frame: Frame, colours: ColourModel | None) -> np.ndarray:
        """(h,w) bool: the frame's candidate mask when at least ``candidate_colour_fraction`` of its pixels off the
        arm are of the object's ``colours`` (log-odds above ``colour_min_log_odds``), else none: the blob at the
        fingertips is then something else the hand reaches past. The whole candidate without ``colours``, and
        when none of it lies off the arm."""
        p = self.params
        candidate = frame.candidate
        if colours is None or p.candidate_colour_fraction <= 0 or not candidate.any():
            return candidate
        own = candidate & ~arm_margin(frame.arm, p.arm_dilation_px)
        if not own.any() or self._colour_fraction(frame.rgb[own], colours) >= p.candidate_colour_fraction:
            return candidate
        return np.zeros_like(candidate)

    def _colour_fraction(self, rgb: np.ndarray, colours: ColourModel) -> float:
        """The fraction of (N,3) uint8 colours (N > 0: a mask's pixels, a place's voxels) that are the object's
        ``colours``: log-odds, object vs surroundings, above ``colour_min_log_odds``."""
        return float((colours.score(rgb) > self.params.colour_min_log_odds).mean())

    def _hand_colours(self, video: VideoSource, seed: TrackSeed, colours: ColourModel | None) -> HandColours | None:
        """The colour models that tell the hand from this object (:class:`HandColours`); None without the arm
        step's colour model (the ``gt`` and ``onnx`` backends: nothing is then taken for the hand).

        The hand's samples are the arm mask's pixels within ``hand_reach_px`` of the candidate mask of the
        object's ``colours`` (:meth:`_own_candidate`) in ``hand_frames`` frames spread over the interaction; the
        object's are the seed mask's pixels (eroded by a pixel, the arm's neighbourhood left out) that are not
        arm-coloured (arm log-odds at most ``hand_arm_log_odds``): the seed is a candidate mask, and the fingers
        the arm mask missed are in it too.
        """
        p = self.params
        if video.arm_colours is None:
            return None
        best = video.frame(seed.best_frame)
        own = cv2.erode(seed.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~arm_margin(best.arm, p.arm_dilation_px)
        own &= video.arm_colours.score(best.rgb) <= p.hand_arm_log_odds
        hand = []
        for t in np.unique(np.linspace(seed.start, seed.end, p.hand_frames).round().astype(int)):
            f = video.frame(int(t))
            hand.append(f.rgb[f.arm & dilate_square(self._own_candidate(f, colours), p.hand_reach_px)])
        hand_px = np.concatenate(hand)
        if not own.any() or not len(hand_px):
            return None
        return HandColours(arm=video.arm_colours, hand_vs_object=ColourModel.learn(hand_px, best.rgb[own], p.colour_bins))

    def _hand(self, frame: Frame, colours: HandColours | None) -> np.ndarray:
        """(h,w) bool: the frame's pixels within ``hand_reach_px`` of its arm mask that are arm-coloured (arm
        log-odds above ``hand_arm_log_odds``) and more the hand's colour than the object's (above
        ``hand_log_odds``), which no mask of the object takes; none without ``colours``."""
        p = self.params
        if colours is None or not frame.arm.any():
            return np.zeros(frame.arm.shape, bool)
        near = dilate_square(frame.arm, p.hand_reach_px)
        rgb = frame.rgb[near]
        hand = np.zeros(frame.arm.shape, bool)
        hand[near] = (colours.arm.score(rgb) > p.hand_arm_log_odds) & (colours.hand_vs_object.score(rgb) > p.hand_log_odds)
        return hand

    def _rest_mask(self, video: VideoSource, frame: Frame, place: ObjectModel | None) -> tuple[np.ndarray | None, bool]:
        """The mask of a resting place (world points) in ``frame`` (None when there is none or it is empty) and
        whether the depth sees through the place (the object is not there)."""
        if place is None or not len(place):
            return None, False
        # the surface test's tolerance reaches the surfaces around a small place (a brick's neighbours in a
        # grid): its presence is asked of more of its pixels, as much more as its heights are capped
        p = self.params
        presence = max(p.presence_fraction, min(p.small_place_presence_fraction, p.presence_fraction * (self.rho_m / self.heights.off_scene_m)))
        return self._mask(video, frame, place, np.eye(4), presence)

    def track(self, video: VideoSource, seed: TrackSeed, write_masks: Callable[[int, np.ndarray], None]) -> np.ndarray:
        started, cpu_started = time.perf_counter(), time.thread_time()
        p = self.params
        T = video.num_frames
        poses = np.full((T, 4, 4), np.nan)
        model, origin = self._seed(video, seed)
        best = video.frame(seed.best_frame)
        colours = learn_object_colours(best.rgb, seed.mask, arm_margin(best.arm, p.arm_dilation_px), (p.colour_gap_px, p.colour_surround_px), p.colour_bins)
        hand_colours = self._hand_colours(video, seed, colours)
        before = after = beside = None
        span = (seed.start, seed.end)  # the frames tracked in the hand: the interaction and its extensions
        if origin is not None and len(model):
            b = seed.best_frame
            poses[b] = _translation(origin)
            # the places' reach comes from the seed: the grown model can hold hand points far from the object,
            # and a reach that large takes in its neighbours on the table
            radius = float(np.linalg.norm(model.points, axis=1).max()) + p.place_margin_m
            self._follow(video, model, range(b + 1, seed.end + 1), poses, poses[b], colours)
            self._follow(video, model, range(b - 1, seed.start - 1, -1), poses, poses[b], colours)
            if p.height_cap_fraction > 0:
                # a small object is low: a lego brick 24 mm tall rests mostly within rho of the table, and
                # lifted, its place is seen through by less than vanish_margin_m
                self.heights = self.heights.capped(max(MIN_HEIGHT_CAP_M, p.height_cap_fraction * middle_extent(model.points)))
            window = max(1, int(round(p.place_window_s * video.fps)))
            guard = int(round(p.place_guard_s * video.fps))
            stride = max(1, int(round(video.fps / p.place_fps)))
            known = np.flatnonzero(np.isfinite(poses[seed.start : seed.end + 1, 0, 0])) + seed.start
            if known.size and p.extend_s > 0:
                extension = int(round(p.extend_s * video.fps))
                first = self._extend(video, model, range(known[0] - 1, max(0, seed.start - extension) - 1, -1), poses)
                last = self._extend(video, model, range(known[-1] + 1, min(T, seed.end + extension + 1)), poses)
                span = (min(seed.start, first if first is not None else seed.start), max(seed.end, last if last is not None else seed.end))
                known = np.flatnonzero(np.isfinite(poses[span[0] : span[1] + 1, 0, 0])) + span[0]
            # where the object is at the tracked span's ends: the tracked pose, or the candidates there
            starts = [poses[known[0], :3, 3] if known.size else None, self._candidate_centre(video, range(seed.start, seed.end + 1), colours)]
            ends = [poses[known[-1], :3, 3] if known.size else None, self._candidate_centre(video, range(seed.end, seed.start - 1, -1), colours)]
            lo = max(0, span[0] - guard - window)
            sampled_before = range(lo, max(lo, span[0] - guard), stride)
            sampled_during = range(span[0] + guard, span[1] + 1, stride)
            sampled_after = range(span[1] + guard, min(T, span[1] + guard + window), stride)
            with video.kept([*sampled_before, *sampled_during, *sampled_after]):
                before, beside = self._place_before(video, starts, sampled_before, sampled_during, radius + p.place_search_m)
                if len(sampled_after):
                    after = self._returned(video, before, sampled_after)
                    if after is None:
                        after = self._place_after(video, ends, sampled_after, sampled_before, radius + p.arrive_search_m, colours)
        masked = 0
        # outside the detected span, the object is in the hand from the last frame it is seen in its place before
        # until the first it is seen in its place after (each within held_margin_s): the last resting-place
        # masks before the span are found walking back from it, the first one after on the way
        margin = p.held_margin_s * video.fps
        rest_before: dict[int, tuple[np.ndarray | None, bool]] = {}
        for t in range(seed.start - 1, max(-1, seed.start - int(margin) - 1), -1):
            rest_before[t] = self._rest_mask(video, video.frame(t), before)
            if rest_before[t][0] is not None:
                break
        left_place = min(rest_before, default=seed.start)
        arrived = False
        # a chunk's masks are written once the next chunk's first frame is known: a frame's dropouts are filled
        # from the frames on either side (:func:`fill_dropouts`)
        held_back: tuple[int, np.ndarray] | None = None
        before_held: np.ndarray | None = None

        def write_held_back(after: np.ndarray | None) -> None:
            start, masks = held_back
            write_masks(start, fill_dropouts(masks, before_held, after) if p.fill_dropouts else masks)

        for a in range(0, T, video.chunk):
            z = min(T, a + video.chunk)
            out = np.zeros((z - a, video.h, video.w), bool)
            for t in range(a, z):
                frame = video.frame(t)
                if seed.start <= t <= seed.end:
                    mask, gone = (self._mask(video, frame, model, poses[t]) if np.isfinite(poses[t, 0, 0]) else (None, False))
                    if gone and t != seed.best_frame:
                        # the seed says where the object is in its best frame, whatever the depth behind it
                        poses[t] = np.nan
                    tracked = mask is not None
                    mask = self._with_candidate(frame, mask, colours)
                    held = self._held(video, frame, colours, beside) if colours is not None else None
                    if held is not None:
                        mask = held if mask is None else mask | held
                    if not tracked and (mask is None or t > seed.best_frame):
                        # no pose: the detected span can start before the lift and end after the put-down, so
                        # the object may still (already) rest in its place; the place's mask is empty when the
                        # depth sees through it. After the put-down the blob at the fingertips can be the next
                        # object the hand reaches for (clutter s0: the mug, after the brick); before the best frame
                        # a resting mask disagreeing with the candidate is not trusted over it (lego-grid s0: the
                        # place before of a brick in a grid of touching bricks bleeds onto its neighbours)
                        rest = self._rest_mask(video, frame, before if t < seed.best_frame else after)[0]
                        if rest is not None and (mask is None or (mask & rest).sum() < p.candidate_agreement * mask.sum()):
                            mask = rest
                elif span[0] <= t <= span[1] and np.isfinite(poses[t, 0, 0]):
                    # the track's extension beyond the detected span: the object off its places, still tracked
                    mask, gone = self._mask(video, frame, model, poses[t])
                    if gone:
                        poses[t] = np.nan
                    if mask is None:
                        mask = self._rest_mask(video, frame, before if t < seed.start else after)[0]
                else:
                    mask = (rest_before[t] if t in rest_before else self._rest_mask(video, frame, before if t < seed.start else after))[0]
                    arrived |= t > seed.end and mask is not None
                    carried = left_place < t < seed.start or (seed.end < t <= seed.end + margin and not arrived)
                    if mask is None and carried and colours is not None:
                        # off its place just outside the detected span (which can start late and end early):
                        # in the hand (before it left its place, or once it is back, the hand may hold another
                        # object of its colour), whether its place is seen through or not seen at all (the hand
                        # carrying it hides the place: paper-1 s0's brick, carried 145 frames past the detected end)
                        mask = self._carried(video, frame, colours, beside)
                if mask is not None:
                    hand = self._hand(frame, hand_colours)
                    distance = np.asarray(frame.distance, np.float32)
                    off_scene = ~(distance < self.heights.off_scene_m)  # moved, or no depth
                    # the object is off its place (in the hand, or put down elsewhere) when most of its mask is
                    # off the initial scene; what is still where the static phase saw it is then something else
                    moved = bool(off_scene[mask].mean() >= p.moved_fraction) if mask.any() else False
                    in_hand = span[0] <= t <= span[1]  # the span holds the detected interaction
                    if colours is not None:
                        # up to the arm itself: the depth steps keep a dilated margin from it, colour can tell
                        # the object's pixels in that margin from the hand's; never onto what stands in front,
                        # nor, in the hand, onto the resting things beside it (but within its outline's bleed);
                        # put down, the object's own pixels near the table are within rho of the scene
                        front = in_front_of(mask, frame.depth, p.colour_front_m, p.colour_front_bleed_px)
                        if not moved and not in_hand:
                            # resting where the static phase saw it, the object is not what moved since: that
                            # passes in front of it (paper-2 s2's soup can, carried before the sugar box)
                            front |= (distance >= self.heights.off_scene_m) & ~dilate_square(mask, p.colour_front_bleed_px)
                        blocked = frame.arm | hand | front
                        if moved and in_hand:
                            blocked |= ~off_scene & ~dilate_square(mask, p.colour_front_bleed_px)
                        # nor onto the depth lost on what stands in front, not the hand (the soup can's: 168 of
                        # the 245 pixels the growth took from it in one frame)
                        no_depth = ~np.isfinite(frame.depth) & ~mask & ~blocked & dilate_square(mask, p.colour_ring_px)
                        blocked |= occluder_holes(no_depth, front & ~frame.arm & ~hand, mask)
                        mask = grow_by_colour(mask, frame.rgb, blocked, colours, p.colour_ring_px, p.colour_min_log_odds)
                    mask = mask & ~hand
                    if moved:
                        # slits and pin holes between the moved mask's pieces, filled off the scene: a resting
                        # object's neighbours are on it (a brick in a grid), and what passes in front is off it
                        mask |= close_square(mask, p.close_px) & off_scene
                    out[t - a] = mask
                    masked += 1
            if held_back is not None:
                write_held_back(out[0])
                before_held = held_back[1][-1]
            held_back = (a, out)
        if held_back is not None:
            write_held_back(None)
        self._rest_poses(model, poses, span, before, after)
        seconds, cpu = time.perf_counter() - started, time.thread_time() - cpu_started
        self.stats.update(frames=T, seconds=round(seconds, 3), frames_per_s=round(T / max(seconds, 1e-9), 1), cpu_s=round(cpu, 3),
                          frames_per_cpu_s=round(T / max(cpu, 1e-9), 1), model_points=len(model), mask_frames=masked,
                          off_scene_m=round(self.heights.off_scene_m, 4), span=[int(span[0]), int(span[1])], before_points=len(before) if before is not None else 0, after_points=len(after) if after is not None else 0,
                          beside_points=len(beside) if beside is not None else 0)
        return poses

    def _rest_poses(self, model: ObjectModel, poses: np.ndarray, span: tuple[int, int], before: ObjectModel | None, after: ObjectModel | None) -> None:
        """Poses outside the tracked ``span`` (first, last frame): the first (last) tracked pose, held, where the
        model placed there covers the place the object was found at before (after) the span; unknown otherwise."""
        known = np.flatnonzero(np.isfinite(poses[span[0] : span[1] + 1, 0, 0])) + span[0]
        if not known.size:
            return
        for pose, place, frames in ((poses[known[0]], before, slice(0, span[0])), (poses[known[-1]], after, slice(span[1] + 1, None))):
            if place is None or not len(place) or model.tree is None:
                continue
            obj = (place.points - pose[:3, 3]) @ pose[:3, :3]  # world -> object frame
            d, _ = model.tree.query(obj, distance_upper_bound=self.params.place_match_m)
            if np.isfinite(d).mean() >= self.params.place_match_fraction:
                poses[frames] = pose


# ---------------------------------------------------------------------------------------------- the step
#
# The step fans out: one task creates the (incomplete) ``objects`` group and every object's arrays, one task
# per object tracks it and writes only its own arrays (so every chunk keeps one writer), and a last task
# suppresses duplicates and completes the group. ``writing_step`` spans a single task, so the three share
# ``begin_step``/``mark_complete`` by hand, with the same guarantee: the group is complete only at the end.

OBJECTS_GROUP = "objects"


def make_tracker(params: TrackingParams, rho_m: float) -> MaskTracker:
    """The tracker of ``params.backend``; ``rho_m`` is the moving threshold (``moving.rho_m``)."""
    if params.backend == "geometric":
        return GeometricTracker(params, rho_m)
    raise ValueError(f"unknown tracking backend {params.backend!r}")


def read_seeds(store: ScanStore, seeds_group: str) -> list[dict]:
    """The objects to track, from a seed step's group of ``store``: JSON records ``{id, start, end, best_frame,
    stable, iou, mask}``, ``mask`` being ``[array path, index]`` of the seed mask in the store.

    - ``best_frames`` (discovery): one per interaction (its attribute ``interactions``, object id = interaction
      id); the seed mask is the candidate mask at the best frame.
    - ``oracle_seeds`` (the ``oracle-mask`` baseline): one per handled object (its attribute ``seeds``); the
      seed mask is the true mask in the object's clearest frame, row ``id`` of its ``mask``. Such a seed is
      ``stable`` by construction and has no best-frame IoU (None).
    """
    if seeds_group == "best_frames":
        records = store.root[seeds_group].attrs["interactions"]
        return [{k: int(i[k]) for k in ("id", "start", "end", "best_frame")} | {"stable": bool(i["stable"]), "iou": i["iou"], "mask": ["candidates/mask", int(i["best_frame"])]} for i in records]
    if seeds_group == ORACLE_STEP:
        records = store.root[seeds_group].attrs["seeds"]
        return [{k: int(i[k]) for k in ("id", "start", "end", "best_frame")} | {"stable": True, "iou": None, "mask": [f"{ORACLE_STEP}/mask", int(i["id"])]} for i in records]
    raise ValueError(f"{seeds_group!r} is not a seed step (best_frames or {ORACLE_STEP})")


@task(name="objects-begin", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def begin_objects_task(seeds_ref: StoreRef, params: TrackingParams, fingerprint: str) -> list[dict]:
    """Create the incomplete ``objects`` group with ``<id>/mask`` and ``<id>/poses`` for every seed of the seed
    step ``seeds_ref`` (see :func:`read_seeds`); return the seeds."""
    store = ScanStore.open(Path(seeds_ref.store))
    group = store.begin_step(OBJECTS_GROUP, params=params.model_dump(mode="json"), input_fingerprint=fingerprint)
    seeds = read_seeds(store, seeds_ref.group)
    T = store.num_frames
    for s in seeds:
        g = group.create_group(str(s["id"]))
        store.create_frame_array(g, "mask", "bool", store.frame_size, fill_value=False)
        g.create_array("poses", shape=(T, 4, 4), chunks=(max(T, 1), 4, 4), dtype="float64", fill_value=np.nan)
    group.attrs["started_at"] = time.time()
    return seeds


def track_seed_record(store: ScanStore, seed: dict, params: TrackingParams, rho_m: float, write_masks: Callable[[int, np.ndarray], None]) -> tuple[np.ndarray, dict]:
    """Track one object of ``store`` from ``seed`` (a record of :func:`read_seeds`), handing its masks to
    ``write_masks`` (as :meth:`MaskTracker.track`); its (T,4,4) object-to-world poses and the tracker's statistics."""
    array, index = seed["mask"]
    track_seed = TrackSeed(**{k: seed[k] for k in ("id", "start", "end", "best_frame")}, mask=np.asarray(store.root[array][index], dtype=bool))
    tracker = make_tracker(params, rho_m)
    poses = tracker.track(VideoSource(store), track_seed, write_masks)
    return poses, getattr(tracker, "stats", {})


@task(name="track-object", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def track_object_task(store_path: str, seed: dict, params: TrackingParams, rho_m: float, fingerprint: str) -> dict:
    """:func:`track_object` in a worker process (objects track side by side, each holding the GIL)."""
    return run_in_worker_process(track_object, store_path, seed, params, rho_m)


def track_object(store_path: str, seed: dict, params: TrackingParams, rho_m: float) -> dict:
    """Track one object (a record of :func:`read_seeds`); write ``objects/<id>/mask`` and ``objects/<id>/poses``;
    return the tracker's statistics."""
    store = ScanStore.open(Path(store_path))
    g = store.root[OBJECTS_GROUP][str(seed["id"])]
    masks = g["mask"]

    def write(a: int, m: np.ndarray) -> None:
        masks[a : a + len(m)] = m

    poses, stats = track_seed_record(store, seed, params, rho_m, write)
    g["poses"][...] = poses
    return {"id": seed["id"], **stats}


def _responsible(members: list[dict], t: np.ndarray) -> np.ndarray:
    """Index into ``members`` (sorted by start) of the interaction that last moved the object at frames ``t``:
    the first one that has not ended yet, and the last one after all of them."""
    ends = np.array([m["end"] for m in members])
    return np.minimum(np.searchsorted(ends, t, side="left"), len(members) - 1)


@task(name="objects-suppress", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def suppress_objects_task(store_path: str, seeds: list[dict], tracked: list[dict], params: TrackingParams, fingerprint: str) -> StoreRef:
    """Non-maximum suppression by containment over every ``nms_stride``-th frame; a survivor takes over its
    duplicates' interactions, and in the frames after one of them moved it (until the next), their masks and
    poses. Completes the ``objects`` group with attributes ``objects`` (records) and ``tracking`` (statistics)."""
    store = ScanStore.open(Path(store_path))
    group = store.root[OBJECTS_GROUP]
    detections = [Detection(id=s["id"], start=s["start"], end=s["end"], stable=s["stable"], best_iou=float(s["iou"] if s["iou"] is not None else np.nan)) for s in seeds]
    T = store.num_frames
    sampled = np.arange(0, T, params.nms_stride)
    masks = [np.asarray(group[str(s["id"])]["mask"].get_orthogonal_selection((sampled, slice(None), slice(None)))).reshape(len(sampled), -1) for s in seeds]
    n = len(seeds)
    areas = np.array([m.sum(axis=1) for m in masks]).reshape(n, len(sampled))
    inter = np.zeros((n, n, len(sampled)))
    for i in range(n):
        for j in range(i, n):
            inter[i, j] = inter[j, i] = (masks[i] & masks[j]).sum(axis=1)
    contains = containment_matrix(areas, inter, params.nms_min_frames)
    suppressed = suppress_duplicates(contains, detections, params.nms_threshold)
    records = []
    for s in seeds:
        members = sorted([s] + [d for d in seeds if suppressed.get(d["id"]) == s["id"]], key=lambda m: m["start"])
        records.append({
            "id": s["id"],
            "interaction_ids": [m["id"] for m in members],
            "start": s["start"],
            "end": s["end"],
            "best_frame": s["best_frame"],
            "suppressed": s["id"] in suppressed,
            "suppressed_by": suppressed.get(s["id"]),
        })
        if len(members) > 1 and s["id"] not in suppressed:
            _take_over(store, group, s["id"], members)
    stats = sorted(tracked, key=lambda r: r["id"])
    store.mark_complete(OBJECTS_GROUP, objects=records, tracking=stats, containment=np.where(np.isfinite(contains), contains, -1).round(4).tolist(), compute_s=round(time.time() - float(group.attrs["started_at"]), 3))
    return StoreRef(store=store_path, group=OBJECTS_GROUP, fingerprint=fingerprint)


def _reframed(other: np.ndarray, own: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """A duplicate's poses at ``frames`` expressed for the survivor's object frame (each object's frame has its
    own origin): ``other[t] @ inv(other[c]) @ own[c]`` with c the frame nearest ``frames`` where both poses are
    known; NaN when there is none.

    Args:
        other: (T,4,4) the duplicate's object-to-world poses.
        own: (T,4,4) the survivor's.
        frames: the frames to convert.
    """
    both = np.flatnonzero(np.isfinite(other[:, 0, 0]) & np.isfinite(own[:, 0, 0]))
    if not both.size or not frames.size:
        return np.full((len(frames), 4, 4), np.nan)
    c = both[np.argmin(np.minimum(np.abs(both - frames.min()), np.abs(both - frames.max())))]
    return other[frames] @ (invert_rigid(other[c]) @ own[c])


def _take_over(store: ScanStore, group, survivor: int, members: list[dict]) -> None:
    """Rewrite the survivor's masks and poses in the frames a merged duplicate is responsible for."""
    T = store.num_frames
    owner = np.array([members[k]["id"] for k in _responsible(members, np.arange(T))])
    target = group[str(survivor)]
    poses = np.asarray(target["poses"][...])
    for m in members:
        if m["id"] == survivor or not (owner == m["id"]).any():
            continue
        src = group[str(m["id"])]
        frames = np.flatnonzero(owner == m["id"])
        poses[frames] = _reframed(np.asarray(src["poses"][...]), poses, frames)
        for a, b in store.frame_ranges():
            mine = frames[(frames >= a) & (frames < b)]
            if mine.size:
                chunk = np.asarray(target["mask"][a:b])
                chunk[mine - a] = np.asarray(src["mask"][a:b])[mine - a]
                target["mask"][a:b] = chunk
    target["poses"][...] = poses
