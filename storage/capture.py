"""The common shape of every capture reader: metadata up front, frames streamed in chunks.

A reader validates everything it can from the capture's metadata when it is opened, then yields
:class:`FrameChunk` objects of decoded frames at the working resolution (the depth resolution), so that
memory is bounded by a chunk, not by the capture.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, TypeVar

import numpy as np


@dataclass(frozen=True)
class CaptureInfo:
    """Everything about a capture except its frames.

    Attributes:
        path: the capture file or folder.
        layout: reader name (``"record3d"``, ``"bundlesdf"``, ``"posed-folder"``).
        num_frames: T.
        height: working-resolution height h (rows), the depth image's.
        width: working-resolution width w (columns).
        K: (3,3) intrinsics at the working resolution.
        fps: nominal frame rate.
        timestamps: (T,) seconds, monotone non-decreasing.
        poses: (T,4,4) camera-to-world, OpenCV camera axes, metres; ``None`` when the capture has none.
        imu: (N,7) ``t, ax, ay, az, gx, gy, gz`` (s, m/s^2, rad/s) or ``None``.
        has_confidence: whether frames carry a 0/1/2 confidence map.
        has_masks: whether frames carry an object mask (BundleSDF folders).
        source_resolution: (width, height) of the RGB images before resizing.
        extra: small reader-specific facts worth keeping (stored as attributes).
    """

    path: Path
    layout: str
    num_frames: int
    height: int
    width: int
    K: np.ndarray
    fps: float
    timestamps: np.ndarray
    poses: np.ndarray | None
    imu: np.ndarray | None
    has_confidence: bool
    has_masks: bool
    source_resolution: tuple[int, int]
    extra: dict = field(default_factory=dict)


@dataclass
class FrameChunk:
    """Decoded frames ``start .. start+len-1`` at the working resolution.

    Attributes:
        start: index of the first frame.
        rgb: (n,h,w,3) uint8, RGB order.
        depth: (n,h,w) float32 metres, NaN where there is no depth.
        confidence: (n,h,w) uint8 in {0,1,2}, or ``None``.
        masks: (n,h,w) bool, or ``None``.
    """

    start: int
    rgb: np.ndarray
    depth: np.ndarray
    confidence: np.ndarray | None = None
    masks: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.rgb)


class Capture(Protocol):
    """What every reader provides."""

    info: CaptureInfo

    def iter_chunks(self, chunk_frames: int) -> Iterator[FrameChunk]:
        """Yield consecutive chunks of at most ``chunk_frames`` frames, covering every frame once."""
        ...


T = TypeVar("T")
R = TypeVar("R")


def default_workers() -> int:
    """Decoder threads: one per core the process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def parallel_map(fn: Callable[[T], R], items: Sequence[T], pool: ThreadPoolExecutor | None) -> list[R]:
    """``[fn(x) for x in items]``, in a thread pool when one is given (decoders release the GIL)."""
    if pool is None or len(items) < 2:
        return [fn(x) for x in items]
    return list(pool.map(fn, items))


def sanitize_depth(depth: np.ndarray) -> np.ndarray:
    """Float32 metres with every missing value (NaN, inf, <= 0) as NaN."""
    depth = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(np.nan))
