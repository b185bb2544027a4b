"""Discovery accuracy and speed on a folder of synthetic captures (each a `pickscan synth` output).

For every scan folder (holding scan.r3d and gt.zarr) this runs the whole command `pickscan run scan.r3d
--until discovery` in a fresh process (wall time and peak memory measured), then compares with the ground
truth and prints a table per scan and the figures of issue 4:

* temporal IoU of each handled object's true interaction with its matched detection (Hungarian);
* spurious interactions (detections matched to no true interaction with IoU >= 0.5);
* arm mask IoU on frames with a true arm (mean over frames);
* best-frame candidate mask IoU with the true mask of the matched object;
* camera trajectory error (median translation, mm) of the device poses and of the refined ones;
* frames/s per step, for the whole command, and peak RSS.

    .venv/bin/python benchmarks/discovery.py /tmp/devbench [--out /tmp/devbench-runs] [--only paper-1-s0 ...]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zarr

from pickscan_tasks.masks import masks_iou
from pickscan_tasks.metrics import match_intervals, trajectory_errors
from flows.evaluate import find_scans
from storage.ground_truth import GroundTruth

RUN = r"""
import json, resource, subprocess, sys, time, os
t = time.perf_counter()
p = subprocess.run(sys.argv[1:], capture_output=True, text=True, env={**os.environ, "PICKSCAN_PROGRESS": "0"})
print(json.dumps({"rc": p.returncode, "stderr": p.stderr[-2000:], "seconds": time.perf_counter() - t,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))
"""


def run_scan(scan_dir: Path, out: Path, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "flows.cli", "run", str(scan_dir / "scan.r3d"), "--out", str(out), "--until", "discovery", *extra]
    done = subprocess.run([sys.executable, "-c", RUN, *cmd], capture_output=True, text=True, check=True)
    return json.loads(done.stdout)


def evaluate(scan_dir: Path, run_dir: Path) -> dict:
    gt = GroundTruth.open(scan_dir / "gt.zarr")
    store = zarr.open_group(str(run_dir / "scan.zarr"), mode="r")
    discovery = json.loads((run_dir / "discovery.json").read_text())
    found = [(i["start"], i["end"]) for i in discovery["interactions"]]
    truth = [(int(s), int(e)) for _, s, e in gt.interactions]
    per_truth, spurious = match_intervals(found, truth)
    # arm IoU over frames with a true arm, chunk by chunk
    arm = store["arm"]["mask"]
    ious = []
    T = gt.num_frames
    for a in range(0, T, 256):
        b = min(T, a + 256)
        true_arm = np.asarray(gt.instance[a:b]) == GroundTruth.ARM_ID
        has = true_arm.reshape(b - a, -1).any(axis=1)
        if has.any():
            ious.append(masks_iou(np.asarray(arm[a:b])[has], true_arm[has]))
    arm_iou = float(np.nanmean(np.concatenate(ious))) if ious else float("nan")
    # best-frame candidate IoU against the true object of the matched interaction
    best_ious = []
    cand = store["candidates"]["mask"]
    for i in discovery["interactions"]:
        overlaps = [max(0, min(i["end"], e) - max(i["start"], s) + 1) for (s, e) in truth]
        if not overlaps or max(overlaps) == 0:
            continue
        k = int(gt.interactions[int(np.argmax(overlaps))][0])
        f = i["best_frame"]
        best_ious.append(float(masks_iou(np.asarray(cand[f : f + 1]), gt.object_mask(k, f, f + 1))[0]))
    vio = np.asarray(store["input"]["poses"][...])
    refined = np.asarray(store["poses"]["refined"][...])
    vio_t, _ = trajectory_errors(vio, gt.camera_poses)
    ref_t, _ = trajectory_errors(refined, gt.camera_poses)
    timings = json.loads((run_dir / "timings.json").read_text())
    return {
        "frames": T,
        "static_end": (discovery["static_end_frame"], gt.static_end_frame),
        "tiou": per_truth,
        "spurious": spurious,
        "arm_iou": arm_iou,
        "best_iou": best_ious,
        "traj_vio_mm": float(np.median(vio_t) * 1000),
        "traj_refined_mm": float(np.median(ref_t) * 1000),
        "timings": timings,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="passed to pickscan run")
    args = parser.parse_args()
    out = args.out or args.dataset.parent / f"{args.dataset.name}-runs"
    scans = find_scans(args.dataset, tuple(args.only) if args.only else None)
    extra = [x for o in args.overrides for x in ("--set", o)]
    print(f"cores: {len(os.sched_getaffinity(0))}; {len(scans)} scans; {time.strftime('%Y-%m-%d')}")
    header = f"{'scan':<14} {'frames':>6} {'static end':>11} {'tIoU per object':>22} {'spur':>4} {'arm IoU':>7} {'best IoU':>16} {'traj mm vio/ref':>15} {'steps f/s':>9} {'cmd f/s':>7} {'RSS MB':>6}"
    print(header)
    rows = []
    for scan in scans:
        measured = run_scan(scan, out / scan.name, extra)
        if measured["rc"] != 0:
            print(f"{scan.name:<14} FAILED: {measured['stderr'].strip().splitlines()[-1:]}")
            continue
        r = evaluate(scan, out / scan.name)
        t = r["timings"]
        step_s = sum(v.get("compute_s") or 0 for k, v in t.items() if k not in ("ingest", "total"))
        step_cpu = sum(v.get("cpu_s") or 0 for k, v in t.items() if k not in ("ingest", "total"))
        r["steps_fps"] = r["frames"] / max(step_s, 1e-9)
        # what two free cores would give if the steps kept both busy: frames / (CPU seconds / 2)
        r["steps_fps_cpu"] = r["frames"] / max(step_cpu / 2, 1e-9)
        r["command_fps"] = r["frames"] / measured["seconds"]
        r["peak_rss_mb"] = measured["peak_rss_mb"]
        rows.append((scan.name, r))
        tiou = " ".join(f"{x:.2f}" for x in r["tiou"])
        best = " ".join(f"{x:.2f}" for x in r["best_iou"])
        print(f"{scan.name:<14} {r['frames']:>6} {r['static_end'][0]:>5}/{r['static_end'][1]:<5} {tiou:>22} {r['spurious']:>4} {r['arm_iou']:>7.3f} {best:>16} {r['traj_vio_mm']:>7.1f}/{r['traj_refined_mm']:<7.1f} {r['steps_fps']:>9.0f} {r['command_fps']:>7.0f} {r['peak_rss_mb']:>6.0f}")
    if not rows:
        return
    all_tiou = [x for _, r in rows for x in r["tiou"]]
    print()
    print(f"handled objects: {len(all_tiou)}; tIoU min {min(all_tiou):.3f}, mean {statistics.mean(all_tiou):.3f} (targets: all >= 0.5, mean >= 0.8)")
    print(f"spurious: paper {sum(r['spurious'] for n, r in rows if n.startswith('paper'))}, others max {max([r['spurious'] for n, r in rows if not n.startswith('paper')], default=0)}")
    print(f"arm IoU mean {statistics.mean(r['arm_iou'] for _, r in rows):.3f} (target >= 0.85); best-frame IoU mean {statistics.mean([x for _, r in rows for x in r['best_iou']] or [float('nan')]):.3f} (target >= 0.85)")
    print(f"trajectory median error vio {statistics.mean(r['traj_vio_mm'] for _, r in rows):.1f} mm, refined {statistics.mean(r['traj_refined_mm'] for _, r in rows):.1f} mm")
    steps = {}
    for _, r in rows:
        for k, v in r["timings"].items():
            if k not in ("total",) and v.get("compute_s" if k != "ingest" else "seconds"):
                steps.setdefault(k, []).append(r["frames"] / (v.get("compute_s") or v["seconds"]))
    print("frames/s per step (median over scans): " + ", ".join(f"{k} {statistics.median(v):.0f}" for k, v in steps.items()))
    cpu_steps = {}
    for _, r in rows:
        for k, v in r["timings"].items():
            if k not in ("total", "ingest") and v.get("cpu_s"):
                cpu_steps.setdefault(k, []).append(r["frames"] / (v["cpu_s"] / 2))
    print("frames/s per step from CPU time, frames / (cpu_s / 2) (median over scans): " + ", ".join(f"{k} {statistics.median(v):.0f}" for k, v in cpu_steps.items()))
    print(f"steps 2-9 from CPU time: {statistics.median(r['steps_fps_cpu'] for _, r in rows):.0f} frames/s median (load average now {os.getloadavg()[0]:.1f})")
    print(f"steps 2-9 frames/s median {statistics.median(r['steps_fps'] for _, r in rows):.0f} (target >= 150); whole command median {statistics.median(r['command_fps'] for _, r in rows):.0f} frames/s; peak RSS max {max(r['peak_rss_mb'] for _, r in rows):.0f} MB")
    (out / "discovery-benchmark.json").write_text(json.dumps({n: r for n, r in rows}, indent=2, default=float))


if __name__ == "__main__":
    main()
