"""Step 7 (reference step 5 and the signals of step 6): the candidate object mask of a frame and the two
fingertip distance signals.

Pure functions on numpy arrays, and the Prefect task that runs them over the store's frames.

Conventions:
    * images are (h, w) with rows = image rows v (down) and columns = u (right);
    * ``points`` are (h, w, 3) float32 world coordinates in metres, NaN where the pixel has no depth
      (a pixel has a point when all three coordinates are finite);
    * distances are unsquared Euclidean nearest-neighbour distances in metres.

Deliberate differences from the research code (method reference §4):
    * a blob without any 3D point never wins the closest-blob choice (Open3D returned distance 0 for an empty
      target, so such blobs won automatically);
    * an empty candidate gives ``d_object = +inf`` ("nothing within reach"), never the research code's 0
      (which faked interactions);
    * a fingertip band thinner than one row still keeps the arm's top row (the research code's fingertip mask
      was empty for an arm at most 10 rows tall, which sent the frame to the "no fingertips" fallback);
    * the arm mask is dilated before removal, because its edge pixels mix arm and object depth.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from prefect import task

from pickscan_tasks.common import STEP_CACHE_POLICY, StoreRef, float16_threshold, frame_chunks, map_chunks_in_processes, to_float32, writing_step
from pickscan_tasks.config import CandidateParams, MovingParams
from pickscan_tasks.initial_cloud import world_points
from pickscan_tasks.kernels import blob_boxes_into, edge_neighbours_into, grow_blob_inplace, label_blobs_into, plane_and_edges_into
from pickscan_tasks.masks import arm_margin
from pickscan_tasks.progress import frame_progress
from storage.store import ScanStore

__all__ = ["BlobChoice", "Candidate", "candidate_mask", "candidates_chunk", "candidates_task", "choose_blob", "fingertip_mask", "fingertip_static_distance", "on_plane", "split_blobs"]

#: Store chunks a worker of the candidates step takes at a time (:func:`candidates_chunk`): enough to open the
#: store once for 256 frames, few enough that two workers stay balanced (21 calls on a 5300-frame scan).
CANDIDATE_CHUNKS_PER_CALL = 8

#: Tolerance on the band's row cutoff, so that ``0.1 * 30 = 3.0000000000000004`` does not add a row and
#: ``2.9999999999999996`` does not lose one.
_CUTOFF_EPS = 1e-9


def fingertip_mask(arm: np.ndarray, band: float) -> np.ndarray:
    """The fingertips: the arm pixels in the top ``band`` fraction of the arm mask's vertical extent.

    With ``rmin``/``rmax`` the first/last image row holding an arm pixel, the kept rows are
    ``[rmin, floor(rmin + band * (rmax - rmin)))`` as in the reference, but never fewer than the single row
    ``rmin`` (so a short arm, or a one-row arm, still has fingertips). The heuristic assumes the arm enters
    from the bottom edge of the image, so its top rows are the fingertips.

    Args:
        arm: (h, w) bool arm mask.
        band: fraction of the vertical extent, in (0, 1].

    Returns:
        (h, w) bool, a subset of ``arm``; all False when ``arm`` is empty.
    """
    arm = np.asarray(arm, dtype=bool)
    if arm.ndim != 2:
        raise ValueError(f"arm must be (h, w), got shape {arm.shape}")
    rows = np.flatnonzero(arm.any(axis=1))
    out = np.zeros_like(arm)
    if rows.size == 0:
        return out
    rmin, rmax = int(rows[0]), int(rows[-1])
    n_rows = max(1, int(np.floor(band * (rmax - rmin) + _CUTOFF_EPS)))
    out[rmin : rmin + n_rows] = arm[rmin : rmin + n_rows]
    return out


def split_blobs(mask: np.ndarray, min_area_px: int, connectivity: int) -> tuple[np.ndarray, int]:
    """Connected components of ``mask`` with at least ``min_area_px`` pixels, renumbered 1..K.

    Args:
        mask: (h, w) bool.
        min_area_px: components with fewer pixels are dropped (0 or 1 keeps all).
        connectivity: 4 (edge neighbours, the reference) or 8 (edges and corners).

    Returns:
        ``(labels, K)``: (h, w) int32 with 0 = background and 1..K in raster scan order of each kept
        component's first pixel, and the number K of kept components.
    """
    if connectivity not in (4, 8):
        raise ValueError(f"connectivity must be 4 or 8, got {connectivity!r}")
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (h, w), got shape {mask.shape}")
    labels = np.empty(mask.shape, np.int32)
    count = label_blobs_into(np.ascontiguousarray(mask), connectivity == 8, int(min_area_px), labels)
    return labels, count


def _gather(points: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(m, 3) the points of the flat pixel indices ``pixels``.

    ``np.take`` on the flattened (h*w, 3) array is an order of magnitude faster than boolean indexing of the
    (h, w, 3) array with an (h, w) mask.
    """
    return np.take(points.reshape(-1, 3), pixels, axis=0)


def _exists(pts: np.ndarray) -> np.ndarray:
    """(m,) bool: the rows of an (m, 3) array whose coordinates are all finite (column-wise: ``.all(axis=1)``
    over a length-3 axis is slow)."""
    return np.isfinite(pts[:, 0]) & np.isfinite(pts[:, 1]) & np.isfinite(pts[:, 2])


def _finite_points(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(m, 3) the points of ``mask``'s pixels that exist (all coordinates finite), in raster order."""
    selected = _gather(points, np.flatnonzero(mask.reshape(-1)))
    return np.compress(_exists(selected), selected, axis=0)  # compress: boolean indexing of (m, 3) is slow


def _tree(points: np.ndarray) -> cKDTree:
    # Unbalanced, non-compact trees build several times faster; for a query set of a few hundred points the
    # build dominates, and the queries stay exact.
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


class BlobChoice(NamedTuple):
    """The outcome of :func:`choose_blob`.

    Attributes:
        label: the chosen blob in 1..count, 0 for none.
        distance: metres, the nearest blob's median fingertip distance ``d(b)`` whether or not it is within
            ``max_distance`` (the ``d_object`` signal); +inf when no blob has a 3D point; NaN without
            fingertip points.
    """

    label: int
    distance: float


def choose_blob(labels: np.ndarray, count: int, points: np.ndarray, fingertips: np.ndarray, max_distance: float = np.inf) -> BlobChoice:
    """The blob nearest the fingertips: argmin over blobs of the median fingertip-to-blob distance.

    For blob b, ``d(b)`` = median over the fingertip points (fingertip pixels with a 3D point) of the distance
    to the nearest 3D point of blob b (the reference took the mean, which a few flying pixels at the hand's
    edge, metres behind it, dominate). A blob without any 3D point never wins; nor does any blob when the
    best ``d(b)`` exceeds ``max_distance``. Without fingertip points the
    blob with the most 3D points wins (the reference used pixel count; points are what later steps use).
    Ties go to the lowest label.

    Args:
        labels: (h, w) integer labels, 0 = background, blobs 1..count (as from :func:`split_blobs`).
        count: number of blobs K.
        points: (h, w, 3) float world points in metres, NaN where there is no depth.
        fingertips: (h, w) bool fingertip mask.

    Returns:
        The :class:`BlobChoice`; label 0 when no blob has a 3D point or the nearest is beyond ``max_distance``.
    """
    tips = _finite_points(points, np.asarray(fingertips, dtype=bool))
    if count <= 0:
        return BlobChoice(0, float("inf") if tips.shape[0] else float("nan"))
    labels = np.ascontiguousarray(labels, np.int32)
    n_points = np.empty(count + 1, np.int64)
    lo32, hi32 = np.empty((count + 1, 3), np.float32), np.empty((count + 1, 3), np.float32)
    blob_boxes_into(labels, np.ascontiguousarray(points, np.float32), n_points, lo32, hi32)
    if not n_points[1:].any():
        return BlobChoice(0, float("inf") if tips.shape[0] else float("nan"))
    if tips.shape[0] == 0:
        return BlobChoice(int(np.argmax(n_points[1:])) + 1, float("nan"))  # argmax: the lowest label on ties
    # Exact pruning: the median distance to a blob's axis-aligned bounding box is a lower bound of d(b). Blobs
    # are visited by increasing bound, and one whose bound already exceeds the best d(b) is skipped, so the
    # usual frame (the held object touches the hand, the others are far) builds a single tree.
    present = np.flatnonzero(n_points[1:]) + 1
    lo, hi = lo32[present].astype(np.float64), hi32[present].astype(np.float64)
    t = tips.astype(np.float64)
    sq = np.zeros((present.size, t.shape[0]))
    for a in range(3):  # per axis, so that the temporaries are (blobs, tips), not (blobs, tips, 3)
        gap = np.maximum(np.maximum(lo[:, None, a] - t[None, :, a], t[None, :, a] - hi[:, None, a]), 0.0)
        sq += gap * gap
    lower = np.median(np.sqrt(sq), axis=1)
    mean_d = np.full(count, np.inf)
    best = np.inf
    for i in np.argsort(lower, kind="stable"):
        # Skip only what is certainly worse: a bound equal to the best may still tie (ties go to the lowest
        # label), and the slack covers the rounding of bound and tree distances.
        if lower[i] > best * (1 + 1e-9) + 1e-12:
            break
        b = present[i]
        mean_d[b - 1] = np.median(_tree(_finite_points(points, labels == b)).query(tips, k=1)[0])
        best = min(best, mean_d[b - 1])
    if best > max_distance:  # nothing near the fingertips: better no candidate than the wall behind the hand
        return BlobChoice(0, float(best))
    return BlobChoice(int(np.argmin(mean_d)) + 1, float(best))


def depth_edges(points: np.ndarray, max_gap: float) -> np.ndarray:
    """(h,w) bool: pixels whose point is more than ``max_gap`` metres from the point of a 4-neighbour.

    Args:
        points: (h,w,3) world points, NaN without depth (NaN neighbours do not make an edge).
    """
    return _table_and_edges(points, None, 0.0, max_gap)[1]


def _table_and_edges(points: np.ndarray, plane: np.ndarray | None, tolerance: float, max_gap: float) -> tuple[np.ndarray | None, np.ndarray]:
    """(:func:`on_plane` or None without a plane or tolerance, :func:`depth_edges`) of a point image, in one
    compiled pass (0.7 ms a frame as numpy expressions, paper-1 s0)."""
    h, w, _ = points.shape
    table, edges = np.empty((h, w), bool), np.empty((h, w), bool)
    use_plane = plane is not None and tolerance > 0
    plane_and_edges_into(np.ascontiguousarray(points, np.float32), np.asarray(plane if use_plane else np.zeros(4), np.float64), float(tolerance) if use_plane else 0.0, float(max_gap), table, edges)
    return (table if use_plane else None), edges


class Candidate(NamedTuple):
    """The candidate of one frame.

    Attributes:
        mask: (h, w) bool, the chosen blob; all False when no blob qualifies.
        d_object: metres, the chosen blob's median fingertip distance (:attr:`BlobChoice.distance`); +inf
            when no blob is within reach (``max_fingertip_distance_m``), NaN without fingertip points.
    """

    mask: np.ndarray
    d_object: float


def on_plane(points: np.ndarray, plane: np.ndarray, tolerance: float) -> np.ndarray:
    """(h,w) bool: pixels whose point (h,w,3, NaN without depth) lies within ``tolerance`` metres of the plane
    ``(a, b, c, d)`` (unit normal; ``a*x + b*y + c*z + d = 0``)."""
    a, b, c, d = (float(v) for v in plane)
    with np.errstate(invalid="ignore"):
        return np.abs(points[..., 0] * a + points[..., 1] * b + points[..., 2] * c + d) < tolerance


def candidate_mask(moving: np.ndarray, arm: np.ndarray, points: np.ndarray, params: CandidateParams, table_plane: np.ndarray | None = None) -> Candidate:
    """The candidate object mask of one frame: moving minus the arm and its margin (:func:`arm_margin`), the
    table and depth edges, the blob nearest the fingertips, grown back over its outline, its depth holes and the
    arm's band (:func:`grow_blob`).

    Args:
        moving: (h, w) bool moving mask; pixels without depth are expected to be False already.
        arm: (h, w) bool arm mask.
        points: (h, w, 3) float world points in metres, NaN where there is no depth.
        params: blob area (fraction of h*w), connectivity, fingertip band, arm margin (pixels, square kernel),
            table tolerance.
        table_plane: (4,) the table's plane (:func:`pickscan_tasks.initial_cloud.dominant_plane`); None: no table.

    Returns:
        The :class:`Candidate`.
    """
    moving = np.asarray(moving, dtype=bool)
    arm = np.asarray(arm, dtype=bool)
    h, w = moving.shape
    if arm.shape != (h, w) or points.shape != (h, w, 3):
        raise ValueError(f"moving {moving.shape}, arm {arm.shape} and points {points.shape} do not match")
    free = moving & ~arm_margin(arm, int(params.arm_dilation_px))
    table, edges = _table_and_edges(points, table_plane, params.table_plane_m, params.depth_edge_m)
    if table is not None:
        free &= ~table
    objects = free & ~edges
    min_area = int(round(params.min_blob_fraction * h * w))
    labels, count = split_blobs(objects, min_area, params.connectivity)
    choice = choose_blob(labels, count, points, fingertip_mask(arm, params.fingertip_band), params.max_fingertip_distance_m)
    if not choice.label:
        # Nothing within reach reads as +inf, not as the distance of a blob further away: that blob is often
        # not the held object but, say, the table where it stood, while the hand hides the object itself
        # (paper-1 s0: 0.3 m for a second mid-interaction, which closed it).
        return Candidate(np.zeros((h, w), dtype=bool), float("nan") if np.isnan(choice.distance) else float("inf"))
    blob = labels == choice.label
    blob |= edge_neighbours(blob, free & edges, points, params.depth_edge_m)
    if params.grow_px > 0:
        # the outline, the depth holes and the band the dilated arm took: off the scene, not arm, not table
        # (moving is False without depth, so the depth-less pixels are added back here)
        grow_into = (moving | ~np.isfinite(points[..., 2])) & ~arm
        if table is not None:
            grow_into &= ~table
        blob = grow_blob(blob, grow_into, points, params.grow_px, params.grow_gap_m)
    return Candidate(blob, choice.distance)


def grow_blob(blob: np.ndarray, allowed: np.ndarray, points: np.ndarray, steps: int, max_gap: float) -> np.ndarray:
    """Grow ``blob`` by up to ``steps`` pixels into ``allowed`` pixels that continue its surface.

    Each step adds the allowed pixels 8-adjacent to the blob that either have no point, or whose point is
    within ``max_gap`` metres of an adjacent blob pixel's point (a depth-less blob pixel vouches for
    nothing, so growth cannot jump across a hole onto another surface). The candidate blob loses its outline
    to the depth-edge cut, the band beside the hand to the arm's dilation and its depth holes to the moving
    test; on paper-1, clutter and lego-grid s0 these were all of its error at the best frames (no false
    positive pixel, 250-400 missed).

    Args:
        blob: (h,w) bool; allowed: (h,w) bool; points: (h,w,3) world points in metres, NaN without depth.
        steps: at most this many pixels of growth; max_gap: metres.

    Returns:
        (h,w) bool, a superset of ``blob``.
    """
    grown = np.array(blob, dtype=bool, order="C")
    if steps > 0 and grown.any():
        grow_blob_inplace(grown, np.ascontiguousarray(allowed, bool), np.ascontiguousarray(points, np.float32), int(steps), float(max_gap))
    return grown


def edge_neighbours(blob: np.ndarray, allowed: np.ndarray, points: np.ndarray, max_gap: float) -> np.ndarray:
    """The ``allowed`` pixels 4-adjacent to ``blob`` whose point is within ``max_gap`` metres of that neighbour's.

    Cutting blobs at depth edges (:func:`depth_edges`) takes the object's own outline with it, a ring of
    one pixel (10 % of a 2000-pixel object); this gives back the outline pixels on the object's side of
    each edge, not those across it.

    Args:
        blob: (h,w) bool; allowed: (h,w) bool candidates to add; points: (h,w,3) world points, NaN without depth.

    Returns:
        (h,w) bool, disjoint from ``blob``.
    """
    out = np.empty(blob.shape, bool)
    edge_neighbours_into(np.ascontiguousarray(blob, bool), np.ascontiguousarray(allowed, bool), np.ascontiguousarray(points, np.float32), float(max_gap), out)
    return out


def fingertip_static_distance(distance: np.ndarray, fingertips: np.ndarray) -> float:
    """The ``d_static`` signal of one frame: the median of ``distance`` (each pixel's distance to the initial
    static cloud, metres) over the fingertip pixels where it is finite; NaN when there are none (never 0).

    Args:
        distance: (h, w) float (float16 allowed) metres, NaN where there is no depth.
        fingertips: (h, w) bool fingertip mask (from :func:`fingertip_mask`).
    """
    d_tips = distance[np.asarray(fingertips, dtype=bool)].astype(np.float64)
    d_tips = d_tips[np.isfinite(d_tips)]
    return float(np.median(d_tips)) if d_tips.size else float("nan")


def candidates_chunk(store_path: str, a: int, b: int, params: CandidateParams, moving: MovingParams) -> tuple[np.ndarray, np.ndarray]:
    """Frames [a, b) of the candidates step, chunk-aligned (several chunks of the store): their masks written
    into ``candidates/mask`` of the store at ``store_path`` (created beforehand), a chunk at a time, their two
    signals returned.

    The store and its arrays are opened once for all the chunks: opened per chunk of 32 frames, opening and
    reading their metadata took a fifth of the step's time (paper-1 s0: 2.4-2.8 against 1.9-2.0 ms a frame).

    Returns:
        ``(d_object, d_static)``, (b - a,) float64 metres each (NaN for frames without an arm).
    """
    store = ScanStore.open(Path(store_path))
    plane = store.root["initial_cloud"].attrs.get("table_plane")
    table = None if plane is None else np.asarray(plane)
    poses_array, distance, arm, depth = store.root["poses"]["refined"], store.root["moving"]["distance"], store.root["arm"]["mask"], store.input["depth"]
    masks, K = store.root["candidates"]["mask"], store.K
    # float16 distances compared in float32 with rho rounded to float16: what numpy's float16 comparison gives
    rho = float16_threshold(moving.rho_m)
    poses = np.asarray(poses_array[a:b])
    d_object, d_static = np.full(b - a, np.nan), np.full(b - a, np.nan)
    for start, stop in frame_chunks(store, a, b):
        dist_chunk, arm_chunk, depth_chunk = to_float32(np.asarray(distance[start:stop])), np.asarray(arm[start:stop]), np.asarray(depth[start:stop])
        out = np.zeros(dist_chunk.shape, bool)
        for i in range(stop - start):
            if not arm_chunk[i].any():
                continue  # no hand, no interaction: the reference's "largest blob" fallback only adds noise
            f = start + i - a
            points = world_points(depth_chunk[i], K, poses[f], moving.depth_trunc_m)
            with np.errstate(invalid="ignore"):
                is_moving = dist_chunk[i] >= rho
            out[i], d_object[f] = candidate_mask(is_moving, arm_chunk[i], points, params, table)
            d_static[f] = fingertip_static_distance(dist_chunk[i], fingertip_mask(arm_chunk[i], params.fingertip_band))
        masks[start:stop] = out
    return d_object, d_static


@task(name="candidates", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def candidates_task(arm_ref: StoreRef, moving_ref: StoreRef, params: CandidateParams, moving: MovingParams, fingerprint: str) -> StoreRef:
    """``candidates/mask`` (T,h,w) bool and the signals ``candidates/d_static``, ``candidates/d_object`` (T,) metres."""
    with writing_step(arm_ref.store, "candidates", params.model_dump(mode="json"), fingerprint) as (store, group, attrs):
        store.create_frame_array(group, "mask", "bool", store.frame_size, fill_value=False)
        with frame_progress("candidates", store.num_frames) as advance:
            done = map_chunks_in_processes(store, candidates_chunk, params, moving, progress=advance, chunks_per_call=CANDIDATE_CHUNKS_PER_CALL)
        group.create_array("d_object", data=np.concatenate([d for d, _ in done.results]))
        group.create_array("d_static", data=np.concatenate([d for _, d in done.results]))
        attrs["worker_cpu_s"] = done.cpu_s
    return StoreRef(store=arm_ref.store, group="candidates", fingerprint=fingerprint)
