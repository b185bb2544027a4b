"""The developer benchmark: generate its synthetic scans (reusing finished ones), then evaluate them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from flows.evaluate import METHODS, evaluate, pending_runs_bytes, scan_pixels
from flows.process_scan import STAGES
from pickscan_tasks.config import PickScanConfig
from storage.errors import ScanInputError, require_free_space

if TYPE_CHECKING:
    from pickscan_tasks.synth.config import SceneConfig

#: Issue 7's developer benchmark: the paper-like presets with several seeds, then one scan of each stress case.
SEEDED_PRESETS = ("paper-1", "paper-2", "paper-3")
SINGLE_PRESETS = ("lego-grid", "clutter", "twice")
DEFAULT_SEEDS = (0, 1, 2)
PLAN_FILE = "benchmark.json"
#: Disk a generated scan takes per depth pixel of its frames (bytes; capture, ground truth, meshes), measured on
#: paper-1 s0 (5317 frames of 192×256: 2.51 GB).
SCAN_BYTES_PER_PIXEL = 9.61


def benchmark_plan(presets: tuple[str, ...] = SEEDED_PRESETS + SINGLE_PRESETS, seeds: tuple[int, ...] = DEFAULT_SEEDS) -> list[tuple[str, int]]:
    """``(preset, seed)`` of every scan, in order: the paper presets with every seed, any other preset once, with
    the first seed (its scene is a stress case, not a sample of a distribution)."""
    if not presets or not seeds:
        raise ScanInputError("pickscan benchmark", "give at least one preset and one seed")
    return [(p, s) for p in presets for s in (seeds if p in SEEDED_PRESETS else seeds[:1])]


def parse_plan(presets: str, seeds: str) -> list[tuple[str, int]]:
    """:func:`benchmark_plan` from the command line's comma-separated ``--presets`` and ``--seeds``; a one-line
    :class:`ScanInputError` for an unknown preset or a seed that is not an integer."""
    from pickscan_tasks.synth.config import PRESETS

    names = tuple(p.strip() for p in presets.split(",") if p.strip())
    unknown = [p for p in names if p not in PRESETS]
    if unknown:
        raise ScanInputError("--presets", f"unknown preset(s) {', '.join(unknown)}; choose from {', '.join(PRESETS)}")
    try:
        numbers = tuple(int(s) for s in seeds.split(",") if s.strip())
    except ValueError:
        raise ScanInputError("--seeds", f"{seeds!r}: expected comma-separated integers") from None
    return benchmark_plan(names, numbers)


def scan_name(preset: str, seed: int) -> str:
    """Folder name of a benchmark scan, ``<preset>-s<seed>`` (as in the developer benchmark folders)."""
    return f"{preset}-s{seed}"


@task(name="generate-scan", cache_policy=NO_CACHE)
def generate_scan(preset: str, seed: int, frames: int | None, out: Path, workers: int | None = None) -> Path:
    """Generate one synthetic scan into ``out`` unless a finished one made with the same preset, seed and frame
    limit is there (its ``benchmark.json`` says how it was made). Not cached by Prefect: the folder is the cache."""
    from pickscan_tasks.synth.generate import generate

    if is_generated(preset, seed, frames, out):
        return out
    generate(scan_config(preset, seed, frames), out, workers=workers)
    (out / PLAN_FILE).write_text(json.dumps({"preset": preset, "seed": seed, "frames": frames}) + "\n")
    return out


def is_generated(preset: str, seed: int, frames: int | None, out: Path) -> bool:
    """``out`` holds a finished scan made with this preset, seed and frame limit (its ``benchmark.json`` says so)."""
    marker = Path(out) / PLAN_FILE
    return (Path(out) / "gt.zarr" / "zarr.json").is_file() and marker.is_file() and json.loads(marker.read_text()) == {"preset": preset, "seed": seed, "frames": frames}


def scan_config(preset: str, seed: int, frames: int | None) -> SceneConfig:
    """The generator's scene of a benchmark scan."""
    from pickscan_tasks.synth.config import preset as load_preset

    cfg = load_preset(preset, seed=seed)
    return cfg if frames is None else cfg.model_copy(update={"max_frames": frames})


def benchmark_disk_bytes(out: Path, plan: list[tuple[str, int]], frames: int | None, methods: tuple[str, ...]) -> int:
    """The disk (bytes) the benchmark is still to write: the scans not generated yet (their frame counts planned
    without rendering) and the runs not finished yet (:func:`flows.evaluate.pending_runs_bytes`), estimated."""
    from pickscan_tasks.synth.generate import planned_frames

    scans, pixels, to_generate = Path(out) / "scans", {}, 0
    for preset, seed in plan:
        folder = scans / scan_name(preset, seed)
        if is_generated(preset, seed, frames, folder):
            pixels[folder.name] = scan_pixels(folder)
        else:
            cfg = scan_config(preset, seed, frames)
            pixels[folder.name] = planned_frames(cfg) * cfg.depth_size[0] * cfg.depth_size[1]
            to_generate += pixels[folder.name]
    return int(to_generate * SCAN_BYTES_PER_PIXEL) + pending_runs_bytes(pixels, methods, Path(out) / "results" / "runs")


@flow(name="benchmark", flow_run_name="benchmark {out}")
def benchmark(out: Path, plan: list[tuple[str, int]], frames: int | None = None, methods: tuple[str, ...] = METHODS, config: PickScanConfig = PickScanConfig(), until: str = STAGES[-1], workers: int | None = None) -> list[dict]:
    """Generate the scans of ``plan`` into ``out/scans/<preset>-s<seed>/`` and evaluate them into ``out/results/``.
    Refused first, with a one-line error, when what it is still to write (:func:`benchmark_disk_bytes`) exceeds
    the free disk.

    Returns:
        The rows of ``out/results/results.csv``.
    """
    require_free_space(out, benchmark_disk_bytes(out, plan, frames, methods), f"the benchmark ({len(plan)} scan(s), {len(methods)} method(s))")
    scans = Path(out) / "scans"
    for preset, seed in plan:
        generate_scan(preset, seed, frames, scans / scan_name(preset, seed), workers)
    return evaluate(scans, Path(out) / "results", methods, config, until, only=tuple(scan_name(p, s) for p, s in plan))
