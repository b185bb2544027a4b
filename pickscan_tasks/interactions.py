"""Steps 8 and 9 (reference steps 6 and 7): interaction periods from the fingertip signals, and the best
frame of each interaction from the stability of its candidate masks.

Pure functions on numpy arrays, and the Prefect tasks that run them on the store (with :func:`vacated_frames`,
which reads the depth and poses it tests). Frame indices are positions in the capture.

Deliberate differences from the research code (method reference §4):
    * the median filter ignores NaN and truncates its window at the ends (``scipy.signal.medfilt`` zero-pads,
      which pulled the first and last samples toward 0, and propagated NaN arbitrarily);
    * the crossing logic has hysteresis (``±hysteresis_m``), so a δ that wiggles around 0 does not toggle;
    * an interaction already open at the first frame is detected, one still open at the end is kept (closed at
      the last frame with a finite δ);
    * the minimum duration is in seconds (frames / fps) and inclusive;
    * best-frame selection includes the last pair of the stable run, accepts a run of a single pair, and
      returns a (flagged) frame when no pair is stable instead of crashing or discarding the interaction.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from prefect import task

from pickscan_tasks.common import STEP_CACHE_POLICY, StoreRef, writing_step
from pickscan_tasks.config import BestFrameParams, InteractionParams
from pickscan_tasks.initial_cloud import world_points
from pickscan_tasks.masks import masks_iou
from storage.geometry import invert_rigid, nearest_pixels

__all__ = [
    "BestFrame",
    "consecutive_ious",
    "detect_interactions",
    "long_runs",
    "mask_iou",
    "moved_best_frame",
    "nan_median_filter",
    "ranked_best_frames",
    "select_best_frame",
    "seen_through_share",
    "vacated_frames",
]

#: Slack (seconds) on the minimum-duration comparison, so that exactly ``n`` frames at ``fps`` pass a
#: threshold of ``n / fps`` seconds whatever the floating-point rounding of either side.
_DURATION_EPS_S = 1e-9


def nan_median_filter(x: np.ndarray, kernel: int) -> np.ndarray:
    """Centred running median of a 1-D signal that ignores NaN.

    Output sample t is the median of the non-NaN values of ``x[t - kernel//2 : t + kernel//2 + 1]``, the window
    truncated at both ends (no zero padding, unlike ``scipy.signal.medfilt``); NaN where the whole window is NaN.

    Args:
        x: (T,) float signal.
        kernel: odd window length >= 1 (1 returns a copy).

    Returns:
        (T,) float64.
    """
    if isinstance(kernel, bool) or not isinstance(kernel, (int, np.integer)) or kernel < 1 or kernel % 2 == 0:
        raise ValueError(f"median kernel must be an odd integer >= 1, got {kernel!r}")
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"signal must be 1-D, got shape {x.shape}")
    if kernel == 1 or x.size == 0:
        return x.copy()
    r = kernel // 2
    # NaN padding truncates the window at the ends, because NaN is ignored by the median.
    padded = np.concatenate((np.full(r, np.nan), x, np.full(r, np.nan)))
    windows = np.lib.stride_tricks.sliding_window_view(padded, kernel)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # "All-NaN slice encountered": NaN is the answer there
        return np.nanmedian(windows, axis=1)


def detect_interactions(
    d_static: np.ndarray,
    d_object: np.ndarray,
    fps: float,
    params: InteractionParams,
    first_frame: int = 0,
    hand_present: np.ndarray | None = None,
    reach_m: float = np.inf,
) -> list[tuple[int, int]]:
    """Interaction periods: the fingertips are closer to the candidate object than to the initial scene.

    Both signals are median-filtered (:func:`nan_median_filter`, ``params.median_kernel``), then
    ``δ = d_static - d_object``. A two-state machine runs over δ: closed → open at a frame with
    ``δ > +hysteresis_m``, open → closed at a frame with ``δ < -hysteresis_m``; NaN and values within
    ``±hysteresis_m`` keep the state. An interaction opened at frame s and closed at frame c is ``(s, c - 1)``;
    one still open at the end ends at the last frame whose δ is finite. With ``params.start_after_last_close``
    it starts instead right after the last decisive "closed" sample before s (when there is one): the
    undecided samples before the opening belong to it, as those after it do until the close. Intervals separated by fewer than
    ``params.merge_gap_s`` seconds of frames are merged, then those lasting at least ``params.min_duration_s``
    (``(end - start + 1) / fps``) are kept.

    Two further close rules end an interaction after the object is put down, when the candidate is gone:

    * ``d_object = +inf`` (fingertips seen, no object within ``reach_m``) says only ``d_object > reach_m``, so
      ``d_static - reach_m`` bounds δ from above: such a sample closes when that bound is below
      ``-hysteresis_m`` (the fingertips are nearer the scene than any object could be) and never opens;
    * a run of at least ``params.hand_absent_s`` seconds without a hand (``hand_present`` False) closes.

    Args:
        d_static: (T',) metres, fingertips to the initial cloud, for frames ``first_frame ..``; NaN = unknown.
        d_object: (T',) metres, fingertips to the candidate object, same frames; +inf = nothing within reach.
        fps: frames per second of the capture (> 0).
        params: median kernel, hysteresis (metres), minimum duration and hand absence (seconds).
        first_frame: capture index of the signals' first sample (typically the static-phase end).
        hand_present: (T',) bool, whether the frame has an arm; None = always.
        reach_m: the candidate step's maximum fingertip-to-object distance (metres).

    Returns:
        ``[(start, end), ...]`` inclusive capture frame indices, in time order, non-overlapping.
    """
    d_static = np.asarray(d_static, dtype=np.float64)
    d_object = np.asarray(d_object, dtype=np.float64)
    if d_static.ndim != 1 or d_static.shape != d_object.shape:
        raise ValueError(f"d_static {d_static.shape} and d_object {d_object.shape} must be equal-length 1-D signals")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps!r}")
    if d_static.size == 0:
        return []
    h = params.hysteresis_m
    static_f = nan_median_filter(d_static, params.median_kernel)
    object_f = nan_median_filter(d_object, params.median_kernel)
    with np.errstate(invalid="ignore"):
        delta = static_f - object_f
        out_of_reach = object_f == np.inf
        bound = static_f[out_of_reach] - reach_m
        delta[out_of_reach] = np.where(bound < -h, bound, np.nan)  # may close, never opens
    # Decisive samples only; comparisons with NaN are False, so NaN samples are never decisive.
    event = np.where(delta > h, 1, 0) - np.where(delta < -h, 1, 0)
    if hand_present is not None:
        absent = ~np.asarray(hand_present, dtype=bool)
        if absent.shape != d_static.shape:
            raise ValueError(f"hand_present {absent.shape} must match the signals {d_static.shape}")
        event[long_runs(absent, int(np.ceil(params.hand_absent_s * fps - _DURATION_EPS_S)))] = -1
    at = np.flatnonzero(event)
    if at.size == 0:
        return []
    value = event[at]
    # The state before each decisive sample is the previous decisive sample's value (closed before the first).
    before = np.concatenate(([-1], value[:-1]))
    is_open = (value == 1) & (before == -1)
    opens = at[is_open]
    closes = at[(value == -1) & (before == 1)]
    if params.start_after_last_close:
        # the decisive sample just before each opening sample is a close (or there is none: keep the opening)
        previous = np.flatnonzero(is_open) - 1
        opens = np.where(previous >= 0, at[np.maximum(previous, 0)] + 1, opens)
    # Opens and closes alternate, starting with an open; a trailing open ends at the last finite δ.
    ends = closes - 1
    if opens.size > closes.size:
        ends = np.append(ends, np.flatnonzero(np.isfinite(delta))[-1])
    if opens.size > 1:  # merge across short gaps (frames strictly between an end and the next start)
        joined = (opens[1:] - ends[:-1] - 1) / float(fps) < params.merge_gap_s - _DURATION_EPS_S
        opens, ends = opens[np.concatenate(([True], ~joined))], ends[np.concatenate((~joined, [True]))]
    n_frames = ends - opens + 1
    keep = n_frames / float(fps) >= params.min_duration_s - _DURATION_EPS_S
    offset = int(first_frame)
    return [(int(s) + offset, int(e) + offset) for s, e in zip(opens[keep], ends[keep])]


def true_runs(flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(starts, stops)``: the runs of True in ``flags`` (T,) bool, as index arrays, stops exclusive, in order."""
    edges = np.diff(np.concatenate(([0], np.asarray(flags, dtype=bool).astype(np.int8), [0])))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def long_runs(flags: np.ndarray, min_length: int) -> np.ndarray:
    """(T,) bool: the samples of ``flags`` (T,) bool that belong to a run of True at least ``min_length`` long."""
    flags = np.asarray(flags, dtype=bool)
    starts, stops = true_runs(flags)
    out = np.zeros(flags.shape, bool)
    for a, b in zip(starts, stops):
        if b - a >= max(1, min_length):
            out[a:b] = True
    return out


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks of one shape; NaN when both are empty."""
    a = np.asarray(a, dtype=bool)
    b = np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"masks differ in shape: {a.shape} vs {b.shape}")
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else float("nan")


def consecutive_ious(masks: np.ndarray) -> np.ndarray:
    """IoU of each mask with the next one.

    Args:
        masks: (n, h, w) bool.

    Returns:
        (n-1,) float64, element f = IoU(masks[f], masks[f+1]), NaN where both are empty; (0,) when n < 2.
    """
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"masks must be (n, h, w), got shape {masks.shape}")
    if masks.shape[0] < 2:
        return np.zeros(0, dtype=np.float64)
    return masks_iou(masks[:-1], masks[1:])


@dataclass(frozen=True)
class BestFrame:
    """The best frame of one interaction.

    Attributes:
        frame: capture index of the best frame.
        stable: whether it lies in a stable run (consecutive-mask IoU above the threshold).
        run: ``(first, last)`` capture indices of the stable run holding the best frame, as the later frames of
            its first and last pairs; None when not stable.
        iou: the IoU of the best frame with its predecessor; NaN when it has none or both are empty.
    """

    frame: int
    stable: bool
    run: tuple[int, int] | None
    iou: float


def ranked_best_frames(masks: np.ndarray, start: int, params: BestFrameParams) -> list[BestFrame]:
    """The choices of an interaction's best frame, best first: one per stable run (per stable pair for
    ``largest_stable``), or the single unstable fallback.

    Pair f = (frame f, frame f+1) (local indices) is stable when its IoU > ``params.iou_threshold`` (strict);
    a pair's frame is its later frame. A run's choice is its highest-IoU pair (ties: the earliest), all pairs
    of the run included. By ``params.rule`` the choices are ordered (ties: the earliest first):

    * ``longest_run`` (the reference): by the run's number of pairs;
    * ``sized_run``: by the run's number of pairs times the square root of the median area of its frames (the
      later frames of its pairs): a small piece of the object, or of the hand, that stays put for long
      outranks the whole object only when it lasts longer by the ratio of their linear sizes;
    * ``largest_stable``: every stable pair, by the area of its later frame.

    Without a stable pair: the later frame of the highest-IoU pair, flagged ``stable=False``; if no pair has an
    IoU (all masks empty, or a single frame), the frame with the largest mask (ties: the earliest).

    Args:
        masks: (n, h, w) bool candidate masks of frames ``start .. start + n - 1``, n >= 1.
        start: capture index of ``masks[0]``.
        params: the IoU threshold and the rule.

    Returns:
        :class:`BestFrame` choices in capture indices, at least one.
    """
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3 or masks.shape[0] == 0:
        raise ValueError(f"masks must be (n, h, w) with n >= 1, got shape {masks.shape}")
    start = int(start)
    ious = consecutive_ious(masks)
    stable = ious > params.iou_threshold  # NaN compares False: two empty masks are never stable
    areas = np.count_nonzero(masks.reshape(masks.shape[0], -1), axis=1)
    if stable.any():
        firsts, stops = true_runs(stable)
        lasts = stops - 1
        if params.rule == "largest_stable":
            pairs = np.flatnonzero(stable)
            pairs = pairs[np.argsort(-areas[pairs + 1], kind="stable")]
            holding = np.searchsorted(firsts, pairs, side="right") - 1  # the run holding each pair
            return [BestFrame(start + int(p) + 1, True, (start + int(firsts[k]) + 1, start + int(lasts[k]) + 1), float(ious[p])) for p, k in zip(pairs, holding)]
        length = lasts - firsts + 1
        if params.rule == "sized_run":
            score = length * np.array([np.sqrt(np.median(areas[a + 1 : b + 2])) for a, b in zip(firsts, lasts)])
        else:
            score = length.astype(np.float64)
        choices = []
        for k in np.argsort(-score, kind="stable"):
            pair = int(firsts[k]) + int(np.argmax(ious[firsts[k] : lasts[k] + 1]))
            choices.append(BestFrame(start + pair + 1, True, (start + int(firsts[k]) + 1, start + int(lasts[k]) + 1), float(ious[pair])))
        return choices
    if np.isfinite(ious).any():
        pair = int(np.nanargmax(ious))
        return [BestFrame(frame=start + pair + 1, stable=False, run=None, iou=float(ious[pair]))]
    return [BestFrame(frame=start + int(np.argmax(areas)), stable=False, run=None, iou=float("nan"))]


def select_best_frame(masks: np.ndarray, start: int, params: BestFrameParams) -> BestFrame:
    """The best frame of an interaction: the first of :func:`ranked_best_frames`."""
    return ranked_best_frames(masks, start, params)[0]


def seen_through_share(points: np.ndarray, depth: np.ndarray, K: np.ndarray, camera: np.ndarray, margin_m: float, tolerance_m: float, min_seen: float) -> float:
    """How much of a place a frame sees through: the share of the world points that its depth passes behind.

    Each (N,3) world point (metres) is projected through ``K`` (3,3) from ``camera`` (4,4 camera-to-world,
    OpenCV axes) to its nearest pixel of the (h,w) ``depth`` (metres, NaN without depth). The frame sees
    *through* a point when the depth there is more than ``margin_m`` behind it, *on* it when within
    ``tolerance_m``; in front of it (a hand, say), out of view or without depth it sees neither.

    Returns:
        through / (through + on); NaN when fewer than ``min_seen * N`` points are seen through or on.
    """
    h, w = depth.shape
    world_to_camera = invert_rigid(camera)
    cam = points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    u, v, inside = nearest_pixels(cam, K, h, w)
    d = depth[v, u]
    with np.errstate(invalid="ignore"):
        through = np.count_nonzero(inside & (d > cam[:, 2] + margin_m))
        on = np.count_nonzero(inside & (np.abs(d - cam[:, 2]) <= tolerance_m))
    seen = through + on
    return through / seen if seen and seen >= min_seen * len(points) else float("nan")


@task(name="interactions", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def interactions_task(candidates_ref: StoreRef, static_ref: StoreRef, params: InteractionParams, reach_m: float, fingerprint: str) -> StoreRef:
    """Group ``interactions`` with attribute ``periods``: inclusive ``[start, end]`` frame pairs."""
    with writing_step(candidates_ref.store, "interactions", params.model_dump(mode="json"), fingerprint) as (store, _, attrs):
        start = int(store.root["static"].attrs["static_end_frame"])
        g = store.root["candidates"]
        d_static, d_object = np.asarray(g["d_static"][...]), np.asarray(g["d_object"][...])
        hand = np.asarray(store.root["arm"]["area"][...]) > 0
        periods = (
            detect_interactions(d_static[start:], d_object[start:], store.fps, params, first_frame=start, hand_present=hand[start:], reach_m=reach_m)
            if start < store.num_frames
            else []
        )
        attrs["periods"] = [[int(a), int(b)] for a, b in periods]
    return StoreRef(store=candidates_ref.store, group="interactions", fingerprint=fingerprint)


#: Rate (frames per second) at which an interaction's frames are tested for its object having left its place,
#: the seconds after its end that are tested too (a slow put-down), the test's depth margins (metres: a place
#: is seen through when the depth lies more than the margin behind it, on it within the tolerance) and the
#: least share of its points a test frame must see either way.
VACATED_SAMPLE_FPS = 15.0
VACATED_AFTER_S = 2.0
VACATED_MARGIN_M = 0.03
VACATED_TOLERANCE_M = 0.01
VACATED_MIN_SEEN = 0.3


def vacated_frames(store, start: int, end: int, best: int, mask: np.ndarray, enough: int) -> int:
    """How many sampled frames of an interaction (and :data:`VACATED_AFTER_S` after it) see through most of
    the points of ``mask`` (h,w bool, the candidate of frame ``best``): the object has left the place it had
    at its best frame. Counting stops at ``enough``.

    The frames are read a depth chunk at a time, the chunks farthest from the best frame first: the object is
    farthest from its best-frame place there (at rest before the lift, or put down), so one chunk usually
    settles it, where reading all of them took 0.75 s per interaction on paper-1 s0."""
    depth, poses = store.input["depth"], store.root["poses"]["refined"]
    K = np.asarray(store.K, np.float64)
    points = world_points(np.asarray(depth[best]), K, np.asarray(poses[best]), np.inf)[mask].astype(np.float64)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) == 0:
        return 0
    step = max(1, int(round(store.fps / VACATED_SAMPLE_FPS)))
    frames = np.arange(start, min(store.num_frames, end + 1 + int(round(VACATED_AFTER_S * store.fps))), step)
    chunk = depth.chunks[0]
    groups = [frames[frames // chunk == c] for c in np.unique(frames // chunk)]
    count = 0
    for group in sorted(groups, key=lambda g: -np.abs(g - best).max()):
        cameras = np.asarray(poses.get_orthogonal_selection((group,)), np.float64)
        for image, camera in zip(depth.get_orthogonal_selection((group,)), cameras):
            count += bool(seen_through_share(points, image, K, camera, VACATED_MARGIN_M, VACATED_TOLERANCE_M, VACATED_MIN_SEEN) > 0.5)
            if count >= enough:
                return count
    return count


#: At most this many of an interaction's best-frame choices (:func:`ranked_best_frames`) are tested for having
#: moved; when none has, the interaction is taken for the hand passing by objects at rest.
MAX_CHOICES_TESTED = 5


def moved_best_frame(store, start: int, end: int, span: np.ndarray, params: BestFrameParams) -> tuple[BestFrame, int | None] | None:
    """The first of the best-frame choices of an interaction (``span``: (n,h,w) bool candidate masks of its
    frames ``start..end``) whose object leaves its place (:func:`vacated_frames` at least
    ``params.min_vacated_frames``), with that count (None when the test is off: the first choice); None when
    none of the first :data:`MAX_CHOICES_TESTED` moves."""
    choices = ranked_best_frames(span, start, params)
    if params.min_vacated_frames <= 0:
        return choices[0], None
    for best in choices[:MAX_CHOICES_TESTED]:
        vacated = vacated_frames(store, start, end, best.frame, span[best.frame - start], params.min_vacated_frames)
        if vacated >= params.min_vacated_frames:
            return best, vacated
    return None


@task(name="best-frames", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def best_frames_task(interactions_ref: StoreRef, candidates_ref: StoreRef, params: BestFrameParams, fingerprint: str) -> StoreRef:
    """Group ``best_frames`` with attribute ``interactions``: ``{id, start, end, best_frame, stable, iou,
    vacated}`` (:func:`moved_best_frame`; ``vacated`` counted up to ``params.min_vacated_frames``).

    An interaction whose candidate mask is empty in every frame has nothing to track and is dropped (its
    period is kept in ``dropped``); so is one none of whose best-frame choices leaves its place (the hand
    passed by objects at rest; kept in ``still`` as ``[start, end]``)."""
    with writing_step(interactions_ref.store, "best_frames", params.model_dump(mode="json"), fingerprint) as (store, _, attrs):
        masks = store.root["candidates"]["mask"]
        kept, dropped, still = [], [], []
        for start, end in store.root["interactions"].attrs["periods"]:
            span = np.asarray(masks[start : end + 1])
            if not span.any():
                dropped.append([start, end])
                continue
            found = moved_best_frame(store, start, end, span, params)
            if found is None:
                still.append([start, end])
                continue
            best, vacated = found
            iou = None if not np.isfinite(best.iou) else round(float(best.iou), 4)
            kept.append({"id": len(kept), "start": start, "end": end, "best_frame": best.frame, "stable": best.stable, "iou": iou, "vacated": vacated})
        attrs.update(interactions=kept, dropped=dropped, still=still)
    return StoreRef(store=interactions_ref.store, group="best_frames", fingerprint=fingerprint)
