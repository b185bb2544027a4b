"""Hand-computed cases for the candidate object mask and the fingertip signals (pickscan_tasks/candidates.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from pickscan_tasks.candidates import candidate_mask, choose_blob, depth_edges, edge_neighbours, fingertip_mask, fingertip_static_distance, grow_blob, on_plane, split_blobs
from pickscan_tasks.config import CandidateParams

NAN = np.nan


def nan_points(h: int, w: int) -> np.ndarray:
    return np.full((h, w, 3), NAN, dtype=np.float32)


def plane_points(h: int, w: int, step: float = 0.01) -> np.ndarray:
    """Pixel (v, u) -> world point (u*step, v*step, 1): pixel distances scaled to metres."""
    v, u = np.mgrid[0:h, 0:w]
    return np.stack([u * step, v * step, np.ones((h, w))], axis=-1).astype(np.float32)


# --- fingertip_mask -------------------------------------------------------------------------------------


def hand_drawn_arm() -> np.ndarray:
    """A finger tip at row 2, a knuckle row at 3, the palm and forearm rows 4..12 (arm enters from below)."""
    arm = np.zeros((16, 8), dtype=bool)
    arm[2, 3] = True
    arm[3, 2:5] = True
    arm[4:13, 1:6] = True
    return arm


def test_fingertip_band_on_hand_drawn_arm():
    arm = hand_drawn_arm()  # rmin 2, rmax 12: extent 10 rows
    tips = fingertip_mask(arm, 0.35)  # cutoff 2 + 3.5 -> rows 2, 3, 4
    expected = np.zeros_like(arm)
    expected[2, 3] = True
    expected[3, 2:5] = True
    expected[4, 1:6] = True
    assert tips.dtype == bool and tips.shape == arm.shape
    np.testing.assert_array_equal(tips, expected)
    assert tips.sum() == 1 + 3 + 5
    # The default 10 %: cutoff 2 + 1.0 -> only the top row, the single tip pixel.
    tips10 = fingertip_mask(arm, 0.10)
    assert np.argwhere(tips10).tolist() == [[2, 3]]


def test_fingertip_band_rounding_does_not_add_a_row():
    arm = np.zeros((40, 4), dtype=bool)
    arm[5:36] = True  # rmin 5, rmax 35: 0.1 * 30 = 3.0000000000000004 in floating point
    tips = fingertip_mask(arm, 0.1)
    assert np.flatnonzero(tips.any(axis=1)).tolist() == [5, 6, 7]


def test_fingertip_band_keeps_top_row_of_short_and_one_row_arms():
    one_row = np.zeros((6, 6), dtype=bool)
    one_row[4, 1:5] = True
    np.testing.assert_array_equal(fingertip_mask(one_row, 0.1), one_row)
    short = np.zeros((10, 6), dtype=bool)
    short[3:8, 2:4] = True  # 5 rows: 0.1 * 4 = 0.4 -> the reference's band was empty; ours keeps row 3
    assert np.argwhere(fingertip_mask(short, 0.1)).tolist() == [[3, 2], [3, 3]]


def test_fingertip_band_full_extent_excludes_bottom_row_like_the_reference():
    arm = np.zeros((8, 3), dtype=bool)
    arm[2:6, 1] = True  # rows 2..5, band 1.0 -> [2, 5)
    assert np.flatnonzero(fingertip_mask(arm, 1.0).any(axis=1)).tolist() == [2, 3, 4]


def test_fingertip_band_of_empty_arm_is_empty():
    tips = fingertip_mask(np.zeros((5, 7), dtype=bool), 0.1)
    assert tips.shape == (5, 7) and tips.dtype == bool and not tips.any()


# --- split_blobs ----------------------------------------------------------------------------------------

BLOBS = np.array(
    [
        [1, 1, 0, 0, 0, 0, 0, 1],
        [1, 1, 0, 0, 0, 0, 1, 0],
        [0, 0, 1, 0, 0, 0, 0, 0],
        [0, 0, 0, 0, 0, 0, 0, 0],
        [1, 1, 1, 0, 0, 1, 1, 1],
        [0, 0, 0, 0, 0, 1, 0, 0],
    ],
    dtype=bool,
)
# 4-connected: A (0,0) 4 px, B (0,7) 1 px, C (1,6) 1 px, D (2,2) 1 px, E (4,0) 3 px, F (4,5) 4 px.
# 8-connected: A+D 5 px, B+C 2 px, E 3 px, F 4 px.


def test_split_blobs_4_connectivity_scan_order():
    labels, k = split_blobs(BLOBS, 1, 4)
    expected = np.array(
        [
            [1, 1, 0, 0, 0, 0, 0, 2],
            [1, 1, 0, 0, 0, 0, 3, 0],
            [0, 0, 4, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 0, 0, 0],
            [5, 5, 5, 0, 0, 6, 6, 6],
            [0, 0, 0, 0, 0, 6, 0, 0],
        ]
    )
    assert k == 6 and labels.dtype == np.int32
    np.testing.assert_array_equal(labels, expected)


def test_split_blobs_min_area_is_inclusive_and_renumbers():
    labels, k = split_blobs(BLOBS, 3, 4)  # keeps A (4), E (3, exactly the minimum), F (4)
    expected = np.zeros(BLOBS.shape, dtype=np.int32)
    expected[0:2, 0:2] = 1
    expected[4, 0:3] = 2
    expected[4, 5:8] = 3
    expected[5, 5] = 3
    assert k == 3
    np.testing.assert_array_equal(labels, expected)
    labels, k = split_blobs(BLOBS, 4, 4)  # E (3) dropped
    assert k == 2 and labels[4, 0] == 0 and labels[0, 0] == 1 and labels[4, 5] == 2


def test_split_blobs_8_connectivity():
    labels, k = split_blobs(BLOBS, 1, 8)
    assert k == 4
    assert labels[0, 0] == labels[2, 2] == 1  # A and D touch diagonally
    assert labels[0, 7] == labels[1, 6] == 2  # so do B and C
    assert labels[4, 0] == 3 and labels[5, 5] == 4
    labels, k = split_blobs(BLOBS, 5, 8)  # only A+D has 5 px
    assert k == 1 and labels.sum() == 5 and labels[2, 2] == 1


def test_split_blobs_empty_and_invalid():
    labels, k = split_blobs(np.zeros((3, 4), dtype=bool), 1, 4)
    assert k == 0 and labels.shape == (3, 4) and labels.dtype == np.int32 and not labels.any()
    labels, k = split_blobs(BLOBS, 6, 8)  # everything too small
    assert k == 0 and not labels.any()
    with pytest.raises(ValueError):
        split_blobs(BLOBS, 1, 6)


# --- choose_blob ----------------------------------------------------------------------------------------


def three_blob_frame():
    """Labels on a 4x6 image: blob 1 at (0,0),(0,1), blob 2 at (0,4),(0,5), blob 3 at (3,0); tips at row 2."""
    labels = np.zeros((4, 6), dtype=np.int32)
    labels[0, 0:2] = 1
    labels[0, 4:6] = 2
    labels[3, 0] = 3
    tips = np.zeros((4, 6), dtype=bool)
    tips[2, 2:4] = True
    pts = nan_points(4, 6)
    pts[2, 2] = (0, 0, 0)
    pts[2, 3] = (1, 0, 0)
    pts[3, 0] = (10, 0, 0)  # blob 3: far away
    return labels, tips, pts


def test_choose_blob_averages_over_tips_not_the_nearest_point():
    labels, tips, pts = three_blob_frame()
    pts[0, 0] = (-0.25, 0, 0)  # blob 1: tip0 0.25, tip1 1.25 -> mean 0.75 (nearest single point: 0.25)
    pts[0, 1] = (-0.5, 0, 0)
    pts[0, 4] = (0.5, 0, 0)  # blob 2: 0.5 to both tips -> mean 0.5
    pts[0, 5] = (0.5, 0, 3)
    assert choose_blob(labels, 3, pts, tips).label == 2


def test_choose_blob_tie_goes_to_lowest_label():
    labels, tips, pts = three_blob_frame()
    pts[0, 0] = (0, 0, 1)  # blob 1: 1 and 1 -> mean 1
    pts[0, 1] = (1, 0, 1)
    pts[0, 4] = (3, 0, 0)  # blob 2: tip0 0.5 (to -0.5), tip1 1.5 -> mean 1
    pts[0, 5] = (-0.5, 0, 0)
    assert choose_blob(labels, 3, pts, tips).label == 1
    pts[0, 5] = (-0.25, 0, 0)  # blob 2: 0.25 and 1.25 -> mean 0.75 < 1
    assert choose_blob(labels, 3, pts, tips).label == 2


def test_blob_without_points_never_wins_even_when_nearest_in_pixels():
    labels = np.zeros((5, 5), dtype=np.int32)
    labels[1, 1:4] = 1  # right above the fingertips in the image, but no depth at all
    labels[4, 4] = 2
    tips = np.zeros((5, 5), dtype=bool)
    tips[2, 1:4] = True
    pts = plane_points(5, 5)
    pts[1, 1:4] = NAN
    assert choose_blob(labels, 2, pts, tips).label == 2
    pts[4, 4] = NAN  # no blob has a point
    assert choose_blob(labels, 2, pts, tips).label == 0


def test_blob_pixels_without_points_are_ignored_in_its_distance():
    labels = np.zeros((3, 8), dtype=np.int32)
    labels[0, 0:3] = 1
    labels[0, 5:8] = 2
    tips = np.zeros((3, 8), dtype=bool)
    tips[2, 0] = True
    pts = nan_points(3, 8)
    pts[2, 0] = (0, 0, 0)
    pts[0, 2] = (0.3, 0, 0)  # blob 1's only point: 0.3
    pts[0, 5] = (0.2, 0, 0)  # blob 2's only point: 0.2; its NaN pixels must not count as distance 0
    assert choose_blob(labels, 2, pts, tips).label == 2


def test_no_fingertip_points_picks_blob_with_most_points():
    labels = np.zeros((4, 4), dtype=np.int32)
    labels[0, 0:3] = 1  # 3 pixels, 1 point
    labels[3, 0:2] = 2  # 2 pixels, 2 points
    pts = nan_points(4, 4)
    pts[0, 0] = (0, 0, 1)
    pts[3, 0] = (1, 0, 1)
    pts[3, 1] = (2, 0, 1)
    no_tips = np.zeros((4, 4), dtype=bool)
    assert choose_blob(labels, 2, pts, no_tips).label == 2
    tips_without_depth = np.zeros((4, 4), dtype=bool)
    tips_without_depth[1, 3] = True
    assert choose_blob(labels, 2, pts, tips_without_depth).label == 2
    pts[0, 1] = (0, 1, 1)  # now 2 points each: tie -> lowest label
    assert choose_blob(labels, 2, pts, no_tips).label == 1


def test_choose_blob_without_blobs():
    assert choose_blob(np.zeros((3, 3), dtype=np.int32), 0, plane_points(3, 3), np.ones((3, 3), bool)).label == 0


def test_choose_blob_matches_brute_force():
    # The bounding-box pruning must be exact: compare with all pairwise distances on random frames.
    rng = np.random.default_rng(4)
    for _ in range(40):
        labels, k = split_blobs(rng.random((12, 14)) < 0.45, 2, 4)
        pts = (rng.random((12, 14, 3)) * rng.choice([0.1, 1.0, 10.0])).astype(np.float32)
        pts[rng.random((12, 14)) < 0.2] = NAN
        tips = (rng.random((12, 14)) < 0.1) & (labels == 0)
        tip_pts = pts[tips][np.isfinite(pts[tips]).all(axis=1)]
        means = []
        for b in range(1, k + 1):
            blob = pts[labels == b]
            blob = blob[np.isfinite(blob).all(axis=1)]
            means.append(np.median(cdist(tip_pts.astype(float), blob.astype(float)).min(axis=1)) if len(blob) else np.inf)
        if k == 0 or not tip_pts.size or not np.isfinite(means).any():
            continue
        assert choose_blob(labels, k, pts, tips).label == int(np.argmin(means)) + 1


# --- candidate_mask -------------------------------------------------------------------------------------


def candidate_scene():
    """20x20: arm at rows 10..19, cols 8..11 (entering from below) with its mixed 1-px edge at cols 7 and 12;
    the held object right above it (rows 5..9, cols 8..11); a far blob at rows 0..3, cols 0..3."""
    arm = np.zeros((20, 20), dtype=bool)
    arm[10:20, 8:12] = True
    moving = arm.copy()
    moving[10:20, 7] = True
    moving[10:20, 12] = True
    moving[5:10, 8:12] = True
    moving[0:4, 0:4] = True
    return moving, arm, plane_points(20, 20)


def test_candidate_excludes_dilated_arm_and_keeps_nearest_blob():
    moving, arm, pts = candidate_scene()
    params = CandidateParams(min_blob_fraction=10 / 400, arm_dilation_px=1, grow_px=0)
    cand = candidate_mask(moving, arm, pts, params).mask
    expected = np.zeros((20, 20), dtype=bool)
    expected[5:9, 8:12] = True  # row 9 is within one pixel of the arm: removed with it
    assert cand.dtype == bool
    np.testing.assert_array_equal(cand, expected)
    # d_object: fingertips (row 10, cols 8..11) to the object's nearest row 8 in the same column: 0.02 m
    assert candidate_mask(moving, arm, pts, params).d_object == pytest.approx(0.02)
    out_of_reach = candidate_mask(moving, arm, pts, params.model_copy(update={"max_fingertip_distance_m": 0.015}))
    assert not out_of_reach.mask.any() and out_of_reach.d_object == math.inf


def test_candidate_keeps_the_margin_of_an_arm_speck_on_the_object():
    moving, arm, pts = candidate_scene()
    arm[6, 9] = True  # a pixel of arm colour on the held object (its label shares the sleeve's colour)
    params = CandidateParams(min_blob_fraction=10 / 400, arm_dilation_px=1, grow_px=0)
    cand = candidate_mask(moving, arm, pts, params).mask
    expected = np.zeros((20, 20), dtype=bool)
    expected[5:9, 8:12] = True
    expected[6, 9] = False  # the speck stays out; banded, it took 9 of the 16 pixels, leaving 7 (minimum blob 10)
    np.testing.assert_array_equal(cand, expected)


def test_on_plane_hand_values():
    pts = np.array([[[0, 0, 1.0], [0, 0, 1.009], [0, 0, 1.011], [NAN, NAN, NAN]]], np.float32)
    np.testing.assert_array_equal(on_plane(pts, np.array([0, 0, -1.0, 1.0]), 0.01), [[True, True, False, False]])


def test_candidate_never_takes_the_table():
    moving, arm, pts = candidate_scene()  # every point lies on the plane z = 1
    lifted = pts.copy()
    lifted[5:10, 8:12, 2] = 0.97  # the held object, 3 cm off that plane
    params = CandidateParams(min_blob_fraction=10 / 400, arm_dilation_px=1, depth_edge_m=0.5, grow_px=0)
    table = np.array([0, 0, 1.0, -1.0])
    cand = candidate_mask(moving, arm, lifted, params, table_plane=table).mask
    expected = np.zeros((20, 20), dtype=bool)
    expected[5:9, 8:12] = True
    np.testing.assert_array_equal(cand, expected)
    # with the object on the table too, nothing is left; without a plane (or tolerance 0) the table blob wins
    assert not candidate_mask(moving, arm, pts, params, table_plane=table).mask.any()
    assert candidate_mask(moving, arm, pts, params).mask.sum() == 16
    assert candidate_mask(moving, arm, pts, params.model_copy(update={"table_plane_m": 0.0}), table_plane=table).mask.sum() == 16


def test_candidate_without_dilation_keeps_row_next_to_arm():
    moving, arm, pts = candidate_scene()
    # The edge columns 7 and 12 survive as 10-px blobs; the fingertips (row 10, cols 8..11) are 0.01 m from
    # the object's row 9 (mean 0.01) and 0.01..0.04 m from column 7 (mean 0.025): the object still wins.
    params = CandidateParams(min_blob_fraction=10 / 400, arm_dilation_px=0)
    cand = candidate_mask(moving, arm, pts, params).mask
    expected = np.zeros((20, 20), dtype=bool)
    expected[5:10, 8:12] = True
    np.testing.assert_array_equal(cand, expected)


def test_candidate_min_area_is_rounded_fraction_of_image():
    moving, arm, pts = candidate_scene()  # after dilation: object 16 px, far blob 16 px
    kept = candidate_mask(moving, arm, pts, CandidateParams(min_blob_fraction=16.4 / 400, arm_dilation_px=1)).mask  # round -> 16
    assert kept.sum() == 16 and kept[5, 8]
    dropped = candidate_mask(moving, arm, pts, CandidateParams(min_blob_fraction=16.6 / 400, arm_dilation_px=1)).mask  # round -> 17
    assert not dropped.any()


def test_candidate_without_arm_takes_blob_with_most_points():
    moving, _, pts = candidate_scene()
    moving[:] = False
    moving[0:4, 0:4] = True  # 16 px
    moving[10:13, 10:15] = True  # 15 px
    cand = candidate_mask(moving, np.zeros((20, 20), bool), pts, CandidateParams(min_blob_fraction=10 / 400)).mask
    np.testing.assert_array_equal(cand, np.pad(np.ones((4, 4), bool), ((0, 16), (0, 16))))


def test_candidate_empty_inputs():
    moving, arm, pts = candidate_scene()
    params = CandidateParams(min_blob_fraction=10 / 400)
    assert not candidate_mask(np.zeros_like(moving), arm, pts, params).mask.any()
    assert not candidate_mask(arm.copy(), arm, pts, params).mask.any()  # only the arm moves
    no_depth = candidate_mask(moving, arm, nan_points(20, 20), params).mask
    assert no_depth.shape == (20, 20) and not no_depth.any()  # blobs without points never win


# --- signals --------------------------------------------------------------------------------------------


def test_fingertip_static_distance_hand_made_medians():
    tips = np.zeros((3, 4), dtype=bool)
    tips[0, :] = True
    distance = np.full((3, 4), NAN, dtype=np.float16)
    distance[0, :3] = (0.125, 0.5, 0.25)  # fingertip (0,3) has no depth
    distance[2, :] = 9.0  # not fingertips: ignored
    d = fingertip_static_distance(distance, tips)
    assert d == 0.25 and isinstance(d, float)  # median(0.125, 0.5, 0.25)
    distance[0, 2] = NAN
    assert fingertip_static_distance(distance, tips) == pytest.approx((0.125 + 0.5) / 2)
    assert math.isnan(fingertip_static_distance(distance, np.zeros_like(tips)))  # NaN, never 0
    assert math.isnan(fingertip_static_distance(np.full((3, 4), NAN, np.float16), tips))


def test_choose_blob_distance_is_the_median_and_kept_beyond_reach():
    labels, tips, pts = three_blob_frame()
    pts[0, 0] = (-0.25, 0, 0)  # blob 1: 0.25 and 1.25 -> median of two = 0.75
    pts[0, 4] = (0.5, 0, 0)  # blob 2: 0.5 and 0.5 -> 0.5
    choice = choose_blob(labels, 3, pts, tips)
    assert choice.label == 2 and choice.distance == pytest.approx(0.5)
    beyond = choose_blob(labels, 3, pts, tips, max_distance=0.4)  # nothing within reach: no label, the distance stays
    assert beyond.label == 0 and beyond.distance == pytest.approx(0.5)
    no_blob = choose_blob(np.zeros_like(labels), 0, pts, tips)
    assert no_blob.label == 0 and no_blob.distance == math.inf  # fingertips, but nothing moving
    no_tips = choose_blob(labels, 3, pts, np.zeros_like(tips))
    assert no_tips.label == 1 and math.isnan(no_tips.distance)  # unknown without fingertips
    assert math.isnan(choose_blob(np.zeros_like(labels), 0, pts, np.zeros_like(tips)).distance)


def test_choose_blob_is_robust_to_a_flying_fingertip_pixel_and_respects_max_distance():
    # tips at x = 0, 0.01, 0.02 and one flying pixel 2 m behind; blob 1 at 0.05 from the real tips, blob 2 beside
    # the flying pixel. The mean would pick blob 2 (0.05*3 + 2.0 vs ...); the median picks blob 1.
    pts = np.full((1, 8, 3), np.nan, np.float32)
    tips = np.zeros((1, 8), bool)
    pts[0, 0:4] = [(0, 0, 0), (0.01, 0, 0), (0.02, 0, 0), (0, 0, 2.0)]
    tips[0, 0:4] = True
    labels = np.zeros((1, 8), np.int32)
    pts[0, 5], labels[0, 5] = (0.01, 0.05, 0), 1
    pts[0, 7], labels[0, 7] = (0.0, 0.0, 1.9), 2
    assert choose_blob(labels, 2, pts, tips).label == 1
    assert choose_blob(labels, 2, pts, tips, max_distance=0.03).label == 0  # its median distance is about 0.05


# --- edge_neighbours -------------------------------------------------------------------------------------


def test_edge_neighbours_restore_the_objects_outline_not_the_far_side():
    # one row: the object at z = 1 m (pixels 0..3), the wall behind at z = 2 m (4..7), both moving
    pts = np.zeros((1, 8, 3), np.float32)
    pts[0, :, 0] = np.arange(8) * 0.01
    pts[0, :, 2] = [1, 1, 1, 1, 2, 2, 2, 2]
    edges = depth_edges(pts, 0.03)
    assert edges[0].tolist() == [0, 0, 0, 1, 1, 0, 0, 0]  # both sides of the 1 m step
    blob = np.zeros((1, 8), bool)
    blob[0, :3] = True  # what survives the cut
    restored = edge_neighbours(blob, edges, pts, 0.03)
    assert restored[0].tolist() == [0, 0, 0, 1, 0, 0, 0, 0]  # pixel 3 (0.01 m from 2), never 4 (across)
    # vertical neighbours too, and only allowed pixels
    col = np.transpose(pts, (1, 0, 2)).copy()
    assert edge_neighbours(blob.T.copy(), edges.T.copy(), col, 0.03)[:, 0].tolist() == [0, 0, 0, 1, 0, 0, 0, 0]
    assert not edge_neighbours(blob, np.zeros_like(edges), pts, 0.03).any()
    # NaN neighbours are never close
    pts[0, 3] = np.nan
    assert not edge_neighbours(blob, edges, pts, 0.03).any()


# --- grow_blob ------------------------------------------------------------------------------------------


def test_grow_blob_adds_one_ring_per_step_on_a_continuous_surface():
    pts = plane_points(9, 9, step=0.005)  # neighbours 5 mm apart, diagonals 7 mm
    blob = np.zeros((9, 9), bool)
    blob[4, 4] = True
    allowed = np.ones((9, 9), bool)
    one = grow_blob(blob, allowed, pts, steps=1, max_gap=0.01)
    np.testing.assert_array_equal(one, np.pad(np.ones((3, 3), bool), 3))
    two = grow_blob(blob, allowed, pts, steps=2, max_gap=0.01)
    np.testing.assert_array_equal(two, np.pad(np.ones((5, 5), bool), 2))
    # a 4 mm gap limit keeps the diagonals (7 mm) out: a plus, then a diamond
    plus = grow_blob(blob, allowed, pts, steps=1, max_gap=0.004)
    assert plus.sum() == 1  # 5 mm > 4 mm: nothing joins
    cross = grow_blob(blob, allowed, pts, steps=1, max_gap=0.006)
    assert cross.sum() == 5 and cross[3, 4] and cross[4, 3] and not cross[3, 3]
    assert not grow_blob(np.zeros((9, 9), bool), allowed, pts, 3, 0.01).any()


def test_grow_blob_stops_at_depth_steps_and_disallowed_pixels():
    pts = plane_points(7, 7, step=0.005)
    pts[:, 5:, 2] = 1.05  # columns 5..6 are a surface 5 cm behind
    blob = np.zeros((7, 7), bool)
    blob[2:5, 2:4] = True
    allowed = np.ones((7, 7), bool)
    allowed[0, :] = False  # say, the arm
    out = grow_blob(blob, allowed, pts, steps=3, max_gap=0.01)
    expected = np.zeros((7, 7), bool)
    expected[1:7, 0:5] = True  # rows 1..6, columns 0..4: not row 0 (disallowed), not behind the step
    np.testing.assert_array_equal(out, expected)


def test_grow_blob_fills_depth_holes_but_does_not_vouch_across_them():
    pts = plane_points(1, 6, step=0.005)  # one row: blob at column 0, a hole at column 1
    pts[0, 1] = NAN
    blob = np.array([[True, False, False, False, False, False]])
    out = grow_blob(blob, np.ones((1, 6), bool), pts, steps=4, max_gap=0.01)
    # the hole joins; column 2 has depth and its only grown neighbour (the hole) has none: growth stops
    np.testing.assert_array_equal(out, [[True, True, False, False, False, False]])


def test_grow_blob_at_the_image_border():
    pts = plane_points(4, 4, step=0.005)
    blob = np.zeros((4, 4), bool)
    blob[0, 0] = True
    out = grow_blob(blob, np.ones((4, 4), bool), pts, steps=2, max_gap=0.01)
    np.testing.assert_array_equal(out, np.pad(np.ones((3, 3), bool), ((0, 1), (0, 1))))


def test_candidate_grows_back_the_band_the_dilated_arm_took():
    moving, arm, _ = candidate_scene()
    pts = plane_points(20, 20, step=0.005)
    params = CandidateParams(min_blob_fraction=10 / 400, arm_dilation_px=1, grow_px=1, grow_gap_m=0.01, max_fingertip_distance_m=0.05)
    cand = candidate_mask(moving, arm, pts, params).mask
    expected = np.zeros((20, 20), dtype=bool)
    expected[5:10, 8:12] = True  # row 9 comes back; the arm (row 10) and the non-moving columns 7, 12 stay out
    np.testing.assert_array_equal(cand, expected)
