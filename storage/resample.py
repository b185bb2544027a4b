"""Shrinking images by area averaging: OpenCV's ``INTER_AREA``, to the bit, three times faster at the
non-integer factors of a capture's colour images.

A Record3D capture's JPEGs are 720x960 and its depth maps 192x256: decoded at half size (480x360) the colour
images shrink by 1.875 to the depth's size, and OpenCV's general area path took 2.2 ms of the frame's 3.9 ms
of JPEG work there (clutter s0); this one takes 0.7 ms.
"""

from __future__ import annotations

import functools

import cv2
import numba
import numpy as np

__all__ = ["area_taps", "shrink_area"]


@functools.lru_cache(maxsize=16)
def area_taps(src: int, dst: int) -> tuple[np.ndarray, np.ndarray]:
    """The source pixels and weights of each destination pixel when ``src`` pixels shrink to ``dst``, as OpenCV
    computes them for ``INTER_AREA`` (``computeResizeAreaTab``): the pixels the destination cell covers, the
    partial ones at its two ends weighted by the part covered (skipped below 1e-3 of a pixel), the weights
    divided by the cell's width.

    Returns:
        ``(index, weight)``: (dst, taps) int64 source indices and float32 weights in increasing source order,
        padded with index 0 and weight 0.
    """
    if not 0 < dst <= src:
        raise ValueError(f"area taps shrink: need 0 < dst <= src, got src={src}, dst={dst}")
    scale = 1.0 / (dst / src)  # OpenCV's rounding: the inverse of its inverse scale
    rows: list[list[tuple[int, float]]] = []
    for d in range(dst):
        lo = d * scale
        hi = lo + scale
        first = min(int(np.ceil(lo)), src - 1)
        last = min(int(np.floor(hi)), src - 1)
        first = min(first, last)
        width = min(scale, src - lo)
        taps = []
        if first - lo > 1e-3:
            taps.append((first - 1, (first - lo) / width))
        taps.extend((s, 1.0 / width) for s in range(first, last))
        if hi - last > 1e-3:
            taps.append((last, min(min(hi - last, 1.0), width) / width))
        rows.append(taps)
    count = max(len(t) for t in rows)
    index = np.zeros((dst, count), np.int64)
    weight = np.zeros((dst, count), np.float32)
    for d, taps in enumerate(rows):
        for t, (s, w) in enumerate(taps):
            index[d, t], weight[d, t] = s, w
    return index, weight


@numba.njit(cache=True, nogil=True)
def _shrink_area_into(image: np.ndarray, row_index: np.ndarray, row_weight: np.ndarray, column_index: np.ndarray, column_weight: np.ndarray, out: np.ndarray) -> None:
    """Separable weighted sums in float32, rows of the source first, in OpenCV's order of additions, then
    rounded half to even and saturated, as ``cv2.resize(..., INTER_AREA)`` does for shrinking by a
    non-integer factor.

    Args:
        image: (h, w, c) uint8; out: (oh, ow, c) uint8; row_*: (oh, taps); column_*: (ow, taps).
    """
    h, w, ch = image.shape
    oh, ow, _ = out.shape
    n = ow * ch
    taps = column_index.shape[1]
    source = np.empty((taps, n), np.int64)
    weight = np.empty((taps, n), np.float32)
    for t in range(taps):
        for x in range(ow):
            for c in range(ch):
                source[t, x * ch + c] = column_index[x, t] * ch + c
                weight[t, x * ch + c] = column_weight[x, t]
    flat = image.reshape(h, w * ch)
    across = np.zeros((h, n), np.float32)
    for y in range(h):
        row = flat[y]
        acc = across[y]
        for t in range(taps):
            for k in range(n):
                acc[k] += weight[t, k] * np.float32(row[source[t, k]])
    sums = np.empty(n, np.float32)
    flat_out = out.reshape(oh, n)
    for y in range(oh):
        sums[:] = 0
        for t in range(row_index.shape[1]):
            beta = row_weight[y, t]
            src = across[row_index[y, t]]
            for k in range(n):
                sums[k] += beta * src[k]
        for k in range(n):
            flat_out[y, k] = np.uint8(min(np.float32(255), max(np.float32(0), np.rint(sums[k]))))


def shrink_area(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``cv2.resize(image, size, interpolation=cv2.INTER_AREA)`` for shrinking a uint8 image, equal to the bit.

    Args:
        image: (h, w) or (h, w, c) uint8.
        size: (width, height) of the result, each at most the image's.

    Returns:
        (height, width[, c]) uint8.
    """
    h, w = image.shape[:2]
    ow, oh = size
    if image.dtype != np.uint8 or not (0 < ow <= w and 0 < oh <= h):
        raise ValueError(f"shrink_area: a uint8 image shrunk, got {image.dtype} {w}x{h} -> {ow}x{oh}")
    if w % ow == 0 and h % oh == 0:  # integer factors: OpenCV's own fast path (integer sums), another rounding
        return cv2.resize(image, (ow, oh), interpolation=cv2.INTER_AREA)
    src = np.ascontiguousarray(image).reshape(h, w, -1)
    out = np.empty((oh, ow, src.shape[2]), np.uint8)
    _shrink_area_into(src, *area_taps(h, oh), *area_taps(w, ow), out)
    return out.reshape((oh, ow, *image.shape[2:]))
