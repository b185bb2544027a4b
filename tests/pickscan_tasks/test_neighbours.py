"""NearestWithin: the answers of cKDTree.query(x, distance_upper_bound=r), hand-made and random."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pickscan_tasks import neighbours
from pickscan_tasks.neighbours import NearestWithin


def test_convention_pin_strictly_within_the_radius():
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], np.float32)
    nw = NearestWithin(points, 0.05)
    dist, index = nw.query(np.array([[0.01, 0.0, 0.0], [0.09, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.0, 0.05], [np.nan, 0, 0]]))
    np.testing.assert_allclose(dist[:2], [0.01, 0.01], rtol=1e-6)
    assert index.tolist() == [0, 1, 2, 2, 2]  # 2 = len(points): nothing strictly closer than 0.05, or a NaN query
    assert np.isinf(dist[2:]).all()


def test_queries_outside_the_points_box_find_points_on_its_edge():
    points = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], np.float32)
    dist, index = NearestWithin(points, 0.1).query(np.array([[-0.05, 0.0, 0.0], [1.0, 1.0, 1.08], [2.0, 2.0, 2.0]]))
    assert index.tolist() == [0, 1, 2]
    np.testing.assert_allclose(dist[:2], [0.05, 0.08], rtol=1e-6)


@pytest.mark.parametrize("radius", [0.004, 0.015, 0.05])
def test_the_same_neighbours_as_a_kd_tree(radius):
    rng = np.random.default_rng(3)
    # a noisy plane and a blob: cells with none, one and many points
    plane = np.c_[rng.uniform(0, 0.5, (4000, 2)), rng.normal(0, 0.002, 4000)]
    blob = rng.normal([0.2, 0.2, 0.1], 0.01, (2000, 3))
    points = np.concatenate([plane, blob]).astype(np.float32)
    queries = np.concatenate([points[rng.choice(len(points), 3000)] + rng.normal(0, radius, (3000, 3)), rng.uniform(-0.1, 0.6, (1000, 3))])
    want_d, want_i = cKDTree(points).query(queries, distance_upper_bound=radius)
    got_d, got_i = NearestWithin(points, radius).query(queries)
    assert 0.05 < np.isfinite(want_d).mean() < 0.95
    np.testing.assert_array_equal(got_i, want_i)
    np.testing.assert_array_equal(got_d, want_d)


def test_cells_grow_when_the_box_would_need_too_many(monkeypatch):
    monkeypatch.setattr(neighbours, "MAX_CELLS", 1000)
    rng = np.random.default_rng(4)
    points = rng.uniform(0, 1, (500, 3)).astype(np.float32)
    nw = NearestWithin(points, 0.01)
    assert np.prod(nw.dims) <= 1000 and nw.cell >= 0.01
    queries = rng.uniform(0, 1, (2000, 3))
    np.testing.assert_array_equal(nw.query(queries)[1], cKDTree(points).query(queries, distance_upper_bound=0.01)[1])


def test_an_empty_point_set_finds_nothing():
    dist, index = NearestWithin(np.zeros((0, 3), np.float32), 0.01).query(np.zeros((3, 3)))
    assert index.tolist() == [0, 0, 0] and np.isinf(dist).all()


def test_a_radius_must_be_positive():
    with pytest.raises(ValueError, match="radius"):
        NearestWithin(np.zeros((1, 3)), 0.0)
