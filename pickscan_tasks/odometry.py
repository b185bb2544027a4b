"""Step 1 (``camera``): the camera-to-world pose of every frame, the capture's own or estimated by RGB-D odometry.

Odometry (captures without poses): every ``round(fps / rate_hz)``-th frame is aligned to the current keyframe
with Open3D's tensor multi-scale RGB-D odometry (point-to-plane or hybrid, on the working-resolution depth and
the RGB already resized to it). Each step starts from a prior: the previous step's motion (constant velocity),
with its rotation replaced by the gyroscope's integrated rotation where IMU samples exist. A step that fails
(too little overlap) or is implausible (too far from the prior) takes the prior. A frame becomes the new
keyframe when its overlap with the keyframe drops or it has moved far from it, so drift grows per keyframe,
not per frame. Poses of the frames in between are interpolated (slerp and linear).

Conventions: poses are (4,4) camera-to-world with OpenCV camera axes (x right, y down, z forward), metres.
World frame of the estimate: with accelerometer samples at the start of the capture, the first camera's centre
as origin, y up (gravity along -y, like ARKit's world) and the first camera's viewing direction projected on
the horizontal plane along -z (x = y x z); without them, the first camera's own frame. The IMU's axes are the
camera's (OpenCV) axes (``storage/imu.py``, ``pickscan_tasks/synth/sensor.py``): the gyroscope measures the
body rate ``w`` with ``R(t + dt) = R(t) exp([w] dt)``, and at rest the accelerometer reads +9.81 m/s^2 along up.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from prefect import task
from scipy.spatial.transform import Rotation, Slerp

from pickscan_tasks.common import CAMERA_GROUP, STEP_CACHE_POLICY, StoreRef, writing_step
from pickscan_tasks.config import OdometryParams
from pickscan_tasks.poses import interpolate_corrections
from storage.store import ScanStore

if TYPE_CHECKING:
    import open3d as o3d

#: Factor on the constant-velocity prior after each step that took the prior (half-life of one step).
PRIOR_VELOCITY_DECAY = 0.5


@functools.cache
def _open3d():
    """Open3D, imported on first use: only captures without poses run odometry, and importing Open3D (with
    the plotting libraries its ``visualization`` package loads) took 0.85 s of every command's start-up."""
    import open3d

    return open3d


def sampled_frames(num_frames: int, fps: float, rate_hz: float) -> np.ndarray:
    """Indices of the frames odometry runs on: every ``round(fps / rate_hz)``-th (at least every) frame, and the last."""
    stride = max(1, int(round(fps / rate_hz)))
    return np.unique(np.r_[np.arange(0, num_frames, stride), num_frames - 1]) if num_frames else np.zeros(0, int)


def gyro_orientations(imu: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Integrated gyroscope orientation at each of ``times``, (T,3,3), relative to the first IMU sample.

    Args:
        imu: (N,7) ``t, ax, ay, az, gx, gy, gz`` (s, m/s^2, rad/s), camera axes, increasing t.
        times: (T,) seconds on the IMU's clock; clipped to the samples' span.

    Returns:
        ``G`` with ``G[i]^T G[j]`` the camera rotation from frame i to frame j (camera-to-camera, in frame i's
        axes), i.e. ``R_world(j) = R_world(i) @ G[i]^T G[j]``. The rate of sample k holds until sample k+1.
    """
    t, rate = imu[:, 0], imu[:, 4:7]
    steps = Rotation.from_rotvec(rate[:-1] * np.diff(t)[:, None])
    cumulative = [Rotation.identity()]
    for s in steps:  # N is 100 per second: a Python loop over compositions is cheap next to odometry
        cumulative.append(cumulative[-1] * s)
    orientations = Rotation.concatenate(cumulative)
    if len(t) == 1:
        return np.tile(np.eye(3), (len(times), 1, 1))
    return Slerp(t, orientations)(np.clip(times, t[0], t[-1])).as_matrix()


def gravity_alignment(imu: np.ndarray, start: float, window_s: float) -> np.ndarray | None:
    """Rotation (3,3) from the camera frame at ``start`` to the gravity-aligned world (y up, forward along -z).

    The up direction is the mean accelerometer reading over ``[start, start + window_s]`` (the specific force
    reads +g along up when the camera moves smoothly). None without samples in the window.
    """
    t = imu[:, 0]
    near = (t >= start) & (t <= start + window_s)
    if not near.any():
        return None
    up = imu[near, 1:4].mean(axis=0)
    if np.linalg.norm(up) < 1e-6:
        return None
    y = up / np.linalg.norm(up)
    forward = np.array([0.0, 0.0, 1.0])
    if abs(forward @ y) > 0.95:  # looking straight up or down: the image's up direction defines the heading
        forward = np.array([0.0, -1.0, 0.0])
    z = -(forward - (forward @ y) * y)
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    return np.stack([x, y, z])  # rows: the world axes in camera coordinates, so R @ v_camera = v_world


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (degrees) of a (3,3) rotation."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def rgbd_image(rgb: np.ndarray, depth: np.ndarray) -> o3d.t.geometry.RGBDImage:
    """(h,w,3) uint8 RGB and (h,w) float32 metres (NaN = none) -> Open3D tensor RGBD image (colour in [0,1], 0 = no depth)."""
    colour = np.ascontiguousarray(rgb, dtype="=f4") / np.float32(255)
    metres = np.nan_to_num(np.asarray(depth, dtype="=f4"), nan=0.0, posinf=0.0, neginf=0.0)
    o3d = _open3d()
    return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3d.core.Tensor(colour)), o3d.t.geometry.Image(o3d.core.Tensor(metres)))


class RGBDAligner:
    """Open3D multi-scale RGB-D odometry with fixed intrinsics and parameters.

    ``align(source, target, init)`` returns ``(T, fitness)``: T (4,4) maps source-camera points to the target
    camera (``T = inv(pose_target) @ pose_source``), fitness the fraction of target pixels with a correspondence
    (0 when the alignment failed, with ``T = init``).
    """

    def __init__(self, K: np.ndarray, params: OdometryParams) -> None:
        o3d = _open3d()
        odometry = o3d.t.pipelines.odometry
        self.K = o3d.core.Tensor(np.asarray(K, dtype="=f8"))
        self.criteria = [odometry.OdometryConvergenceCriteria(n) for n in params.iterations]
        self.loss = odometry.OdometryLossParams(params.max_correspondence_m, params.huber_m)
        self.method = {"hybrid": odometry.Method.Hybrid, "point_to_plane": odometry.Method.PointToPlane}[params.method]
        self.depth_max = params.depth_max_m

    def align(self, source: o3d.t.geometry.RGBDImage, target: o3d.t.geometry.RGBDImage, init: np.ndarray) -> tuple[np.ndarray, float]:
        o3d = _open3d()
        try:
            result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                source, target, self.K, o3d.core.Tensor(np.asarray(init, dtype="=f8")), 1.0, self.depth_max, self.criteria, self.method, self.loss
            )
        except RuntimeError:  # Open3D raises on a singular system (no depth, a featureless view): a failed step
            return init, 0.0
        T = result.transformation.numpy()
        if not np.isfinite(T).all():
            return init, 0.0
        return T, float(result.fitness)


def interpolate_poses(frames: np.ndarray, poses: np.ndarray, num_frames: int) -> np.ndarray:
    """Poses at increasing ``frames`` (M,) -> (T,4,4) for every frame: slerp of rotations, linear translations."""
    return interpolate_corrections(np.asarray(frames, float), poses, num_frames)


def estimate_poses(
    read_frame: Callable[[int], tuple[np.ndarray, np.ndarray]],
    timestamps: np.ndarray,
    fps: float,
    K: np.ndarray,
    imu: np.ndarray | None,
    params: OdometryParams,
) -> tuple[np.ndarray, dict]:
    """Camera-to-world poses (T,4,4) of every frame by keyframe RGB-D odometry, and a summary of the run.

    Args:
        read_frame: ``read_frame(i)`` -> ((h,w,3) uint8 RGB, (h,w) float32 depth in metres, NaN = none).
        timestamps: (T,) seconds, on the IMU's clock.
        fps: frames per second.
        K: (3,3) intrinsics of the depth image.
        imu: (N,7) IMU samples (see :func:`gyro_orientations`), or None.

    Returns:
        (poses in the world frame of the module docstring, summary: sampled frames, keyframes, steps that
        took the prior, whether the gyroscope and gravity were used).
    """
    T = len(timestamps)
    frames = sampled_frames(T, fps, params.rate_hz)
    has_imu = imu is not None and len(imu) >= 2
    gyro = gyro_orientations(imu, timestamps[frames]) if has_imu else None
    aligner = RGBDAligner(K, params)
    estimated = np.tile(np.eye(4), (len(frames), 1, 1))
    keyframe = (0, rgbd_image(*read_frame(int(frames[0]))))
    previous = keyframe
    # The last step's motion per second (m/s and rotation vector in rad/s), in the previous camera's axes.
    linear, angular = np.zeros(3), np.zeros(3)
    keyframes, fallbacks = 1, 0
    for k in range(1, len(frames)):
        dt = float(timestamps[frames[k]] - timestamps[frames[k - 1]])
        step = np.eye(4)
        step[:3, :3] = gyro[k - 1].T @ gyro[k] if gyro is not None else Rotation.from_rotvec(angular * dt).as_matrix()
        step[:3, 3] = linear * dt
        prior = estimated[k - 1] @ step
        image = rgbd_image(*read_frame(int(frames[k])))
        pose, fitness = _aligned(aligner, image, keyframe, estimated, prior, params)
        if pose is None and previous[0] != keyframe[0]:  # the keyframe may be out of view: try the last frame
            pose, fitness = _aligned(aligner, image, previous, estimated, prior, params)
        on_prior = pose is None
        if on_prior:
            pose, fitness = prior, 0.0
            fallbacks += 1
        estimated[k] = pose
        relative = np.linalg.inv(estimated[keyframe[0]]) @ pose
        if fitness < params.keyframe_fitness or np.linalg.norm(relative[:3, 3]) > params.keyframe_max_m or rotation_angle_deg(relative[:3, :3]) > params.keyframe_max_deg:
            keyframe = (k, image)
            keyframes += 1
        previous = (k, image)
        motion = np.linalg.inv(estimated[k - 1]) @ pose
        # A step on the prior measured nothing: its velocity decays, so that a run of failures (no depth, a
        # covered lens) slows the camera down instead of extrapolating it away.
        gain = PRIOR_VELOCITY_DECAY / max(dt, 1e-6) if on_prior else 1.0 / max(dt, 1e-6)
        linear, angular = motion[:3, 3] * gain, Rotation.from_matrix(motion[:3, :3]).as_rotvec() * gain
    world = gravity_alignment(imu, float(timestamps[0]), params.gravity_window_s) if has_imu else None
    if world is not None:
        to_world = np.eye(4)
        to_world[:3, :3] = world
        estimated = to_world @ estimated
    summary = {
        "sampled_frames": int(len(frames)),
        "keyframes": keyframes,
        "steps_on_prior": fallbacks,
        "gyroscope": gyro is not None,
        "world": "gravity-aligned" if world is not None else "first-camera",
    }
    return interpolate_poses(frames, estimated, T), summary


def _aligned(aligner: RGBDAligner, image, reference: tuple[int, object], estimated: np.ndarray, prior: np.ndarray, params: OdometryParams) -> tuple[np.ndarray | None, float]:
    """The pose of ``image`` aligned to ``reference`` = (sampled index, image), or (None, fitness) when the step
    failed or is implausible against ``prior``."""
    ref_pose = estimated[reference[0]]
    T, fitness = aligner.align(image, reference[1], np.linalg.inv(ref_pose) @ prior)
    pose = ref_pose @ T
    deviation = np.linalg.inv(prior) @ pose
    if fitness < params.min_fitness or np.linalg.norm(deviation[:3, 3]) > params.max_deviation_m or rotation_angle_deg(deviation[:3, :3]) > params.max_deviation_deg:
        return None, fitness
    return pose, fitness


def sequential_reader(store: ScanStore) -> Callable[[int], tuple[np.ndarray, np.ndarray]]:
    """``read(i)`` -> (RGB, depth) of frame i, decompressing each chunk of frames once for increasing i."""
    rgb, depth = store.input["rgb"], store.input["depth"]
    chunk = store.chunk_frames
    cached: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def read(i: int) -> tuple[np.ndarray, np.ndarray]:
        c = i // chunk
        if c not in cached:
            cached.clear()
            cached[c] = (rgb[c * chunk : (c + 1) * chunk], depth[c * chunk : (c + 1) * chunk])
        colour, metres = cached[c]
        return colour[i - c * chunk], metres[i - c * chunk]

    return read


@task(name="camera", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def camera_task(inp: StoreRef, params: OdometryParams | None, fingerprint: str) -> StoreRef:
    """Group ``camera``: ``poses`` (T,4,4) camera-to-world, the capture's own (attribute ``source: capture``) or
    estimated by RGB-D odometry (``source: rgbd-odometry``, with the run's summary). ``params`` may be None for
    a capture with poses (the defaults apply otherwise)."""
    with writing_step(inp.store, CAMERA_GROUP, params.model_dump(mode="json") if params else {}, fingerprint) as (store, group, attrs):
        if store.input.attrs.get("has_poses"):
            poses, summary = store.poses, {"source": "capture"}
        else:
            imu = np.asarray(store.input["imu"][...]) if "imu" in store.input else None
            poses, summary = estimate_poses(sequential_reader(store), store.timestamps, store.fps, store.K, imu, params or OdometryParams())
            summary = {"source": "rgbd-odometry", **summary}
        group.create_array("poses", data=poses)
        attrs.update(summary)
    return StoreRef(store=inp.store, group=CAMERA_GROUP, fingerprint=fingerprint)
