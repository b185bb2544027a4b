"""Step 2: arm (hand + forearm) segmentation, behind one interface with three backends.

* ``appearance`` (default, no weights): the arm's colours are learned from the scan itself. Right after the
  static phase ends, whatever is in front of the known scene and connected to the image border can only be
  the arm (nothing has been touched yet); its colours against the scene's colours give a per-colour
  log-odds table. In every later frame the arm is the moving (or depth-less) pixels whose colour says arm,
  in components that reach the image border (the arm enters the view from its edge).
* ``onnx``: a user-supplied segmentation model run with onnxruntime.
* ``gt``: the arm of a synthetic scan's ground truth, for ablations.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import zarr
from prefect import task
from scipy.spatial import cKDTree

from pickscan_tasks.common import STEP_CACHE_POLICY, ComputedAhead, FramesPrefetched, StoreRef, float16_threshold, for_each_chunk, to_float32, writing_step
from pickscan_tasks.config import ArmParams
from pickscan_tasks.initial_cloud import load_grid, world_points
from pickscan_tasks.kernels import arm_seed_into, colour_bins_into, kept_labels_into, masked_label_counts_into, plane_pixels_into
from pickscan_tasks.moving import occluders
from pickscan_tasks.progress import frame_progress
from storage.errors import ScanInputError
from storage.ground_truth import GroundTruth
from storage.store import ScanStore

#: Probability added to every bin of both colour histograms before their log ratio is taken.
HISTOGRAM_PRIOR = 1e-5


class ArmSegmenter(Protocol):
    """Anything that turns a chunk of frames into arm masks."""

    def segment(self, rgb: np.ndarray, distance: np.ndarray, start: int) -> np.ndarray:
        """(n,h,w,3) uint8 RGB and (n,h,w) float16 moving distance of frames start.. -> (n,h,w) bool arm masks."""
        ...


#: Luma levels of the colour histograms. Few: shading changes luma far more than chroma, and a held object
#: turned to the light must still look like itself.
LUMA_BINS = 8


def colour_bins(rgb: np.ndarray, bins: int) -> np.ndarray:
    """Histogram bin index of each pixel, in YCrCb with ``bins`` levels per chroma channel and
    :data:`LUMA_BINS` luma levels.

    Args:
        rgb: (..., 3) uint8 RGB.

    Returns:
        (...) int32 indices in [0, LUMA_BINS * bins * bins).
    """
    shape = rgb.shape[:-1]
    out = np.empty(int(np.prod(shape)), np.int32)
    if out.size:
        colour_bins_into(ycrcb_pixels(rgb), LUMA_BINS, bins, out)
    return out.reshape(shape)


def ycrcb_pixels(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB (at least one pixel) -> (N, 3) uint8 Y, Cr, Cb of its pixels in order."""
    # One long row: OpenCV converts row by row, and an (N,1,3) column of one-pixel rows took 30x longer.
    return cv2.cvtColor(np.ascontiguousarray(rgb, np.uint8).reshape(1, -1, 3), cv2.COLOR_RGB2YCrCb).reshape(-1, 3)


@dataclass(frozen=True)
class ColourModel:
    """Per-colour log-odds of "arm" against "not arm".

    Attributes:
        log_odds: (LUMA_BINS * bins * bins,) float32, log P(colour | arm) - log P(colour | not arm).
        bins: levels per chroma channel.
    """

    log_odds: np.ndarray
    bins: int

    @classmethod
    def learn(cls, arm_rgb: np.ndarray, scene_rgb: np.ndarray, bins: int) -> ColourModel:
        """From (N,3) uint8 arm pixels and (M,3) uint8 scene pixels."""
        size = LUMA_BINS * bins * bins
        arm = np.bincount(colour_bins(arm_rgb, bins).ravel(), minlength=size).astype(np.float64)
        scene = np.bincount(colour_bins(scene_rgb, bins).ravel(), minlength=size).astype(np.float64)
        # Smoothing in probability, the same for both classes, so that a colour seen in neither (a held object's
        # lit side, say) gets log-odds 0, "not arm" at any positive threshold, whatever the two sample counts.
        log_odds = np.log(arm / max(arm.sum(), 1) + HISTOGRAM_PRIOR) - np.log(scene / max(scene.sum(), 1) + HISTOGRAM_PRIOR)
        return cls(log_odds=log_odds.astype(np.float32), bins=bins)

    def with_part(self, part: ColourModel) -> ColourModel:
        """This model and ``part``'s, learned from one part of the arm alone (against the same scene): a colour is
        the arm's when either says so. A part learned alone keeps its samples from diluting this model's colours
        (paper-3 s1: its sleeve's samples pooled with the hand's pushed a skin colour below the threshold)."""
        return ColourModel(log_odds=np.maximum(self.log_odds, part.log_odds), bins=self.bins)

    def score(self, rgb: np.ndarray) -> np.ndarray:
        """(...,3) uint8 -> (...) float32 log-odds."""
        return self.log_odds[colour_bins(rgb, self.bins)]


#: An arm component must come this close to the image border (fraction of the image's width/height): arms
#: enter the view from its edge, but their depth or colour may fade out in the last few pixels.
BORDER_MARGIN = 0.08


def _near_border(stats: np.ndarray, h: int, w: int) -> np.ndarray:
    x, y, bw, bh = stats[:, 0], stats[:, 1], stats[:, 2], stats[:, 3]
    mx, my = BORDER_MARGIN * w, BORDER_MARGIN * h
    return (x <= mx) | (y <= my) | (x + bw >= w - mx) | (y + bh >= h - my)


def border_components(mask: np.ndarray, min_area: int) -> np.ndarray:
    """Keep the 8-connected components of ``mask`` (h,w bool) that reach within :data:`BORDER_MARGIN` of the
    image border and have at least ``min_area`` pixels."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros(mask.shape, bool)
    h, w = mask.shape
    keep = _near_border(stats, h, w) & (stats[:, 4] >= min_area)
    keep[0] = False
    return keep[labels]


#: Seconds between the frames compared to tell the moving arm from static things the cloud missed, and how
#: many earlier frames (at multiples of it) are compared.
PERSISTENCE_S = 0.5
PERSISTENCE_FRAMES = 4

#: Arm-coloured groups this close (pixels) to a group that reaches the border are the arm too.
REACH_PX = 30

#: Share of the scene colour samples given to static objects the initial cloud missed.
OBJECT_SHARE = 0.2

#: Rate (frames per second) at which the learning window is sampled.
LEARN_FPS = 10.0

_CLOSE = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
_GROUP = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))


@dataclass(frozen=True)
class TablePlane:
    """The initial cloud's table plane ``(a, b, c, d)`` (unit normal, ``a*x + b*y + c*z + d = 0``, world metres)
    and the distance from it within which a pixel's point is the table's."""

    plane: np.ndarray
    tolerance_m: float

    def pixels(self, depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """(h,w) bool: the pixels of a (h,w) depth image (metres, NaN without depth) seen from ``pose`` (4,4
        camera-to-world) whose point lies on the table; the point's signed distance is linear in its depth
        along the pixel's ray, so no point image is built. ``K`` (3,3) intrinsics, zero skew."""
        h, w = depth.shape
        n = np.asarray(pose[:3, :3]).T @ self.plane[:3]  # the plane's normal in the camera frame
        # the ray (x, y, 1) of pixel (u, v) has x = (u - cx) / fx and y = (v - cy) / fy: its product with n
        # is a column term plus a row term
        columns = ((np.arange(w) - K[0, 2]) / K[0, 0] * n[0]).astype(np.float32)
        rows = ((np.arange(h) - K[1, 2]) / K[1, 1] * n[1] + n[2]).astype(np.float32)
        out = np.empty((h, w), bool)
        offset = np.float32(self.plane[:3] @ pose[:3, 3] + self.plane[3])
        plane_pixels_into(np.ascontiguousarray(depth, np.float32), rows, columns, offset, np.float32(self.tolerance_m), out)
        return out


@dataclass(frozen=True)
class StoreTable:
    """The table's pixels in a store's frames: :meth:`TablePlane.pixels` on each frame's depth, seen from its
    refined camera pose."""

    plane: TablePlane
    depth: zarr.Array  # the store's (T,h,w) float32 depth, metres
    cameras: np.ndarray  # (T,4,4) camera-to-world
    K: np.ndarray  # (3,3)

    def frames(self, a: int, b: int) -> np.ndarray:
        """(b-a,h,w) bool: the table's pixels in frames a..b-1."""
        depth = np.asarray(self.depth[a:b])
        return np.stack([self.plane.pixels(d, self.K, pose) for d, pose in zip(depth, self.cameras[a:b])])


def appearance_arm_mask(rgb: np.ndarray, distance: np.ndarray, model: ColourModel, rho: float, params: ArmParams, table: np.ndarray | None = None) -> np.ndarray:
    """Arm mask of one frame from its colours and its moving distance.

    Args:
        rgb: (h,w,3) uint8.
        distance: (h,w) float distance to the initial cloud, NaN without depth.
        model: the learned colour model.
        rho: moving threshold in metres.
        table: (h,w) bool pixels on the table (:meth:`TablePlane.pixels`), never arm; None: no table.

    Returns:
        (h,w) bool.
    """
    h, w = distance.shape
    # Arm-coloured pixels off the scene: moving, or without depth (dark sleeves drop out of LiDAR depth), but
    # not table the static phase did not see, which is off the scene too and may be the hand's colour (a
    # wooden table). A float16 distance is compared in float32 with rho rounded to float16, as numpy compares
    # a float16 image with a Python float.
    rho_compared = float16_threshold(rho) if np.asarray(distance).dtype == np.float16 else np.float32(rho)
    distance = to_float32(distance)
    seed = np.empty((h, w), bool)
    arm_seed_into(ycrcb_pixels(rgb), model.log_odds, LUMA_BINS, model.bins, np.float32(params.log_odds), distance, rho_compared, np.zeros((0, 0), bool) if table is None else np.ascontiguousarray(table), seed)
    candidate = cv2.morphologyEx(seed.view(np.uint8), cv2.MORPH_CLOSE, _CLOSE).astype(bool)
    if table is not None:
        candidate &= ~table
    # Group fragments a few pixels apart (shading and depth holes split thin forearms) before the area test; the
    # groups that reach the border are the arm, and those near one: a hand cut off from its sleeve by the
    # object it holds.
    grouped = cv2.dilate(candidate.astype(np.uint8), _GROUP)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(grouped, connectivity=8)
    # Every region of arm size counts: a hand wrapped around a held object is often cut off from its sleeve
    # by the object (keeping only regions comparable to the largest lost it: arm IoU 0.877 -> 0.882 on
    # paper-1 s0 and 0.858 -> 0.865 on paper-2 s0 without that rule, precision unchanged at 0.997/0.993).
    area = np.zeros(n, np.int64)
    masked_label_counts_into(labels, candidate, area)
    large = area >= int(round(params.min_area_fraction * h * w))
    keep = _near_border(stats, h, w)
    keep[0] = False
    # Only a large group can be kept for being near one at the border: without one the distance transform,
    # a fifth of the step, is skipped.
    if keep.any() and (large[1:] & ~keep[1:]).any():
        near = cv2.distanceTransform((~keep[labels]).astype(np.uint8), cv2.DIST_L2, 3) <= REACH_PX
        keep[labels[near]] = True
        keep[0] = False
    keep &= large
    arm = np.empty((h, w), bool)
    # A depth-less colour blob alone is not an arm: require real moving pixels in it.
    if not kept_labels_into(labels, candidate, keep, distance, rho_compared, arm):
        return np.zeros((h, w), bool)
    return arm


@dataclass
class AppearanceSegmenter:
    """The ``appearance`` backend with a learned :class:`ColourModel`; arm-free before ``static_end``."""

    model: ColourModel
    static_end: int
    rho: float
    params: ArmParams
    table: StoreTable | None = None

    def segment(self, rgb: np.ndarray, distance: np.ndarray, start: int) -> np.ndarray:
        out = np.zeros(distance.shape, bool)
        first = max(start, self.static_end) - start
        if first >= len(rgb):
            return out
        table = None if self.table is None else self.table.frames(start + first, start + len(rgb))
        for i in range(first, len(rgb)):
            out[i] = appearance_arm_mask(rgb[i], distance[i], self.model, self.rho, self.params, None if table is None else table[i - first])
        return out


@dataclass
class OnnxSegmenter:
    """The ``onnx`` backend: input (1,3,h,w) float32 RGB in [0,1]; output (1,1,h,w) probabilities or logits,
    or (1,2,h,w) two-class scores (softmax taken)."""

    session: object
    threshold: float

    @classmethod
    def load(cls, path, threshold: float) -> OnnxSegmenter:
        import onnxruntime

        return cls(onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"]), threshold)

    def segment(self, rgb: np.ndarray, distance: np.ndarray, start: int) -> np.ndarray:
        name = self.session.get_inputs()[0].name
        out = np.zeros(rgb.shape[:3], bool)
        for i in range(len(rgb)):
            x = (rgb[i].astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
            y = np.asarray(self.session.run(None, {name: x})[0])[0]
            if y.shape[0] == 2:
                e = np.exp(y - y.max(axis=0))
                prob = e[1] / e.sum(axis=0)
            else:
                prob = y[0]
                if prob.min() < 0 or prob.max() > 1:  # logits
                    prob = 1 / (1 + np.exp(-prob))
            out[i] = prob > self.threshold
        return out


def arm_learning_mask(occluder: np.ndarray, distance: np.ndarray, min_area: int) -> np.ndarray:
    """The arm right after its entry: near-border components of "in front of the known scene" pixels.

    Pixels without depth join the components (the LiDAR loses dark sleeves, which would otherwise cut the hand
    off from the border) but are not returned: a dark object next to the hand loses its depth too, and its
    colours must not be learned as the arm's.

    Args:
        occluder: (h,w) bool, from :func:`pickscan_tasks.moving.occluders`.
        distance: (h,w) moving distance, NaN without depth.
    """
    no_depth = ~np.isfinite(distance)
    n, labels, stats, _ = cv2.connectedComponentsWithStats((occluder | no_depth).astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros(occluder.shape, bool)
    h, w = occluder.shape
    support = np.bincount(labels[occluder], minlength=n)
    keep = _near_border(stats, h, w) & (support >= min_area)
    keep[0] = False
    return keep[labels] & occluder


def touching(mask: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """(h,w) bool: the pixels of ``mask`` in its groups (8-connected after a 7-pixel dilation, as the arm's
    fragments are grouped) that hold a ``seeds`` pixel."""
    n, labels = cv2.connectedComponents(cv2.dilate(mask.astype(np.uint8), _GROUP), connectivity=8)
    hit = np.zeros(n, bool)
    hit[labels[seeds & mask]] = True
    hit[0] = False
    return hit[labels] & mask


def near_points(points: np.ndarray, where: np.ndarray, reference: np.ndarray, radius: float) -> np.ndarray:
    """(h,w) bool: the ``where`` pixels whose point (h,w,3, NaN allowed) lies within ``radius`` of some (M,3)
    reference point; False elsewhere."""
    out = np.zeros(points.shape[:2], bool)
    pixels = np.flatnonzero(where.reshape(-1))
    query = points.reshape(-1, 3)[pixels]
    ok = np.isfinite(query).all(axis=1)
    if len(reference) == 0 or not ok.any():
        return out
    # an unbalanced tree builds several times faster, and the queries stay exact
    d, _ = cKDTree(reference, balanced_tree=False, compact_nodes=False).query(query[ok], distance_upper_bound=radius)
    out.reshape(-1)[pixels[ok]] = np.isfinite(d)
    return out


#: A colour is new to the scene when fewer than this share of the scene samples fall in its bin (a uniform
#: spread over the 8192 bins of the default model would give 1.2e-4 each).
NOVEL_SCENE_PROBABILITY = 1e-4


def scene_and_arm_samples(
    rgb_learn: np.ndarray,
    arm_learn: np.ndarray,
    rgb_scene: np.ndarray,
    objects_rgb: np.ndarray | None = None,
    max_pixels: int = 400_000,
    seed: int = 0,
    table_learn: np.ndarray | None = None,
    table_scene: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The two classes' colour samples from frames whose arm pixels are known.

    Args:
        rgb_learn: (n,h,w,3) frames right after the arm's entry.
        arm_learn: (n,h,w) bool: their border-connected in-front-of-the-scene pixels (the arm).
        rgb_scene: (m,h,w,3) static-phase frames (the scene, objects included).
        objects_rgb: (N,3) pixels of static things in front of the scene (objects the cloud missed); they make
            up :data:`OBJECT_SHARE` of the scene samples, since a table's thousands of pixels would otherwise
            drown the colours of the few objects the hand will hold.
        max_pixels: random subsample size per class (seeded).
        table_learn, table_scene: (n,h,w) and (m,h,w) bool, the table's pixels in those frames, left out of the
            scene's samples (never tested: :func:`appearance_arm_mask`); None keeps them.

    Returns:
        (arm, scene): (N,3) and (M,3) uint8 pixels.
    """
    rng = np.random.default_rng(seed)

    def sample(px: np.ndarray, n: int) -> np.ndarray:
        return px[rng.choice(len(px), n, replace=len(px) < n)] if len(px) and n else px[:0]

    arm_px = rgb_learn[arm_learn]
    not_arm = ~arm_learn if table_learn is None else ~arm_learn & ~table_learn
    scene_px = np.concatenate([rgb_scene.reshape(-1, 3) if table_scene is None else rgb_scene[~table_scene], rgb_learn[not_arm]])
    arm_px = sample(arm_px, min(len(arm_px), max_pixels))
    if objects_rgb is not None and len(objects_rgb):
        n_objects = int(OBJECT_SHARE * max_pixels)
        scene_px = np.concatenate([sample(scene_px, max_pixels - n_objects), sample(objects_rgb, n_objects)])
    else:
        scene_px = sample(scene_px, min(len(scene_px), max_pixels))
    return arm_px, scene_px


#: A colour recurs in the later arm-like regions when it fills at least RECURRING_BIN_SHARE of the region in at
#: least RECURRING_FRAME_SHARE of the later frames that have one.
RECURRING_BIN_SHARE = 0.01
RECURRING_FRAME_SHARE = 0.5

#: A colour the first seconds did not show that recurs in at least ARM_PART_FRAME_SHARE of the later frames (less
#: often than RECURRING_FRAME_SHARE) is a part of the arm that is often out of view: paper-3 s1's blue sleeve is in 19
#: of its 44 later frames, while a handled object of the benchmark's three-object scans fills at most about a third
#: of them.
ARM_PART_FRAME_SHARE = 0.4

#: Such a colour must also be rare in the scene, fewer than this share of its samples (8 times the share of a
#: uniform spread): paper-2 s2 learned a shade that fills 5.7 % of its scene, seen at the edges of the arm regions in
#: 18 of 38 later frames, and its sugar box lost 0.09 of mask IoU to the arm. The sleeves of paper-3 s1 and s0
#: fill 4.9e-4 and 1.2e-4.
ARM_PART_MAX_SCENE_SHARE = 1e-3


def _recurring_bins(per_frame: list[np.ndarray], size: int, frame_share: float) -> np.ndarray:
    """(size,) bool: the colour bins filling at least RECURRING_BIN_SHARE of a frame's region in at least
    ``frame_share`` of the frames (``per_frame``: each frame's region pixels' bins)."""
    presence = np.zeros(size)
    for b in per_frame:
        presence += np.bincount(b, minlength=size) >= RECURRING_BIN_SHARE * len(b)
    return presence >= frame_share * len(per_frame)


def later_arm_colours(regions: list[np.ndarray], first: ColourModel, scene_rgb: np.ndarray) -> np.ndarray:
    """The pixels of later arm-like regions whose colours may be learned as the arm's.

    After the first seconds, what is in front of the scene and reaches the border is the arm plus, at times, a
    held object. The object was on the table through the static phase, so its colours are the scene's; the
    parts of the arm the first seconds did not show (a sleeve that enters after the hand) are new to the scene,
    or, when the scene holds the same colour (paper-3: a blue sleeve and a blue can), recur: the sleeve is in
    view whenever the arm is, a held object only while it is handled. A pixel is kept when the first model
    already calls it arm (log-odds >= 0), its colour is new to the scene (:data:`NOVEL_SCENE_PROBABILITY`), or
    its colour recurs (:data:`RECURRING_BIN_SHARE`, :data:`RECURRING_FRAME_SHARE`).

    Args:
        regions: per later frame, (N_i,3) uint8 pixels of its border-connected in-front regions.
        first: the model learned from the first seconds.
        scene_rgb: (M,3) uint8 scene samples that model was learned against.

    Returns:
        (K,3) uint8, K <= sum of N_i.
    """
    size = first.log_odds.size
    scene_share = np.bincount(colour_bins(scene_rgb, first.bins).ravel(), minlength=size) / max(len(scene_rgb), 1)
    regions = [r for r in regions if len(r)]
    if not regions:
        return np.zeros((0, 3), np.uint8)
    per_frame = [colour_bins(r, first.bins) for r in regions]
    recurring = _recurring_bins(per_frame, size, RECURRING_FRAME_SHARE)
    b = np.concatenate(per_frame)
    return np.concatenate(regions)[(first.log_odds[b] >= 0) | (scene_share[b] < NOVEL_SCENE_PROBABILITY) | recurring[b]]


def arm_part_colours(regions: list[np.ndarray], first: ColourModel, scene_rgb: np.ndarray) -> np.ndarray:
    """The pixels of later arm-like regions whose colour is a part of the arm often out of view (a sleeve the
    camera sees in fewer than half of the frames): not arm-like to the first model (log-odds < 0), not new to the
    scene but rare in it (:data:`ARM_PART_MAX_SCENE_SHARE`), recurring in at least :data:`ARM_PART_FRAME_SHARE`
    but fewer than :data:`RECURRING_FRAME_SHARE` of the later frames (more often, or new to the scene,
    :func:`later_arm_colours` keeps it already).

    Args and layout as :func:`later_arm_colours`. Returns (K,3) uint8, often K = 0.
    """
    size = first.log_odds.size
    regions = [r for r in regions if len(r)]
    if not regions:
        return np.zeros((0, 3), np.uint8)
    scene_share = np.bincount(colour_bins(scene_rgb, first.bins).ravel(), minlength=size) / max(len(scene_rgb), 1)
    per_frame = [colour_bins(r, first.bins) for r in regions]
    part = _recurring_bins(per_frame, size, ARM_PART_FRAME_SHARE) & ~_recurring_bins(per_frame, size, RECURRING_FRAME_SHARE)
    part &= (first.log_odds < 0) & (scene_share >= NOVEL_SCENE_PROBABILITY) & (scene_share < ARM_PART_MAX_SCENE_SHARE)
    b = np.concatenate(per_frame)
    return np.concatenate(regions)[part[b]]


@dataclass
class GroundTruthSegmenter:
    """The ``gt`` backend: the arm (instance 255) of a synthetic scan's ``gt.zarr``."""

    instance: object  # lazy (T,h,w) uint8 array

    def segment(self, rgb: np.ndarray, distance: np.ndarray, start: int) -> np.ndarray:
        return np.asarray(self.instance[start : start + len(rgb)]) == GroundTruth.ARM_ID


@dataclass
class NoArm:
    """No arm in any frame (a capture whose static phase never ends)."""

    def segment(self, rgb: np.ndarray, distance: np.ndarray, start: int) -> np.ndarray:
        return np.zeros(distance.shape, bool)


#: How many frames ahead of the learning the helper thread of :func:`make_segmenter` computes in-front pixels.
IN_FRONT_AHEAD = 6


def make_segmenter(store: ScanStore, params: ArmParams, static_end: int, rho: float, depth_trunc: float) -> ArmSegmenter:
    """Build the configured backend for this store (learning the appearance model when that is the backend)."""
    if params.backend == "onnx":
        if params.onnx_model is None:
            raise ScanInputError("arm.onnx_model", "the onnx backend needs a model file (--set arm.onnx_model=PATH)")
        return OnnxSegmenter.load(params.onnx_model, params.onnx_threshold)
    if params.backend == "gt":
        path = params.gt_path or Path(store.input.attrs["source"]).parent / "gt.zarr"
        return GroundTruthSegmenter(GroundTruth.open(path).instance)
    T = store.num_frames
    if static_end >= T:
        return NoArm()
    # Learning frames are sampled at about LEARN_FPS with persistence references PERSISTENCE_S apart, later
    # frames at params.later_fps with references one later frame apart: each set of references lies on its
    # frames' grid, so each frame's "in front of the scene" points are computed once.
    step = max(1, int(round(store.fps / LEARN_FPS)))
    lag = step * max(1, int(round(PERSISTENCE_S * store.fps / step)))
    learn_end = min(T, static_end + max(1, int(round(params.learn_s * store.fps))))
    learn = list(range(static_end, learn_end, step))
    later_lag = lag * max(1, int(round(store.fps / max(params.later_fps, 1e-9) / lag)))
    later = [f for f in range(static_end, T, later_lag) if f >= learn_end] if params.later_fps > 0 else []
    grid = load_grid(store)
    poses = np.asarray(store.root["poses"]["refined"][...])
    h, w = store.frame_size
    min_area = int(round(params.min_area_fraction * h * w))

    # the static phase's frames after those fused into the initial cloud may hold the arm's first sliver (the
    # static step's guard): what is in front of the scene there is not known to be a static object
    unsure = int(store.root["initial_cloud"].attrs["fused_frames"])

    def references(f: int, lag: int) -> list[int]:
        """The earlier frames frame f is compared with, ``lag`` frames apart."""
        return sorted({g for g in (max(0, f - k * lag) for k in range(1, PERSISTENCE_FRAMES + 1)) if not unsure <= g < static_end})

    # Every frame the model reads, announced: they lie in different chunks (one frame a second after the
    # learning window), and reading them a batch at a time decodes those chunks concurrently, where frame by
    # frame the learning waited on each in turn (2 of its 5 s on paper-1 s0).
    wanted = [g for frames, lag_ in ((learn, lag), (later, later_lag)) for f in frames for g in (f, *references(f, lag_))]
    distance, rgb = (FramesPrefetched(a, wanted) for a in (store.root["moving"]["distance"], store.input["rgb"]))
    # Each frame's in-front pixels need nothing from the others: a helper thread computes them a few frames
    # ahead, in the order the learning asks for them, while it compares frames (a third of the learning). It
    # reads the depth of every frame with a reader of its own (a reader is not thread-safe); the learning
    # itself reads only its learning frames' depth (for the table's pixels).
    depth, learn_depth = FramesPrefetched(store.input["depth"], wanted), FramesPrefetched(store.input["depth"], learn)
    in_front: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    arm_of: dict[int, np.ndarray] = {}

    def in_front_of(f: int) -> tuple[np.ndarray, np.ndarray]:
        points = world_points(depth[f], store.K, poses[f], depth_trunc)
        return points, occluders(points, poses[f][:3, 3], grid, rho)

    ahead = ComputedAhead(in_front_of, list(dict.fromkeys(wanted)), IN_FRONT_AHEAD, "arm-ahead")

    def occluding(f: int) -> tuple[np.ndarray, np.ndarray]:
        if f not in in_front:
            in_front[f] = ahead.get(f)
        return in_front[f]

    def arm_region(f: int, lag: int) -> tuple[np.ndarray, np.ndarray]:
        """(arm-like region, persistent in-front pixels) of frame f, references ``lag`` frames apart."""
        points, occluder = occluding(f)
        # Things in front of the known scene that were already there PERSISTENCE_S earlier are not the arm,
        # which moves: they are objects the initial cloud missed (dark ones lose their LiDAR depth, at random
        # from frame to frame, hence several earlier frames). Only the earlier frames' non-arm pixels count: a
        # slow arm overlaps where it was half a second before, and must not be taken for a static object.
        # Before the static end there is no arm, so the induction starts from objects alone.
        reference = []
        for g in references(f, lag):
            g_points, g_occluder = occluding(g)
            if g in arm_of:
                g_occluder = g_occluder & ~arm_of[g]
            reference.append(g_points[g_occluder])
        persistent = near_points(points, occluder, np.concatenate(reference), rho)
        arm_of[f] = arm_learning_mask(occluder & ~persistent, np.asarray(distance[f], np.float32), min_area)
        for g in [g for g in in_front if g < f - PERSISTENCE_FRAMES * max(lag, later_lag)]:  # nothing looks back this far
            del in_front[g]
            arm_of.pop(g, None)
        return arm_of[f], persistent

    try:
        plane = store.root["initial_cloud"].attrs.get("table_plane")
        table = None if plane is None or params.table_plane_m <= 0 else TablePlane(np.asarray(plane, np.float64), params.table_plane_m)
        masks, objects, learn_rgb, table_learn = [], [], [], []
        for f in learn:
            region, persistent = arm_region(f, lag)
            masks.append(region)
            learn_rgb.append(rgb[f])
            if table is not None:
                table_learn.append(table.pixels(learn_depth[f], store.K, poses[f]))
            # static things the cloud missed: their colours are the scene's; not what is grouped with the arm region,
            # a slow arm's part still where it was (paper-3 s2: once the whole arm, the hand's skin then scene-coloured)
            objects.append(rgb[f][persistent & ~touching(persistent | region, region)])
        scene_frames = np.unique(np.linspace(0, max(0, static_end - 1), num=min(static_end, 20)).astype(int))
        table_scene = None
        if table is not None:
            scene_depth = store.input["depth"].get_orthogonal_selection((scene_frames,))
            table_scene = np.stack([table.pixels(d, store.K, poses[f]) for d, f in zip(scene_depth, scene_frames)])
        arm_px, scene_px = scene_and_arm_samples(
            np.stack(learn_rgb), np.stack(masks), store.input["rgb"].get_orthogonal_selection((scene_frames,)), objects_rgb=np.concatenate(objects),
            table_learn=np.stack(table_learn) if table is not None else None, table_scene=table_scene,
        )
        model = ColourModel.learn(arm_px, scene_px, params.color_bins)
        if later:
            regions = [rgb[f][arm_region(f, later_lag)[0]] for f in later]
            first = model
            model = ColourModel.learn(np.concatenate([arm_px, later_arm_colours(regions, first, scene_px)]), scene_px, params.color_bins)
            part = arm_part_colours(regions, first, scene_px)
            if len(part):
                model = model.with_part(ColourModel.learn(part, scene_px, params.color_bins))
    finally:
        ahead.close()
    return AppearanceSegmenter(model, static_end, rho, params, None if table is None else StoreTable(table, store.input["depth"], poses, store.K))


@task(name="arm-segmentation", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def arm_task(moving_ref: StoreRef, static_ref: StoreRef, params: ArmParams, rho: float, depth_trunc: float, fingerprint: str) -> StoreRef:
    """``arm/mask`` (T,h,w) bool from the configured backend and ``arm/area`` (T,) its fraction of the image."""
    with writing_step(moving_ref.store, "arm", params.model_dump(mode="json"), fingerprint) as (store, group, attrs):
        static_end = int(store.root["static"].attrs["static_end_frame"])
        segmenter = make_segmenter(store, params, static_end, rho, depth_trunc)
        out = store.create_frame_array(group, "mask", "bool", store.frame_size, fill_value=False)
        rgb, distance = store.input["rgb"], store.root["moving"]["distance"]
        area = np.zeros(store.num_frames)
        with frame_progress("arm segmentation", store.num_frames) as advance:

            def work(a: int, b: int) -> None:
                masks = segmenter.segment(rgb[a:b], distance[a:b], a)
                out[a:b] = masks
                area[a:b] = masks.mean(axis=(1, 2))
                advance(b - a)

            for_each_chunk(store, work, workers=1 if isinstance(segmenter, OnnxSegmenter) else None)
        if isinstance(segmenter, AppearanceSegmenter):
            group.create_array("colour_log_odds", data=segmenter.model.log_odds)
        group.create_array("area", data=area.astype(np.float32))
        attrs.update(backend=params.backend, frames_with_arm=int((area > 0).sum()))
    return StoreRef(store=moving_ref.store, group="arm", fingerprint=fingerprint)
