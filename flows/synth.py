"""``pickscan synth``: generate a synthetic capture with ground truth (register with ``app.command()(synth)``)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer


def synth(
    out: Annotated[Path, typer.Option("--out", help="Output folder (replaced when complete): scan.r3d, gt.zarr, meshes/, imu.csv, preview.png.")],
    scene: Annotated[Optional[Path], typer.Option("--scene", help="Scene YAML file (paths relative to it).")] = None,
    preset: Annotated[Optional[str], typer.Option("--preset", help="Built-in scene: paper-1, paper-2, paper-3, lego-grid, clutter, fast, twice, tiny.")] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Override the scene's random seed.")] = None,
    frames: Annotated[Optional[int], typer.Option("--frames", min=1, help="Stop after this many frames (a shortened capture).")] = None,
    duration: Annotated[Optional[float], typer.Option("--duration", min=0.1, help="Stop after this many seconds of capture.")] = None,
    static_s: Annotated[Optional[float], typer.Option("--static-s", min=1.0, help="Override the static phase length, seconds.")] = None,
    workers: Annotated[Optional[int], typer.Option("--workers", min=1, help="Rendering processes (default: one per core, at most 8, or 1 for a small capture; 1 = in this process). The output does not depend on it.")] = None,
) -> None:
    """Render a synthetic RGB-D capture of objects handled on a table, with full ground truth."""
    from pickscan_tasks.synth.config import load_scene
    from pickscan_tasks.synth.config import preset as load_preset
    from pickscan_tasks.synth.generate import generate
    from pickscan_tasks.synth.workers import WorkerError
    from storage.errors import ScanInputError

    try:
        if (scene is None) == (preset is None):
            raise ScanInputError("pickscan synth", "give exactly one of --scene FILE or --preset NAME")
        overrides = {"seed": seed, "static_s": static_s}
        cfg = load_scene(scene, **overrides) if scene is not None else load_preset(preset, **overrides)
        limit = frames
        if duration is not None:
            by_time = max(1, int(round(duration * cfg.fps)))
            limit = by_time if limit is None else min(limit, by_time)
        if limit is not None:
            cfg = cfg.model_copy(update={"max_frames": limit})

        def report(done: int, total: int) -> None:
            print(f"\rrendered {done}/{total} frames", end="", file=sys.stderr, flush=True)

        result = generate(cfg, out, progress=report, workers=workers)
    except ScanInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise typer.Exit(2) from None
    except WorkerError as exc:
        print(f"\nerror: {exc}", file=sys.stderr)
        raise typer.Exit(1) from None
    print("", file=sys.stderr)
    print(
        f"wrote {result.out}: {result.num_frames} frames at {cfg.fps:g} fps, arm from frame {result.static_end_frame}, "
        f"{len(result.interactions)} interactions, {result.frames_per_second:.1f} frames/s"
    )
