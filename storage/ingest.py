"""Streaming a capture into a new scan store, atomically."""

from __future__ import annotations

import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np

from storage.capture import Capture
from storage.store import CODE_VERSION, INPUT_GROUP, ScanStore, replace_directory


def ingest_to_store(
    capture: Capture,
    out: Path,
    *,
    chunk_frames: int,
    input_fingerprint: str,
    params: dict,
    progress: Callable[[int], None] | None = None,
) -> ScanStore:
    """Decode every frame of ``capture`` into a new store at ``out``, replacing what is there.

    The store is built in a hidden folder beside ``out`` and moved into place only after its ``input`` group
    is marked complete, so ``out`` is never a half-written store, even if the process is killed or a frame is
    bad halfway through. Memory is bounded by two chunks of decoded frames.

    Args:
        capture: an opened capture.
        out: the store path to create.
        chunk_frames: frames per zarr chunk (and per decoding batch).
        input_fingerprint: recorded in the ``input`` group; identifies the source and the parameters.
        params: the ingest parameters, recorded in the ``input`` group.
        progress: called with the number of frames written after each chunk.
    """
    out = Path(out)
    info = capture.info
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:12]}"
    try:
        store = ScanStore.create(
            tmp,
            num_frames=info.num_frames,
            height=info.height,
            width=info.width,
            chunk_frames=chunk_frames,
            has_confidence=info.has_confidence,
            has_masks=info.has_masks,
            num_imu=None if info.imu is None else len(info.imu),
        )
        g = store.input
        valid = np.zeros(info.num_frames, dtype=np.float64)
        for chunk in capture.iter_chunks(chunk_frames):
            sl = slice(chunk.start, chunk.start + len(chunk))
            g["rgb"][sl] = chunk.rgb
            g["depth"][sl] = chunk.depth
            if chunk.confidence is not None:
                g["confidence"][sl] = chunk.confidence
            if chunk.masks is not None:
                g["object_masks"][sl] = chunk.masks
            valid[sl] = np.isfinite(chunk.depth).mean(axis=(1, 2))
            if progress is not None:
                progress(len(chunk))
        g["K"][...] = info.K
        if info.poses is not None:
            g["poses"][...] = info.poses
        g["timestamps"][...] = info.timestamps
        if info.imu is not None:
            g["imu"][...] = info.imu
        g.attrs.update(
            {
                "params": params,
                "code_version": CODE_VERSION,
                "input_fingerprint": input_fingerprint,
                "source": str(Path(info.path).resolve()),
                "layout": info.layout,
                "fps": info.fps,
                "has_poses": info.poses is not None,
                "has_masks": info.has_masks,
                "source_resolution": list(info.source_resolution),
                "depth_valid_fraction": round(float(valid.mean()), 6) if len(valid) else 0.0,
                "depth_valid_fraction_min_frame": int(valid.argmin()) if len(valid) else None,
                "reader": {k: v for k, v in info.extra.items() if isinstance(v, (str, int, float, bool, list, type(None)))},
            }
        )
        store.mark_complete(INPUT_GROUP)
        replace_directory(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ScanStore.open(out)
