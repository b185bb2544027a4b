"""The handheld egocentric camera: a static-phase sweep around the table, then following the handling.

Frames: room frame, gravity-aligned, y up, metres (see :mod:`pickscan_tasks.synth.scene`). Poses are
camera-to-room 4x4 matrices with OpenCV camera axes (x right, y down, z forward). The camera path is the
sum of a smooth minimum-jerk path of the eye and the looked-at point, and a small hand shake of the eye
position (about 1.5 mm RMS) and of the orientation (about 0.25 deg RMS), so it can be evaluated at any
time (frames and 100 Hz IMU samples alike).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pickscan_tasks.synth.motion import Shake, VectorTrack, look_at, min_jerk, poses

UP = np.array([0.0, 1.0, 0.0])


def horizontal(azimuth_rad: float) -> np.ndarray:
    """Unit horizontal vector at ``azimuth`` (0 = +z, towards the person's default side; +90 deg = +x)."""
    return np.array([np.sin(azimuth_rad), 0.0, np.cos(azimuth_rad)])


def viewpoint(target: np.ndarray, azimuth_rad: float, distance: float, pitch_deg: float) -> np.ndarray:
    """Eye position ``distance`` from ``target``, on the ``azimuth`` side, looking down by ``pitch_deg``."""
    p = np.radians(pitch_deg)
    return target + distance * (np.cos(p) * horizontal(azimuth_rad) + np.sin(p) * UP)


class CameraPath:
    """Camera trajectory: static sweep for ``t < static_end``, then keyframed eye/target, plus shake.

    Args:
        centre: (3,) room point the static sweep circles around (the middle of the objects).
        static_end: end of the static phase, s.
        azimuth_range: (start, end) azimuth of the sweep, radians (|end-start| >= 60 deg).
        rng: random generator for the small variations and the shake.
    """

    def __init__(self, centre: np.ndarray, static_end: float, azimuth_range: tuple[float, float], rng: np.random.Generator) -> None:
        self.centre = np.asarray(centre, float)
        self.static_end = float(static_end)
        self.az0, self.az1 = azimuth_range
        self.base_distance = rng.uniform(0.55, 0.65)
        self.base_pitch = rng.uniform(40, 48)
        self.var_freq = rng.uniform(0.05, 0.12, 2)
        self.var_phase = rng.uniform(0, 2 * np.pi, 2)
        self.pos_shake = Shake(rng, 0.0015, (0.4, 3.0))
        self.rot_shake = Shake(rng, np.radians(0.25), (0.3, 2.5))
        self.track = VectorTrack(6)
        eye, tgt = self._sweep(np.array([self.static_end]))
        self.track.add(self.static_end, np.concatenate([eye[0], tgt[0]]))

    @property
    def end_azimuth(self) -> float:
        return self.az1

    def _sweep(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.clip(t / max(self.static_end, 1e-9), 0, 1)
        az = self.az0 + (self.az1 - self.az0) * min_jerk(tau)
        window = np.sin(np.pi * tau) ** 2  # variations vanish at both ends of the sweep
        dist = self.base_distance + 0.06 * window * np.sin(2 * np.pi * self.var_freq[0] * t + self.var_phase[0])
        pitch = np.radians(self.base_pitch + 7.0 * window * np.sin(2 * np.pi * self.var_freq[1] * t + self.var_phase[1]))
        dirs = np.stack([np.sin(az), np.zeros_like(az), np.cos(az)], axis=1)
        eye = self.centre[None] + dist[:, None] * (np.cos(pitch)[:, None] * dirs + np.sin(pitch)[:, None] * UP[None])
        tgt = np.repeat(self.centre[None], len(t), axis=0)
        return eye, tgt

    def add_keyframe(self, t: float, eye: np.ndarray, target: np.ndarray) -> None:
        """Reach ``eye`` looking at ``target`` at time ``t`` (min-jerk from the previous keyframe)."""
        self.track.add(t, np.concatenate([eye, target]))

    def eye_target(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Smooth (N,3) eye and target positions at times ``t`` (no shake)."""
        t = np.atleast_1d(np.asarray(t, float))
        eye, tgt = self._sweep(t)
        later = t >= self.static_end
        if later.any():
            v = self.track(t[later])
            eye[later], tgt[later] = v[:, :3], v[:, 3:]
        return eye, tgt

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """(N,4,4) camera-to-room poses (OpenCV axes) at times ``t`` (s)."""
        t = np.atleast_1d(np.asarray(t, float))
        eye, tgt = self.eye_target(t)
        rot = look_at(eye, tgt, UP)
        rot = rot @ Rotation.from_rotvec(self.rot_shake(t)).as_matrix()
        return poses(rot, eye + self.pos_shake(t))
