"""The ``pickscan`` command line."""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

import flows  # noqa: F401  (sets Prefect's environment defaults before Prefect is imported)
from flows.prefect_server import prestart, prestarted

app = typer.Typer(add_completion=False, no_args_is_help=True, help="PickScan: discover, track and reconstruct the objects handled in an RGB-D capture.")
console = Console()
err_console = Console(stderr=True)

class _HideBadInputTracebacks(logging.Filter):
    """Drop Prefect's log records that carry a bad-input exception: the CLI prints those as one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        from storage.errors import ScanInputError, disk_full

        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, ScanInputError) or disk_full(exc) is not None:
            return False
        message = record.getMessage()
        return not any(s in message for s in ("ScanInputError", "StoreError", "No space left on device"))


@app.callback()
def main(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Show Prefect's run logs on the console.")] = False) -> None:
    """PickScan: discover, track and reconstruct the objects handled in an RGB-D capture."""
    # Prefect's console handler shows every run log; by default the CLI shows only errors there (the
    # dashboard keeps the full logs). Set before Prefect is imported, which commands do lazily.
    if not verbose:
        os.environ.setdefault("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "ERROR")
        # The temporary server's own shutdown races (events still being flushed when the command ends) are
        # logged as errors by its subprocess; they are harmless and not the user's concern.
        os.environ.setdefault("PREFECT_LOGGING_SERVER_LEVEL", "CRITICAL")
        os.environ.setdefault("PREFECT_LOGGING_ROOT_LEVEL", "CRITICAL")


def _fail(message: str) -> None:
    err_console.print(f"[red]error:[/red] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def _run_guarded(fn, *args, **kwargs):
    """Run a flow; bad input and bad configuration become one line on stderr and exit status 2, a full disk
    one line and exit status 1 (what was being written is left incomplete, never marked complete)."""
    from pickscan_tasks.config import ConfigError
    from storage.errors import ScanInputError, disk_full

    from prefect import Flow

    server = prestarted()
    if server is not None and isinstance(fn, Flow):
        server.wait_ready()
    hide = _HideBadInputTracebacks()
    for name in ("prefect", "prefect.flow_runs", "prefect.task_runs"):
        logging.getLogger(name).addFilter(hide)
    for handler in logging.getLogger("prefect").handlers + logging.getLogger().handlers:
        handler.addFilter(hide)
    try:
        return fn(*args, **kwargs)
    except (ScanInputError, ConfigError) as exc:
        _fail(str(exc))
    except Exception as exc:
        full = disk_full(exc)
        if full is None:
            raise
        where = f" writing {full.filename}" if full.filename else ""
        err_console.print(f"[red]error:[/red] no space left on device{where}: free some space and run again (completed steps are reused)", highlight=False, soft_wrap=True)
        raise typer.Exit(1) from None


def _load(config: Optional[Path], overrides: list[str]):
    from pickscan_tasks.config import ConfigError, load_config

    try:
        return load_config(config, overrides)
    except ConfigError as exc:
        _fail(str(exc))


def _parse_intrinsics(text: Optional[str]) -> Optional[list[float]]:
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 4:
        _fail(f"--intrinsics {text!r}: expected four numbers fx,fy,cx,cy")
    return values


ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="YAML file of parameters (see `pickscan config`).")]
SetOpt = Annotated[list[str], typer.Option("--set", help="Override one parameter: section.key=value (repeatable).")]


@app.command()
def ingest(
    scan: Annotated[Path, typer.Argument(help="A .r3d file, a BundleSDF folder or a posed folder (color/, depth/, pose.txt).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Store to create, e.g. scan.zarr (created at exactly this path).")],
    config: ConfigOpt = None,
    set_: SetOpt = [],
    intrinsics: Annotated[Optional[str], typer.Option(help="fx,fy,cx,cy for posed folders without intrinsics.yaml.")] = None,
    fps: Annotated[Optional[float], typer.Option(help="Frame rate for folder layouts.")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace a store at OUT made from another capture.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Read a capture into a zarr scan store (the first step of every run)."""
    prestart()  # first: its start-up overlaps the imports below
    shortcuts = {"intrinsics": _parse_intrinsics(intrinsics), "fps": fps}
    cfg = _load(config, [*set_, *(f"ingest.{k}={v}" for k, v in shortcuts.items() if v is not None)])
    from flows.ingest import ingest_flow

    ref = _run_guarded(ingest_flow, scan, out, cfg.ingest, overwrite)
    _print_summary(ref.store, as_json)


@app.command()
def run(
    scan: Annotated[Path, typer.Argument(help="A .r3d file, a folder of a supported layout, or an existing scan store.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Run folder: scan.zarr, params.yaml, timings.json, discovery.json, objects.json.")],
    config: ConfigOpt = None,
    set_: SetOpt = [],
    until: Annotated[str, typer.Option(help="Last stage to run: discovery, tracking or reconstruction.")] = "reconstruction",
    runner: Annotated[str, typer.Option(help="Task runner of the per-object reconstruction: threads or dask.")] = "threads",
    dask_address: Annotated[Optional[str], typer.Option(help="Existing Dask scheduler for --runner dask, tcp://HOST:PORT (default: a LocalCluster).")] = None,
) -> None:
    """Process a capture: discover the handled objects and track them (every step a cached Prefect task)."""
    prestart()  # first: its start-up overlaps the imports below
    cfg = _load(config, set_)
    from flows.process_scan import prime, process_scan
    from flows.reconstruct import check_runner_options

    _run_guarded(check_runner_options, runner, dask_address)  # before any work
    prime(scan, cfg)  # while the temporary server starts
    result = _run_guarded(process_scan, scan, out, cfg, until, runner, dask_address)
    _print_discovery(out, result)
    if "objects" in result:
        _print_objects(result["objects"])


def _print_objects(objects: list[dict]) -> None:
    table = Table(title=f"{sum(not o['suppressed'] for o in objects)} object(s) after duplicate suppression")
    for col in ("id", "interactions", "best frame", "suppressed by"):
        table.add_column(col, justify="right")
    for o in objects:
        table.add_row(str(o["id"]), " ".join(map(str, o["interaction_ids"])), str(o["best_frame"]), "" if o["suppressed_by"] is None else str(o["suppressed_by"]))
    console.print(table)


def _print_discovery(run_dir: Path, discovery: dict) -> None:
    timings = json.loads((run_dir / "timings.json").read_text())
    fps = discovery["fps"]
    table = Table(title=f"{len(discovery['interactions'])} interaction(s); static phase ends at frame {discovery['static_end_frame']} ({discovery['static_end_frame'] / fps:.1f} s)")
    for col in ("id", "start", "end", "best frame", "seconds", "stable"):
        table.add_column(col, justify="right")
    for i in discovery["interactions"]:
        table.add_row(str(i["id"]), str(i["start"]), str(i["end"]), str(i["best_frame"]), f"{(i['end'] - i['start'] + 1) / fps:.1f}", "yes" if i["stable"] else "no")
    console.print(table)
    total = timings["total"]
    cached = sum(1 for t in timings.values() if t.get("cached"))
    console.print(f"{total['frames']} frames in {total['seconds']:.1f} s ({total['frames'] / max(total['seconds'], 1e-9):.0f} frames/s), {cached} step(s) from the cache; outputs in {run_dir}")


def _print_results(results: Path) -> None:
    """Print results.csv as a table; failed runs (tables written without them) as one line each, exit status 1."""
    rows = _read_csv(results / "results.csv")
    table = Table(title=f"{results}: results.csv, per_object.csv, results.md")
    columns = {"scene": "scene", "method": "method", "false_positives": "FP", "precision": "prec.", "recall": "recall", "mask_iou": "mask IoU", "chamfer_cm": "CD cm", "interaction_tiou": "tIoU", "runtime_s": "run s"}
    for header in columns.values():
        table.add_column(header, justify="right")
    for r in rows:
        table.add_row(r["scene"], r["method"], *[f"{float(r[c]):.3g}" if r[c] else "–" for c in list(columns)[2:]])
    console.print(table)
    from pickscan_tasks.evaluation import FAILED

    failed = [r for r in rows if r["level"] == FAILED]
    for r in failed:
        err_console.print(f"[red]error:[/red] {r['scene']} / {r['method']}: {r['error']}", highlight=False, soft_wrap=True)
    if failed:
        raise typer.Exit(1)


def _read_csv(path: Path) -> list[dict]:
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


MethodsOpt = Annotated[str, typer.Option("--methods", help="Comma-separated: ours, oracle-mask (true masks instead of discovery), gt-arm (true arm masks).")]
UntilOpt = Annotated[Optional[str], typer.Option(help="Last stage of each run (default: the last there is).")]


@app.command("eval")
def eval_(
    dataset: Annotated[Path, typer.Argument(help="A folder of scan folders (each with scan.r3d and gt.zarr, e.g. `pickscan synth` outputs), or one.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Results folder: runs/, results.csv, per_object.csv, results.md.")],
    methods: MethodsOpt = "ours,oracle-mask,gt-arm",
    config: ConfigOpt = None,
    set_: SetOpt = [],
    until: UntilOpt = None,
) -> None:
    """Run every method on every scan with ground truth and score it: the paper's results table."""
    prestart()  # first: its start-up overlaps the imports below
    cfg = _load(config, set_)
    from flows.evaluate import evaluate, parse_methods
    from flows.process_scan import STAGES
    from storage.errors import ScanInputError

    try:
        chosen = parse_methods(methods)
    except ScanInputError as exc:
        _fail(str(exc))
    _run_guarded(evaluate, dataset, out, chosen, cfg, until or STAGES[-1])
    _print_results(out)


@app.command()
def benchmark(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder: scans/<preset>-s<seed>/ (generated, reused when finished) and results/.")],
    presets: Annotated[str, typer.Option(help="Comma-separated presets; paper-* get every seed, others the first.")] = "paper-1,paper-2,paper-3,lego-grid,clutter,twice",
    seeds: Annotated[str, typer.Option(help="Comma-separated seeds.")] = "0,1,2",
    frames: Annotated[Optional[int], typer.Option("--frames", min=1, help="Shorten every capture to this many frames.")] = None,
    methods: MethodsOpt = "ours,oracle-mask,gt-arm",
    config: ConfigOpt = None,
    set_: SetOpt = [],
    until: UntilOpt = None,
    workers: Annotated[Optional[int], typer.Option("--workers", min=1, help="Rendering processes per capture.")] = None,
) -> None:
    """Generate the developer benchmark (synthetic scans with ground truth) and evaluate it."""
    prestart()  # first: its start-up overlaps the imports below
    cfg = _load(config, set_)
    from flows.benchmark import benchmark as benchmark_flow
    from flows.benchmark import parse_plan
    from flows.evaluate import parse_methods
    from flows.process_scan import STAGES
    from storage.errors import ScanInputError

    try:
        plan = parse_plan(presets, seeds)
        chosen = parse_methods(methods)
    except ScanInputError as exc:
        _fail(str(exc))
    _run_guarded(benchmark_flow, out, plan, frames, chosen, cfg, until or STAGES[-1], workers)
    _print_results(out / "results")


@app.command()
def info(
    store: Annotated[Path, typer.Argument(help="A scan store made by `pickscan ingest`.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Describe a scan store: frames, resolution, fps, duration, intrinsics, trajectory, depth validity."""
    _print_summary(store, as_json)


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the demo's capture and run.")] = Path("demo-output"),
) -> None:
    """The main job on the embedded default: generate the `tiny` synthetic capture and discover its objects."""
    prestart()  # first: its start-up overlaps the imports below
    from flows.process_scan import process_scan
    from pickscan_tasks.config import PickScanConfig
    from pickscan_tasks.synth.config import preset
    from pickscan_tasks.synth.generate import generate
    from storage.ground_truth import GroundTruth

    capture = out / "capture"
    if not (capture / "gt.zarr" / "zarr.json").is_file():
        console.print(f"generating the synthetic capture {capture} (preset tiny)")
        generate(preset("tiny"), capture)
    discovery = _run_guarded(process_scan, capture / "scan.r3d", out / "run", PickScanConfig())
    _print_discovery(out / "run", discovery)
    truth = GroundTruth.open(capture / "gt.zarr")
    spans = ", ".join(f"{truth.object_names[k]} frames {a}-{b}" for k, a, b in truth.interactions.tolist())
    console.print(f"ground truth: static phase ends at frame {truth.static_end_frame}; handled: {spans}")


@app.command("config")
def show_config(config: ConfigOpt = None, set_: SetOpt = []) -> None:
    """Print the resolved parameters as YAML (defaults, then --config, then --set)."""
    import yaml

    cfg = _load(config, set_)
    console.print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), end="", highlight=False)


def _print_summary(store_path, as_json: bool) -> None:
    from storage.errors import ScanInputError
    from storage.store import ScanStore

    try:
        summary = ScanStore.open(Path(store_path), mode="r").summary()
    except ScanInputError as exc:
        _fail(str(exc))
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
        return
    table = Table(title=f"scan store {summary['store']}", show_header=False)
    K = summary["K"]
    rows = [
        ("source", f"{summary['source']} ({summary['layout']})"),
        ("frames", str(summary["frames"])),
        ("resolution", f"{summary['width']}x{summary['height']} (RGB source {summary['source_resolution'][0]}x{summary['source_resolution'][1]})"),
        ("fps / duration", f"{summary['fps']:g} fps, {summary['duration_s']:.2f} s"),
        ("K", f"fx {K[0][0]:.3f}  fy {K[1][1]:.3f}  cx {K[0][2]:.3f}  cy {K[1][2]:.3f}"),
        ("poses", f"trajectory {summary['trajectory_length_m']:.3f} m" if summary["has_poses"] else "none (estimated by RGB-D odometry in `pickscan run`)"),
        ("depth valid", f"{100 * summary['depth_valid_fraction']:.1f} % of pixels (worst frame {summary['depth_valid_fraction_min_frame']})"),
        ("confidence / IMU", f"{'yes' if summary['has_confidence'] else 'no'} / {summary['imu_samples']} samples"),
        ("steps", ", ".join(f"{k}{'' if v else ' (incomplete)'}" for k, v in summary["steps"].items())),
    ]
    for k, v in rows:
        table.add_row(k, v)
    console.print(table)


from flows.synth import synth  # noqa: E402  (registered here so that every command lives in one app)

app.command(help="Generate a synthetic capture with ground truth (PickScan-Synth).")(synth)


if __name__ == "__main__":
    app()
