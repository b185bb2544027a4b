"""RGB-D odometry: a known motion of a hand-made scene is recovered; the gyroscope's and the accelerometer's axes;
a tiny synthetic capture with its poses dropped is tracked against its ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pickscan_tasks.config import OdometryParams
from pickscan_tasks.metrics import align_trajectory, trajectory_errors
from pickscan_tasks.odometry import RGBDAligner, estimate_poses, gravity_alignment, gyro_orientations, rgbd_image, sampled_frames, sequential_reader

H, W = 96, 128
K = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])
#: The inside of a room-sized box around the camera: its walls constrain every degree of freedom.
BOX_LO, BOX_HI = np.array([-0.6, -0.5, -0.5]), np.array([0.7, 0.4, 1.3])


def _render(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(RGB, z-depth) of the textured box interior seen from camera-to-world ``pose`` (OpenCV axes)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)  # z = 1
    d = rays @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (BOX_HI - o) / d, (BOX_LO - o) / d)  # exit distance through each pair of walls
    t = t.min(axis=-1)  # the ray leaves the box at the nearest wall; z-depth = t because rays have z = 1
    p = o + d * t[..., None]
    texture = 0.5 + 0.25 * np.sin(23 * p[..., 0]) * np.cos(19 * p[..., 1]) + 0.2 * np.sin(29 * p[..., 2] + 7 * p[..., 0])
    depth = t
    rgb = np.repeat(np.clip(255 * texture, 0, 255)[..., None], 3, axis=-1).astype(np.uint8)
    return rgb, depth.astype(np.float32)


def _pose(rotvec_deg, t) -> np.ndarray:
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    P[:3, 3] = t
    return P


# Open3D's hybrid cost compares intensities at the nearest pixel (no interpolation): half a pixel at the back
# wall (1.3 m, f = 100 px) is 6.5 mm, which bounds its accuracy at this resolution; point-to-plane is not limited so.
@pytest.mark.parametrize(("method", "tolerance_m", "tolerance_deg"), [("point_to_plane", 0.002, 0.1), ("hybrid", 0.007, 0.3)])
def test_a_known_motion_is_recovered_source_to_target(method, tolerance_m, tolerance_deg):
    moved = _pose([1.0, -2.0, 0.5], [0.02, -0.01, 0.015])
    target = rgbd_image(*_render(np.eye(4)))
    source = rgbd_image(*_render(moved))
    T, fitness = RGBDAligner(K, OdometryParams(method=method)).align(source, target, np.eye(4))
    # T maps source-camera points into the target camera: inv(pose_target) @ pose_source = moved
    assert fitness > 0.8
    assert np.linalg.norm(T[:3, 3] - moved[:3, 3]) < tolerance_m
    assert np.degrees(Rotation.from_matrix(T[:3, :3].T @ moved[:3, :3]).magnitude()) < tolerance_deg


def test_estimate_poses_chains_steps_into_first_camera_world():
    truth = np.stack([_pose([0.0, -1.0 * k, 0.0], [0.012 * k, 0.0, 0.004 * k]) for k in range(9)])
    frames = [_render(p) for p in truth]
    poses, summary = estimate_poses(lambda i: frames[i], np.arange(9) / 30.0, 30.0, K, None, OdometryParams(rate_hz=15))
    assert summary["world"] == "first-camera" and summary["sampled_frames"] == 5  # frames 0, 2, 4, 6, 8
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    dt, dr = trajectory_errors(poses, truth)
    assert dt.max() < 0.003 and dr.max() < 0.15  # frames in between are interpolated


def test_gyroscope_rotation_is_in_camera_axes_like_the_generator():
    from pickscan_tasks.synth.sensor import imu_samples

    def pose_fn(t):  # turning about the world's vertical and tilting, camera at the origin
        R = Rotation.from_euler("yx", np.stack([40 * np.sin(t), 15 * t], axis=1), degrees=True).as_matrix()
        out = np.tile(np.eye(4), (len(t), 1, 1))
        out[:, :3, :3] = R @ np.diag([1.0, -1.0, -1.0])  # a camera looking along -z with y down
        return out

    imu = imu_samples(pose_fn, 3.0, np.random.default_rng(0))
    times = np.array([0.5, 2.5])
    G = gyro_orientations(imu, times)
    true = pose_fn(times)[:, :3, :3]
    # G_a^T G_b is the camera-frame rotation a -> b: R_world(b) = R_world(a) @ G_a^T G_b
    err = Rotation.from_matrix((true[0] @ G[0].T @ G[1]).T @ true[1]).magnitude()
    assert np.degrees(err) < 0.5  # gyroscope bias (about 0.1 deg/s) over 2 s, plus noise


def test_gyroscope_integration_of_a_constant_rate():
    t = np.arange(0, 1.01, 0.01)
    imu = np.zeros((len(t), 7))
    imu[:, 0] = t
    imu[:, 5] = np.radians(30.0)  # 30 deg/s about the camera's y axis (down)
    G = gyro_orientations(imu, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(Rotation.from_matrix(G[0].T @ G[2]).as_rotvec(), [0, np.radians(30), 0], atol=1e-9)
    np.testing.assert_allclose(Rotation.from_matrix(G[1].T @ G[2]).as_rotvec(), [0, np.radians(15), 0], atol=1e-9)


def test_gravity_alignment_of_a_level_camera():
    """A level camera looking ahead: its -y axis is up, so the accelerometer reads (0, -9.81, 0). The world is
    y up with the viewing direction along -z: the rotation is diag(1, -1, -1) (OpenCV to OpenGL axes)."""
    imu = np.zeros((50, 7))
    imu[:, 0] = np.arange(50) / 100
    imu[:, 2] = -9.80665
    np.testing.assert_allclose(gravity_alignment(imu, 0.0, 0.5), np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    camera_to_world = np.diag([1.0, -1.0, -1.0]) @ Rotation.from_euler("x", 30, degrees=True).as_matrix()  # pitched
    imu[:, 1:4] = camera_to_world.T @ np.array([0.0, 9.80665, 0.0])  # at rest: +g along up, in camera axes
    np.testing.assert_allclose(gravity_alignment(imu, 0.0, 0.5), camera_to_world, atol=1e-9)
    assert gravity_alignment(imu, 5.0, 0.5) is None


def test_sampled_frames_include_the_last():
    assert sampled_frames(10, 60.0, 15.0).tolist() == [0, 4, 8, 9]
    assert sampled_frames(3, 10.0, 15.0).tolist() == [0, 1, 2]


def test_implausible_steps_take_the_prior():
    """Frames with no depth fail (fitness 0): the constant-velocity prior (here: standing still) is kept."""
    blank = (np.zeros((H, W, 3), np.uint8), np.full((H, W), np.nan, np.float32))
    frames = [_render(np.eye(4)), blank, blank]
    poses, summary = estimate_poses(lambda i: frames[i], np.arange(3) / 10.0, 10.0, K, None, OdometryParams())
    assert summary["steps_on_prior"] == 2
    np.testing.assert_allclose(poses, np.tile(np.eye(4), (3, 1, 1)), atol=1e-12)


#: Measured on the tiny capture (seed 9): median 3.8 cm and 1.5 deg after alignment, tilt at most 4.1 deg. It is
#: the hard case: 10 fps (a step is 6 frames at 60 fps) on 96x128 depth, so each step errs by 3-5 mm and
#: 0.1-0.4 deg; the full-size 60 fps captures do better (benchmarks/odometry.py). The bounds leave 50% margin.
TINY_MEDIAN_M, TINY_MEDIAN_DEG, TINY_TILT_DEG = 0.06, 2.3, 6.0


def test_tiny_capture_without_poses_is_tracked(tiny_scan, tmp_path):
    """The tiny capture (10 fps, 96x128 depth, 16 s) ingested, its poses ignored, tracked with its IMU."""
    from storage.ground_truth import GroundTruth
    from storage.ingest import ingest_to_store
    from storage.readers import open_capture

    store = ingest_to_store(open_capture(tiny_scan.out / "scan.r3d"), tmp_path / "s.zarr", chunk_frames=16, input_fingerprint="t", params={})
    truth = GroundTruth.open(tiny_scan.out / "gt.zarr").camera_poses[...]
    imu = np.asarray(store.input["imu"][...])
    poses, summary = estimate_poses(sequential_reader(store), store.timestamps, store.fps, store.K, imu, OdometryParams())
    assert summary["gyroscope"] and summary["world"] == "gravity-aligned"
    dt, dr = trajectory_errors(align_trajectory(poses, truth), truth)
    assert np.median(dt) < TINY_MEDIAN_M and np.median(dr) < TINY_MEDIAN_DEG
    # gravity-aligned: the estimate's up axis is the truth's (y up) without any alignment
    up = np.einsum("nij,nj->ni", poses[:, :3, :3].transpose(0, 2, 1), np.broadcast_to([0, 1.0, 0], (len(poses), 3)))
    true_up = np.einsum("nij,nj->ni", truth[:, :3, :3].transpose(0, 2, 1), np.broadcast_to([0, 1.0, 0], (len(poses), 3)))
    assert np.degrees(np.arccos(np.clip((up * true_up).sum(axis=1), -1, 1))).max() < TINY_TILT_DEG


def test_a_run_of_failures_slows_the_camera_down():
    """Two good frames give a velocity; then the depth is gone: the prior's steps halve each time instead of
    carrying the camera away at constant speed."""
    truth = [_pose([0, 0, 0], [0.0, 0.0, 0.0]), _pose([0, 0, 0], [0.01, 0.0, 0.0])]
    blank = (np.zeros((H, W, 3), np.uint8), np.full((H, W), np.nan, np.float32))
    frames = [_render(p) for p in truth] + [blank] * 4
    poses, summary = estimate_poses(lambda i: frames[i], np.arange(6) / 10.0, 10.0, K, None, OdometryParams())
    assert summary["steps_on_prior"] == 4
    steps = np.diff(poses[:, 0, 3])
    np.testing.assert_allclose(steps, [0.01, 0.01, 0.005, 0.0025, 0.00125], atol=5e-4)
