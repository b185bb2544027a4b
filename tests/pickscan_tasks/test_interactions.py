"""Hand-computed cases for interaction detection and best-frame selection (pickscan_tasks/interactions.py)."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
import zarr

from pickscan_tasks.config import BestFrameParams, InteractionParams
from pickscan_tasks.interactions import (
    BestFrame,
    consecutive_ious,
    detect_interactions,
    long_runs,
    mask_iou,
    nan_median_filter,
    moved_best_frame,
    ranked_best_frames,
    seen_through_share,
    select_best_frame,
    vacated_frames,
)

NAN = np.nan


# --- nan_median_filter ----------------------------------------------------------------------------------


def test_median_filter_hand_values_with_nan_windows():
    x = np.array([1, 5, 2, NAN, 8, NAN, NAN, NAN, 3])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the all-NaN window must not warn
        y = nan_median_filter(x, 3)
    # windows: {1,5} {1,5,2} {5,2} {2,8} {8} {8} {} {3} {3}
    np.testing.assert_array_equal(y, [3, 2, 3.5, 5, 8, 8, NAN, 3, 3])
    assert y.dtype == np.float64


def test_median_filter_truncates_windows_at_the_ends():
    y = nan_median_filter(np.array([1.0, 2, 3, 4, 100]), 5)
    # windows {1,2,3} {1,2,3,4} {1,2,3,4,100} {2,3,4,100} {3,4,100}; medfilt's zero padding would give 1 first
    np.testing.assert_array_equal(y, [2, 2.5, 3, 3.5, 4])


def test_median_filter_kernel_one_empty_and_all_nan():
    x = np.array([0.5, NAN, 2.0])
    np.testing.assert_array_equal(nan_median_filter(x, 1), x)
    assert nan_median_filter(np.zeros(0), 11).shape == (0,)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.isnan(nan_median_filter(np.full(4, NAN), 3)).all()
    # a window longer than the signal: every sample is the median of the whole signal
    np.testing.assert_array_equal(nan_median_filter(np.array([3.0, 1.0, 2.0]), 11), [2, 2, 2])


@pytest.mark.parametrize("kernel", [0, -1, 2, 10, 3.0, True])
def test_median_filter_rejects_bad_kernels(kernel):
    with pytest.raises(ValueError):
        nan_median_filter(np.zeros(5), kernel)


def test_median_filter_rejects_2d():
    with pytest.raises(ValueError):
        nan_median_filter(np.zeros((2, 3)), 3)


# --- detect_interactions --------------------------------------------------------------------------------


def raw(h: float = 0.1, min_duration_s: float = 0.0, merge_gap_s: float = 0.0, start_after_last_close: bool = False) -> InteractionParams:
    """No filtering and no merging, so δ is exactly d_static - d_object and every crossing counts; by default
    interactions start at their opening sample (the reference's state machine)."""
    return InteractionParams(median_kernel=1, hysteresis_m=h, min_duration_s=min_duration_s, merge_gap_s=merge_gap_s, start_after_last_close=start_after_last_close)


def detect(delta, params: InteractionParams, fps: float = 1.0, first_frame: int = 0):
    delta = np.asarray(delta, dtype=float)
    return detect_interactions(delta, np.zeros_like(delta), fps, params, first_frame)


WIGGLE = [-1, 0.05, -0.05, 0.08, 0.5, 0.05, -0.05, 0.09, -0.5, -0.05, 0.05]


def test_hysteresis_wiggles_inside_band_do_not_toggle():
    # opens at 4 (0.5 > 0.1), closes at 8 (-0.5 < -0.1): frames 4..7
    assert detect(WIGGLE, raw(0.1)) == [(4, 7)]


def test_without_hysteresis_every_sign_change_toggles():
    # h = 0: open 1 close 2, open 3 close 6, open 7 close 8, open 10 still open at the end
    assert detect(WIGGLE, raw(0.0)) == [(1, 1), (3, 5), (7, 7), (10, 10)]


def test_delta_equal_to_hysteresis_is_not_a_crossing():
    assert detect([0.1, 0.1, -0.1, -0.1], raw(0.1)) == []
    assert detect([0.2, 0.1, -0.1, -0.2, 0.0], raw(0.1)) == [(0, 2)]


def test_nan_keeps_the_state():
    assert detect([-1, 1, NAN, NAN, 1, NAN, -1, NAN], raw()) == [(1, 5)]
    assert detect([NAN, NAN, 1, 1, -1], raw()) == [(2, 3)]
    assert detect([NAN, -1, NAN, -1], raw()) == []
    assert detect([NAN] * 5, raw()) == []


def test_interaction_open_at_the_start():
    assert detect([1, 1, 1, -1, -1], raw()) == [(0, 2)]


def test_interaction_open_at_the_end_closes_at_last_finite_delta():
    assert detect([-1, 1, 1, 1, NAN, NAN], raw()) == [(1, 3)]
    assert detect([-1, 1, 0.0, 0.05], raw()) == [(1, 3)]  # inside the band at the end: still open


def test_first_frame_offset():
    assert detect([-1, 1, 1, -1, 1, NAN], raw(), first_frame=100) == [(101, 102), (104, 104)]


def test_out_of_reach_samples_close_but_never_open():
    # reach 0.1 m, h = 0.005: d_object = inf bounds δ by d_static - 0.1
    inf = math.inf
    d_static = np.array([0.30, 0.30, 0.30, 0.20, 0.03, 0.30, 0.30])
    d_object = np.array([inf, 0.02, 0.02, inf, inf, inf, 0.02])
    params = raw(0.005)
    # frame 0: bound +0.2 cannot open; opens at 1; frame 3: bound +0.1, keeps; frame 4: bound -0.07 closes;
    # frame 5: bound +0.2 cannot reopen; frame 6 opens again
    assert detect_interactions(d_static, d_object, 1.0, params, reach_m=0.1) == [(1, 3), (6, 6)]
    # without the reach every out-of-reach sample is a close (δ = -inf would be decisive), with it not:
    assert detect_interactions(d_static, d_object, 1.0, params, reach_m=0.1) != detect_interactions(d_static, np.where(np.isinf(d_object), 1.0, d_object), 1.0, params)


def test_start_after_last_close_takes_the_undecided_samples_before_an_opening():
    # decisive: 0 close, 4 open, 8 close, 10 open; 1..3 and 9 are undecided (inside the band or NaN)
    delta = [-1, 0.05, NAN, 0.08, 0.5, 0.05, -0.05, 0.09, -0.5, NAN, 0.5]
    assert detect(delta, raw(0.1)) == [(4, 7), (10, 10)]
    assert detect(delta, raw(0.1, start_after_last_close=True)) == [(1, 7), (9, 10)]
    # an opening with no decisive sample before it keeps its start
    assert detect([NAN, 0.05, 0.5, -0.5], raw(0.1, start_after_last_close=True)) == [(2, 2)]


def test_start_after_last_close_follows_out_of_reach_and_absent_hand_closes():
    # a hand holding an object it hides: out of reach (no candidate) but far from the scene is undecided
    inf = math.inf
    d_static = np.array([0.03, 0.20, 0.20, 0.20, 0.20, 0.20])
    d_object = np.array([inf, inf, inf, inf, 0.02, 0.02])
    params = raw(0.005, start_after_last_close=True)
    assert detect_interactions(d_static, d_object, 1.0, params, reach_m=0.1) == [(1, 5)]  # frame 0 closed it
    hand = np.array([1, 0, 0, 1, 1, 1], bool)  # 2 s without a hand is a close (hand_absent_s 0.5 at 1 fps)
    assert detect_interactions(d_static, d_object, 1.0, params, hand_present=hand, reach_m=0.1) == [(3, 5)]


def test_hand_absent_long_enough_closes():
    # open from 1; the hand is gone for frames 3..5 (3 frames = 1.5 s at 2 fps >= 1.0 s): closes at 3
    d_static = np.array([0.0, 0.3, 0.3, NAN, NAN, NAN, 0.3, 0.3])
    d_object = np.array([0.3, 0.0, 0.0, NAN, NAN, NAN, 0.0, 0.0])
    hand = np.array([1, 1, 1, 0, 0, 0, 1, 1], bool)
    params = InteractionParams(median_kernel=1, hysteresis_m=0.005, min_duration_s=0.0, hand_absent_s=1.0)
    assert detect_interactions(d_static, d_object, 2.0, params, hand_present=hand) == [(1, 2), (6, 7)]
    # a 1-frame absence (0.5 s < 1.0 s) keeps the state: one interaction
    hand_short = np.array([1, 1, 1, 0, 1, 1, 1, 1], bool)
    assert detect_interactions(d_static, d_object, 2.0, params, hand_present=hand_short) == [(1, 7)]
    with pytest.raises(ValueError):
        detect_interactions(d_static, d_object, 2.0, params, hand_present=hand[:-1])


def test_short_gaps_merge():
    # crossings give (1,2), (4,5), (9,9) at 1 fps; gaps of 1 frame (3) and 3 frames (6..8)
    delta = [-1, 1, 1, -1, 1, 1, -1, -1, -1, 1]
    assert detect(delta, raw()) == [(1, 2), (4, 5), (9, 9)]
    assert detect(delta, raw(merge_gap_s=1.5)) == [(1, 5), (9, 9)]  # 1 s < 1.5 s merges, 3 s does not
    assert detect(delta, raw(merge_gap_s=1.0)) == [(1, 2), (4, 5), (9, 9)]  # strictly shorter only
    assert detect(delta, raw(merge_gap_s=3.5)) == [(1, 9)]
    # merging happens before the duration filter: two 2-frame pieces make one 5-frame interaction
    assert detect(delta, raw(merge_gap_s=1.5, min_duration_s=4.0)) == [(1, 5)]


def test_long_runs_hand_values():
    flags = np.array([1, 1, 0, 1, 1, 1, 0, 0, 1], bool)
    assert long_runs(flags, 3).tolist() == [0, 0, 0, 1, 1, 1, 0, 0, 0]
    assert long_runs(flags, 2).tolist() == [1, 1, 0, 1, 1, 1, 0, 0, 0]
    assert long_runs(flags, 1).tolist() == flags.tolist()
    assert long_runs(np.zeros(0, bool), 2).tolist() == []


def test_single_frame_spike_is_removed_by_the_median_filter():
    d_static = np.full(30, 0.3)
    d_static[10] = 1.0
    d_object = np.full(30, 0.5)
    filtered = InteractionParams(median_kernel=5, hysteresis_m=0.01, min_duration_s=0)
    assert detect_interactions(d_static, d_object, 30.0, filtered) == []
    assert detect_interactions(d_static, d_object, 30.0, raw(0.01)) == [(10, 10)]


def test_filtered_step_keeps_its_edges_through_gaps_and_spikes():
    d_static = np.full(30, 0.3)
    d_object = np.full(30, 0.5)
    d_object[10:20] = 0.1  # δ = +0.2 on frames 10..19, -0.2 elsewhere
    d_object[14] = 0.9  # a one-frame tracking glitch
    d_static[16] = NAN  # and a missing sample
    d_object[25] = NAN
    params = InteractionParams(median_kernel=5, hysteresis_m=0.005, min_duration_s=0)
    assert detect_interactions(d_static, d_object, 30.0, params, first_frame=7) == [(17, 26)]


def test_min_duration_boundary_at_default_100_frames_at_60_fps():
    def signals(n_frames):
        d_object = np.full(200, 0.5)
        d_object[50 : 50 + n_frames] = 0.1
        return np.full(200, 0.3), d_object

    params = InteractionParams()  # kernel 11, 0.005 m, 100/60 s
    assert detect_interactions(*signals(100), 60.0, params) == [(50, 149)]
    assert detect_interactions(*signals(99), 60.0, params) == []


def test_min_duration_in_seconds_at_other_frame_rates():
    delta = [-1] + [1] * 10 + [-1]  # frames 1..10: 10 frames
    assert detect(delta, raw(min_duration_s=10 / 30), fps=30.0) == [(1, 10)]
    assert detect(delta, raw(min_duration_s=11 / 30), fps=30.0) == []
    assert detect(delta, raw(min_duration_s=1.0), fps=10.0) == [(1, 10)]


def test_several_interactions_some_too_short():
    delta = [1, 1, 1, -1, 1, -1, -1, 1, 1, 1, 1, -1]
    assert detect(delta, raw(min_duration_s=3.0)) == [(0, 2), (7, 10)]


def test_detect_interactions_input_errors():
    with pytest.raises(ValueError):
        detect_interactions(np.zeros(4), np.zeros(5), 30.0, raw())
    with pytest.raises(ValueError):
        detect_interactions(np.zeros(4), np.zeros(4), 0.0, raw())
    with pytest.raises(ValueError):  # the configuration allows an even kernel; the filter does not
        detect_interactions(np.zeros(4), np.zeros(4), 30.0, InteractionParams(median_kernel=4))
    assert detect_interactions(np.zeros(0), np.zeros(0), 30.0, raw()) == []


# --- IoU ------------------------------------------------------------------------------------------------


def test_mask_iou_hand_values():
    a = np.zeros((3, 4), dtype=bool)
    b = np.zeros((3, 4), dtype=bool)
    a[0:2, 0:2] = True
    b[0:2, 1:3] = True  # overlap 2, union 6
    assert mask_iou(a, b) == pytest.approx(1 / 3)
    assert mask_iou(a, a) == 1.0
    assert mask_iou(a, np.zeros_like(a)) == 0.0
    assert math.isnan(mask_iou(np.zeros_like(a), np.zeros_like(a)))
    with pytest.raises(ValueError):
        mask_iou(a, np.zeros((4, 3), bool))


def test_consecutive_ious():
    a = np.zeros((3, 4), dtype=bool)
    b = np.zeros((3, 4), dtype=bool)
    a[0:2, 0:2] = True
    b[0:2, 1:3] = True
    empty = np.zeros_like(a)
    ious = consecutive_ious(np.stack([a, b, empty, empty, a]))
    np.testing.assert_allclose(ious, [1 / 3, 0.0, NAN, 0.0])
    assert consecutive_ious(a[None]).shape == (0,)


# --- select_best_frame ----------------------------------------------------------------------------------


def prefix_masks(sizes) -> np.ndarray:
    """Mask f = the first sizes[f] pixels of a 1x100 image, so IoU(f, f+1) = min/max of the sizes."""
    masks = np.zeros((len(sizes), 1, 100), dtype=bool)
    for f, s in enumerate(sizes):
        masks[f, 0, :s] = True
    return masks


THRESHOLD = BestFrameParams(rule="longest_run")  # 0.75, the reference's rule
LARGEST = BestFrameParams(rule="largest_stable")


def test_longest_run_tie_goes_to_earliest_and_its_last_pair_counts():
    # pair IoUs: .5 | .9 .9 .95 | .42 | 1.0 .95 .95 | .5  -> two runs of 3 pairs; the earliest wins, and its
    # maximum is its last pair (the reference's off-by-one skipped it and the 1.0 of the later run is ignored)
    masks = prefix_masks([50, 100, 90, 100, 95, 40, 40, 38, 40, 20])
    best = select_best_frame(masks, 100, THRESHOLD)
    assert best == BestFrame(frame=104, stable=True, run=(102, 104), iou=0.95)


def test_best_frame_ties_inside_run_go_to_earliest():
    best = select_best_frame(prefix_masks([100, 90, 100, 90, 100]), 10, THRESHOLD)
    assert best == BestFrame(frame=11, stable=True, run=(11, 14), iou=0.9)


def test_longest_run_beats_a_higher_iou_elsewhere():
    # .99 | .1 | .9 1.0 1.0 1.0: the 4-pair run wins, its first 1.0 is pair 3
    best = select_best_frame(prefix_masks([100, 99, 10, 9, 9, 9, 9]), 0, THRESHOLD)
    assert best == BestFrame(frame=4, stable=True, run=(3, 6), iou=1.0)


def test_single_pair_run_is_valid():
    best = select_best_frame(prefix_masks([100, 50, 48, 10]), 20, THRESHOLD)  # .5 .96 .208
    assert best == BestFrame(frame=22, stable=True, run=(22, 22), iou=0.96)


def test_threshold_is_strict_and_unstable_fallback_takes_highest_iou():
    best = select_best_frame(prefix_masks([100, 75]), 5, THRESHOLD)
    assert best == BestFrame(frame=6, stable=False, run=None, iou=0.75)
    best = select_best_frame(prefix_masks([100, 50, 60, 10]), 5, BestFrameParams(iou_threshold=0.9))
    assert (best.frame, best.stable, best.run) == (7, False, None)
    assert best.iou == pytest.approx(50 / 60)


def test_unstable_fallback_ignores_empty_pairs():
    best = select_best_frame(prefix_masks([0, 0, 10, 5]), 0, THRESHOLD)  # nan, 0, .5
    assert best == BestFrame(frame=3, stable=False, run=None, iou=0.5)


def test_all_empty_masks_and_single_frame():
    best = select_best_frame(prefix_masks([0, 0, 0]), 30, THRESHOLD)
    assert (best.frame, best.stable, best.run) == (30, False, None) and math.isnan(best.iou)
    best = select_best_frame(prefix_masks([7]), 30, THRESHOLD)
    assert (best.frame, best.stable, best.run) == (30, False, None) and math.isnan(best.iou)
    with pytest.raises(ValueError):
        select_best_frame(np.zeros((0, 2, 2), bool), 0, THRESHOLD)


def test_largest_stable_takes_the_biggest_mask_of_any_stable_pair():
    # pair IoUs .9 .9 | .5 | .956 .953 .976 1.0: frame 1 (100 px) is the largest stable frame, although the
    # longest run is the later one
    masks = prefix_masks([90, 100, 90, 45, 43, 41, 40, 40])
    best = select_best_frame(masks, 10, LARGEST)
    assert best == BestFrame(frame=11, stable=True, run=(11, 12), iou=0.9)
    assert select_best_frame(masks, 10, THRESHOLD).frame == 17  # the reference: the 4-pair run's 1.0


SIZED = BestFrameParams(rule="sized_run")


def test_sized_run_weighs_run_length_by_the_square_root_of_its_median_area():
    # sizes 100 96 100 | 5 | 9 x 9: a 2-pair run of ~98 px (score 2 * sqrt(98) = 19.8) and an 8-pair run of
    # 9 px (score 8 * 3 = 24): the small piece wins. With 5 frames of 9 px (4 pairs, score 12) the big run
    # wins, and inside it the first of its two 0.96 pairs, where the reference still takes the small run.
    best = select_best_frame(prefix_masks([100, 96, 100, 5, *[9] * 9]), 0, SIZED)
    assert best == BestFrame(frame=5, stable=True, run=(5, 12), iou=1.0)
    masks = prefix_masks([100, 96, 100, 5, *[9] * 5])
    assert select_best_frame(masks, 0, SIZED) == BestFrame(frame=1, stable=True, run=(1, 2), iou=0.96)
    assert select_best_frame(masks, 0, THRESHOLD).run == (5, 8)


def test_sized_run_ties_go_to_the_earliest_run():
    # two 1-pair runs of 16 px each (IoU 1.0), separated by an unstable pair
    best = select_best_frame(prefix_masks([16, 16, 4, 16, 16]), 0, SIZED)
    assert best == BestFrame(frame=1, stable=True, run=(1, 1), iou=1.0)


def test_largest_stable_ties_go_to_the_earliest_and_unstable_frames_never_win():
    # sizes 100 20 | 80 80 | 10 80 80: pairs .2 .25 1.0 .125 .125 1.0 -> frames 3 and 6 tie at 80 px; the
    # 100-px frame 0 is the earlier frame of an unstable pair only
    best = select_best_frame(prefix_masks([100, 20, 80, 80, 10, 80, 80]), 0, LARGEST)
    assert best == BestFrame(frame=3, stable=True, run=(3, 3), iou=1.0)


def test_best_frame_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        BestFrame(frame=1, stable=True, run=(1, 1), iou=1.0).frame = 2  # type: ignore[misc]


# --- seen_through_share, vacated_frames ---------------------------------------------------------------------

PIN_K = np.array([[10.0, 0.0, 2.0], [0.0, 10.0, 2.0], [0.0, 0.0, 1.0]])  # 5x5 image, principal point (2, 2)


def test_seen_through_share_counts_through_and_on_and_ignores_the_rest():
    # five points 1 m in front of an identity camera, at pixels (2,2), (3,2), (2,3), (4,4) and one outside
    points = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.1, 1.0], [0.2, 0.2, 1.0], [1.0, 0.0, 1.0]])
    depth = np.full((5, 5), np.nan)
    depth[2, 2] = 1.05  # 5 cm behind: through (margin 3 cm)
    depth[2, 3] = 1.005  # on (tolerance 1 cm)
    depth[3, 2] = 0.5  # in front (a hand): neither
    # (4,4) has no depth: neither; the fifth point projects to u = 12: out of view
    share = seen_through_share(points, depth, PIN_K, np.eye(4), 0.03, 0.01, 0.0)
    assert share == 0.5
    assert math.isnan(seen_through_share(points, depth, PIN_K, np.eye(4), 0.03, 0.01, 0.5))  # 2 of 5 seen < 2.5
    # the camera moved 1 m back along its axis (camera-to-world translation -1 in z): all points 2 m away,
    # now at the image centre
    back = np.eye(4)
    back[2, 3] = -1.0
    assert seen_through_share(points[:1], np.full((5, 5), 2.1), PIN_K, back, 0.03, 0.01, 0.0) == 1.0


class _Store:
    """What :func:`vacated_frames` reads of a scan store."""

    def __init__(self, depth: np.ndarray, fps: float) -> None:
        self.input = {"depth": zarr.create_array(zarr.storage.MemoryStore(), data=depth, chunks=(4, *depth.shape[1:]))}
        poses = np.broadcast_to(np.eye(4), (len(depth), 4, 4)).copy()
        self.root = {"poses": {"refined": zarr.create_array(zarr.storage.MemoryStore(), data=poses)}}
        self.K, self.fps, self.num_frames = PIN_K, fps, len(depth)


def _depth_with_object(n: int, gone: list[int]) -> np.ndarray:
    depth = np.full((n, 5, 5), 1.2, np.float32)  # the table, 1.2 m away
    depth[:, 1:4, 1:4] = 1.0  # the object in front of it, 3x3 pixels
    depth[gone, 1:4, 1:4] = 1.2  # where it has been taken away
    return depth


def test_vacated_frames_counts_the_sampled_frames_that_see_through_the_best_frames_object():
    mask = np.zeros((5, 5), bool)
    mask[1:4, 1:4] = True
    # 30 frames at 30 fps, sampled every 2nd frame (15 /s), 2 s after the end would reach past the capture
    store = _Store(_depth_with_object(30, gone=[10, 11, 12, 13, 20]), fps=30.0)
    assert vacated_frames(store, 0, 29, 5, mask, enough=100) == 3  # frames 10, 12 and 20 are sampled
    assert vacated_frames(store, 0, 9, 5, mask, enough=100) == 3  # the 2 s after the end are tested too
    assert vacated_frames(store, 0, 29, 5, mask, enough=2) == 2  # counting stops there
    store = _Store(_depth_with_object(30, gone=[]), fps=30.0)
    assert vacated_frames(store, 0, 29, 5, mask, enough=2) == 0  # an object at rest never leaves
    assert vacated_frames(store, 0, 29, 5, np.zeros((5, 5), bool), enough=2) == 0  # nothing to test


def test_ranked_best_frames_orders_the_runs_by_the_rule():
    # runs: pairs 0-1 of ~98 px (2 pairs), pairs 4-7 of 9 px (4 pairs); sized_run: 19.8 > 12
    masks = prefix_masks([100, 96, 100, 5, *[9] * 5])
    assert [b.frame for b in ranked_best_frames(masks, 0, SIZED)] == [1, 5]
    assert [b.frame for b in ranked_best_frames(masks, 0, THRESHOLD)] == [5, 1]
    assert [b.frame for b in ranked_best_frames(masks, 0, LARGEST)] == [2, 1, 5, 6, 7, 8]  # ties: the earliest
    assert ranked_best_frames(prefix_masks([100, 10]), 0, SIZED) == [BestFrame(frame=1, stable=False, run=None, iou=0.1)]


def test_moved_best_frame_passes_over_a_choice_that_never_leaves_its_place():
    # 30 frames at 30 fps. Frames 0-9: a 5-px patch in the top row, always there (a wall patch: 9 stable pairs,
    # score 9 * sqrt(5) = 20.1); frame 10 empty; frames 11-15: the 3x3 object (4 pairs, score 12), taken away
    # in frames 20-25 (sampled: 20, 22, 24)
    depth = _depth_with_object(30, gone=list(range(20, 26)))
    depth[:, 0, :] = 1.0
    store = _Store(depth, fps=30.0)
    span = np.zeros((30, 5, 5), bool)
    span[0:10, 0, :] = True
    span[11:16, 1:4, 1:4] = True
    params = BestFrameParams()
    assert select_best_frame(span, 0, params).frame == 1  # the patch ranks first
    best, vacated = moved_best_frame(store, 0, 29, span, params)
    assert (best.frame, best.run, vacated) == (12, (12, 15), 2)
    assert moved_best_frame(store, 0, 29, span, BestFrameParams(min_vacated_frames=0)) == (select_best_frame(span, 0, params), None)
    still = _Store(_depth_with_object(30, gone=[]), fps=30.0)
    assert moved_best_frame(still, 0, 29, span, params) is None
