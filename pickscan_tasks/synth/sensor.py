"""Sensor models of an iPhone-12-Pro-like capture in Record3D: LiDAR depth, RGB camera, VIO poses, IMU.

Depth (192x256 by default, metres, z-depth):
- noise ``sigma(z) = depth_noise * (2 mm + 0.5 % of z)``, spatially correlated: the unit noise field is
  ``sqrt(rho) * G + sqrt(1 - rho) * white`` with ``G`` white noise blurred by a Gaussian of
  ``NOISE_BLUR_PX`` pixels and rescaled to unit variance, ``rho = NOISE_CORRELATED_SHARE``; its lag-1
  autocorrelation is :func:`noise_lag1_correlation`.
- flying pixels: at depth edges (3x3 range above 2 cm + 2 % of depth) a pixel takes, with probability
  ``FLYING_PROB``, a depth between the near and the far side.
- dropouts (NaN): probability grows on dark albedo (linear luminance < 0.025), shiny materials at oblique view,
  grazing incidence (|cos| < 0.2) and beyond ``MAX_RANGE``; thresholded against a smooth random field, so
  holes come in blobs as on the real sensor.
- confidence 0/1/2: 0 where depth is missing or flying, 1 near edges (2 px) and on weak returns
  (dark, grazing, far), 2 elsewhere.

RGB: linear radiance from the renderer, exposure, vignetting, resampled to the RGB size, shot + read noise
(``RGB_SHOT_NOISE``, ``RGB_READ_NOISE`` in linear units), sRGB encoding; JPEG is done by the writer.

VIO: reported pose = true pose with position error ``dp(t)`` and rotation error ``dR(t)`` (world frame),
each a random walk (smoothed over half a second) of ``VIO_POS_WALK`` m/sqrt(min) and
``VIO_ROT_WALK_DEG`` deg/sqrt(min) per axis; the rotation walk is scaled by 0.3 about the two horizontal
axes because gravity keeps pitch and roll observable, so it is mostly yaw. Plus white jitter
``VIO_JITTER_POS`` / ``VIO_JITTER_DEG`` per frame; everything times ``vio_drift``.

IMU (100 Hz), in the camera's OpenCV axes (x right, y down, z forward): accelerometer = specific force
``R^T (a - g)`` with ``g = (0, -9.80665, 0)`` in the y-up world (so at rest it reads +9.81 m/s^2 along
the world's up direction), gyroscope = body angular rate; each with a constant bias, a slow bias random
walk and white noise (values below).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

DEPTH_SIGMA_BASE = 0.002
DEPTH_SIGMA_REL = 0.005
NOISE_BLUR_PX = 1.5
NOISE_CORRELATED_SHARE = 0.7
FLYING_PROB = 0.5
MAX_RANGE = 5.0
EDGE_ABS, EDGE_REL = 0.02, 0.02

RGB_SHOT_NOISE = 0.012
RGB_READ_NOISE = 0.004
RGB_GRAIN = 2.0
EXPOSURE = 1.15

VIO_POS_WALK = 0.006  # m / sqrt(min), per axis (about 1 cm/min in norm)
VIO_ROT_WALK_DEG = 0.3  # deg / sqrt(min), per axis (about 0.5 deg/min in norm)
VIO_JITTER_POS = 0.0005
VIO_JITTER_DEG = 0.02

IMU_RATE = 100.0
GRAVITY = np.array([0.0, -9.80665, 0.0])
ACC_NOISE, GYRO_NOISE = 0.02, 0.0017  # per sample, m/s^2 and rad/s
ACC_BIAS, GYRO_BIAS = 0.03, 0.002  # constant bias std
ACC_BIAS_WALK, GYRO_BIAS_WALK = 0.0005, 0.00003  # per sqrt(s)


def _gauss_kernel(sigma: float) -> np.ndarray:
    r = int(np.ceil(3 * sigma))
    x = np.arange(-r, r + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


_KERNEL = _gauss_kernel(NOISE_BLUR_PX)
#: std of white noise after the 2D separable blur
_BLUR_STD = float(np.sqrt((_KERNEL**2).sum()) ** 2)


def noise_lag1_correlation() -> float:
    """Correlation of the unit depth-noise field between horizontally (or vertically) adjacent pixels."""
    k = _KERNEL
    c1 = float((k[:-1] * k[1:]).sum() / (k**2).sum())
    return NOISE_CORRELATED_SHARE * c1


def depth_sigma(z: np.ndarray, scale: float) -> np.ndarray:
    """Noise standard deviation (m) at depth ``z`` (m) for a ``depth_noise`` multiplier ``scale``."""
    return scale * (DEPTH_SIGMA_BASE + DEPTH_SIGMA_REL * z)


def unit_noise_field(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """(h,w) float32 zero-mean unit-variance spatially correlated noise (see module docstring)."""
    white = rng.standard_normal(shape, dtype=np.float32)
    blur_src = rng.standard_normal(shape, dtype=np.float32)
    k = _KERNEL.astype(np.float32)
    g = cv2.sepFilter2D(blur_src, -1, k, k, borderType=cv2.BORDER_REFLECT) / np.float32(_BLUR_STD)
    return np.float32(np.sqrt(NOISE_CORRELATED_SHARE)) * g + np.float32(np.sqrt(1 - NOISE_CORRELATED_SHARE)) * white


def smooth_uniform_field(rng: np.random.Generator, shape: tuple[int, int], sigma: float = 2.5) -> np.ndarray:
    """(h,w) float32 field with roughly uniform marginals on [0,1] and blob-like spatial structure."""
    from scipy.special import ndtr

    g = cv2.GaussianBlur(rng.standard_normal(shape, dtype=np.float32), (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    g /= g.std() + 1e-9
    return ndtr(g).astype(np.float32)


def lidar_depth(z_true: np.ndarray, albedo_lum: np.ndarray, cos_inc: np.ndarray, shiny: np.ndarray, rng: np.random.Generator, noise_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Turn noiseless z-depth into a LiDAR-like measurement.

    Args:
        z_true: (h,w) float32 metres, NaN where nothing is hit.
        albedo_lum: (h,w) linear albedo luminance 0..1.
        cos_inc: (h,w) |cos| of the incidence angle.
        shiny: (h,w) bool specular material.
        rng: random generator for this frame.
        noise_scale: the ``depth_noise`` multiplier.

    Returns:
        depth (h,w) float32 metres with NaN where missing, confidence (h,w) uint8 0/1/2.
    """
    h, w = z_true.shape
    valid = np.isfinite(z_true)
    z = np.where(valid, z_true, 0).astype(np.float32)
    zbig = np.where(valid, z_true, 50.0).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(zbig, kernel)
    zmin = cv2.erode(zbig, kernel)
    edge = (zmax - zmin) > (EDGE_ABS + EDGE_REL * zbig)
    noise = unit_noise_field(rng, (h, w))
    out = z + depth_sigma(z, noise_scale).astype(np.float32) * noise
    # flying pixels between the two sides of a depth edge
    u = rng.random((h, w), dtype=np.float32)
    flying = edge & valid & (u < FLYING_PROB) & (zmax < 49.0)
    mix = rng.uniform(0.15, 0.85, (h, w)).astype(np.float32)
    out = np.where(flying, zmin + mix * (zmax - zmin), out)
    # dropouts
    dark = np.clip((0.025 - albedo_lum) / 0.02, 0, 1)
    grazing = np.clip((0.20 - cos_inc) / 0.15, 0, 1)
    spec = np.where(shiny, np.clip((0.75 - cos_inc) / 0.5, 0, 1) * 0.6, 0)
    far = np.clip((z - (MAX_RANGE - 1.0)) / 1.0, 0, 1)
    p_drop = np.clip(0.6 * dark + grazing + spec + far, 0, 1)
    field = smooth_uniform_field(rng, (h, w))
    drop = (field < p_drop) | ~valid | (z > MAX_RANGE)
    out = np.where(drop, np.nan, out).astype(np.float32)
    conf = np.full((h, w), 2, np.uint8)
    edge_band = cv2.dilate(edge.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    weak = edge_band | (p_drop > 0.05) | (z > 3.0)
    conf[weak] = 1
    conf[drop | flying] = 0
    return out, conf


class RGBSensor:
    """Camera response: exposure, vignetting, shot + read noise, sRGB, resampling to the RGB size, fine grain.

    Noise and tone mapping are applied on the render grid (``render_scale`` x the depth resolution); the
    uint8 result is resampled to the RGB size (bilinear, which also gives the slight softness of a phone
    image) and a fine full-resolution grain (``RGB_GRAIN`` levels RMS) is added.

    Args:
        render_size: (Wr, Hr) of the render grid; rays at depth-pixel coordinates ``i / s``.
        depth_size: (w, h) of the depth image.
        rgb_size: (W, H) of the output.
        s: render scale.
        rng: generator for the fixed grain bank.
    """

    def __init__(self, render_size: tuple[int, int], depth_size: tuple[int, int], rgb_size: tuple[int, int], s: int, rng: np.random.Generator) -> None:
        W, H = rgb_size
        dw, dh = depth_size
        Wr, Hr = render_size
        # rgb pixel u -> depth coordinate (u + 0.5) * dw/W - 0.5 -> render index s * that
        self.M = np.array([[s * dw / W, 0, s * (0.5 * dw / W - 0.5)], [0, s * dh / H, s * (0.5 * dh / H - 0.5)]], np.float64)
        self.size = (W, H)
        yy, xx = np.mgrid[0:Hr, 0:Wr].astype(np.float32)
        r2 = ((xx - Wr / 2) ** 2 + (yy - Hr / 2) ** 2) / ((Wr / 2) ** 2 + (Hr / 2) ** 2)
        self.gain = (EXPOSURE * (1 - 0.25 * r2))[..., None].astype(np.float32)
        self.bank = []
        for _ in range(3):
            g = np.rint(RGB_GRAIN * rng.standard_normal((H + 16, W + 16, 3)))
            self.bank.append(np.stack([np.clip(g, 0, 255), np.clip(-g, 0, 255)]).astype(np.uint8))  # (+, -) parts
        self.noise = [rng.standard_normal((Hr + 8, Wr + 8, 3), dtype=np.float32) for _ in range(3)]
        from pickscan_tasks.synth.render import _LIN_LUT_N, LINEAR_TO_SRGB

        self.lut = np.clip(LINEAR_TO_SRGB + 0.5, 0, 255).astype(np.uint8)
        self.lut_n = _LIN_LUT_N
        self.render_size = render_size

    def __call__(self, radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(Hr,Wr,3) linear radiance -> (H,W,3) uint8 sRGB."""
        W, H = self.size
        Wr, Hr = self.render_size
        img = radiance * self.gain
        k, oy, ox = int(rng.integers(3)), *rng.integers(0, 8, 2)
        sigma = np.sqrt(RGB_SHOT_NOISE**2 * np.maximum(img, 0) + RGB_READ_NOISE**2)
        img += sigma * self.noise[k][oy : oy + Hr, ox : ox + Wr]
        idx = np.clip(img * (self.lut_n - 1), 0, self.lut_n - 1).astype(np.int32)
        low = self.lut[idx]
        out = cv2.warpAffine(low, self.M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        k, oy, ox = int(rng.integers(3)), *rng.integers(0, 16, 2)
        grain = self.bank[k][:, oy : oy + H, ox : ox + W]
        return cv2.subtract(cv2.add(out, grain[0]), grain[1])


# ---------------------------------------------------------------------------------------------- VIO
def vio_poses(true_poses: np.ndarray, fps: float, rng: np.random.Generator, scale: float) -> np.ndarray:
    """(T,4,4) odometry poses: true camera-to-world poses with drift and jitter (see module docstring)."""
    T = len(true_poses)
    dt_min = 1.0 / fps / 60.0
    walk_p = np.cumsum(rng.standard_normal((T, 3)) * VIO_POS_WALK * np.sqrt(dt_min), axis=0)
    walk_r = np.cumsum(rng.standard_normal((T, 3)) * np.radians(VIO_ROT_WALK_DEG) * np.sqrt(dt_min), axis=0)
    walk_r[:, [0, 2]] *= 0.3  # pitch and roll are held by gravity
    sig = max(fps * 0.5, 1.0)  # smooth over about half a second
    walk_p = gaussian_filter1d(walk_p, sig, axis=0, mode="nearest")
    walk_r = gaussian_filter1d(walk_r, sig, axis=0, mode="nearest")
    walk_p -= walk_p[0]
    walk_r -= walk_r[0]
    jit_p = rng.standard_normal((T, 3)) * VIO_JITTER_POS
    jit_r = rng.standard_normal((T, 3)) * np.radians(VIO_JITTER_DEG)
    out = np.array(true_poses, dtype=np.float64)
    dR = Rotation.from_rotvec(scale * (walk_r + jit_r)).as_matrix()
    out[:, :3, :3] = dR @ out[:, :3, :3]
    out[:, :3, 3] += scale * (walk_p + jit_p)
    return out


# ---------------------------------------------------------------------------------------------- IMU
def imu_samples(pose_fn: Callable[[np.ndarray], np.ndarray], t_end: float, rng: np.random.Generator, rate: float = IMU_RATE) -> np.ndarray:
    """(N,7) ``t, ax, ay, az, gx, gy, gz`` from the true camera-to-world trajectory ``pose_fn(t) -> (N,4,4)``.

    Axes: the camera's OpenCV axes. Acceleration by central differences (h = 2 ms) of the position,
    angular rate from the relative rotation ``R(t-h)^T R(t+h)``; then bias and noise are added.
    """
    t = np.arange(0.0, t_end, 1.0 / rate)
    h = 0.002
    pm, p0, pp = pose_fn(t - h), pose_fn(t), pose_fn(t + h)
    acc_w = (pp[:, :3, 3] - 2 * p0[:, :3, 3] + pm[:, :3, 3]) / h**2
    R = p0[:, :3, :3]
    f_body = np.einsum("nji,nj->ni", R, acc_w - GRAVITY[None])
    rel = np.einsum("nji,njk->nik", pm[:, :3, :3], pp[:, :3, :3])
    gyro = Rotation.from_matrix(rel).as_rotvec() / (2 * h)
    n = len(t)
    acc_bias = rng.standard_normal(3) * ACC_BIAS + np.cumsum(rng.standard_normal((n, 3)) * ACC_BIAS_WALK / np.sqrt(rate), axis=0)
    gyro_bias = rng.standard_normal(3) * GYRO_BIAS + np.cumsum(rng.standard_normal((n, 3)) * GYRO_BIAS_WALK / np.sqrt(rate), axis=0)
    acc = f_body + acc_bias + rng.standard_normal((n, 3)) * ACC_NOISE
    gyr = gyro + gyro_bias + rng.standard_normal((n, 3)) * GYRO_NOISE
    return np.concatenate([t[:, None], acc, gyr], axis=1)
