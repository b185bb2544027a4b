"""Small pure geometry helpers shared by readers, writers and pipeline steps.

Conventions: poses are 4x4 homogeneous camera-to-world matrices in metres; camera axes are OpenCV's
(x right, y down, z forward) unless a name says otherwise; quaternions are scalar-last ``(qx, qy, qz, qw)``;
pixel ``(u, v)`` = (column, row) with integer pixel centres.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

#: Right-multiplying a camera-to-world pose by this flips its camera axes between OpenGL / ARKit
#: (x right, y up, looking along -z) and OpenCV (x right, y down, looking along +z). It is its own inverse.
OPENGL_TO_OPENCV_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])

#: Largest allowed deviation of a quaternion's norm from 1, and of R^T R from the identity.
RIGIDITY_TOLERANCE = 1e-3


def poses_from_quaternions(quat_xyzw: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Build 4x4 poses from unit quaternions and translations.

    Args:
        quat_xyzw: (N, 4) scalar-last quaternions; normalised here (callers check the norm first).
        translation: (N, 3) translations in metres.

    Returns:
        (N, 4, 4) float64 poses.
    """
    quat_xyzw = np.asarray(quat_xyzw, dtype=np.float64).reshape(-1, 4)
    translation = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    poses = np.tile(np.eye(4), (len(quat_xyzw), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    poses[:, :3, 3] = translation
    return poses


def quaternions_from_poses(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`poses_from_quaternions`: (N,4,4) poses -> ((N,4) xyzw quaternions, (N,3) translations).

    The sign of each quaternion is chosen with ``qw >= 0`` so that equal rotations give equal numbers.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    quat[quat[:, 3] < 0] *= -1.0
    return quat, poses[:, :3, 3].copy()


def quaternion_norm_errors(quat_xyzw: np.ndarray) -> np.ndarray:
    """(N,4) quaternions -> (N,) absolute deviation of their norms from 1 (NaN stays NaN)."""
    return np.abs(np.linalg.norm(np.asarray(quat_xyzw, dtype=np.float64), axis=-1) - 1.0)


def rigidity_errors(poses: np.ndarray) -> np.ndarray:
    """(N,4,4) poses -> (N,) largest deviation from a proper rigid transform.

    The deviation is the max of |R^T R - I|, |det R - 1| and |last row - (0,0,0,1)|; it is NaN or inf for
    poses with non-finite entries.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    rot = poses[:, :3, :3]
    orth = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
    det = np.abs(np.linalg.det(rot) - 1.0)
    last = np.abs(poses[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    return np.maximum(np.maximum(orth, det), last)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by factors ``sx`` (width) and ``sy`` (height).

    With integer pixel centres, a resize maps source pixel coordinate u to ``(u + 0.5) * sx - 0.5`` (what
    ``cv2.resize`` does), so ``fx' = fx*sx``, ``cx' = (cx + 0.5)*sx - 0.5`` and likewise for y. fx and fy
    are scaled separately: the two ratios need not be equal.

    Args:
        K: (3,3) pinhole intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
        sx: new width / old width.
        sy: new height / old height.
    """
    K = np.asarray(K, dtype=np.float64)
    out = K.copy()
    out[0, 0] = K[0, 0] * sx
    out[0, 1] = K[0, 1] * sx
    out[1, 1] = K[1, 1] * sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def project_points(K: np.ndarray, world_to_camera: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Project (N,3) world points to (N,2) pixel coordinates ``(u, v)`` through a pinhole camera.

    Args:
        K: (3,3) intrinsics.
        world_to_camera: (4,4) transform, the inverse of a camera-to-world pose (OpenCV camera axes).
        points: (N,3) points in metres.

    Returns:
        (N,2) ``(u, v)`` = (column, row); points behind the camera give NaN.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cam = pts @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    z = np.where(cam[:, 2] > 0, cam[:, 2], np.nan)
    u = K[0, 0] * cam[:, 0] / z + K[0, 1] * cam[:, 1] / z + K[0, 2]
    v = K[1, 1] * cam[:, 1] / z + K[1, 2]
    return np.stack([u, v], axis=1)


def nearest_pixels(points_cam: np.ndarray, K: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest pixels of (N,3) camera-frame points (metres, OpenCV axes) through ``K`` (3,3) in an h x w image.

    Returns:
        ``(u, v, ok)``: (N,) int64 column and row (0 where not ``ok``) and (N,) bool: in front of the camera
        (z > 1 cm) and inside the image.
    """
    z = points_cam[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.rint(K[0, 0] * points_cam[:, 0] / z + K[0, 2])
        v = np.rint(K[1, 1] * points_cam[:, 1] / z + K[1, 2])
    ok = (z > 0.01) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return np.where(ok, u, 0).astype(np.int64), np.where(ok, v, 0).astype(np.int64), ok


@lru_cache(maxsize=8)
def _unit_rays_cached(K_bytes: bytes, h: int, w: int) -> np.ndarray:
    K = np.frombuffer(K_bytes, np.float64).reshape(3, 3)
    u = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    v = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    rays = np.stack([np.broadcast_to(u[None, :], (h, w)), np.broadcast_to(v[:, None], (h, w)), np.ones((h, w))], axis=-1)
    rays = np.ascontiguousarray(rays.reshape(-1, 3), np.float32)
    rays.setflags(write=False)
    return rays


def unit_rays(K: np.ndarray, h: int, w: int) -> np.ndarray:
    """(h*w, 3) float32 camera-frame rays with z = 1 through every pixel centre (u, v), row-major (cached).

    Args:
        K: (3,3) intrinsics (zero skew).
    """
    return _unit_rays_cached(np.ascontiguousarray(K, np.float64).tobytes(), h, w)


def backproject_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Back-project a depth image to camera-frame points.

    Args:
        depth: (h,w) metres, NaN where there is no depth.
        K: (3,3) intrinsics of that image (zero skew assumed).

    Returns:
        (h,w,3) float32 points in the camera frame (OpenCV axes); NaN where depth is NaN.
    """
    h, w = depth.shape
    return (unit_rays(K, h, w) * depth.astype(np.float32).reshape(-1, 1)).reshape(h, w, 3)


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4,4) rigid transform to points of shape (..., 3)."""
    pts = np.asarray(points)
    return pts @ transform[:3, :3].T.astype(pts.dtype) + transform[:3, 3].astype(pts.dtype)


def invert_rigid(poses: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transform(s), shape (...,4,4), using R^T rather than a general inverse."""
    poses = np.asarray(poses, dtype=np.float64)
    out = np.zeros_like(poses)
    rot_t = np.swapaxes(poses[..., :3, :3], -1, -2)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, poses[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius) to a (3,3) matrix; for a sum of rotations, their chordal mean."""
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def mean_rigid(poses: np.ndarray) -> np.ndarray:
    """(4,4) mean of rigid transforms (n,4,4), n >= 1: the chordal mean of the rotations and the mean of the
    translations (the least-squares rigid transform nearest to all of them in the Frobenius sense)."""
    poses = np.asarray(poses, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = nearest_rotation(poses[:, :3, :3].sum(axis=0))
    out[:3, 3] = poses[:, :3, 3].mean(axis=0)
    return out
