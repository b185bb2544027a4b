"""The developer benchmark: generate its synthetic scans (reusing finished ones), then evaluate them."""

from __future__ import annotations

import json
from pathlib import Path

from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from flows.evaluate import METHODS, evaluate
from flows.process_scan import STAGES
from pickscan_tasks.config import PickScanConfig
from storage.errors import ScanInputError

#: Issue 7's developer benchmark: the paper-like presets with several seeds, then one scan of each stress case.
SEEDED_PRESETS = ("paper-1", "paper-2", "paper-3")
SINGLE_PRESETS = ("lego-grid", "clutter", "twice")
DEFAULT_SEEDS = (0, 1, 2)
PLAN_FILE = "benchmark.json"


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
    from pickscan_tasks.synth.config import preset as load_preset
    from pickscan_tasks.synth.generate import generate

    plan = {"preset": preset, "seed": seed, "frames": frames}
    marker = out / PLAN_FILE
    if (out / "gt.zarr" / "zarr.json").is_file() and marker.is_file() and json.loads(marker.read_text()) == plan:
        return out
    cfg = load_preset(preset, seed=seed)
    if frames is not None:
        cfg = cfg.model_copy(update={"max_frames": frames})
    generate(cfg, out, workers=workers)
    marker.write_text(json.dumps(plan) + "\n")
    return out


@flow(name="benchmark", flow_run_name="benchmark {out}")
def benchmark(out: Path, plan: list[tuple[str, int]], frames: int | None = None, methods: tuple[str, ...] = METHODS, config: PickScanConfig = PickScanConfig(), until: str = STAGES[-1], workers: int | None = None) -> list[dict]:
    """Generate the scans of ``plan`` into ``out/scans/<preset>-s<seed>/`` and evaluate them into ``out/results/``.

    Returns:
        The rows of ``out/results/results.csv``.
    """
    scans = Path(out) / "scans"
    for preset, seed in plan:
        generate_scan(preset, seed, frames, scans / scan_name(preset, seed), workers)
    return evaluate(scans, Path(out) / "results", methods, config, until, only=tuple(scan_name(p, s) for p, s in plan))
