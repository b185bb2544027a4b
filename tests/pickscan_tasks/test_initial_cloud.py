"""Initial cloud fusion and its distance grid, against hand-made geometry and a KD-tree."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pickscan_tasks.initial_cloud import DistanceGrid, VoxelAccumulator, dominant_plane, world_points


def test_world_points_pins_pixel_to_point():
    K = np.array([[100.0, 0, 1.0], [0, 100.0, 1.0], [0, 0, 1]])
    depth = np.array([[2.0, 2.0, 2.0], [2.0, 4.0, np.nan], [2.0, 2.0, 2.0]], np.float32)
    pose = np.eye(4)
    pose[:3, 3] = [10.0, 0.0, 0.0]
    pts = world_points(depth, K, pose, depth_trunc=3.0)
    np.testing.assert_allclose(pts[0, 0], [10.0 - 0.02, -0.02, 2.0], rtol=1e-6)  # (u,v)=(0,0): one pixel left/up
    assert np.isnan(pts[1, 1]).all()  # 4 m is beyond the 3 m truncation
    assert np.isnan(pts[1, 2]).all()  # no depth


def test_voxels_are_cells_aligned_at_the_origin():
    acc = VoxelAccumulator(voxel=0.01)
    acc.add_frame(np.array([[0.001, 0.001, 0.001], [0.009, 0.009, 0.009], [0.011, 0, 0], [-0.001, 0, 0]]))
    np.testing.assert_allclose(acc.cloud(min_views=1), [[-0.001, 0, 0], [0.005, 0.005, 0.005], [0.011, 0, 0]], rtol=1e-6)  # key order


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """The accumulator's key convention, written out: floor(p / voxel) + 2^20 per axis, 21 bits each, x highest."""
    ijk = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def test_accumulator_counts_views_per_frame_and_averages_points():
    acc = VoxelAccumulator(voxel=0.1)
    acc.add_frame(np.array([[0.01, 0.01, 0.01], [0.03, 0.01, 0.01], [0.5, 0.5, 0.5]]))  # two points, one voxel
    acc.add_frame(np.array([[0.05, 0.05, 0.05], [np.nan, 0, 0]]))
    acc.add_frame(np.array([[0.07, 0.01, 0.01]]))
    cloud2 = acc.cloud(min_views=2)
    np.testing.assert_allclose(cloud2, [[(0.01 + 0.03 + 0.05 + 0.07) / 4, 0.02, 0.02]], rtol=1e-6)
    assert len(acc.cloud(min_views=1)) == 2 and len(acc.cloud(min_views=4)) == 0


def _sorted_fusion(frames: list[np.ndarray], voxel: float, min_views: int) -> np.ndarray:
    """The reference fusion: each frame's voxels by sorting (np.unique) and summing (np.bincount) in point
    order, the frames' sums added in frame order, centroids in key order."""
    keys, sums = [], []
    for pts in frames:
        pts = pts[np.isfinite(pts).all(axis=1)]
        uk, inv = np.unique(_voxel_keys(pts, voxel), return_inverse=True)
        frame = np.stack([np.bincount(inv, weights=pts[:, d], minlength=len(uk)) for d in range(3)] + [np.bincount(inv, minlength=len(uk)).astype(float), np.ones(len(uk))], axis=1)
        keys.append(uk)
        sums.append(frame)
    uk, inv = np.unique(np.concatenate(keys), return_inverse=True)
    stats = np.stack([np.bincount(inv, weights=np.concatenate(sums)[:, c], minlength=len(uk)) for c in range(5)], axis=1)
    keep = stats[:, 4] >= min_views
    return (stats[keep, :3] / stats[keep, 3:4]).astype(np.float32)


def test_accumulator_equals_sorted_fusion_to_the_bit_through_table_growth():
    rng = np.random.default_rng(3)
    frames = []
    for _ in range(12):  # 12 frames of a 1 m patch at 1 cm: ~10 000 voxels, the table grows from 65 536 rows twice
        pts = rng.uniform([-0.5, 0.0, -0.5], [0.5, 0.02, 0.5], (20_000, 3)).astype(np.float32)
        pts[rng.random(len(pts)) < 0.1, rng.integers(0, 3)] = np.nan
        frames.append(pts)
    frames.append(rng.uniform(-3, 3, (100_000, 3)).astype(np.float32))  # many new voxels at once
    acc = VoxelAccumulator(voxel=0.01)
    for pts in frames:
        acc.add_frame(pts)
    for min_views in (1, 2, 5):
        got, want = acc.cloud(min_views), _sorted_fusion(frames, 0.01, min_views)
        assert got.shape == want.shape and np.array_equal(got.view(np.uint32), want.view(np.uint32)), min_views
    assert len(acc._table) > 1 << 16


def test_accumulator_refuses_points_beyond_the_key_range():
    acc = VoxelAccumulator(voxel=0.001)
    with pytest.raises(ValueError, match="key range"):
        acc.add_frame(np.array([[0.0, 0.0, 0.0], [2000.0, 0.0, 0.0]], np.float32))  # 2e6 voxels > 2^20


def test_distance_grid_matches_kdtree_on_planes():
    rng = np.random.default_rng(0)
    xs, zs = np.meshgrid(np.arange(0, 1.0, 0.01), np.arange(0, 0.8, 0.01))
    table = np.stack([xs.ravel(), np.full(xs.size, 0.75), zs.ravel()], axis=1)
    floor = np.stack([xs.ravel(), np.zeros(xs.size), zs.ravel()], axis=1)
    cloud = (np.concatenate([table, floor]) + rng.normal(0, 0.002, (2 * xs.size, 3))).astype(np.float32)
    grid = DistanceGrid.build(cloud, voxel=0.01, margin=0.15, max_cells=10_000_000)
    q = np.concatenate([table[::7], table[::11]]) + rng.normal(0, 0.003, (len(table[::7]) + len(table[::11]), 3))
    q[: len(table[::7]), 1] += rng.uniform(0.0, 0.12, len(table[::7]))  # lifted above the table, up to 12 cm
    truth, _ = cKDTree(cloud).query(q)
    got = grid.distance(q.astype(np.float32))
    err = np.abs(got - truth)
    assert err.max() < 0.5 * np.sqrt(3) * grid.cell + 1e-4  # the Lipschitz bound
    band = (truth > 0.015) & (truth < 0.10)
    assert np.abs(got - truth)[band].max() < 0.004  # away from the surface, a few mm at most
    assert np.median(err) < 0.002


def test_distance_grid_nan_and_outside_queries():
    cloud = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], np.float32)
    grid = DistanceGrid.build(cloud, voxel=0.01, margin=0.05, max_cells=1_000_000)
    d = grid.distance(np.array([[np.nan, 0, 0], [0.05, 0.0, 0.0], [2.0, 0.0, 0.0]], np.float32))
    assert np.isnan(d[0])
    assert d[1] == pytest.approx(0.05, abs=1e-3)
    assert d[2] >= 1.9 - 1e-3 and d[2] < 1.9 + 0.06  # an upper bound, within the margin of the truth


def test_distance_grid_coarsens_to_respect_the_cell_budget():
    cloud = np.array([[0.0, 0.0, 0.0], [2.0, 2.0, 2.0]], np.float32)
    grid = DistanceGrid.build(cloud, voxel=0.01, margin=0.0, max_cells=1_000_000)
    assert grid.values.size <= 1_000_000 and grid.cell > 0.01
    assert grid.distance(np.array([[1.0, 1.0, 1.0]], np.float32))[0] == pytest.approx(np.sqrt(3.0), abs=grid.cell)


def test_dominant_plane_finds_the_table_under_objects():
    rng = np.random.default_rng(3)
    table = np.column_stack([rng.uniform(-1, 1, 3000), np.full(3000, 0.7), rng.uniform(0, 2, 3000)])  # y = 0.7
    table[:, 1] += rng.normal(0, 0.002, 3000)
    box = rng.uniform([0.1, 0.71, 0.5], [0.3, 0.9, 0.7], (1500, 3))  # an object on it
    wall = np.column_stack([rng.uniform(-1, 1, 1000), rng.uniform(0.7, 2, 1000), np.full(1000, 2.0)])
    plane = dominant_plane(np.concatenate([table, box, wall]), tolerance=0.01)
    normal, d = plane[:3], plane[3]
    assert np.linalg.norm(normal) == pytest.approx(1.0)
    np.testing.assert_allclose(normal, [0, 1, 0], atol=0.01)  # pointing up
    assert d == pytest.approx(-0.7, abs=0.002)  # y - 0.7 = 0
    assert dominant_plane(np.zeros((2, 3)), 0.01) is None


def test_dominant_plane_ignores_a_bigger_wall():
    rng = np.random.default_rng(4)
    table = np.column_stack([rng.uniform(-1, 1, 1000), np.full(1000, 0.7), rng.uniform(0, 2, 1000)])
    wall = np.column_stack([rng.uniform(-1, 1, 4000), rng.uniform(0.7, 2, 4000), np.full(4000, 2.0)])
    np.testing.assert_allclose(dominant_plane(np.concatenate([table, wall]), 0.01), [0, 1, 0, -0.7], atol=0.01)


def test_dominant_plane_follows_a_table_slightly_off_level():
    rng = np.random.default_rng(5)
    xz = rng.uniform(0, 1, (3000, 2))
    tilted = np.column_stack([xz[:, 0], 0.5 + 0.017 * xz[:, 0], xz[:, 1]])  # 1 degree: 1.7 cm over a metre
    plane = dominant_plane(tilted, 0.01)
    assert np.abs(tilted @ plane[:3] + plane[3]).max() < 1e-6
    assert np.degrees(np.arccos(plane[1])) == pytest.approx(np.degrees(np.arctan(0.017)), abs=0.01)
