"""Duplicate suppression: containment matrices and the greedy loop, on hand-made masks."""

from __future__ import annotations

import numpy as np
import pytest

from pickscan_tasks.nms import Detection, containment_matrix, suppress_duplicates, support_key


def _counts(masks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """areas (n,F) and intersections (n,n,F) of n (F,h,w) mask stacks."""
    flat = [m.reshape(m.shape[0], -1) for m in masks]
    areas = np.array([f.sum(axis=1) for f in flat])
    inter = np.array([[(a & b).sum(axis=1) for b in flat] for a in flat])
    return areas, inter


def test_containment_is_the_fraction_of_j_inside_i_over_covisible_frames():
    # 2 frames of 1x4 pixels. i covers 4 pixels, j covers 2 of them in frame 0 and 2 pixels, one inside i, in frame 1.
    i = np.array([[[1, 1, 1, 1]], [[1, 1, 0, 0]]], bool)
    j = np.array([[[0, 1, 1, 0]], [[0, 1, 1, 0]]], bool)
    c = containment_matrix(*_counts([i, j]), min_frames=1)
    assert c[0, 1] == pytest.approx((2 / 2 + 1 / 2) / 2)  # j inside i: frame 0 all of j, frame 1 half
    assert c[1, 0] == pytest.approx((2 / 4 + 1 / 2) / 2)  # i inside j
    assert np.isnan(c[0, 0]) and np.isnan(c[1, 1])


def test_frames_where_either_mask_is_empty_do_not_count_and_too_few_give_nan():
    full = np.ones((1, 1, 4), bool)
    empty = np.zeros((1, 1, 4), bool)
    i = np.concatenate([full, full, empty])  # i absent in frame 2
    j = np.concatenate([full, empty, full])  # j absent in frame 1
    areas, inter = _counts([i, j])
    assert containment_matrix(areas, inter, min_frames=1)[0, 1] == pytest.approx(1.0)  # only frame 0 counts
    assert np.isnan(containment_matrix(areas, inter, min_frames=2)[0, 1])  # one co-visible frame < 2
    never = np.zeros((3, 1, 4), bool)
    c = containment_matrix(*_counts([i, never]), min_frames=1)
    assert np.isnan(c[0, 1]) and np.isnan(c[1, 0])


def test_the_better_supported_detection_survives_not_the_container():
    long_unstable = Detection(id=0, start=0, end=299, stable=False)
    short_stable = Detection(id=1, start=400, end=499, stable=True)
    # 1 is contained in 0 (0.9): the reference would drop 1; 1 has the stable best frame, so 0 goes.
    contains = np.array([[np.nan, 0.9], [0.7, np.nan]])
    assert suppress_duplicates(contains, [long_unstable, short_stable], threshold=0.6) == {0: 1}
    both_stable = [Detection(id=0, start=0, end=299, stable=True), Detection(id=1, start=400, end=499, stable=True)]
    assert suppress_duplicates(contains, both_stable, threshold=0.6) == {1: 0}  # then the longer interaction


def test_nan_entries_neither_suppress_nor_stop_the_loop():
    d = [Detection(id=k, start=100 * k, end=100 * k + 50, stable=True) for k in range(3)]
    contains = np.array([[np.nan, np.nan, 0.8], [np.nan, np.nan, np.nan], [0.1, np.nan, np.nan]])
    assert suppress_duplicates(contains, d, threshold=0.6) == {2: 0}  # with a NaN max the reference suppressed nothing


def test_threshold_is_strict_and_ties_go_to_the_lower_id():
    a, b = Detection(id=3, start=0, end=99, stable=True), Detection(id=5, start=200, end=299, stable=True)
    at = np.array([[np.nan, 0.6], [0.6, np.nan]])
    assert suppress_duplicates(at, [a, b], threshold=0.6) == {}
    above = np.array([[np.nan, 0.61], [0.61, np.nan]])
    assert suppress_duplicates(above, [a, b], threshold=0.6) == {5: 3}  # equal support: id 3 is kept
    assert support_key(a) > support_key(b)


def test_a_chain_of_duplicates_points_at_the_last_survivor():
    d = [
        Detection(id=0, start=0, end=49, stable=True),  # shortest
        Detection(id=1, start=100, end=199, stable=True),
        Detection(id=2, start=300, end=499, stable=True),  # longest
    ]
    # 0~1 strongest pair first (0 goes, 1 survives), then 1~2 (1 goes): 0 ends up pointing at 2.
    contains = np.array([[np.nan, 0.95, 0.1], [0.9, np.nan, 0.8], [0.1, 0.7, np.nan]])
    assert suppress_duplicates(contains, d, threshold=0.6) == {0: 2, 1: 2}


def test_no_detections():
    assert suppress_duplicates(np.zeros((0, 0)), [], threshold=0.6) == {}
    assert containment_matrix(np.zeros((0, 4)), np.zeros((0, 0, 4)), min_frames=1).shape == (0, 0)
