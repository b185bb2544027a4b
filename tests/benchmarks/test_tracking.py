"""The tracking benchmark's in-hand pose figures (``benchmarks/tracking.py``), on hand-made poses."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from tests.benchmark_scripts import load_benchmark
from tests.poses import turn_z


def test_in_hand_poses_are_measured_from_the_best_frame_over_the_interaction_frames():
    bench = load_benchmark("tracking")
    T = 10
    # the true mesh frame turns 10 deg and moves 1 cm a frame; the object is handled in frames 2..7
    truth = np.stack([turn_z(10.0 * t, (0.01 * t, 0.0, 0.5)) for t in range(T)])
    gt = SimpleNamespace(interactions=np.array([[0, 2, 7], [1, 0, 9]]), object_poses=truth[None])
    # the track's object frame: world axes at its best frame 4, origin 3 cm off the mesh origin
    alignment = np.linalg.inv(truth[4]) @ turn_z(0.0, (0.03, 0.0, 0.5))
    poses = truth @ alignment
    poses[3] = np.nan  # lost
    poses[6, :3, 3] += [0.0, 0.02, 0.0]  # 2 cm off
    poses[7, :3, :3] = poses[7, :3, :3] @ turn_z(8.0, (0, 0, 0))[:3, :3]  # 8 deg off
    poses[0] = turn_z(90.0, (1.0, 1.0, 1.0))  # outside the interaction: not counted
    got = bench.evaluate_poses(poses, gt, 0, best_frame=4)
    assert got["pose_known"] == pytest.approx(5 / 6)
    assert got["pose_cm"] == pytest.approx(0.0, abs=1e-9)  # 0, 0, 0, 2 cm, 0 (the rotated frame keeps its centroid)
    assert got["pose_deg"] == pytest.approx(0.0, abs=1e-6)  # 0, 0, 0, 0, 8 deg
    assert got["pose_ok"] == pytest.approx(3 / 6)  # frames 2, 4, 5
    assert bench.evaluate_poses(poses, gt, 0, best_frame=6)["pose_cm"] == pytest.approx(2.0)  # aligned on the wrong frame


def test_a_track_without_any_pose_has_none_known_and_no_error():
    bench = load_benchmark("tracking")
    gt = SimpleNamespace(interactions=np.array([[0, 1, 3]]), object_poses=np.tile(np.eye(4), (1, 5, 1, 1)))
    got = bench.evaluate_poses(np.full((5, 4, 4), np.nan), gt, 0, best_frame=2)
    assert got["pose_known"] == 0.0 and got["pose_ok"] == 0.0
    assert np.isnan(got["pose_cm"]) and np.isnan(got["pose_deg"])


def test_the_stage_throughput_counts_every_tracked_object_over_the_stage_wall_time():
    bench = load_benchmark("tracking")
    # paper-1 s0 at b59d897: three objects of 5317 frames in a stage of 145.465 s
    assert bench.stage_throughput({"objects": 3, "frames": 5317, "tracking_s": 145.465}) == pytest.approx(3 * 5317 / 145.465)
    assert bench.stage_throughput({"objects": 1, "frames": 100, "tracking_s": 2.0}) == 50.0
