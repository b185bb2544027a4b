"""The main flow: a capture in, discovered interactions (and later objects) out, every step a cached task."""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

from prefect import flow, unmapped
from prefect.artifacts import create_table_artifact
from prefect.task_runners import ThreadPoolTaskRunner

from flows.ingest import ingest_flow
from flows.reconstruct import check_runner_options, reconstruct_objects
from pickscan_tasks.arm import arm_task
from pickscan_tasks.candidates import candidates_chunk, candidates_task
from pickscan_tasks.common import StoreRef, code_fingerprint, start_worker_server, step_fingerprint
from pickscan_tasks.config import PickScanConfig, dump_config
from pickscan_tasks.ingest import source_fingerprint
from pickscan_tasks.initial_cloud import initial_cloud_task
from pickscan_tasks.interactions import best_frames_task, interactions_task
from pickscan_tasks.moving import moving_task
from pickscan_tasks.odometry import camera_task
from pickscan_tasks.poses import refine_poses_task
from pickscan_tasks.static_phase import static_end_task
from pickscan_tasks.tracking import OBJECTS_GROUP, begin_objects_task, suppress_objects_task, track_object, track_object_task
from storage.capture import default_workers
from storage.errors import ScanInputError
from storage.readers import detect_layout
from storage.store import INPUT_GROUP, ScanStore

#: Stages ``--until`` accepts, in order.
STAGES = ("discovery", "tracking", "reconstruction")


class _Steps:
    """Runs step tasks with a refreshed cache where the store lacks the step's output, and times them."""

    def __init__(self, store: str) -> None:
        self.store = store
        self.timings: dict[str, dict] = {}

    def __call__(self, task, group: str, refs: tuple[StoreRef, ...], *params) -> StoreRef:
        fingerprint = step_fingerprint(group, task.fn.__module__, *[r.fingerprint for r in refs], *params)
        current = ScanStore.open(Path(self.store), mode="r").step_is_complete(group, fingerprint)
        started = time.perf_counter()
        state = task.with_options(refresh_cache=not current)(*refs, *params, fingerprint=fingerprint, return_state=True)
        ref = state.result()
        self._record(group, started, state.is_completed() and state.name == "Cached")
        return ref

    def objects(self, seeds_ref: StoreRef, candidates: StoreRef, params, rho_m: float) -> StoreRef:
        """The tracking step, fanned out: the ``objects`` group is begun with one object per seed of the seed
        step ``seeds_ref`` (discovery's ``best_frames`` or the oracle's ``oracle_seeds``), every object is tracked
        by its own (mapped, parallel) task through the video of the steps up to ``candidates`` (poses, moving
        distance, arm and candidate masks), then duplicates are suppressed and the group completed."""
        fingerprint = step_fingerprint(OBJECTS_GROUP, track_object_task.fn.__module__, seeds_ref.fingerprint, candidates.fingerprint, params, rho_m)
        current = ScanStore.open(Path(self.store), mode="r").step_is_complete(OBJECTS_GROUP, fingerprint)
        started = time.perf_counter()
        fresh = {"refresh_cache": not current}
        seeds = begin_objects_task.with_options(**fresh)(seeds_ref, params, fingerprint=fingerprint)
        futures = track_object_task.with_options(**fresh).map(unmapped(self.store), seeds, unmapped(params), unmapped(rho_m), fingerprint=unmapped(fingerprint))
        tracked = [f.result() for f in futures]
        state = suppress_objects_task.with_options(**fresh)(self.store, seeds, tracked, params, fingerprint=fingerprint, return_state=True)
        ref = state.result()
        self._record(OBJECTS_GROUP, started, state.is_completed() and state.name == "Cached")
        return ref

    def _record(self, group: str, started: float, cached: bool) -> None:
        store = ScanStore.open(Path(self.store), mode="r")
        self.timings[group] = {
            "seconds": round(time.perf_counter() - started, 3),
            "compute_s": store.root[group].attrs.get("compute_s"),
            "cpu_s": store.root[group].attrs.get("cpu_s"),
            "cached": cached,
            "frames": store.num_frames,
        }


#: The functions whose worker processes the steps fork (candidates in chunks, tracking per object).
WORKER_FUNCTIONS = (candidates_chunk, track_object)


def prime(scan: Path, config: PickScanConfig) -> None:
    """Start the worker processes' server (:func:`start_worker_server`) and compute the memoized fingerprints
    a run needs first: the capture's (0.6 s for a 560 MB capture) and the code of the steps (0.35 s). The
    command calls this while Prefect's temporary server starts up, when a core is idle. Bad input is left to
    the flow, which reports it."""
    start_worker_server(*WORKER_FUNCTIONS)
    for step_task in (camera_task, static_end_task, initial_cloud_task, refine_poses_task, moving_task, arm_task, candidates_task, interactions_task, best_frames_task, track_object_task):
        code_fingerprint(step_task.fn.__module__)
    try:
        if detect_layout(scan) != "store":
            source_fingerprint(scan, config.ingest)
    except (ScanInputError, OSError):
        pass


def _input_ref(scan: Path, store_path: Path, config: PickScanConfig) -> StoreRef:
    if detect_layout(scan) != "store":
        return ingest_flow(scan, store_path, config.ingest, overwrite=True)
    if Path(scan).resolve() != store_path.resolve():
        shutil.rmtree(store_path, ignore_errors=True)
        shutil.copytree(scan, store_path)
    store = ScanStore.open(store_path)
    return StoreRef(store=str(store_path), group=INPUT_GROUP, fingerprint=store.input.attrs["input_fingerprint"])


def scene_steps(step: _Steps, inp: StoreRef, c: PickScanConfig) -> tuple[StoreRef, StoreRef]:
    """Steps 1–7 on the ingested capture ``inp``: camera, static phase, initial cloud, refined poses, moving
    distance, arm and candidates, all that discovery's seeds and tracking read. Returns the ``static`` and
    ``candidates`` references (the last depends on all the others)."""
    start_worker_server(*WORKER_FUNCTIONS)  # the workers' server starts up while the steps before run (if prime has not)
    # Odometry's parameters concern only captures without poses; elsewhere they must not invalidate the cache.
    has_poses = bool(ScanStore.open(Path(inp.store), mode="r").input.attrs.get("has_poses"))
    camera = step(camera_task, "camera", (inp,), None if has_poses else c.odometry)
    static = step(static_end_task, "static", (camera,), c.static, c.initial_cloud, c.moving)
    cloud = step(initial_cloud_task, "initial_cloud", (static, camera), c.initial_cloud, c.static.guard_s)
    poses = step(refine_poses_task, "poses", (cloud, camera), c.poses, c.moving.depth_trunc_m)
    moving = step(moving_task, "moving", (poses, cloud), c.moving)
    arm = step(arm_task, "arm", (moving, static), c.arm, c.moving.rho_m, c.moving.depth_trunc_m)
    candidates = step(candidates_task, "candidates", (arm, moving), c.candidates, c.moving)
    return static, candidates


def downstream_steps(step: _Steps, seeds_ref: StoreRef, candidates: StoreRef, run_dir: Path, c: PickScanConfig, until: str, runner: str = "threads", dask_address: str | None = None) -> list[dict] | None:
    """The stages after the seeds, up to ``until``: tracking from the seed step ``seeds_ref`` (writes
    ``run_dir/objects.json``), then reconstruction (``run_dir/objects/<id>/``), both timed into ``step.timings``.

    Returns:
        The records of ``objects.json``; None when ``until`` stops before tracking.
    """
    if STAGES.index(until) < STAGES.index("tracking"):
        return None
    step.objects(seeds_ref, candidates, c.tracking, c.moving.rho_m)
    store_path = Path(step.store)
    objects = list(ScanStore.open(store_path, mode="r").root[OBJECTS_GROUP].attrs["objects"])
    (run_dir / "objects.json").write_text(json.dumps({"objects": objects}, indent=2) + "\n")
    if until == "reconstruction":
        started = time.perf_counter()
        reconstruct_objects(store_path, run_dir, None, c.reconstruction, runner, dask_address)
        store = ScanStore.open(store_path, mode="r")
        attrs = store.root["reconstruction"].attrs
        step.timings["reconstruction"] = {"seconds": round(time.perf_counter() - started, 3), "cached": not (attrs["recomputed"] or attrs["exported"]), "frames": store.num_frames}
    return objects


def write_timings(step: _Steps, run_dir: Path, started: float) -> None:
    """``run_dir/timings.json``: the steps' timings and the run's total since ``started`` (``time.perf_counter``)."""
    step.timings["total"] = {"seconds": round(time.perf_counter() - started, 3), "frames": ScanStore.open(Path(step.store), mode="r").num_frames}
    (run_dir / "timings.json").write_text(json.dumps(step.timings, indent=2) + "\n")


@flow(name="process-scan", flow_run_name="process {scan}", task_runner=ThreadPoolTaskRunner(max_workers=default_workers()))
def process_scan(scan: Path, run_dir: Path, config: PickScanConfig = PickScanConfig(), until: str = "reconstruction", runner: str = "threads", dask_address: str | None = None) -> dict:
    """Process one capture into ``run_dir``: ``scan.zarr``, ``params.yaml``, ``timings.json``, ``discovery.json``,
    from ``until="tracking"`` on also ``objects.json``, and with ``until="reconstruction"`` ``objects/<id>/``.

    Args:
        scan: a ``.r3d``, a folder of a supported layout, or an existing scan store.
        run_dir: the run's output folder (created).
        config: every parameter; saved resolved as ``params.yaml``.
        until: the last stage to run (one of :data:`STAGES`).
        runner: task runner of the per-object reconstruction (``threads`` or ``dask``).
        dask_address: an existing Dask scheduler (``tcp://HOST:PORT``) for ``runner="dask"``.

    Returns:
        The content of ``discovery.json``, plus ``objects`` (the records of ``objects.json``) when tracked.
    """
    if until not in STAGES:
        raise ScanInputError("--until", f"stage {until!r} is not available; choose one of {', '.join(STAGES)}")
    check_runner_options(runner, dask_address)  # bad runner options fail before any work
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    dump_config(config, run_dir / "params.yaml")
    store_path = run_dir / "scan.zarr"
    started = time.perf_counter()
    inp = _input_ref(Path(scan), store_path, config)
    step = _Steps(inp.store)
    step.timings["ingest"] = {"seconds": round(time.perf_counter() - started, 3), "frames": ScanStore.open(store_path, mode="r").num_frames}
    c = config
    static, candidates = scene_steps(step, inp, c)
    interactions = step(interactions_task, "interactions", (candidates, static), c.interactions, c.candidates.max_fingertip_distance_m)
    best_frames = step(best_frames_task, "best_frames", (interactions, candidates), c.best_frame)

    store = ScanStore.open(store_path, mode="r")
    discovery = {
        "fps": store.fps,
        "static_end_frame": int(store.root["static"].attrs["static_end_frame"]),
        "interactions": [
            {k: i[k] for k in ("id", "start", "end", "best_frame")} | {"stable": i["stable"]}
            for i in store.root["best_frames"].attrs["interactions"]
        ],
    }
    (run_dir / "discovery.json").write_text(json.dumps(discovery, indent=2) + "\n")
    result = dict(discovery)
    objects = downstream_steps(step, best_frames, candidates, run_dir, c, until, runner, dask_address)
    if objects is not None:
        result["objects"] = objects
    write_timings(step, run_dir, started)
    key = re.sub(r"[^a-z0-9-]+", "-", f"discovery-{Path(scan).stem}".lower()).strip("-")
    create_table_artifact(
        key=key,
        table=discovery["interactions"] or [{"id": None, "start": None, "end": None, "best_frame": None, "stable": None}],
        description=f"Interactions found in {scan} (static phase ends at frame {discovery['static_end_frame']}).",
    )
    if "objects" in result:
        create_table_artifact(
            key=key.replace("discovery-", "objects-", 1),
            table=[{k: (v if not isinstance(v, list) else " ".join(map(str, v))) for k, v in o.items()} for o in result["objects"]] or [{"id": None}],
            description=f"Objects tracked in {scan} (suppressed duplicates included, flagged).",
        )
    return result
