"""Pose refinement: ICP recovers a known error on a hand-made scene; corrections interpolate."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pickscan_tasks.config import PoseParams
from pickscan_tasks.poses import PointToPlaneTarget, estimate_normals, icp_point_to_plane, interpolate_corrections, refine_poses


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
    params = PoseParams(iterations=15)
    refined, inliers = icp_point_to_plane(source, PointToPlaneTarget(cloud, estimate_normals(cloud), params.max_correspondence_m), start, params)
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



def _corner_depth(eye: np.ndarray, K: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth image and camera-to-world pose of a camera at ``eye`` looking at the corner of three unit squares
    (x = 0, y = 0 and z = 0 planes), OpenCV axes with world z up."""
    fwd = np.array([0.3, 0.3, 0.3]) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, np.cross(fwd, right), fwd], axis=1)
    pose[:3, 3] = eye
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], axis=-1) @ pose[:3, :3].T
    depth = np.full((h, w), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in range(3):
            t = -eye[axis] / rays[..., axis]  # z-depth, since the camera-frame rays have z = 1
            hit = eye + t[..., None] * rays
            others = [a for a in range(3) if a != axis]
            inside = (t > 0) & np.all((hit[..., others] >= 0) & (hit[..., others] <= 1), axis=-1)
            depth = np.where(inside, np.minimum(depth, t), depth)
    return np.where(np.isfinite(depth), depth, np.nan).astype(np.float32), pose


def test_refinement_removes_a_constant_device_error_whatever_the_chunking():
    rng = np.random.default_rng(2)
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    frames = [_corner_depth(np.array([1.2 + 0.02 * i, 1.0, 1.3 - 0.01 * i]), K, 48, 64) for i in range(12)]
    depth = np.stack([d for d, _ in frames])
    truth = np.stack([p for _, p in frames])
    error = np.eye(4)
    error[:3, :3] = Rotation.from_euler("y", 1.0, degrees=True).as_matrix()
    error[:3, 3] = [0.01, -0.005, 0.0]
    device = error @ truth
    params = PoseParams(keyframe_interval_s=0.25, iterations=15, smoothing_keyframes=3)
    refined, summary = refine_poses(depth, device, K, _corner(rng), fps=4.0, params=params, depth_trunc=5.0, chunk=32)
    assert summary["keyframes"] == 12
    assert np.linalg.norm(refined[:, :3, 3] - truth[:, :3, 3], axis=1).max() < 0.002
    angles = np.degrees(Rotation.from_matrix(np.einsum("nji,njk->nik", truth[:, :3, :3], refined[:, :3, :3])).magnitude())
    assert angles.max() < 0.1
    # keyframes sample their pixels with generators of their own: blocks of 5 frames on the thread pool give
    # the same poses as one block of 32
    again, _ = refine_poses(depth, device, K, _corner(np.random.default_rng(2)), fps=4.0, params=params, depth_trunc=5.0, chunk=5)
    np.testing.assert_array_equal(again, refined)


def test_point_to_plane_normal_equations_match_the_array_formula():
    """The compiled one-pass system equals the textbook one: KD-tree matches, Huber weights, J = [p x n, n]."""
    from scipy.spatial import cKDTree

    from pickscan_tasks.poses import HUBER_M

    rng = np.random.default_rng(5)
    cloud = _corner(rng)
    normals = estimate_normals(cloud)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [0.3, -0.2, 0.4], degrees=True).as_matrix()
    pose[:3, 3] = [0.004, -0.003, 0.002]
    source = cloud[rng.choice(len(cloud), 800, replace=False)].astype(np.float64) + rng.normal(0, 0.004, (800, 3))
    A, b, matches = PointToPlaneTarget(cloud, normals, 0.015).normal_equations(source, pose, HUBER_M)

    p = source @ pose[:3, :3].T + pose[:3, 3]
    dist, idx = cKDTree(cloud).query(p, distance_upper_bound=0.015)
    ok = np.isfinite(dist)
    p, q, n = p[ok], cloud[idx[ok]].astype(np.float64), normals[idx[ok]].astype(np.float64)
    r = ((p - q) * n).sum(axis=1)
    w = np.where(np.abs(r) <= HUBER_M, 1.0, HUBER_M / np.abs(r))
    J = np.concatenate([np.cross(p, n), n], axis=1)
    assert matches == ok.sum() and 500 < matches < 800  # some points beyond 1.5 cm have no match
    assert (w < 1).any()  # the Huber weight is exercised
    np.testing.assert_allclose(A, (J * w[:, None]).T @ J, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(b, -(J * w[:, None]).T @ r, rtol=1e-10, atol=1e-14)
