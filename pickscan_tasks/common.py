"""What every task wrapper shares: the reference it passes on, and its cache policy."""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import zarr
from prefect.cache_policies import INPUTS, TASK_SOURCE
from pydantic import BaseModel, ConfigDict

from storage.store import ScanStore

def _code_fingerprint() -> str:
    """Hash of every source file of the algorithm and storage packages. Prefect's TASK_SOURCE sees only a task
    function's own text, not the helpers it calls; this makes any code change invalidate cached steps."""
    from storage.fingerprint import fingerprint_paths

    root = Path(__file__).resolve().parent.parent
    files = sorted(p for pkg in ("pickscan_tasks", "storage") for p in (root / pkg).rglob("*.py"))
    return fingerprint_paths(files)


CODE_FINGERPRINT = _code_fingerprint()

#: Keyed on the task's inputs and its source code, never on the run id, so that a second run with the
#: same inputs is served from the cache. Inputs are small (paths, fingerprints, parameter objects).
STEP_CACHE_POLICY = INPUTS + TASK_SOURCE


class StoreRef(BaseModel):
    """A small, JSON-serialisable pointer to a step's output in a scan store; what tasks return and persist.

    Attributes:
        store: path of the scan store.
        group: the step group inside it.
        fingerprint: the ``input_fingerprint`` recorded in that group (identifies inputs and parameters).
    """

    model_config = ConfigDict(frozen=True)

    store: str
    group: str
    fingerprint: str


#: The step group whose ``poses`` (T,4,4) every later step works with (the capture's, or estimated).
CAMERA_GROUP = "camera"


def camera_poses(store: ScanStore) -> np.ndarray:
    """The (T,4,4) float64 camera-to-world poses of the ``camera`` step."""
    return np.asarray(store.root[CAMERA_GROUP]["poses"][...])


def step_fingerprint(step: str, *parts: object) -> str:
    """Fingerprint of a step's inputs: its name, its upstream references and its parameter sections."""
    from storage.fingerprint import fingerprint_record

    def plain(p: object) -> object:
        return p.model_dump(mode="json") if isinstance(p, BaseModel) else p

    return fingerprint_record({"step": step, "code": CODE_FINGERPRINT, "parts": [plain(p) for p in parts]})


@contextmanager
def writing_step(store_path: str, step: str, params: dict, fingerprint: str) -> Iterator[tuple[ScanStore, zarr.Group, dict]]:
    """Open the store, start group ``step`` (incomplete), yield ``(store, group, extra_attrs)``; on success record
    ``extra_attrs`` and the compute time, then mark the group complete (last). On failure the group stays
    incomplete, so nothing half-written is ever taken for a result."""
    store = ScanStore.open(Path(store_path))
    group = store.begin_step(step, params=params, input_fingerprint=fingerprint)
    extra: dict = {}
    started, cpu_started = time.perf_counter(), time.process_time()
    yield store, group, extra
    # cpu_s: the process's CPU time over the step (all threads); on a machine shared with other work the
    # wall time grows with the load, the CPU time much less.
    store.mark_complete(step, compute_s=round(time.perf_counter() - started, 3), cpu_s=round(time.process_time() - cpu_started, 3), **extra)


def frame_chunks(store: ScanStore, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, int]]:
    """The store's chunk-aligned frame ranges clipped to [start, stop)."""
    stop = store.num_frames if stop is None else stop
    for a, b in store.frame_ranges():
        if b > start and a < stop:
            yield max(a, start), min(b, stop)


def for_each_chunk(store: ScanStore, work, start: int = 0, stop: int | None = None, workers: int | None = None) -> None:
    """Call ``work(a, b)`` for every chunk-aligned frame range, on a thread per core.

    Each call computes and writes its own chunk, so every zarr chunk keeps exactly one writer. Threads
    suffice because the heavy parts (numpy on whole images, the numba kernels, OpenCV, KD-trees) release the GIL:
    measured 1.5-1.7x on 2 cores for the per-frame steps.
    """
    from storage.capture import default_workers

    ranges = list(frame_chunks(store, start, stop))
    with ThreadPoolExecutor(workers or default_workers(), thread_name_prefix="chunk") as pool:
        for future in [pool.submit(work, a, b) for a, b in ranges]:
            future.result()


class FramesInOrder:
    """Single frames of a (T, ...) zarr array, for frames visited mostly in increasing order.

    Reading one frame from zarr decompresses its whole chunk; this keeps the last chunk read, so a pass over
    sparse frames decompresses each chunk once instead of once per frame.
    """

    def __init__(self, array: zarr.Array) -> None:
        self.array = array
        self.chunk = int(array.chunks[0])
        self.start = -1
        self.block: np.ndarray | None = None

    def __getitem__(self, f: int) -> np.ndarray:
        start = f - f % self.chunk
        if start != self.start:
            self.block, self.start = np.asarray(self.array[start : start + self.chunk]), start
        return self.block[f - start]
