"""What every task wrapper shares: the reference it passes on, and its cache policy."""

from __future__ import annotations

import bisect
import functools
import multiprocessing
import multiprocessing.forkserver
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import numpy as np
import zarr
from prefect.cache_policies import INPUTS, TASK_SOURCE
from pydantic import BaseModel, ConfigDict

from pickscan_tasks.kernels import float_bits_to_half_bits_into, half_bits_to_float_bits_into
from storage.store import ScanStore

#: The packages whose code a step's fingerprint covers; the rest (numpy, Open3D, ...) is pinned by the install.
_OWN_PACKAGES = ("pickscan_tasks", "storage")
_ROOT = Path(__file__).resolve().parent.parent


def _module_file(name: str) -> Path | None:
    """The source file of the own module ``name`` (a module or a package's ``__init__``), None if there is none."""
    base = _ROOT.joinpath(*name.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imported_modules(file: Path) -> frozenset[str]:
    """Own modules a source file imports anywhere in it (function-local imports included)."""
    stat = file.stat()
    return _imported_modules_of_version(file, stat.st_mtime_ns, stat.st_size)


@functools.cache
def _imported_modules_of_version(file: Path, mtime_ns: int, size: int) -> frozenset[str]:
    """:func:`_imported_modules` of the file as it is at this modification time and size: every step's
    fingerprint walks the modules it imports, parsing the shared ones again each time (0.75 s of a run's
    start-up for the nine steps)."""
    import ast

    names: set[str] = set()
    for node in ast.walk(ast.parse(file.read_text(), str(file))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)  # ``from package import module``
    return frozenset(n for n in names if n.split(".")[0] in _OWN_PACKAGES)


def code_modules(module: str) -> dict[str, Path]:
    """The own module ``module`` and every own module it imports, directly or through others, with the packages
    they are in (whose ``__init__`` an import runs): name -> file."""
    found: dict[str, Path] = {}
    pending = [module]
    while pending:
        name = pending.pop()
        file = _module_file(name)
        if name in found or file is None:
            continue
        found[name] = file
        pending.extend(_imported_modules(file))
        pending.extend(".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1))
    if module not in found:
        raise ValueError(f"{module} is not a module of {', '.join(_OWN_PACKAGES)}")
    return found


@functools.cache
def code_fingerprint(module: str) -> str:
    """Hash of the source files of :func:`code_modules` of ``module``. A step's fingerprint contains its task
    module's: Prefect's TASK_SOURCE sees only a task function's own text, not the helpers it calls, and hashing
    only what a step runs keeps an edit to the evaluation code or to a later step from invalidating the steps
    before it (their upstream fingerprints carry a change in any step before on)."""
    from storage.fingerprint import fingerprint_paths, fingerprint_record

    return fingerprint_record({name: fingerprint_paths([file]) for name, file in code_modules(module).items()})


#: Keyed on the task's inputs and its source code, never on the run id, so that a second run with the
#: same inputs is served from the cache. Inputs are small (paths, fingerprints, parameter objects).
STEP_CACHE_POLICY = INPUTS + TASK_SOURCE


def to_float16(values: np.ndarray) -> np.ndarray:
    """A float32 array as float16, equal to ``values.astype(np.float16)`` (checked on every float32 but NaN
    payloads) and ten times faster on a frame (:func:`pickscan_tasks.kernels.float_bits_to_half_bits_into`)."""
    bits = np.ascontiguousarray(values, np.float32).view(np.uint32)
    out = np.empty(bits.shape, np.uint16)
    float_bits_to_half_bits_into(bits.reshape(-1), out.reshape(-1))
    return out.view(np.float16)


def to_float32(values: np.ndarray) -> np.ndarray:
    """A float16 array as float32, exactly (``values.astype(np.float32)``, ten times faster on a frame); any
    other dtype is cast by numpy."""
    if np.asarray(values).dtype != np.float16:
        return np.ascontiguousarray(values, np.float32)
    bits = np.ascontiguousarray(values).view(np.uint16)
    out = np.empty(bits.shape, np.uint32)
    half_bits_to_float_bits_into(bits.reshape(-1), out.reshape(-1))
    return out.view(np.float32)


def float16_threshold(value: float) -> np.float32:
    """``value`` rounded to float16, as float32: comparing a float16 image converted by :func:`to_float32` with it
    gives what numpy gives comparing the float16 image with the Python float ``value``."""
    return np.float32(np.float16(value))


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


def step_fingerprint(step: str, code: str, *parts: object) -> str:
    """Fingerprint of a step's inputs: its name, the code of its task module ``code`` (:func:`code_fingerprint`),
    its upstream references and its parameter sections."""
    from storage.fingerprint import fingerprint_record

    def plain(p: object) -> object:
        return p.model_dump(mode="json") if isinstance(p, BaseModel) else p

    return fingerprint_record({"step": step, "code": code_fingerprint(code), "parts": [plain(p) for p in parts]})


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
    # cpu_s: the process's CPU time over the step (all threads) plus what its worker processes report
    # (``extra["worker_cpu_s"]``); on a machine shared with other work the wall time grows with the load, the
    # CPU time much less.
    cpu_s = time.process_time() - cpu_started + extra.pop("worker_cpu_s", 0.0)
    store.mark_complete(step, compute_s=round(time.perf_counter() - started, 3), cpu_s=round(cpu_s, 3), **extra)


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


class ChunkResults(NamedTuple):
    """What :func:`map_chunks_in_processes` returns.

    Attributes:
        results: ``work``'s return value for each frame range, in range order.
        cpu_s: CPU seconds the workers spent in ``work`` (their process time, all threads).
    """

    results: list
    cpu_s: float


def _timed_call(work, *args):
    started = time.process_time()
    result = work(*args)
    return result, time.process_time() - started


def map_chunks_in_processes(store: ScanStore, work, *args, progress=None, workers: int | None = None, chunks_per_call: int = 1) -> ChunkResults:
    """``work(store_path, a, b, *args)`` for every chunk-aligned frame range of ``chunks_per_call`` chunks (the
    last range may hold fewer), in worker processes.

    For steps whose per-frame work holds the GIL (many small numpy and scipy calls a frame), where threads help
    little: paper-1 s0's candidates step alone took 14.7 / 11.3 s on two threads and 9.9 / 9.3 s in two
    processes (alternated runs).
    ``work`` must be a module-level function (workers import it by name); it opens the store at
    ``store_path`` itself, writes only its own frames' chunks (one writer per chunk) and returns what the
    step gathers. Workers fork from a server process that has imported ``work``'s module once, so they start
    in a fraction of a second, and none inherits this process's threads. With one worker, runs here.

    Args:
        progress: called with the number of frames of each range as it completes.
        workers: processes (default one per core).
        chunks_per_call: store chunks per call of ``work``.
    """
    from storage.capture import default_workers

    chunks = list(frame_chunks(store))
    ranges = [(group[0][0], group[-1][1]) for group in (chunks[k : k + chunks_per_call] for k in range(0, len(chunks), chunks_per_call))]
    workers = workers or default_workers()
    path = str(store.path)
    if workers == 1 or len(ranges) < 2:
        timed = []
        for a, b in ranges:
            timed.append(_timed_call(work, path, a, b, *args))
            if progress is not None:
                progress(b - a)
    else:
        with ProcessPoolExecutor(min(workers, len(ranges)), mp_context=_worker_context(work)) as pool:
            futures = {pool.submit(_timed_call, work, path, a, b, *args): b - a for a, b in ranges}
            for future in as_completed(futures):
                future.result()  # a failed range fails the step now, not after the others
                if progress is not None:
                    progress(futures[future])
            timed = [f.result() for f in futures]
    return ChunkResults(results=[r for r, _ in timed], cpu_s=sum(c for _, c in timed))


#: Imported by the worker server after the workers' modules: loads the compiled kernels the workers call.
WORKER_WARM_UP_MODULE = "pickscan_tasks.worker_warm_up"


def _worker_context(*functions) -> multiprocessing.context.BaseContext:
    """The fork-server context whose server imports the modules of ``functions`` and :data:`WORKER_WARM_UP_MODULE`
    when it starts (a server already running keeps what it imported, and a worker imports what is missing
    itself)."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload([*sorted({f.__module__ for f in functions}), WORKER_WARM_UP_MODULE])
    return context


def start_worker_server(*functions) -> None:
    """Start the server that :func:`map_chunks_in_processes` and :func:`run_in_worker_process` fork their
    workers from, without waiting for it: it imports the modules of ``functions`` and loads the compiled
    kernels (2-3 s of CPU on two cores, most of it Prefect's and SciPy's imports) while the steps before run,
    instead of when the first step that needs it begins. Nothing to do with a single core."""
    from storage.capture import default_workers

    if default_workers() > 1:
        _worker_context(*functions)
        multiprocessing.forkserver.ensure_running()


def run_in_worker_process(work, *args):
    """``work(*args)`` in a process of its own, forked from the worker server, for a task whose work holds the
    GIL and runs beside others of its kind (the tracker: two objects tracked on two threads of one process
    each ran at 75 frames/s on 49 CPU-seconds for 71 s of wall time, paper-1 s0). ``work`` must be a
    module-level function; its arguments and result are pickled. Runs here with a single core."""
    from storage.capture import default_workers

    if default_workers() == 1:
        return work(*args)
    with ProcessPoolExecutor(1, mp_context=_worker_context(work)) as pool:
        return pool.submit(work, *args).result()


class ComputedAhead:
    """``compute(key)`` for ``keys`` asked for in about that order, computed on a helper thread up to ``depth``
    keys ahead of the last one asked for; a key asked for again, or out of order, is computed in the caller.

    For a serial loop whose per-item preparation (reading, back-projecting) needs nothing from the loop: the
    two overlap, the loop's own order and arithmetic are unchanged, and at most ``depth`` prepared items wait
    in memory. ``compute`` runs on the helper thread only (bar the out-of-order keys), so a reader it uses
    needs no lock.
    """

    def __init__(self, compute: Callable, keys: list, depth: int, name: str) -> None:
        self.compute, self.keys, self.depth = compute, keys, depth
        self.next = 0
        self.pending: dict = {}
        self.pool = ThreadPoolExecutor(1, thread_name_prefix=name)

    def get(self, key):
        while self.next < len(self.keys) and len(self.pending) < self.depth:
            self.pending[self.keys[self.next]] = self.pool.submit(self.compute, self.keys[self.next])
            self.next += 1
        future = self.pending.pop(key, None)
        return self.compute(key) if future is None else future.result()

    def close(self) -> None:
        self.pool.shutdown(cancel_futures=True)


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


class FramesPrefetched:
    """Single frames of a (T, ...) zarr array, for frames known in advance (``frames``, any order of access).

    The frames are read ``batch`` at a time, with one selection each: such frames usually lie in different
    chunks, and one selection decodes its chunks concurrently where reading frame by frame decodes them one
    after another. The last two batches are kept, so memory stays bounded whatever the number of frames.
    """

    def __init__(self, array: zarr.Array, frames: list[int], batch: int = 64) -> None:
        self.array = array
        self.frames = sorted(set(frames))
        self.batch = batch
        self.loaded: dict[int, dict[int, np.ndarray]] = {}  # batch index -> frame -> image

    def __getitem__(self, f: int) -> np.ndarray:
        k = bisect.bisect_left(self.frames, f)
        if k == len(self.frames) or self.frames[k] != f:
            raise KeyError(f"frame {f} was not announced")
        b = k // self.batch
        if b not in self.loaded:
            frames = self.frames[b * self.batch : (b + 1) * self.batch]
            self.loaded[b] = dict(zip(frames, self.array.get_orthogonal_selection((frames,))))
            for old in [x for x in self.loaded if x not in (b, b - 1)]:
                del self.loaded[old]
        return self.loaded[b][f]
