"""Hand-computed cases for the shared accuracy measures (pickscan_tasks/metrics.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pickscan_tasks.metrics import masks_iou, match_intervals, match_one_to_one, temporal_iou


def test_temporal_iou_of_inclusive_intervals():
    assert temporal_iou((0, 9), (5, 14)) == pytest.approx(5 / 15)  # frames 5..9 shared, 0..14 in all
    assert temporal_iou((3, 3), (3, 3)) == 1.0 and temporal_iou((0, 4), (5, 9)) == 0.0


def test_hungarian_beats_greedy():
    # greedy takes (0,0)=0.9 and leaves detection 1 with 0.1; the assignment takes 0.8 + 0.85, two matches
    score = np.array([[0.9, 0.8], [0.85, 0.1]])
    assert match_one_to_one(score, 0.5) == [(0, 1), (1, 0)]


def test_sub_threshold_pairs_never_steal_a_detection():
    # on raw scores (0,1)+(1,0) = 1.05 beats (0,0)+(1,1) = 1.0, keeping only the 0.6 match; with the
    # sub-threshold 0.45 and 0.3 counted as zero, 0.7 beats 0.6 and the better match (0,0) is kept
    score = np.array([[0.7, 0.45], [0.6, 0.3]])
    assert match_one_to_one(score, 0.5) == [(0, 0)]


def test_ties_give_one_match_and_leave_the_other_detection_spare():
    pairs = match_one_to_one(np.array([[0.6], [0.6]]), 0.5)
    assert len(pairs) == 1 and pairs[0][1] == 0


def test_nan_and_missing_sides():
    assert match_one_to_one(np.array([[math.nan, 0.7]]), 0.5) == [(0, 1)]
    assert match_one_to_one(np.array([[math.nan]]), 0.5) == []
    assert match_one_to_one(np.zeros((0, 3)), 0.5) == [] and match_one_to_one(np.zeros((2, 0)), 0.5) == []
    assert match_one_to_one(np.array([[0.5]]), 0.5) == [(0, 0)]  # the threshold itself matches
    with pytest.raises(ValueError):
        match_one_to_one(np.zeros(3), 0.5)


def test_match_intervals_misses_and_spurious():
    per_truth, spurious = match_intervals([(0, 9), (100, 109), (50, 52)], [(0, 9), (200, 210)])
    assert per_truth == [1.0, 0.0] and spurious == 2
    assert match_intervals([], [(0, 9)]) == ([0.0], 0)
    assert match_intervals([(0, 9)], []) == ([], 1)


def test_masks_iou_is_nan_where_both_are_empty():
    a = np.zeros((2, 2, 2), bool)
    b = np.zeros((2, 2, 2), bool)
    a[0, 0, 0] = b[0, 0, 0] = b[0, 0, 1] = True
    iou = masks_iou(a, b)
    assert iou[0] == 0.5 and math.isnan(iou[1])
