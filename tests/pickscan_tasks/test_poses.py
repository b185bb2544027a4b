"""Pose refinement: ICP recovers a known error on a hand-made scene; corrections interpolate."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pickscan_tasks.config import PoseParams
from pickscan_tasks.poses import estimate_normals, icp_point_to_plane, interpolate_corrections


def _corner(rng):
    """Three orthogonal planes (floor and two walls), 1 cm spacing: a scene that constrains all 6 DoF."""
    a, b = np.meshgrid(np.arange(0, 1, 0.01), np.arange(0, 1, 0.01))
    a, b, z = a.ravel(), b.ravel(), np.zeros(a.size)
    pts = np.concatenate([np.stack([a, b, z], 1), np.stack([a, z, b], 1), np.stack([z, a, b], 1)])
    return (pts + rng.normal(0, 0.001, pts.shape)).astype(np.float32)


def test_icp_recovers_a_small_pose_error():
    rng = np.random.default_rng(0)
    cloud = _corner(rng)
    true = np.eye(4)
    true[:3, :3] = Rotation.from_euler("xyz", [-35, 40, 10], degrees=True).as_matrix()
    true[:3, 3] = [1.2, 1.0, 1.3]
    source_world = cloud[rng.choice(len(cloud), 1500, replace=False)]
    source = (source_world - true[:3, 3]) @ true[:3, :3]  # the same points in the camera frame
    start = true.copy()
    start[:3, :3] = Rotation.from_euler("z", 1.5, degrees=True).as_matrix() @ true[:3, :3]
    start[:3, 3] += [0.01, -0.008, 0.006]
    refined, inliers = icp_point_to_plane(source, cKDTree(cloud), cloud, estimate_normals(cloud), start, PoseParams(iterations=15))
    assert inliers > 0.95
    assert np.linalg.norm(refined[:3, 3] - true[:3, 3]) < 0.002
    angle = np.degrees(np.linalg.norm(Rotation.from_matrix(refined[:3, :3] @ true[:3, :3].T).as_rotvec()))
    assert angle < 0.1


def test_normals_of_a_plane():
    rng = np.random.default_rng(1)
    a, b = np.meshgrid(np.arange(0, 0.5, 0.01), np.arange(0, 0.5, 0.01))
    plane = np.stack([a.ravel(), b.ravel(), np.zeros(a.size)], 1).astype(np.float32)
    n = estimate_normals(plane)
    assert np.abs(np.abs(n[:, 2]) - 1).max() < 1e-4


def test_corrections_interpolate_between_keyframes_and_hold_at_the_ends():
    c0, c1 = np.eye(4), np.eye(4)
    c1[:3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    c1[:3, 3] = [0.1, 0, 0]
    out = interpolate_corrections(np.array([2.0, 6.0]), np.stack([c0, c1]), 9)
    np.testing.assert_allclose(out[0], c0, atol=1e-12)  # held before the first keyframe
    np.testing.assert_allclose(out[8], c1, atol=1e-12)  # and after the last
    np.testing.assert_allclose(out[4, :3, 3], [0.05, 0, 0])
    assert np.degrees(Rotation.from_matrix(out[4, :3, :3]).magnitude()) == pytest.approx(5.0, abs=1e-9)

