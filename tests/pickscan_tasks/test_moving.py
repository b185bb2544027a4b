"""Moving distance and the in-front-of-the-known-scene test, on hand-made geometry."""

from __future__ import annotations

import numpy as np

from pickscan_tasks.initial_cloud import DistanceGrid
from pickscan_tasks.moving import moving_distance, occluders


def _wall_grid():
    xs, ys = np.meshgrid(np.arange(-1.0, 1.0, 0.01), np.arange(-1.0, 1.0, 0.01))
    wall = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 1.0)], axis=1).astype(np.float32)  # z = 1 m
    return DistanceGrid.build(wall, voxel=0.01, margin=0.15, max_cells=5_000_000)


K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])


def _wall_depth():
    """A 32x24 camera at the origin facing the wall: depth 1 m everywhere, missing in the top-left corner."""
    depth = np.ones((24, 32), np.float32)
    depth[:3, :3] = np.nan
    return depth


def _points(depth):
    uv = np.stack(np.meshgrid(np.arange(32) - 15.5, np.arange(24) - 11.5), axis=-1) / 50.0
    return np.concatenate([uv * depth[..., None], depth[..., None]], axis=-1).astype(np.float32)


def test_wall_pixels_are_static_and_a_box_in_front_is_moving():
    grid = _wall_grid()
    depth = _wall_depth()
    depth[10:14, 10:14] = 0.8  # a box 20 cm in front of the wall
    d = moving_distance(depth[None], np.eye(4)[None], K, grid, depth_trunc=3.0)[0].astype(np.float32)
    wall = np.isfinite(depth) & (depth == 1.0)
    assert np.nanmax(d[wall]) < 0.006  # on the wall (within the grid's half-cell bound)
    np.testing.assert_allclose(d[10:14, 10:14], 0.2, atol=0.002)  # the box: 20 cm from the wall
    assert np.isnan(d[:3, :3]).all()  # no depth: never moving
    far = moving_distance(np.full((1, 24, 32), 3.5, np.float32), np.eye(4)[None], K, grid, depth_trunc=3.0)
    assert np.isnan(far).all()  # beyond the truncation there is no point either


def test_occluders_are_in_front_of_known_surfaces_only():
    grid = _wall_grid()
    depth = _wall_depth()
    depth[10:14, 10:14] = 0.8  # in front of the wall: an occluder
    depth[20, 30] = 4.0  # seen through a gap beyond the wall: far from it, nothing known behind it
    occ = occluders(_points(depth), np.zeros(3), grid, rho=0.02)
    assert occ[10:14, 10:14].all()
    assert not occ[20, 30]
    assert occ.sum() == 16
