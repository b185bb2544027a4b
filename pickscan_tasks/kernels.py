"""Compiled per-pixel loops (numba) for the lookups every frame of every step makes.

Back-projecting a depth image and interpolating the initial cloud's distance grid at its points run once per
pixel of every frame in the moving-distance, arm and candidate steps. As numpy/torch array expressions they
make a dozen passes over (h*w, 3) temporaries; as one loop each they make one, and touch the grid's eight
corner cells in place. Measured on paper-1 s0 (192x256, 431x132x415 grid, 2 busy cores): 2.3 ms a frame for
both against 9-12 ms for ``cv2.transform`` + torch's ``grid_sample``, equal to 1e-6 m.

The kernels release the GIL (``nogil``), so the steps' chunk threads run them in parallel, and are cached on
disk after their first compilation (about 2 s).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def back_project_into(depth: np.ndarray, K: np.ndarray, pose: np.ndarray, depth_trunc: float, out: np.ndarray) -> None:
    """World points of one depth image, written into ``out``.

    Args:
        depth: (h,w) metres, NaN where missing.
        K: (3,3) float64 intrinsics (zero skew).
        pose: (4,4) float64 camera-to-world (OpenCV axes: x right, y down, z forward).
        depth_trunc: pixels deeper than this (or without depth) get NaN.
        out: (h,w,3) float32, filled.
    """
    h, w = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for v in range(h):
        y_unit = (v - cy) / fy
        for u in range(w):
            z = depth[v, u]
            if not (z <= depth_trunc):  # NaN compares false too
                out[v, u, 0] = np.nan
                out[v, u, 1] = np.nan
                out[v, u, 2] = np.nan
                continue
            x = (u - cx) / fx * z
            y = y_unit * z
            for r in range(3):
                out[v, u, r] = pose[r, 0] * x + pose[r, 1] * y + pose[r, 2] * z + pose[r, 3]


@numba.njit(cache=True, nogil=True)
def trilinear_distance_into(points: np.ndarray, values: np.ndarray, origin: np.ndarray, cell: float, out: np.ndarray) -> None:
    """Trilinear interpolation of a distance grid at points, written into ``out``.

    Cell (i,j,k)'s centre is ``origin + cell * (i,j,k)``. A point outside the grid gets the interpolated value
    at the nearest point of the grid plus its distance to it (an upper bound of the true distance).

    Args:
        points: (N,3) metres, rows with a NaN give NaN.
        values: (X,Y,Z) float32.
        origin: (3,) float64.
        cell: metres.
        out: (N,) float32, filled.
    """
    X, Y, Z = values.shape
    for n in range(points.shape[0]):
        gx = (points[n, 0] - origin[0]) / cell
        gy = (points[n, 1] - origin[1]) / cell
        gz = (points[n, 2] - origin[2]) / cell
        if not (np.isfinite(gx) and np.isfinite(gy) and np.isfinite(gz)):
            out[n] = np.nan
            continue
        qx = min(max(gx, 0.0), X - 1.0)
        qy = min(max(gy, 0.0), Y - 1.0)
        qz = min(max(gz, 0.0), Z - 1.0)
        outside = np.sqrt((gx - qx) ** 2 + (gy - qy) ** 2 + (gz - qz) ** 2) * cell
        i, j, k = min(int(qx), max(X - 2, 0)), min(int(qy), max(Y - 2, 0)), min(int(qz), max(Z - 2, 0))
        fx, fy, fz = qx - i, qy - j, qz - k
        i1, j1, k1 = min(i + 1, X - 1), min(j + 1, Y - 1), min(k + 1, Z - 1)  # a one-cell axis has no second corner
        c00 = values[i, j, k] * (1 - fz) + values[i, j, k1] * fz
        c01 = values[i, j1, k] * (1 - fz) + values[i, j1, k1] * fz
        c10 = values[i1, j, k] * (1 - fz) + values[i1, j, k1] * fz
        c11 = values[i1, j1, k] * (1 - fz) + values[i1, j1, k1] * fz
        out[n] = (c00 * (1 - fy) + c01 * fy) * (1 - fx) + (c10 * (1 - fy) + c11 * fy) * fx + outside


@numba.njit(cache=True, nogil=True)
def colour_bins_into(ycc: np.ndarray, luma_levels: int, chroma_levels: int, out: np.ndarray) -> None:
    """Histogram bin of each YCrCb pixel, written into ``out``.

    Bin ``(y * L // 256 * C + cr * C // 256) * C + cb * C // 256`` with ``L`` luma and ``C`` chroma levels
    (integer division), so bins lie in ``[0, L * C * C)``.

    Args:
        ycc: (N,3) uint8 Y, Cr, Cb (OpenCV's ``COLOR_RGB2YCrCb`` order).
        luma_levels, chroma_levels: L and C, each at most 256.
        out: (N,) int32, filled.
    """
    for n in range(ycc.shape[0]):
        y = np.int32(ycc[n, 0]) * luma_levels // 256
        cr = np.int32(ycc[n, 1]) * chroma_levels // 256
        cb = np.int32(ycc[n, 2]) * chroma_levels // 256
        out[n] = (y * chroma_levels + cr) * chroma_levels + cb
