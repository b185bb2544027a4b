"""The reconstruction stage: every object of the ``objects`` group reconstructed by its own task, and its
BundleSDF folder exported by another, all in parallel.

Threads by default (Prefect's ``ThreadPoolTaskRunner``, one per core); ``runner="dask"`` runs the tasks on a
Dask cluster through prefect-dask: a ``LocalCluster`` of one single-threaded worker process per core, or
the existing cluster at ``dask_address``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from prefect import flow
from prefect.task_runners import ThreadPoolTaskRunner

from pickscan_tasks.common import StoreRef, step_fingerprint
from pickscan_tasks.config import ReconstructionParams
from pickscan_tasks.object_exports import BUNDLESDF_GROUP, export_bundlesdf_task
from pickscan_tasks.reconstruction import object_records, reconstruct_object_task
from storage.errors import ScanInputError
from storage.store import ScanStore

RUNNERS = ("threads", "dask")
RECONSTRUCTION_GROUP = "reconstruction"


def check_runner_options(runner: str, dask_address: str | None) -> None:
    """Raise :class:`ScanInputError` (one line) for an unknown runner or an address without ``runner="dask"``."""
    if runner not in RUNNERS:
        raise ScanInputError("--runner", f"{runner!r} is not one of {', '.join(RUNNERS)}")
    if dask_address and runner != "dask":
        raise ScanInputError("--dask-address", "needs --runner dask")


def make_task_runner(runner: str = "threads", dask_address: str | None = None, workers: int | None = None):
    """The Prefect task runner for ``runner`` (``threads`` or ``dask``); ``dask_address`` (``tcp://HOST:PORT``)
    selects an existing Dask scheduler instead of a new LocalCluster of ``workers`` processes (default: cores)."""
    from storage.capture import default_workers

    check_runner_options(runner, dask_address)
    workers = workers or default_workers()
    if runner == "threads":
        return ThreadPoolTaskRunner(max_workers=workers)
    from prefect_dask import DaskTaskRunner

    if dask_address:
        return DaskTaskRunner(address=dask_address)
    return DaskTaskRunner(cluster_class=start_local_cluster, cluster_kwargs=local_cluster_kwargs(workers))


def start_local_cluster(**cluster_kwargs):
    """A ``distributed.LocalCluster`` (``cluster_kwargs`` as :func:`local_cluster_kwargs` gives them) whose
    workers run with some of Dask's defaults changed (:data:`LOCAL_WORKER_CONFIG`).

    The nannies read these settings when the cluster starts its workers, which happens inside this call; a
    worker that a nanny restarts later gets them too (the nanny keeps the configuration it was made with)."""
    import dask
    from distributed import LocalCluster

    with dask.config.set(LOCAL_WORKER_CONFIG):
        return LocalCluster(**cluster_kwargs)


#: Dask settings for the workers of :func:`start_local_cluster`, measured on paper-1 s0's three objects on a
#: running two-worker cluster (2026-12-22, ``benchmarks/reconstruction.py`` and one-object runs):
#:
#: * ``MALLOC_TRIM_THRESHOLD_`` unset. The nanny sets it to 65536 in every worker it spawns, to hand freed
#:   memory back to the system sooner; any trim threshold also switches off glibc's adaptive mmap threshold, so
#:   every array above 128 KiB is mapped afresh and its pages faulted in again. One object in one process:
#:   1.83 million page faults instead of 0.31, 7.6-8.6 instead of 3.2-3.8 s in the kernel, 22.5-24.1 instead
#:   of 17.5-20.3 s.
#: * The worker's statistical profiler off. It samples the running task's stack every 10 ms on the worker's
#:   event loop: 1.9 s of each worker's main thread over the stage, which took 51.1 / 52.6 s with it and
#:   47.2 / 48.7 s without (alternated).
#: * The event loop's tick (20 ms), memory monitor (100 ms) and system monitor (500 ms) less often. Each wake-up
#:   takes the interpreter lock, for which the task's thread then waits on its way back from OpenCV's PNG
#:   encoder (three times a frame): two BundleSDF exports side by side on two workers took 11.3 / 14.3 s with
#:   Dask's intervals and 9.5 / 10.3 s with these (9.5 / 9.5 s in two plain processes).
LOCAL_WORKER_CONFIG = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
}


def local_cluster_kwargs(workers: int) -> dict:
    """Arguments of the ``distributed.LocalCluster`` that ``--runner dask`` starts when given no address."""
    # One single-threaded worker process per core, so that a crash in native code (Open3D, OpenCV) ends one worker
    # and not the flow; OpenMP inside each worker is limited to one thread so that two workers do not fight over
    # two cores. The workers report to this process's Prefect API: without it each would start a temporary server
    # of its own (seen: two more servers, 30 s each on a loaded machine, and SQLite "database is locked" errors).
    env = {"OMP_NUM_THREADS": "1", "PREFECT_API_URL": prefect_api_url()}
    return {"n_workers": workers, "threads_per_worker": 1, "processes": True, "dashboard_address": None, "env": env}


def prefect_api_url() -> str:
    """The Prefect API this process uses: ``PREFECT_API_URL``, else the embedded temporary server (started here
    if it is not running yet; Prefect keeps one per process and the flows use the same)."""
    from prefect.settings import PREFECT_API_URL

    if PREFECT_API_URL.value():
        return str(PREFECT_API_URL.value())
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    server.start()
    return server.api_url


def object_fingerprint(objects_ref: StoreRef, object_id: str, run_dir: str, params: ReconstructionParams) -> str:
    """Fingerprint of one object's reconstruction: the tracking output, the object, the run folder, the parameters."""
    return step_fingerprint(f"{RECONSTRUCTION_GROUP}/objects/{object_id}", reconstruct_object_task.fn.__module__, objects_ref.fingerprint, object_id, run_dir, params)


def bundlesdf_fingerprint(objects_ref: StoreRef, object_id: str, run_dir: str) -> str:
    """Fingerprint of one object's BundleSDF export: the tracking output, the object, the run folder."""
    return step_fingerprint(f"{BUNDLESDF_GROUP}/{object_id}", export_bundlesdf_task.fn.__module__, objects_ref.fingerprint, object_id, run_dir)


def _is_current(store: ScanStore, run_dir: Path, object_id: str, fingerprint: str) -> bool:
    """The object's group is complete from these inputs and its pose export is on disk (else its cache is refreshed)."""
    return store.step_is_complete(f"{RECONSTRUCTION_GROUP}/objects/{object_id}", fingerprint) and (run_dir / "objects" / object_id / "poses.txt").is_file()


def _is_exported(store: ScanStore, run_dir: Path, object_id: str, fingerprint: str) -> bool:
    """The object's BundleSDF group is complete from these inputs and its folder is on disk."""
    return store.step_is_complete(f"{BUNDLESDF_GROUP}/{object_id}", fingerprint) and (run_dir / "objects" / object_id / "bundlesdf" / "cam_K.txt").is_file()


def expected_work(store: ScanStore, record: dict) -> int:
    """Relative cost of reconstructing an object: the frames of its span times its mask's pixels in its best
    frame (ICP's work grows with both: paper-1 s0's foam brick spans as many frames as its mug, 1134 against
    1064, but shows a fifth of the mug's pixels in its best frame and took a third of its time)."""
    mask = store.root["objects"][str(record["id"])]["mask"][int(record["best_frame"])]
    return (int(record["end"]) - int(record["start"]) + 1) * int(np.count_nonzero(mask))


@flow(name="reconstruct-objects", flow_run_name="reconstruct {object_ids}")
def reconstruct_flow(objects_ref: StoreRef, run_dir: str, object_ids: list[str], stale: list[str], stale_exports: list[str], params: ReconstructionParams = ReconstructionParams()) -> list[StoreRef]:
    """Submit :func:`reconstruct_object_task` and :func:`export_bundlesdf_task` for ``object_ids`` (the task
    runner is set by the caller); the ``stale`` reconstructions (see :func:`_is_current`) and ``stale_exports``
    (see :func:`_is_exported`) refresh their cache.

    Longest first: every reconstruction before any export, each kind in the order of ``object_ids`` (the
    caller's most work first, :func:`expected_work`), so that the last task to start is a short one (on two
    workers, three unequal objects submitted shortest first left the longest reconstruction running alone at
    the end). A thread pool starts tasks in submission order; a Dask scheduler by priority, which is set to the
    same order (it does not keep the submission order of tasks without dependencies).
    """
    import dask

    submissions = [(reconstruct_object_task, i, i in stale, object_fingerprint(objects_ref, i, run_dir, params), (params,)) for i in object_ids]
    submissions += [(export_bundlesdf_task, i, i in stale_exports, bundlesdf_fingerprint(objects_ref, i, run_dir), ()) for i in object_ids]
    futures = []
    for rank, (task, object_id, refresh, fingerprint, extra) in enumerate(submissions):
        with dask.annotate(priority=len(submissions) - rank):
            futures.append(task.with_options(refresh_cache=refresh).submit(objects_ref, object_id, run_dir, *extra, fingerprint))
    for future in futures[len(object_ids) :]:
        future.result()
    return [future.result() for future in futures[: len(object_ids)]]


def reconstruct_objects(
    store_path: Path,
    run_dir: Path,
    object_ids: list[str] | None = None,
    params: ReconstructionParams = ReconstructionParams(),
    runner: str = "threads",
    dask_address: str | None = None,
    workers: int | None = None,
) -> list[StoreRef]:
    """Reconstruct the objects of a store's ``objects`` group (the entry point for ``process_scan``).

    Reads ``input/rgb``, ``input/depth``, ``input/K``, ``poses/refined`` (``input/poses`` if absent),
    ``arm/mask`` (optional), ``objects/<id>/mask``, ``objects/<id>/poses`` and the ``objects`` group's records
    (``start``, ``end``, ``best_frame``, ``suppressed``). Writes ``reconstruction/objects/<id>/poses`` (refined
    object-to-world) with statistics as attributes, ``reconstruction/bundlesdf/<id>`` (the export's record), the
    ``reconstruction`` group's attributes ``objects`` (the ids), ``recomputed`` and ``exported`` (the ids whose
    reconstruction or export ran rather than came from the cache) with ``complete: true`` last, and
    ``run_dir/objects/<id>/`` (mesh.ply, mesh.glb, poses.txt, bundlesdf/).

    Args:
        object_ids: objects to reconstruct; default every object that is not suppressed.
        runner: ``threads`` or ``dask``; dask_address: an existing Dask scheduler (``tcp://HOST:PORT``).
        workers: threads, or LocalCluster worker processes (default: one per core).

    Returns:
        One reference per object, in the order of ``object_ids``.
    """
    store = ScanStore.open(Path(store_path))
    records = object_records(store)
    if object_ids is None:
        object_ids = [str(r["id"]) for r in records if not r.get("suppressed")]
    known = {str(r["id"]) for r in records}
    unknown = [i for i in object_ids if i not in known]
    if unknown:
        raise ScanInputError(store.path, f"no object {unknown[0]} in the `objects` group")
    objects_ref = StoreRef(store=str(store_path), group="objects", fingerprint=store.root["objects"].attrs["input_fingerprint"])
    group = store.root.require_group(RECONSTRUCTION_GROUP)
    group.attrs.update({"step": RECONSTRUCTION_GROUP, "complete": False})
    for parent in ("objects", "bundlesdf"):  # made once here, not by parallel tasks racing to create them
        group.require_group(parent)
    # also recorded, so that the run's timings can say whether anything was recomputed
    recomputed = [i for i in object_ids if not _is_current(store, Path(run_dir), i, object_fingerprint(objects_ref, i, str(run_dir), params))]
    stale_exports = [i for i in object_ids if not _is_exported(store, Path(run_dir), i, bundlesdf_fingerprint(objects_ref, i, str(run_dir)))]
    task_runner = make_task_runner(runner, dask_address, workers)
    by_id = {str(r["id"]): r for r in records}
    longest_first = sorted(object_ids, key=lambda i: -expected_work(store, by_id[i]))  # stable on ties
    refs = dict(zip(longest_first, reconstruct_flow.with_options(task_runner=task_runner)(objects_ref, str(run_dir), longest_first, recomputed, stale_exports, params)))
    group.attrs.update({"objects": list(object_ids), "recomputed": recomputed, "exported": stale_exports, "runner": runner})
    group.attrs["complete"] = True
    return [refs[i] for i in object_ids]
