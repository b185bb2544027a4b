"""Accuracy measures: trajectory alignment and errors."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pickscan_tasks.metrics import align_trajectory, trajectory_errors


def test_a_trajectory_in_another_world_is_aligned_back():
    rng = np.random.default_rng(0)
    truth = np.tile(np.eye(4), (20, 1, 1))
    truth[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, (20, 3))).as_matrix()
    truth[:, :3, 3] = rng.normal(0, 0.5, (20, 3))
    other_world = np.eye(4)
    other_world[:3, :3] = Rotation.from_euler("yx", [70, -20], degrees=True).as_matrix()
    other_world[:3, 3] = [1.0, -2.0, 0.5]
    estimate = other_world @ truth  # the same cameras, described in another world frame
    dt, dr = trajectory_errors(align_trajectory(estimate, truth), truth)
    assert dt.max() < 1e-9 and dr.max() < 1e-6


def test_a_standing_camera_is_aligned_by_its_rotations():
    """Camera centres all at one point say nothing about the world's rotation; the frames' rotations do."""
    truth = np.tile(np.eye(4), (5, 1, 1))
    truth[:, :3, :3] = Rotation.from_euler("y", np.arange(5)[:, None] * 10.0, degrees=True).as_matrix()
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    dt, dr = trajectory_errors(align_trajectory(turn @ truth, truth), truth)
    assert dt.max() < 1e-12 and dr.max() < 1e-6
