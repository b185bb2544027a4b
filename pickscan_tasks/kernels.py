"""Compiled per-pixel loops (numba) for the lookups every frame of every step makes.

Back-projecting a depth image and interpolating the initial cloud's distance grid at its points run once per
pixel of every frame in the moving-distance, arm and candidate steps. As numpy/torch array expressions they
make a dozen passes over (h*w, 3) temporaries; as one loop each they make one, and touch the grid's eight
corner cells in place. Measured on paper-1 s0 (192x256, 431x132x415 grid, 2 busy cores): 2.3 ms a frame for
both against 9-12 ms for ``cv2.transform`` + torch's ``grid_sample``, equal to 1e-6 m.

The candidate step's per-frame image operations (the table and depth-edge tests, blob labelling, the blobs'
bounding boxes, growing the chosen blob back over its outline) are loops here too: as numpy and scipy calls
they made about twenty passes a frame; paper-1 s0's candidate masks are identical and the step took 19.4
instead of 24 CPU-seconds.

The static-phase voxel fusion (initial cloud, static end's bootstrap scene) puts each frame's points into a
hash table of voxels in one pass instead of sorting them: the same sums to the bit, clutter s0's 173 fused
frames in 0.5 instead of 1.4 s.

Pose refinement's ICP finds its correspondences among the initial cloud's points bucketed into cells as wide
as its gate, and sums each Gauss-Newton step's normal equations in the same pass: clutter s0's 234 keyframes
in 2.3-2.6 instead of 3.8-4.1 s (4.0-4.4 against 6.9-7.4 CPU-seconds), the refined poses equal to 4e-16 m.

The tracker's frame-to-frame ICP sums each step's normal equations (point-to-plane and point-to-point) over the
pairs its KD-tree found in one loop: 0.04 instead of 0.9 ms a step for 600 pairs, equal to 5e-16 relative. Its
z-buffers (the model's silhouette, its visible points) keep the nearest depth per pixel in one loop instead of
``numpy.minimum.at``: the same buffers to the bit.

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


@numba.njit(cache=True, nogil=True)
def _squared_gap32(points: np.ndarray, v0: int, u0: int, v1: int, u1: int) -> np.float32:
    """Squared distance between the points of pixels (v0,u0) and (v1,u1), in float32 like the numpy
    expressions it replaced (NaN when either has no point)."""
    d0 = points[v0, u0, 0] - points[v1, u1, 0]
    d1 = points[v0, u0, 1] - points[v1, u1, 1]
    d2 = points[v0, u0, 2] - points[v1, u1, 2]
    return d0 * d0 + d1 * d1 + d2 * d2


@numba.njit(cache=True, nogil=True)
def plane_and_edges_into(points: np.ndarray, plane: np.ndarray, plane_tolerance: float, max_gap: float, on_plane: np.ndarray, edges: np.ndarray) -> None:
    """The table pixels and the depth-edge pixels of one point image, in one pass.

    ``on_plane[v,u]``: ``|a*x + b*y + c*z + d| < plane_tolerance`` for ``plane = (a,b,c,d)`` (all False when
    ``plane_tolerance <= 0``). ``edges[v,u]``: the pixel's point is more than ``max_gap`` from the point of a
    4-neighbour. Pixels without a point (NaN) are neither. Arithmetic is float32, as in numpy on float32 points.

    Args:
        points: (h,w,3) float32 world points in metres, NaN without depth.
        plane: (4,) float64.
        on_plane, edges: (h,w) bool, filled.
    """
    h, w = on_plane.shape
    a, b, c, d = np.float32(plane[0]), np.float32(plane[1]), np.float32(plane[2]), np.float32(plane[3])
    tol = np.float32(plane_tolerance)
    limit = np.float32(max_gap * max_gap)
    for v in range(h):
        for u in range(w):
            on_plane[v, u] = plane_tolerance > 0 and abs(points[v, u, 0] * a + points[v, u, 1] * b + points[v, u, 2] * c + d) < tol
            edges[v, u] = False
    for v in range(h):
        for u in range(w):
            if u + 1 < w and _squared_gap32(points, v, u + 1, v, u) > limit:
                edges[v, u] = True
                edges[v, u + 1] = True
            if v + 1 < h and _squared_gap32(points, v + 1, u, v, u) > limit:
                edges[v, u] = True
                edges[v + 1, u] = True


@numba.njit(cache=True, nogil=True)
def edge_neighbours_into(blob: np.ndarray, allowed: np.ndarray, points: np.ndarray, max_gap: float, out: np.ndarray) -> None:
    """``out``: the ``allowed`` pixels outside ``blob``, 4-adjacent to a blob pixel whose point is within
    ``max_gap`` metres of theirs (float32 arithmetic; NaN is never within).

    Args:
        blob, allowed: (h,w) bool; points: (h,w,3) float32; out: (h,w) bool, filled.
    """
    h, w = blob.shape
    limit = np.float32(max_gap * max_gap)
    for v in range(h):
        for u in range(w):
            out[v, u] = False
            if blob[v, u] or not allowed[v, u]:
                continue
            if u > 0 and blob[v, u - 1] and _squared_gap32(points, v, u, v, u - 1) <= limit:
                out[v, u] = True
            elif u + 1 < w and blob[v, u + 1] and _squared_gap32(points, v, u, v, u + 1) <= limit:
                out[v, u] = True
            elif v > 0 and blob[v - 1, u] and _squared_gap32(points, v, u, v - 1, u) <= limit:
                out[v, u] = True
            elif v + 1 < h and blob[v + 1, u] and _squared_gap32(points, v, u, v + 1, u) <= limit:
                out[v, u] = True


@numba.njit(cache=True, nogil=True)
def grow_blob_inplace(grown: np.ndarray, allowed: np.ndarray, points: np.ndarray, steps: int, max_gap: float) -> None:
    """Grow the bool mask ``grown`` in place by up to ``steps`` rings of 8-adjacent ``allowed`` pixels that
    continue its surface (see :func:`pickscan_tasks.candidates.grow_blob`).

    A pixel joins at step s when a pixel of step s-1's mask is 8-adjacent to it and either the pixel has no
    point, or the neighbour has one within ``max_gap`` metres of the pixel's (float32 arithmetic). Only the
    previous step's new pixels can add one (a pixel next to an older one would have joined already), so each
    step visits the last ring only.

    Args:
        grown: (h,w) bool, updated; allowed: (h,w) bool; points: (h,w,3) float32, NaN without depth.
    """
    h, w = grown.shape
    limit = np.float32(max_gap * max_gap)
    frontier = np.empty(h * w, np.int64)
    ring = np.empty(h * w, np.int64)
    n_frontier = 0
    for v in range(h):
        for u in range(w):
            if grown[v, u]:
                frontier[n_frontier] = v * w + u
                n_frontier += 1
    for _ in range(steps):
        n_ring = 0
        for k in range(n_frontier):
            qv, qu = frontier[k] // w, frontier[k] % w
            q_has_point = np.isfinite(points[qv, qu, 2])
            for dv in range(-1, 2):
                pv = qv + dv
                if pv < 0 or pv >= h:
                    continue
                for du in range(-1, 2):
                    pu = qu + du
                    if pu < 0 or pu >= w or grown[pv, pu] or not allowed[pv, pu]:
                        continue
                    if not np.isfinite(points[pv, pu, 2]) or (q_has_point and _squared_gap32(points, pv, pu, qv, qu) <= limit):
                        grown[pv, pu] = True  # marks it for this step's other neighbours too: joins once
                        ring[n_ring] = pv * w + pu
                        n_ring += 1
        if n_ring == 0:
            break
        frontier, ring = ring, frontier
        n_frontier = n_ring


@numba.njit(cache=True, nogil=True)
def blob_boxes_into(labels: np.ndarray, points: np.ndarray, n_points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Per blob, the number of its pixels with a point and the axis-aligned bounding box of those points.

    Args:
        labels: (h,w) int32, 0 = background, blobs 1..K.
        points: (h,w,3) float32 world points, NaN without depth (a pixel has a point when x, y, z are finite).
        n_points: (K+1,) int64, filled (entry 0 unused, left 0).
        lo, hi: (K+1,3) float32, filled with the per-blob minimum and maximum (+inf / -inf for a blob
            without points).
    """
    n_points[:] = 0
    lo[:] = np.inf
    hi[:] = -np.inf
    h, w = labels.shape
    for v in range(h):
        for u in range(w):
            b = labels[v, u]
            if b <= 0 or b >= n_points.shape[0]:  # background (or a label beyond K: ignored)
                continue
            x, y, z = points[v, u, 0], points[v, u, 1], points[v, u, 2]
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
                continue
            n_points[b] += 1
            lo[b, 0], lo[b, 1], lo[b, 2] = min(lo[b, 0], x), min(lo[b, 1], y), min(lo[b, 2], z)
            hi[b, 0], hi[b, 1], hi[b, 2] = max(hi[b, 0], x), max(hi[b, 1], y), max(hi[b, 2], z)


@numba.njit(cache=True, nogil=True)
def _root(parent: np.ndarray, a: int) -> int:
    while parent[a] != a:
        parent[a] = parent[parent[a]]  # path halving
        a = parent[a]
    return a


@numba.njit(cache=True, nogil=True)
def label_blobs_into(mask: np.ndarray, eight: bool, min_area: int, labels: np.ndarray) -> int:
    """Connected components of ``mask`` with at least ``min_area`` pixels, numbered 1..K in raster order of
    each component's first pixel (scipy's ``ndimage.label`` order), written into ``labels``.

    Two passes with a union-find over provisional labels, then one that counts and one that numbers.

    Args:
        mask: (h,w) bool.
        eight: 8-connectivity (edges and corners) if True, else 4 (edges only).
        labels: (h,w) int32, filled (0 = background or a dropped component).

    Returns:
        K.
    """
    h, w = mask.shape
    parent = np.empty(h * w + 1, np.int32)
    provisional = 0
    for v in range(h):
        for u in range(w):
            labels[v, u] = 0
            if not mask[v, u]:
                continue
            best = 0
            for dv, du in ((0, -1), (-1, 0), (-1, -1), (-1, 1)):
                if not eight and dv != 0 and du != 0:
                    continue
                nv, nu = v + dv, u + du
                if nv < 0 or nu < 0 or nu >= w:
                    continue
                other = labels[nv, nu]
                if other == 0:
                    continue
                other = _root(parent, other)
                if best == 0:
                    best = other
                elif other != best:
                    lo_, hi_ = min(best, other), max(best, other)
                    parent[hi_] = lo_
                    best = lo_
            if best == 0:
                provisional += 1
                parent[provisional] = provisional
                best = provisional
            labels[v, u] = best
    area = np.zeros(provisional + 1, np.int64)
    for v in range(h):
        for u in range(w):
            if labels[v, u]:
                r = _root(parent, labels[v, u])
                labels[v, u] = r
                area[r] += 1
    final = np.full(provisional + 1, -1, np.int32)  # -1: not numbered yet
    count = 0
    for v in range(h):
        for u in range(w):
            r = labels[v, u]
            if r == 0:
                continue
            if final[r] < 0:
                if area[r] >= min_area:
                    count += 1
                    final[r] = count
                else:
                    final[r] = 0
            labels[v, u] = final[r]
    return count


@numba.njit(cache=True, nogil=True)
def arm_seed_into(ycc: np.ndarray, log_odds: np.ndarray, luma_levels: int, chroma_levels: int, threshold: np.float32, distance: np.ndarray, rho: np.float32, table: np.ndarray, out: np.ndarray) -> None:
    """The arm's seed pixels of one frame: arm-coloured, off the known scene and not the table.

    A pixel is arm-coloured when the log-odds of its colour bin (:func:`colour_bins_into`) exceed
    ``threshold``, and off the scene unless its distance to the initial cloud is below ``rho`` (no depth is
    off the scene). Comparisons are float32 against float32 thresholds, as numpy makes them.

    Args:
        ycc: (h*w,3) uint8 YCrCb pixels in raster order.
        log_odds: (L*C*C,) float32 per colour bin.
        distance: (h,w) float32 metres, NaN without depth.
        table: (h,w) bool table pixels, or (0,0) for no table.
        out: (h,w) bool, filled.
    """
    h, w = distance.shape
    has_table = table.shape[0] > 0
    for v in range(h):
        for u in range(w):
            n = v * w + u
            y = np.int32(ycc[n, 0]) * luma_levels // 256
            cr = np.int32(ycc[n, 1]) * chroma_levels // 256
            cb = np.int32(ycc[n, 2]) * chroma_levels // 256
            on_scene = distance[v, u] < rho  # NaN compares false: off the scene
            out[v, u] = log_odds[(y * chroma_levels + cr) * chroma_levels + cb] > threshold and not on_scene and not (has_table and table[v, u])


@numba.njit(cache=True, nogil=True)
def masked_label_counts_into(labels: np.ndarray, mask: np.ndarray, out: np.ndarray) -> None:
    """``out[l]`` += the number of pixels labelled ``l`` where ``mask`` is true (``np.bincount(labels[mask])``).

    Args:
        labels: (h,w) int32 component labels in ``0 .. len(out) - 1``.
        mask: (h,w) bool.
        out: (n,) int64, added to.
    """
    h, w = labels.shape
    for v in range(h):
        for u in range(w):
            if mask[v, u]:
                out[labels[v, u]] += 1


@numba.njit(cache=True, nogil=True)
def kept_labels_into(labels: np.ndarray, mask: np.ndarray, keep: np.ndarray, distance: np.ndarray, rho: np.float32, out: np.ndarray) -> bool:
    """``out = mask & keep[labels]``, and whether a kept pixel is off the scene (distance at least ``rho``; NaN,
    no depth, is not).

    Args:
        labels: (h,w) int32 component labels; mask: (h,w) bool; keep: (n,) bool per label.
        distance: (h,w) float32 metres, NaN without depth.
        out: (h,w) bool, filled.
    """
    h, w = labels.shape
    moving = False
    for v in range(h):
        for u in range(w):
            kept = mask[v, u] and keep[labels[v, u]]
            out[v, u] = kept
            if kept and distance[v, u] >= rho:
                moving = True
    return moving


@numba.njit(cache=True, nogil=True)
def plane_pixels_into(depth: np.ndarray, rows: np.ndarray, columns: np.ndarray, offset: np.float32, tolerance: np.float32, out: np.ndarray) -> None:
    """``out[v,u] = |depth[v,u] * (rows[v] + columns[u]) + offset| < tolerance`` in float32 (NaN depth: False):
    a plane's pixels from the depth alone (see :meth:`pickscan_tasks.arm.TablePlane.pixels`).

    Args:
        depth: (h,w) float32 metres; rows: (h,) float32; columns: (w,) float32; out: (h,w) bool, filled.
    """
    h, w = depth.shape
    for v in range(h):
        for u in range(w):
            out[v, u] = abs(depth[v, u] * (rows[v] + columns[u]) + offset) < tolerance


@numba.njit(cache=True, nogil=True)
def float_bits_to_half_bits_into(bits: np.ndarray, out: np.ndarray) -> None:
    """IEEE float32 -> float16 by bits, rounding to nearest even, as numpy's ``astype(np.float16)``.

    numpy casts to and from float16 one element at a time in software: 0.27 ms for a 256x192 frame, a tenth of
    the moving-distance step's work on it; this loop takes 0.03 ms. Overflow gives infinity, NaN stays NaN.

    Args:
        bits: (N,) uint32, the float32 values' bits (``values.view(np.uint32)``).
        out: (N,) uint16, filled with the float16 bits.
    """
    for n in range(bits.shape[0]):
        f = np.uint32(bits[n])
        sign = np.uint32((f >> np.uint32(16)) & np.uint32(0x8000))
        f_exp = f & np.uint32(0x7F800000)
        f_sig = f & np.uint32(0x007FFFFF)
        if f_exp >= np.uint32(0x47800000):  # overflow, infinity or NaN
            if f_exp == np.uint32(0x7F800000) and f_sig != 0:
                h = np.uint32(0x7C00) + (f_sig >> np.uint32(13))
                if h == np.uint32(0x7C00):
                    h += np.uint32(1)  # a NaN whose payload is in the dropped bits stays NaN
                out[n] = np.uint16(sign + h)
            else:
                out[n] = np.uint16(sign + np.uint32(0x7C00))
            continue
        if f_exp <= np.uint32(0x38000000):  # a float16 subnormal, or zero
            if f_exp < np.uint32(0x33000000):
                out[n] = np.uint16(sign)
                continue
            e = f_exp >> np.uint32(23)
            s = (np.uint32(0x00800000) + f_sig) >> (np.uint32(113) - e)
            if (s & np.uint32(0x3FFF)) != np.uint32(0x1000) or (f & np.uint32(0x7FF)) != 0:
                s += np.uint32(0x1000)
            out[n] = np.uint16(sign + (s >> np.uint32(13)))
            continue
        h_exp = (f_exp - np.uint32(0x38000000)) >> np.uint32(13)
        if (f_sig & np.uint32(0x3FFF)) != np.uint32(0x1000):
            f_sig += np.uint32(0x1000)
        out[n] = np.uint16(sign + (f_sig >> np.uint32(13)) + h_exp)  # a carry into the exponent is right


@numba.njit(cache=True, nogil=True)
def half_bits_to_float_bits_into(bits: np.ndarray, out: np.ndarray) -> None:
    """IEEE float16 -> float32 by bits (exact), as numpy's ``astype(np.float32)``.

    Args:
        bits: (N,) uint16 (``values.view(np.uint16)``); out: (N,) uint32, filled with the float32 bits.
    """
    for n in range(bits.shape[0]):
        h = np.uint32(bits[n])
        sign = (h & np.uint32(0x8000)) << np.uint32(16)
        h_exp = h & np.uint32(0x7C00)
        if h_exp == 0:  # zero or subnormal
            h_sig = h & np.uint32(0x03FF)
            if h_sig == 0:
                out[n] = sign
                continue
            h_sig <<= np.uint32(1)
            shift = np.uint32(0)
            while (h_sig & np.uint32(0x0400)) == 0:
                h_sig <<= np.uint32(1)
                shift += np.uint32(1)
            out[n] = sign + ((np.uint32(112) - shift) << np.uint32(23)) + ((h_sig & np.uint32(0x03FF)) << np.uint32(13))
        elif h_exp == np.uint32(0x7C00):  # infinity or NaN
            out[n] = sign + np.uint32(0x7F800000) + ((h & np.uint32(0x03FF)) << np.uint32(13))
        else:
            out[n] = sign + (((h & np.uint32(0x7FFF)) + np.uint32(0x1C000)) << np.uint32(13))


#: Marks an empty slot of a voxel hash table (voxel keys are never negative).
EMPTY_KEY = -1

#: Columns of a voxel hash table's rows (int64; the statistics are float64 through ``table.view(np.float64)``):
#: one row is one 64-byte cache line, so a point's voxel costs one memory access.
VOXEL_KEY, VOXEL_LAST_FRAME, VOXEL_LOCAL, VOXEL_SUM_X, VOXEL_POINTS, VOXEL_VIEWS, VOXEL_COLUMNS = 0, 1, 2, 3, 6, 7, 8


@numba.njit(cache=True, nogil=True)
def _hash_shift(table: np.ndarray) -> np.uint64:
    """64 minus log2 of the table's (power-of-two) number of rows: Fibonacci hashing keeps the product's top bits."""
    bits = 0
    while (1 << bits) < table.shape[0]:
        bits += 1
    return np.uint64(64 - bits)


@numba.njit(cache=True, nogil=True)
def _slot_of(key: np.int64, table: np.ndarray, shift: np.uint64) -> int:
    """The row holding ``key`` in an open-addressing table (linear probing, power-of-two size, ``shift`` from
    :func:`_hash_shift`), or the empty row where it belongs."""
    mask = np.uint64(table.shape[0] - 1)
    slot = ((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> shift) & mask
    while table[slot, VOXEL_KEY] != key and table[slot, VOXEL_KEY] != EMPTY_KEY:
        slot = (slot + np.uint64(1)) & mask
    return np.int64(slot)


@numba.njit(cache=True, nogil=True)
def voxel_frame_into(points: np.ndarray, voxel: np.float32, key_offset: int, key_bits: int, frame: int, table: np.ndarray, values: np.ndarray, frame_slots: np.ndarray, frame_stats: np.ndarray) -> int:
    """Fuse one frame's points into a voxel hash table, exactly as per-frame ``np.unique`` + ``np.bincount``
    followed by a merge in frame order would: each voxel's frame sum is accumulated in the frame's point order
    (float64), then added to the voxel's running sum; the voxel's view count grows by one per frame.

    A point's voxel key packs ``floor(p / voxel)`` (in float32) plus ``key_offset`` for x, y and z, ``key_bits``
    bits each, x highest: cells of size ``voxel`` aligned at the origin.

    Args:
        points: (N,3) float32; rows with a NaN or infinite coordinate are skipped.
        voxel: voxel size (float32, as numpy divides float32 points by it).
        frame: this frame's number, distinct from every earlier one (rows start with last frame -1).
        table: (C, VOXEL_COLUMNS) int64 rows (key ``EMPTY_KEY`` where free); C a power of two holding N more
            keys at load <= 0.5 (N counts the finite rows only).
        values: ``table.view(np.float64)``: the sums of x, y, z, the point count and the frames that saw it.
        frame_slots: (N,) int64 scratch; frame_stats: (N,4) float64 scratch.

    Returns:
        The number of new voxels, or -1 when a point lies outside the key range (the frame is then partly
        added: the table is no longer of any use).
    """
    n = points.shape[0]
    limit = 1 << key_bits
    shift = _hash_shift(table)
    used = 0
    added = 0
    previous_key, slot = EMPTY_KEY, np.int64(0)
    for i in range(n):
        if not (np.isfinite(points[i, 0]) and np.isfinite(points[i, 1]) and np.isfinite(points[i, 2])):
            continue
        key = np.int64(0)
        for d in range(3):
            q = np.int64(np.floor(points[i, d] / voxel)) + key_offset
            if q < 0 or q >= limit:
                return -1
            key = (key << key_bits) | q
        if key != previous_key:  # neighbouring pixels often share a voxel: no lookup then
            slot = _slot_of(key, table, shift)
            previous_key = key
        if table[slot, VOXEL_KEY] == EMPTY_KEY:
            table[slot, VOXEL_KEY] = key
            table[slot, VOXEL_LAST_FRAME] = -1
            added += 1
        if table[slot, VOXEL_LAST_FRAME] != frame:
            table[slot, VOXEL_LAST_FRAME] = frame
            table[slot, VOXEL_LOCAL] = used
            frame_slots[used] = slot
            for c in range(4):
                frame_stats[used, c] = 0.0
            used += 1
        j = table[slot, VOXEL_LOCAL]
        for d in range(3):
            frame_stats[j, d] += np.float64(points[i, d])
        frame_stats[j, 3] += 1.0
    for j in range(used):
        slot = frame_slots[j]
        for c in range(4):
            values[slot, VOXEL_SUM_X + c] += frame_stats[j, c]
        values[slot, VOXEL_VIEWS] += 1.0
    return added


@numba.njit(cache=True, nogil=True)
def rehash_voxels_into(table: np.ndarray, new_table: np.ndarray) -> None:
    """Move every voxel row of one hash table into a larger, empty one (every key ``EMPTY_KEY``)."""
    shift = _hash_shift(new_table)
    for s in range(table.shape[0]):
        key = table[s, VOXEL_KEY]
        if key == EMPTY_KEY:
            continue
        slot = _slot_of(key, new_table, shift)
        for c in range(table.shape[1]):
            new_table[slot, c] = table[s, c]


@numba.njit(cache=True, nogil=True)
def _nearest_in_cell(qx: float, qy: float, qz: float, points: np.ndarray, first: int, stop: int, best: float, found: int) -> tuple[float, int]:
    """The nearest of ``points[first:stop]`` if closer than ``best`` (squared), else ``(best, found)``."""
    for n in range(first, stop):
        dx = qx - np.float64(points[n, 0])
        dy = qy - np.float64(points[n, 1])
        dz = qz - np.float64(points[n, 2])
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best:
            best = d2
            found = n
    return best, found


@numba.njit(cache=True, nogil=True)
def _nearest_within(qx: float, qy: float, qz: float, points: np.ndarray, cell_start: np.ndarray, dims: np.ndarray, origin: np.ndarray, cell: float, bound: float) -> tuple[float, int]:
    """``(squared distance, row)`` of the nearest of ``points`` with squared distance under ``bound`` to the
    (finite) query, ``(bound, -1)`` when there is none; the query's own cell first, then each of the 26 around
    it whose box is nearer than the best so far (see :func:`nearest_within_into`)."""
    X, Y, Z = dims[0], dims[1], dims[2]
    best = bound
    found = -1
    fx = (qx - origin[0]) / cell
    fy = (qy - origin[1]) / cell
    fz = (qz - origin[2]) / cell
    ci, cj, ck = int(np.floor(fx)), int(np.floor(fy)), int(np.floor(fz))
    if 0 <= ci < X and 0 <= cj < Y and 0 <= ck < Z:
        c = (ci * Y + cj) * Z + ck
        best, found = _nearest_in_cell(qx, qy, qz, points, cell_start[c], cell_start[c + 1], best, found)
    for i in range(max(ci - 1, 0), min(ci + 2, X)):
        gx = max(i - fx, 0.0, fx - (i + 1)) * cell  # distance from the query to cell i's slab
        for j in range(max(cj - 1, 0), min(cj + 2, Y)):
            gy = max(j - fy, 0.0, fy - (j + 1)) * cell
            row = (i * Y + j) * Z
            for k in range(max(ck - 1, 0), min(ck + 2, Z)):
                if i == ci and j == cj and k == ck:
                    continue
                gz = max(k - fz, 0.0, fz - (k + 1)) * cell
                if gx * gx + gy * gy + gz * gz < best:
                    best, found = _nearest_in_cell(qx, qy, qz, points, cell_start[row + k], cell_start[row + k + 1], best, found)
    return best, found


@numba.njit(cache=True, nogil=True)
def nearest_within_into(queries: np.ndarray, points: np.ndarray, cell_start: np.ndarray, dims: np.ndarray, origin: np.ndarray, cell: float, radius: float, dist: np.ndarray, index: np.ndarray) -> None:
    """Nearest of ``points`` strictly closer than ``radius`` to each query, among the 27 cells around the query's.

    The points are sorted by cell (cells of ``cell`` >= ``radius`` metres, raster order with the last axis
    fastest); cell c's points are ``points[cell_start[c]:cell_start[c + 1]]``. The query's own cell is searched
    first, and a neighbouring cell only when its box is nearer than the best point so far
    (:func:`_nearest_within`, which :func:`point_to_plane_system_into` searches with too). Squared distances are
    summed in float64 over the axes in order, as ``scipy.spatial.cKDTree`` does, so the point found is the tree's.

    Args:
        queries: (M,3) float64, rows with a NaN find nothing.
        points: (N,3) float32, sorted by cell.
        cell_start: (X*Y*Z+1,) int64.
        dims: (3,) int64 grid shape (X, Y, Z).
        origin: (3,) float64 corner of cell (0,0,0).
        cell, radius: metres.
        dist: (M,) float64 out: the distance, inf where there is none within ``radius``.
        index: (M,) int64 out: the row in ``points``, N where there is none.
    """
    bound = radius * radius
    for m in range(queries.shape[0]):
        qx, qy, qz = queries[m, 0], queries[m, 1], queries[m, 2]
        best, found = bound, -1
        if np.isfinite(qx) and np.isfinite(qy) and np.isfinite(qz):
            best, found = _nearest_within(qx, qy, qz, points, cell_start, dims, origin, cell, bound)
        if found >= 0:
            dist[m] = np.sqrt(best)
            index[m] = found
        else:
            dist[m] = np.inf
            index[m] = points.shape[0]


@numba.njit(cache=True, nogil=True)
def _huber_weight(r: float, huber: float) -> float:
    """The Huber weight of residual ``r``: 1 within ``huber`` of 0, ``huber / |r|`` beyond."""
    return 1.0 if abs(r) <= huber else huber / abs(r)


@numba.njit(cache=True, nogil=True)
def _add_point_to_plane_pair(qx: float, qy: float, qz: float, nx: float, ny: float, nz: float, r: float, huber: float, J: np.ndarray, A: np.ndarray, b: np.ndarray) -> None:
    """Add one pair's Huber-weighted point-to-plane row to the upper triangle of ``A`` and to ``b``: point q, the
    target's normal n, residual ``r = (q - p) . n``, ``J = [q x n, n]`` (``J`` is scratch, (6,))."""
    w = _huber_weight(r, huber)
    J[0] = qy * nz - qz * ny
    J[1] = qz * nx - qx * nz
    J[2] = qx * ny - qy * nx
    J[3], J[4], J[5] = nx, ny, nz
    for u in range(6):
        b[u] -= w * J[u] * r
        for v in range(u, 6):
            A[u, v] += w * J[u] * J[v]


@numba.njit(cache=True, nogil=True)
def point_to_plane_system_into(source: np.ndarray, pose: np.ndarray, points: np.ndarray, normals: np.ndarray, cell_start: np.ndarray, dims: np.ndarray, origin: np.ndarray, cell: float, radius: float, huber: float, A: np.ndarray, b: np.ndarray) -> int:
    """One Gauss-Newton step's normal equations of robust point-to-plane ICP, in one pass over the points.

    Each source point moved by ``pose`` is matched to its nearest target point closer than ``radius`` (the
    search of :func:`nearest_within_into`, :func:`_nearest_within`); a match with residual ``r = (p - q) . n``
    adds ``w J^T J`` to ``A`` and ``-w J r`` to ``b``, with ``J = [p x n, n]`` (the derivative for a left
    perturbation (omega, t)) and the Huber weight ``w = 1`` for ``|r| <= huber``, else ``huber / |r|``.

    Args:
        source: (N,3) float64 points in the moving frame.
        pose: (4,4) float64, the current moving-to-target transform.
        points, normals: (M,3) float32 target points sorted by cell and their unit normals in the same order.
        cell_start, dims, origin, cell: the cell grid of ``points`` (see :func:`nearest_within_into`).
        radius: correspondence distance, metres.
        huber: metres.
        A: (6,6) float64 out.
        b: (6,) float64 out.

    Returns:
        The number of source points with a match.
    """
    bound = radius * radius
    A[:] = 0.0
    b[:] = 0.0
    matches = 0
    J = np.empty(6)
    for m in range(source.shape[0]):
        sx, sy, sz = source[m, 0], source[m, 1], source[m, 2]
        qx = pose[0, 0] * sx + pose[0, 1] * sy + pose[0, 2] * sz + pose[0, 3]
        qy = pose[1, 0] * sx + pose[1, 1] * sy + pose[1, 2] * sz + pose[1, 3]
        qz = pose[2, 0] * sx + pose[2, 1] * sy + pose[2, 2] * sz + pose[2, 3]
        if not (np.isfinite(qx) and np.isfinite(qy) and np.isfinite(qz)):
            continue
        best, found = _nearest_within(qx, qy, qz, points, cell_start, dims, origin, cell, bound)
        if found < 0:
            continue
        matches += 1
        nx, ny, nz = np.float64(normals[found, 0]), np.float64(normals[found, 1]), np.float64(normals[found, 2])
        r = (qx - np.float64(points[found, 0])) * nx + (qy - np.float64(points[found, 1])) * ny + (qz - np.float64(points[found, 2])) * nz
        _add_point_to_plane_pair(qx, qy, qz, nx, ny, nz, r, huber, J, A, b)
    for u in range(6):
        for v in range(u):
            A[u, v] = A[v, u]
    return matches


@numba.njit(cache=True, nogil=True)
def paired_icp_system_into(x: np.ndarray, index: np.ndarray, target: np.ndarray, normals: np.ndarray, huber: float, point_weight: float, A: np.ndarray, b: np.ndarray) -> int:
    """One Gauss-Newton step's normal equations of the tracker's ICP (point-to-plane, Huber-weighted, plus
    ``point_weight`` times point-to-point), from pairs already found, in one pass over them.

    A pair (``x[m]``, ``target[index[m]]``, normal ``n``) with ``r = (x - y) . n`` adds ``w J^T J`` and ``-w J r``
    with ``J = [x x n, n]`` and the Huber weight ``w`` (1 for ``|r| <= huber``, else ``huber / |r|``); its
    point-to-point residual ``e = x - y`` adds ``point_weight`` times ``G^T G`` and ``-G^T e`` with
    ``G = [-[x]_x, I]`` (the derivative of ``x + omega x x + t``, a left perturbation (omega, t)).

    Args:
        x: (N,3) float64 model points at the current pose, camera frame.
        index: (N,) int64 row of each one's target, ``len(target)`` where it has none.
        target: (M,3) float32 or float64 points.
        normals: (M,3) float64 unit normals (zeros: point term only).
        huber: metres.
        point_weight: weight of the point-to-point residual.
        A: (6,6) float64 out.
        b: (6,) float64 out.

    Returns:
        The number of pairs.
    """
    A[:] = 0.0
    b[:] = 0.0
    J = np.empty(6)
    pairs = 0
    sxx = np.zeros((3, 3))  # sum of x x^T
    s = np.zeros(3)  # sum of x
    cross = np.zeros(3)  # sum of x x e
    esum = np.zeros(3)  # sum of e
    M = target.shape[0]
    for m in range(x.shape[0]):
        j = index[m]
        if j >= M:
            continue
        pairs += 1
        px, py, pz = x[m, 0], x[m, 1], x[m, 2]
        ex, ey, ez = px - np.float64(target[j, 0]), py - np.float64(target[j, 1]), pz - np.float64(target[j, 2])
        nx, ny, nz = normals[j, 0], normals[j, 1], normals[j, 2]
        r = ex * nx + ey * ny + ez * nz
        _add_point_to_plane_pair(px, py, pz, nx, ny, nz, r, huber, J, A, b)
        sxx[0, 0] += px * px
        sxx[0, 1] += px * py
        sxx[0, 2] += px * pz
        sxx[1, 1] += py * py
        sxx[1, 2] += py * pz
        sxx[2, 2] += pz * pz
        s[0] += px
        s[1] += py
        s[2] += pz
        cross[0] += py * ez - pz * ey
        cross[1] += pz * ex - px * ez
        cross[2] += px * ey - py * ex
        esum[0] += ex
        esum[1] += ey
        esum[2] += ez
    sxx[1, 0], sxx[2, 0], sxx[2, 1] = sxx[0, 1], sxx[0, 2], sxx[1, 2]
    trace = sxx[0, 0] + sxx[1, 1] + sxx[2, 2]
    # sum of G^T G = [[sum |x|^2 I - x x^T, [s]_x], [[s]_x^T, n I]]; upper triangle only, mirrored below
    for u in range(3):
        for v in range(u, 3):
            A[u, v] += point_weight * ((trace if u == v else 0.0) - sxx[u, v])
        A[u + 3, u + 3] += point_weight * pairs
        b[u] -= point_weight * cross[u]
        b[u + 3] -= point_weight * esum[u]
    A[0, 4] -= point_weight * s[2]
    A[0, 5] += point_weight * s[1]
    A[1, 3] += point_weight * s[2]
    A[1, 5] -= point_weight * s[0]
    A[2, 3] -= point_weight * s[1]
    A[2, 4] += point_weight * s[0]
    for u in range(6):
        for v in range(u):
            A[u, v] = A[v, u]
    return pairs


@numba.njit(cache=True, nogil=True)
def zbuffer_into(points_cam: np.ndarray, K: np.ndarray, w: int, zbuf: np.ndarray, pixel: np.ndarray) -> None:
    """Z-buffer of camera-frame points: each point's nearest pixel (``storage.geometry.nearest_pixels``: rounded
    half to even, in front of the camera beyond 1 cm, inside the image) keeps the smallest depth that falls in it.

    Args:
        points_cam: (N,3) float64 camera-frame points (OpenCV axes), metres; NaN rows fall nowhere.
        K: (3,3) float64 intrinsics.
        w: image width; the height is ``len(zbuf) // w``.
        zbuf: (h*w,) float32 or float64, in and out: lowered to the nearest depth per pixel (fill it with inf).
        pixel: (N,) int64 out: each point's pixel ``v * w + u``, -1 where it falls outside.
    """
    h = zbuf.shape[0] // w
    for m in range(points_cam.shape[0]):
        z = points_cam[m, 2]
        pixel[m] = -1
        if not z > 0.01:
            continue
        u = np.rint(K[0, 0] * points_cam[m, 0] / z + K[0, 2])
        v = np.rint(K[1, 1] * points_cam[m, 1] / z + K[1, 2])
        if not (u >= 0 and u < w and v >= 0 and v < h):
            continue
        p = int(v) * w + int(u)
        pixel[m] = p
        old = zbuf[p]
        zbuf[p] = z  # cast to the buffer's type, then compared in it
        if zbuf[p] > old:
            zbuf[p] = old


@numba.njit(cache=True, nogil=True)
def _bilinear(image: np.ndarray, u0: int, v0: int, fu: float, fv: float) -> float:
    return ((1.0 - fv) * ((1.0 - fu) * image[v0, u0] + fu * image[v0, u0 + 1])
            + fv * ((1.0 - fu) * image[v0 + 1, u0] + fu * image[v0 + 1, u0 + 1]))


@numba.njit(cache=True, nogil=True)
def photometric_system_add(x: np.ndarray, index: np.ndarray, M: int, intensity: np.ndarray, image: np.ndarray, grad_u: np.ndarray, grad_v: np.ndarray, K: np.ndarray, huber: float, weight: float, A: np.ndarray, b: np.ndarray) -> int:
    """Add the photometric residual of the paired model points to one Gauss-Newton step's normal equations
    (direct image alignment, as in dense RGB-D odometry).

    A model point ``x`` (camera frame) with intensity ``c`` projects to ``(u, v) = (fx X/Z + cx, fy Y/Z + cy)``
    (pixel centres at integers, as ``storage.geometry.nearest_pixels``); its residual is ``r = I(u, v) - c``
    with ``I`` sampled bilinearly. Its derivative by ``x`` is ``g = (gu fx / Z, gv fy / Z, -(gu fx X + gv fy Y) / Z^2)``
    (``gu``, ``gv`` the image's gradient per pixel there), so ``J = [x x g, g]`` for a left perturbation
    (omega, t); the pair adds ``weight w J^T J`` to ``A`` and ``-weight w J r`` to ``b`` with the Huber weight
    ``w`` (1 for ``|r| <= huber``, else ``huber / |r|``). Only points with a geometric pair count (the others
    may project onto the background), and only those whose four neighbouring pixels are inside the image.

    Args:
        x: (N,3) float64 model points at the current pose, camera frame (OpenCV axes), metres.
        index: (N,) int64 row of each one's geometric pair, ``M`` where it has none.
        M: number of target points.
        intensity: (N,) float64 model intensities, the image's units.
        image, grad_u, grad_v: (h,w) float64 intensity image and its gradients along columns and rows, per pixel.
        K: (3,3) float64 intrinsics of ``image``.
        huber: intensity units.
        weight: weight of the photometric residual against the geometric ones (squared units: metres^2 per
            intensity^2).
        A: (6,6) float64, in and out (symmetric; both triangles updated).
        b: (6,) float64, in and out.

    Returns:
        The number of points that added a row.
    """
    h, w = image.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    J = np.empty(6)
    rows = 0
    for m in range(x.shape[0]):
        if index[m] >= M:
            continue
        X, Y, Z = x[m, 0], x[m, 1], x[m, 2]
        if not Z > 0.01:
            continue
        u = fx * X / Z + cx
        v = fy * Y / Z + cy
        if not (u >= 0.0 and u < w - 1 and v >= 0.0 and v < h - 1):
            continue
        u0, v0 = int(u), int(v)
        fu, fv = u - u0, v - v0
        r = _bilinear(image, u0, v0, fu, fv) - intensity[m]
        gu = _bilinear(grad_u, u0, v0, fu, fv)
        gv = _bilinear(grad_v, u0, v0, fu, fv)
        gx = gu * fx / Z
        gy = gv * fy / Z
        gz = -(gu * fx * X + gv * fy * Y) / (Z * Z)
        J[0] = Y * gz - Z * gy
        J[1] = Z * gx - X * gz
        J[2] = X * gy - Y * gx
        J[3], J[4], J[5] = gx, gy, gz
        s = weight * _huber_weight(r, huber)
        rows += 1
        for p in range(6):
            b[p] -= s * J[p] * r
            for q in range(6):
                A[p, q] += s * J[p] * J[q]
    return rows
