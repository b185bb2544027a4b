"""The evaluation flow: every method on every scan of a dataset with ground truth, scored, tabulated."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.task_runners import ThreadPoolTaskRunner

from flows.ingest import ingest_flow
from flows.process_scan import STAGES, _Steps, downstream_steps, process_scan, scene_steps, write_timings
from pickscan_tasks.config import PickScanConfig, dump_config
from pickscan_tasks.metrics import mesh_accuracy
from pickscan_tasks.evaluation import OBJECT_COLUMNS, RESULT_COLUMNS, ChamferFn, failed_row, mean_row, score_run_task
from pickscan_tasks.ingest import current_store_ref
from pickscan_tasks.oracle import STEP as ORACLE_STEP
from pickscan_tasks.oracle import oracle_seeds_task
from pickscan_tasks.results_tables import results_markdown, write_csv
from storage.capture import default_workers
from storage.errors import ScanInputError, disk_full, require_free_space
from storage.ground_truth import GroundTruth
from storage.mesh_io import TexturedMesh
from storage.store import ScanStore, share_input

#: ``ours``: the method with its configuration; ``oracle-mask``: true masks in each handled object's clearest
#: frame instead of discovery (SAM*'s analogue); ``gt-arm``: ours with the ground-truth arm masks.
METHODS = ("ours", "oracle-mask", "gt-arm")

def reconstruction_chamfer_m(recon: TexturedMesh, truth: TexturedMesh) -> float:
    """The reconstruction issue's chamfer distance (metres) of a reconstruction already moved into the true
    mesh's frame: 10 000 seeded surface samples per mesh, refined by ICP, two-way mean, unsquared."""
    return float(mesh_accuracy(recon.vertices, recon.faces, truth.vertices, truth.faces, np.eye(4))["chamfer_m"])


#: The chamfer measure used by every evaluation.
CHAMFER_M: ChamferFn = reconstruction_chamfer_m


#: Disk a run writes per depth pixel of its capture's frames (bytes; × frames × height × width), measured on
#: paper-2 s1 at e90ba90 (4943 frames of 192×256, three objects, every stage): the first method's run of a scan,
#: which ingests the capture (2.24 GB), and each further method's, which shares that ingest (0.75 GB).
FIRST_RUN_BYTES_PER_PIXEL = 9.22
SHARED_RUN_BYTES_PER_PIXEL = 3.08


def pending_runs_bytes(pixels: dict[str, int], methods: tuple[str, ...], runs: Path) -> int:
    """The disk (bytes) an evaluation is still to write into ``runs/<scene>/<method>/``, estimated.

    Args:
        pixels: for each scene, its frames × depth height × depth width.
        methods: the methods to run on every scene.
        runs: the evaluation's run folder.

    A run whose ``timings.json`` exists is finished and costs nothing (a cached rerun writes nothing new); a
    scene's first run costs :data:`FIRST_RUN_BYTES_PER_PIXEL` unless another of its runs has finished, every
    other run :data:`SHARED_RUN_BYTES_PER_PIXEL`.
    """
    total = 0.0
    for scene, n in pixels.items():
        done = [(Path(runs) / scene / m / "timings.json").is_file() for m in methods]
        pending = done.count(False)
        if pending:
            first = 0 if any(done) else 1
            total += n * (first * FIRST_RUN_BYTES_PER_PIXEL + (pending - first) * SHARED_RUN_BYTES_PER_PIXEL)
    return int(total)


def scan_pixels(scan_dir: Path) -> int:
    """Frames × depth height × depth width of a scan folder's capture, read from its ground truth."""
    truth = GroundTruth.open(Path(scan_dir) / "gt.zarr")
    return truth.num_frames * int(np.prod(truth.instance.shape[1:]))


def is_scan_folder(path: Path) -> bool:
    """A generator output: ``scan.r3d`` and ``gt.zarr`` side by side."""
    return (path / "scan.r3d").is_file() and (path / "gt.zarr" / "zarr.json").is_file()


def find_scans(dataset: Path, only: tuple[str, ...] | None = None) -> list[Path]:
    """The scan folders of ``dataset`` (its sub-folders, by name, or ``dataset`` itself when it is one),
    restricted to the names in ``only`` when given. Hidden folders are skipped: the generator writes into
    ``.<name>.tmp-<pid>`` and an interrupted run leaves one behind."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise ScanInputError(dataset, "is not a folder of scans")
    if is_scan_folder(dataset):
        return [dataset]
    scans = sorted(p for p in dataset.iterdir() if p.is_dir() and not p.name.startswith(".") and is_scan_folder(p) and (only is None or p.name in only))
    if not scans:
        raise ScanInputError(dataset, "holds no scan folder (a folder with scan.r3d and gt.zarr)")
    return scans


def parse_methods(text: str) -> tuple[str, ...]:
    """``"ours,gt-arm"`` -> ``("ours", "gt-arm")``; unknown or repeated names are a one-line error."""
    names = tuple(m.strip() for m in text.split(",") if m.strip())
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names or len(set(names)) != len(names):
        raise ScanInputError("--methods", f"{text!r}: give distinct names from {', '.join(METHODS)}")
    return names


def method_config(method: str, scan_dir: Path, config: PickScanConfig) -> PickScanConfig:
    """The configuration a method runs with: ``gt-arm`` swaps in the scan's ground-truth arm masks."""
    if method == "gt-arm":
        arm = config.arm.model_copy(update={"backend": "gt", "gt_path": Path(scan_dir) / "gt.zarr"})
        return config.model_copy(update={"arm": arm})
    return config


@flow(name="oracle-mask", flow_run_name="oracle-mask {scan_dir}", task_runner=ThreadPoolTaskRunner(max_workers=default_workers()))
def run_oracle_mask(scan_dir: Path, run_dir: Path, config: PickScanConfig, until: str = STAGES[-1]) -> None:
    """The ``oracle-mask`` run: ``process_scan`` with the true seeds (store group ``oracle_seeds``: each handled
    object's true mask in its clearest frame) in place of discovery's interactions and best frames.

    The steps before (camera, static phase, initial cloud, poses, moving distance, arm, candidates) and after
    (tracking with duplicate suppression, reconstruction) are ``process_scan``'s own, with the same cache and
    the same outputs in ``run_dir`` (``scan.zarr``, ``params.yaml``, ``timings.json``, ``objects.json``,
    ``objects/<id>/``), but no ``discovery.json``: nothing is discovered. With ``until="discovery"`` the run
    stops after the seeds.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    dump_config(config, run_dir / "params.yaml")
    started = time.perf_counter()
    inp = ingest_flow(Path(scan_dir) / "scan.r3d", run_dir / "scan.zarr", config.ingest, overwrite=True)
    step = _Steps(inp.store)
    step.timings["ingest"] = {"seconds": round(time.perf_counter() - started, 3), "frames": ScanStore.open(Path(inp.store), mode="r").num_frames}
    gt_path = Path(scan_dir) / "gt.zarr"
    truth = GroundTruth.open(gt_path)
    _, candidates = scene_steps(step, inp, config)
    seeds = step(oracle_seeds_task, ORACLE_STEP, (inp,), str(gt_path), truth.interactions.tolist())
    downstream_steps(step, seeds, candidates, run_dir, config, until)
    write_timings(step, run_dir, started)


def share_ingest(ingested: Path, store: Path) -> None:
    """Give the run store ``store`` the input of the store ``ingested`` (another method's run of the same scan)
    as hard links, unless it already holds that input: every method ingests the same capture with the same
    parameters, and a copy each cost 1.5 GB and half a minute per 5400 frames. A store that already holds it
    keeps its steps (the cache of an earlier evaluation)."""
    fingerprint = ScanStore.open(ingested, mode="r").input.attrs["input_fingerprint"]
    if current_store_ref(store, fingerprint) is None:
        share_input(ingested, store)


def _plain(row: dict) -> dict:
    """NaN -> None, for JSON artifacts."""
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}


@flow(name="evaluate", flow_run_name="evaluate {dataset}")
def evaluate(dataset: Path, out: Path, methods: tuple[str, ...] = METHODS, config: PickScanConfig = PickScanConfig(), until: str = STAGES[-1], only: tuple[str, ...] | None = None) -> list[dict]:
    """Run (or reuse from the cache) every method on every scan of ``dataset`` and score it against its ground truth.

    Writes into ``out``: ``runs/<scene>/<method>/`` (each method's run folder), ``results.csv`` (a row per scan
    and method, then a ``mean`` row per method), ``per_object.csv`` (a row per true handled object, scan and
    method) and ``results.md`` (the paper's table layout beside its published numbers); publishes the tables
    as the Prefect artifacts ``eval-results``, ``eval-per-object`` and ``eval-table``.

    Args:
        dataset: a folder of scan folders (generator outputs: ``scan.r3d``, ``gt.zarr``, ``meshes/``), or one.
        out: the results folder (created).
        methods: any of :data:`METHODS`.
        config: the method's parameters (``evaluation`` holds the matching thresholds).
        until: the last stage of ``process_scan`` to run (default: the last there is).
        only: evaluate only the scan folders of these names.

    Returns:
        The rows of ``results.csv``.
    """
    if until not in STAGES:
        raise ScanInputError("--until", f"stage {until!r} is not available; choose one of {', '.join(STAGES)}")
    scans = find_scans(dataset, only)
    out = Path(out)
    require_free_space(out, pending_runs_bytes({s.name: scan_pixels(s) for s in scans}, methods, out / "runs"), f"evaluating {len(scans)} scan(s) with {len(methods)} method(s)")
    out.mkdir(parents=True, exist_ok=True)
    rows, object_rows = [], []
    for scan_dir in scans:
        scene = scan_dir.name
        ingested: Path | None = None  # the first run's store: later methods share its input chunks
        for method in methods:
            run_dir = out / "runs" / scene / method
            cfg = method_config(method, scan_dir, config)
            started = time.perf_counter()
            try:
                if ingested is not None:
                    share_ingest(ingested, run_dir / "scan.zarr")
                if method == "oracle-mask":
                    run_oracle_mask(scan_dir, run_dir, cfg, until)
                else:
                    process_scan(scan_dir / "scan.r3d", run_dir, cfg, until)
                wall_s = time.perf_counter() - started
                scores = score_run_task(scan_dir / "gt.zarr", run_dir, cfg.evaluation, oracle=method == "oracle-mask", chamfer_m=CHAMFER_M)
            except Exception as exc:
                if disk_full(exc) is not None:
                    raise  # every later run would fail the same way
                # one scan's bad input (or a failure of ours on it) must not cost the rest of the dataset
                message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                get_run_logger().error(f"{scene} / {method} failed: {message}")
                rows.append(failed_row(scene, method, message if isinstance(exc, ScanInputError) else f"{type(exc).__name__}: {message}"))
                continue
            ingested = ingested or run_dir / "scan.zarr"
            rows.append({"scene": scene, "method": method, **scores.row, "wall_s": round(wall_s, 3)})
            object_rows += [{"scene": scene, "method": method, **o} for o in scores.objects]
    rows += [mean_row(rows, method) for method in methods]
    write_csv(out / "results.csv", rows, RESULT_COLUMNS)
    write_csv(out / "per_object.csv", object_rows, OBJECT_COLUMNS)
    markdown = results_markdown(rows, dataset=str(dataset), methods=methods)
    (out / "results.md").write_text(markdown, encoding="utf-8")
    create_table_artifact(key="eval-results", table=[_plain(r) for r in rows], description=f"Results per scan and method on {dataset}")
    create_table_artifact(key="eval-per-object", table=[_plain(r) for r in object_rows] or [dict.fromkeys(OBJECT_COLUMNS)], description=f"Per true object on {dataset}")
    create_markdown_artifact(key="eval-table", markdown=markdown, description=f"The paper's table layout on {dataset}")
    return rows
