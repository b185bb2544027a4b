"""Step 1: ingest a capture (``.r3d`` or folder) into a scan store."""

from __future__ import annotations

import functools
from pathlib import Path

from prefect import task

from pickscan_tasks.common import STEP_CACHE_POLICY, StoreRef, code_fingerprint
from pickscan_tasks.config import IngestParams
from pickscan_tasks.progress import frame_progress
from storage.errors import ScanInputError
from storage.fingerprint import fingerprint_paths, fingerprint_record
from storage.ingest import ingest_to_store
from storage.readers import open_capture
from storage.store import INPUT_GROUP, ScanStore, StoreError


def source_fingerprint(scan: Path, params: IngestParams) -> str:
    """Fingerprint of the capture's bytes (and its IMU sidecar, if named) together with the ingest parameters."""
    paths = [Path(scan)] + ([Path(params.imu)] if params.imu else [])
    if all(p.is_file() for p in paths):
        source = _files_fingerprint(tuple((str(p.absolute()), st.st_mtime_ns, st.st_size) for p, st in ((p, p.stat()) for p in paths)))
    else:  # a folder's own modification time does not follow its files' contents
        source = fingerprint_paths(paths)
    return fingerprint_record({"source": source, "params": params.model_dump(mode="json"), "code": code_fingerprint(__name__)})


@functools.lru_cache(maxsize=8)
def _files_fingerprint(versions: tuple[tuple[str, int, int], ...]) -> str:
    """:func:`fingerprint_paths` of files given as (path, modification time in ns, size), memoized: the command
    computes its capture's while Prefect's temporary server starts (:func:`flows.process_scan.prime`), and
    the ingest flow then finds it (0.6 s for a 560 MB capture)."""
    return fingerprint_paths([Path(path) for path, _, _ in versions])


def current_store_ref(out: Path, fingerprint: str) -> StoreRef | None:
    """The reference to ``out`` if it is a complete store ingested from exactly this source and parameters."""
    try:
        store = ScanStore.open(out, mode="r")
    except StoreError:
        return None
    if not store.step_is_complete(INPUT_GROUP, fingerprint):
        return None
    return StoreRef(store=str(out), group=INPUT_GROUP, fingerprint=fingerprint)


def ingest_capture(scan: Path, out: Path, params: IngestParams, fingerprint: str) -> StoreRef:
    """Read ``scan`` into a new store at ``out`` (replacing it), recording ``fingerprint`` in its input group."""
    options = dict(fps=params.fps, intrinsics=params.intrinsics, depth_scale=params.depth_scale, imu_path=params.imu)
    capture = open_capture(Path(scan), **options)
    try:
        with frame_progress(f"ingest {Path(scan).name}", capture.info.num_frames) as advance:
            ingest_to_store(
                capture,
                Path(out),
                chunk_frames=params.chunk_frames,
                input_fingerprint=fingerprint,
                params=params.model_dump(mode="json"),
                progress=advance,
            )
    finally:
        close = getattr(capture, "close", None)
        if close:
            close()
    return StoreRef(store=str(out), group=INPUT_GROUP, fingerprint=fingerprint)


@task(name="ingest", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json", retries=1, retry_delay_seconds=1, retry_condition_fn=lambda task, run, state: not _is_bad_input(state))
def ingest_task(scan: Path, out: Path, params: IngestParams, fingerprint: str) -> StoreRef:
    """Prefect wrapper of :func:`ingest_capture`; retried once for I/O errors, never for bad input."""
    return ingest_capture(scan, out, params, fingerprint)


def _is_bad_input(state) -> bool:
    try:
        state.result()
    except ScanInputError:
        return True
    except BaseException:
        return False
    return False
