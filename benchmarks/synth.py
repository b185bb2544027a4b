"""Speed of the synthetic capture generator on a full-size scene (192x256 depth, 720x960 RGB).

Generates a shortened ``paper-1`` (static phase cut to 3 s so that most frames show the arm and a held
object, the expensive case; first ``--frames`` frames) a few times and prints the median frames/s of the
frame loop and of the whole run (including loading meshes, stable poses, starting the worker processes
and the IMU/preview files), and the CPU time spent per frame by this process and its workers together
(a figure that other load on the machine disturbs less than wall time does).
Target: at least 25 frames/s on 2 cores.

    .venv/bin/python benchmarks/synth.py [--frames 600] [--runs 3] [--workers N]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

from pickscan_tasks.synth.config import preset
from pickscan_tasks.synth.generate import generate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--preset", default="paper-1")
    ap.add_argument("--render-scale", type=int, default=None, help="override the RGB render scale (default: the preset's, 2)")
    ap.add_argument("--workers", type=int, default=None, help="rendering processes (default: one per core, at most 8; 1 = in this process)")
    args = ap.parse_args()
    cfg = preset(args.preset, static_s=3.0, max_frames=args.frames, render_scale=args.render_scale)
    loop_fps, total_fps, cpu_ms = [], [], []
    for run in range(args.runs):
        with tempfile.TemporaryDirectory() as tmp:
            marks: list[tuple[int, float]] = []
            t0, c0 = time.perf_counter(), _cpu_seconds()
            res = generate(cfg, Path(tmp) / "out", progress=lambda done, total: marks.append((done, time.perf_counter())), workers=args.workers)
            total = time.perf_counter() - t0
            cpu_ms.append((_cpu_seconds() - c0) / res.num_frames * 1e3)
            # frame loop rate between the first and last chunk (excludes set-up and the closing files)
            (d0, t_first), (d1, t_last) = marks[0], marks[-1]
            loop_fps.append((d1 - d0) / (t_last - t_first) if d1 > d0 else float("nan"))
            total_fps.append(res.num_frames / total)
            print(f"run {run + 1}: {res.num_frames} frames, {total:.1f} s, loop {loop_fps[-1]:.1f} frames/s, overall {total_fps[-1]:.1f} frames/s, CPU {cpu_ms[-1]:.0f} ms/frame", flush=True)
    print(f"{args.preset} ({cfg.depth_size[0]}x{cfg.depth_size[1]} depth, {cfg.rgb_size[0]}x{cfg.rgb_size[1]} RGB, render scale {cfg.render_scale}):"
          f" median {statistics.median(loop_fps):.1f} frames/s in the frame loop, {statistics.median(total_fps):.1f} frames/s overall (target 25),"
          f" {statistics.median(cpu_ms):.0f} ms CPU per frame")


def _cpu_seconds() -> float:
    """User + system CPU time of this process and of its finished child processes."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


if __name__ == "__main__":
    main()
