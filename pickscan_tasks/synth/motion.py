"""Smooth trajectories: minimum-jerk keyframe tracks for positions and rotations, and hand shake.

A track holds keyframes ``(t_i, value_i)``; between two keyframes the value follows the minimum-jerk
profile ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` (zero velocity and acceleration at both ends), which is
how people move their hands. Its peak speed is ``1.875 * distance / duration``, so a segment's duration
follows from a speed limit with :func:`min_jerk_duration`. Rotations are interpolated by slerp along the
same profile. All functions are vectorised over time.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

#: Peak of ds/dtau for the minimum-jerk profile.
MIN_JERK_PEAK = 1.875


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk progress s(tau) for tau in [0, 1] (clipped outside)."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def min_jerk_duration(distance: float, max_speed: float, min_duration: float = 0.0) -> float:
    """Shortest segment duration (s) whose min-jerk peak speed stays at or below ``max_speed``."""
    return max(min_duration, MIN_JERK_PEAK * float(distance) / float(max_speed))


class VectorTrack:
    """A piecewise minimum-jerk curve through keyframes of D-dimensional values (held constant outside)."""

    def __init__(self, dim: int = 3) -> None:
        self.times: list[float] = []
        self.values: list[np.ndarray] = []
        self.dim = dim

    def add(self, t: float, value) -> None:
        value = np.asarray(value, dtype=np.float64).reshape(self.dim)
        if self.times and t < self.times[-1] - 1e-12:
            raise ValueError("keyframes must be added in time order")
        self.times.append(float(t))
        self.values.append(value)

    @property
    def end(self) -> float:
        return self.times[-1]

    @property
    def last(self) -> np.ndarray:
        return self.values[-1]

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """(N,) times -> (N,D) values."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        times = np.asarray(self.times)
        vals = np.stack(self.values)
        if len(times) == 1:
            return np.repeat(vals, len(t), axis=0)
        i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
        t0, t1 = times[i], times[i + 1]
        span = np.where(t1 > t0, t1 - t0, 1.0)
        s = np.where(t1 > t0, min_jerk((t - t0) / span), (t >= t1).astype(float))
        return vals[i] + s[:, None] * (vals[i + 1] - vals[i])


class RotationTrack:
    """A piecewise minimum-jerk slerp through keyframe rotations (each step under 180 deg)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.rots: list[Rotation] = []

    def add(self, t: float, rot: Rotation) -> None:
        if self.times and t < self.times[-1] - 1e-12:
            raise ValueError("keyframes must be added in time order")
        self.times.append(float(t))
        self.rots.append(rot)

    @property
    def last(self) -> Rotation:
        return self.rots[-1]

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """(N,) times -> (N,3,3) rotation matrices."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        times = np.asarray(self.times)
        if len(times) == 1:
            return np.repeat(self.rots[0].as_matrix()[None], len(t), axis=0)
        i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
        t0, t1 = times[i], times[i + 1]
        span = np.where(t1 > t0, t1 - t0, 1.0)
        s = np.where(t1 > t0, min_jerk((t - t0) / span), (t >= t1).astype(float))
        quats = Rotation.concatenate(self.rots)
        r0 = quats[i]
        delta = (r0.inv() * quats[i + 1]).as_rotvec()
        return (r0 * Rotation.from_rotvec(delta * s[:, None])).as_matrix()


class Shake:
    """Smooth pseudo-random hand shake: a sum of sinusoids per axis (deterministic given the generator).

    Args:
        rng: random generator (consumed once at construction).
        amplitude: per-axis RMS amplitude (units of the output).
        freqs_hz: frequency range of the components.
        dim: number of axes.
        components: sinusoids per axis.
    """

    def __init__(self, rng: np.random.Generator, amplitude: float, freqs_hz: tuple[float, float] = (0.3, 2.5), dim: int = 3, components: int = 4) -> None:
        self.freq = rng.uniform(*freqs_hz, size=(dim, components))
        self.phase = rng.uniform(0, 2 * np.pi, size=(dim, components))
        amp = rng.uniform(0.5, 1.0, size=(dim, components)) / self.freq  # more amplitude at low frequency
        amp *= amplitude * np.sqrt(2.0) / np.sqrt((amp**2).sum(axis=1, keepdims=True))
        self.amp = amp

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """(N,) times -> (N,dim) offsets."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        arg = 2 * np.pi * self.freq[None] * t[:, None, None] + self.phase[None]
        return (self.amp[None] * np.sin(arg)).sum(axis=2)


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 1.0, 0.0])) -> np.ndarray:
    """Camera-to-world rotations (N,3,3), OpenCV camera axes, looking from ``position`` at ``target``.

    Args:
        position, target: (N,3) world points (world y up).
        up: world up vector; the camera's y axis (down in the image) is kept as close to ``-up`` as possible.
    """
    position = np.atleast_2d(position)
    target = np.atleast_2d(target)
    z = target - position
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = np.cross(-up[None], z)  # x right = down x forward
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def poses(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """(N,3,3) rotations and (N,3) translations -> (N,4,4) rigid transforms."""
    out = np.tile(np.eye(4), (len(rot), 1, 1))
    out[:, :3, :3] = rot
    out[:, :3, 3] = pos
    return out
