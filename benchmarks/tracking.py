"""Mask-tracking accuracy and speed on a folder of synthetic captures (each a `pickscan synth` output).

For every scan folder (holding scan.r3d and gt.zarr) this runs `pickscan run scan.r3d --until tracking` in a
fresh process (discovery steps come from the cache when the run folder already holds them), then compares
every surviving object's masks with the ground truth and prints the figures of issue 5:

* each surviving object is matched to the true object it follows: the one under most of its mask at its best
  frame (its seed), else the one whose handled spans overlap its interactions most;
* mean mask IoU over the true interaction frames of that object, and over all frames where it is visible
  (at least 100 true pixels, the reference's minimum blob at 192x256); frames where it is visible and the
  mask is empty count as 0;
* wrong-object frames: frames where an object's mask covers more pixels of another true object than of its own;
* surviving duplicates: survivors matched to a true object that already has one; handled objects missed;
* in-hand poses: over the object's true interaction frames, the share with a tracked pose, and where there is
  one its translation (of the object's centroid, cm) and rotation (deg) error, medians, and the share of the
  interaction frames within 1 cm and 5°; the track's object frame is aligned with the true mesh frame at its
  best frame, where the tracker defines it (the seed's centroid, the world's axes), so the errors are the
  drift of the tracked motion from there;
* frames/s per object: the tracker's own timing, frames / wall seconds of its task (objects run in parallel on
  the cores, and the machine may be shared) and frames / CPU seconds of its thread (one core's worth);
* the tracking stage's throughput: frames times objects tracked, over the wall seconds of the whole stage (its
  fan-out, duplicate suppression and writes included; not for ``--retrack``, which runs no stage). On two
  cores the stage runs two objects at a time, so this is the rate at which the machine tracks objects, where
  a task's own rate counts every object as if it had the machine to itself.

    .venv/bin/python benchmarks/tracking.py /tmp/bench [--out /tmp/tracking-runs] [--only twice-s0 ...] [--set arm.backend=gt]
    .venv/bin/python benchmarks/tracking.py /tmp/bench --runs RESULTS/runs --method ours   # score an evaluation's runs

With ``--runs`` nothing is run: the run folders ``RUNS/<scan>/<method>/`` that `pickscan eval` or `pickscan
benchmark` left are scored as they are (scans without one are skipped), speeds being those recorded when the
tracking was computed.

With ``--runs`` and ``--retrack`` each surviving object is tracked again by this checkout's tracker, alone and
read-only, from its run's discovery outputs (seed, camera poses, arm, candidates), with the default tracking
parameters and ``--set tracking.KEY=VALUE`` overrides, in a few minutes instead of the hour a new benchmark
takes (an edit to the tracker's code, or to code it imports, invalidates tracking and every step after it).
Duplicate suppression is not redone: where a track was suppressed, the survivor's take-over of its frames is
missing (the scan's line says so). Speeds are then those of one object at a time on an otherwise idle core.

    .venv/bin/python benchmarks/tracking.py /tmp/bench --runs RESULTS/runs --retrack [--set tracking.hand_arm_log_odds=1.0]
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

from flows.evaluate import find_scans
from pickscan_tasks.config import PickScanConfig, load_config
from pickscan_tasks.metrics import object_pose_errors
from storage.geometry import invert_rigid
from storage.ground_truth import GroundTruth
from storage.store import ScanStore

#: A true object is visible in a frame when it covers at least this many pixels.
MIN_VISIBLE_PX = 100
#: An in-hand pose is right when within both bounds of the truth (metres, degrees): issue 6's per-object bounds
#: on the reconstruction's median pose error.
POSE_OK_M, POSE_OK_DEG = 0.01, 5.0


def run_scan(scan_dir: Path, out: Path, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "flows.cli", "run", str(scan_dir / "scan.r3d"), "--out", str(out), "--until", "tracking", *extra]
    started = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PICKSCAN_PROGRESS": "0"})
    return {"rc": done.returncode, "stderr": done.stderr[-2000:], "seconds": time.perf_counter() - started}


def match_object(record: dict, mask: zarr.Array, interactions: dict[int, tuple[int, int]], gt: GroundTruth) -> int | None:
    """The true object the track follows: the one covering most of its mask at its best frame (the seed),
    else the one whose handled spans overlap its interactions most; None when neither finds one."""
    f = record["best_frame"]
    labels = np.asarray(gt.instance[f])[np.asarray(mask[f])]
    labels = labels[(labels > 0) & (labels != GroundTruth.ARM_ID)]
    if labels.size:
        return int(np.bincount(labels).argmax()) - 1
    overlap: dict[int, int] = {}
    for i in record["interaction_ids"]:
        s, e = interactions[i]
        for k, a, b in gt.interactions.tolist():
            overlap[k] = overlap.get(k, 0) + max(0, min(e, b) - max(s, a) + 1)
    if not overlap or max(overlap.values()) == 0:
        return None
    return max(overlap, key=overlap.get)


def evaluate_object(mask: zarr.Array, gt: GroundTruth, k: int, chunk: int = 128) -> dict:
    """IoU per frame over visible frames, the interaction-frame subset, wrong-object frames, chunk by chunk."""
    T = gt.num_frames
    handled = np.zeros(T, bool)
    for kk, a, b in gt.interactions.tolist():
        if kk == k:
            handled[a : b + 1] = True
    ious, inter_ious, wrong = [], [], 0
    for a in range(0, T, chunk):
        b = min(T, a + chunk)
        m = np.asarray(mask[a:b]).reshape(b - a, -1)
        inst = np.asarray(gt.instance[a:b]).reshape(b - a, -1)
        own = inst == k + 1
        area = own.sum(axis=1)
        inter = (m & own).sum(axis=1)
        union = (m | own).sum(axis=1)
        iou = np.where(union > 0, inter / np.maximum(union, 1), np.nan)
        visible = area >= MIN_VISIBLE_PX
        ious.extend(iou[visible].tolist())
        inter_ious.extend(iou[visible & handled[a:b]].tolist())
        for f in np.flatnonzero(m.any(axis=1)):
            labels = inst[f][m[f]]
            others = labels[(labels > 0) & (labels != GroundTruth.ARM_ID) & (labels != k + 1)]
            if others.size and np.bincount(others).max() > np.count_nonzero(labels == k + 1):
                wrong += 1
    return {
        "iou_interaction": float(np.mean(inter_ious)) if inter_ious else float("nan"),
        "iou_visible": float(np.mean(ious)) if ious else float("nan"),
        "interaction_frames": len(inter_ious),
        "visible_frames": len(ious),
        "wrong_frames": wrong,
    }


def evaluate_poses(poses: np.ndarray, gt: GroundTruth, k: int, best_frame: int) -> dict:
    """The in-hand poses of a track (``poses`` (T,4,4) object-to-world, NaN where unknown) against true object
    ``k``'s over its interaction frames: the share with a pose, the median translation (cm) and rotation (deg)
    errors, and the share within :data:`POSE_OK_M` and :data:`POSE_OK_DEG`. The object frame is aligned with
    the mesh frame at ``best_frame``, where the tracker defines it (a track without a pose there has none)."""
    frames = np.concatenate([np.arange(a, b + 1) for kk, a, b in gt.interactions.tolist() if kk == k] or [np.zeros(0, int)])
    if not frames.size:
        return {"pose_known": float("nan"), "pose_cm": float("nan"), "pose_deg": float("nan"), "pose_ok": float("nan")}
    est, truth = poses[frames], gt.object_poses[k][frames]
    # NaN where the best frame has no pose: then every error is NaN
    dt, dr = object_pose_errors(est, truth, invert_rigid(gt.object_poses[k][best_frame]) @ poses[best_frame])
    known = np.isfinite(dt)
    return {
        "pose_known": float(known.mean()),
        "pose_cm": float(np.median(dt[known]) * 100) if known.any() else float("nan"),
        "pose_deg": float(np.median(dr[known])) if known.any() else float("nan"),
        "pose_ok": float((known & (np.nan_to_num(dt, nan=np.inf) <= POSE_OK_M) & (np.nan_to_num(dr, nan=np.inf) <= POSE_OK_DEG)).mean()),
    }


def retrack(run_dir: Path, object_id: int, config: PickScanConfig) -> tuple[np.ndarray, np.ndarray, dict]:
    """Track object ``object_id`` of a run again with this checkout's tracker, alone, reading the run's store
    only: its (T,h,w) bool masks, (T,4,4) poses and the tracker's statistics."""
    from pickscan_tasks.oracle import STEP as ORACLE_STEP
    from pickscan_tasks.tracking import read_seeds, track_seed_record

    store = ScanStore.open(run_dir / "scan.zarr", mode="r")
    seed = next(s for s in read_seeds(store, ORACLE_STEP if ORACLE_STEP in store.root else "best_frames") if s["id"] == object_id)
    masks = np.zeros((store.num_frames, *store.frame_size), bool)

    def write(a: int, m: np.ndarray) -> None:
        masks[a : a + len(m)] = m

    poses, stats = track_seed_record(store, seed, config.tracking, config.moving.rho_m, write)
    return masks, poses, stats


def evaluate(scan_dir: Path, run_dir: Path, retrack_with: PickScanConfig | None = None) -> dict:
    """Score the surviving tracks of ``run_dir`` against the scan's ground truth; with ``retrack_with``, tracks
    made again by :func:`retrack` with that configuration instead of the stored ones."""
    gt = GroundTruth.open(scan_dir / "gt.zarr")
    store = zarr.open_group(str(run_dir / "scan.zarr"), mode="r")
    records = json.loads((run_dir / "objects.json").read_text())["objects"]
    interactions = {r["id"]: (r["start"], r["end"]) for r in records}
    stats = {s["id"]: s for s in store["objects"].attrs["tracking"]}
    masks = {r["id"]: store["objects"][str(r["id"])]["mask"] for r in records}
    poses = {r["id"]: store["objects"][str(r["id"])]["poses"] for r in records}
    if retrack_with is not None:
        retracked = {r["id"]: retrack(run_dir, r["id"], retrack_with) for r in records if not r["suppressed"]}
        masks.update({i: m for i, (m, _, _) in retracked.items()})
        poses.update({i: p for i, (_, p, _) in retracked.items()})
        stats = {i: s for i, (_, _, s) in retracked.items()}  # the survivors' speeds only: nothing else ran
    survivors, taken, duplicates = [], set(), 0
    for r in records:
        if r["suppressed"]:
            continue
        k = match_object(r, masks[r["id"]], interactions, gt)
        fps = stats[r["id"]].get("frames_per_s")
        cpu_fps = stats[r["id"]].get("frames_per_cpu_s")
        if k is None:
            survivors.append({"id": r["id"], "object": None, "fps": fps, "cpu_fps": cpu_fps})
            continue
        duplicates += k in taken
        taken.add(k)
        survivors.append({"id": r["id"], "object": gt.object_names[k], "fps": fps, "cpu_fps": cpu_fps, **evaluate_object(masks[r["id"]], gt, k), **evaluate_poses(np.asarray(poses[r["id"]][...]), gt, k, r["best_frame"])})
    handled = {int(k) for k in gt.interactions[:, 0].tolist()}
    timings = json.loads((run_dir / "timings.json").read_text())
    return {
        "frames": gt.num_frames,
        "objects": len(records),
        "survivors": survivors,
        "duplicates": duplicates,
        "unmatched": sum(s["object"] is None for s in survivors),
        "missed": len(handled - taken),
        "fps_per_object": [stats[i]["frames_per_s"] for i in sorted(stats)],
        "cpu_fps_per_object": [stats[i]["frames_per_cpu_s"] for i in sorted(stats)],
        "tracking_s": timings.get("objects", {}).get("compute_s"),
        "suppressed": sum(bool(r["suppressed"]) for r in records),
    }


def stage_throughput(result: dict) -> float:
    """Frames times objects tracked (suppressed ones included: each was tracked) per wall second of the tracking
    stage, from an :func:`evaluate` result of a run that computed its tracking."""
    return result["objects"] * result["frames"] / result["tracking_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="passed to pickscan run")
    parser.add_argument("--runs", type=Path, default=None, help="score existing run folders RUNS/<scan>/<method>/ instead of running")
    parser.add_argument("--method", default="ours", help="with --runs: which method's folders")
    parser.add_argument("--retrack", action="store_true", help="with --runs: track the survivors again with this checkout's tracker (--set applies to it)")
    args = parser.parse_args()
    if args.retrack and args.runs is None:
        parser.error("--retrack needs --runs")
    retrack_with = load_config(None, args.overrides) if args.retrack else None
    out = args.out or args.dataset.parent / f"{args.dataset.name}-runs"
    if args.runs is not None:
        out = args.out or args.runs
    scans = find_scans(args.dataset, tuple(args.only) if args.only else None)
    extra = [x for o in args.overrides for x in ("--set", o)]
    print(f"cores: {len(os.sched_getaffinity(0))}; {len(scans)} scans; {time.strftime('%Y-%m-%d')}; overrides: {args.overrides or 'none'}")
    print(f"{'scan':<14} {'obj':>3} {'true object':<16} {'IoU inter':>9} {'IoU vis':>7} {'frames i/v':>11} {'wrong':>5} {'f/s':>6} {'f/cpu-s':>7} {'pose known':>10} {'cm':>5} {'deg':>6} {'1cm,5deg':>8}")
    rows = []
    for scan in scans:
        if args.runs is not None:
            run_dir = args.runs / scan.name / args.method
            if not (run_dir / "objects.json").is_file():
                continue
        else:
            run_dir = out / scan.name
            measured = run_scan(scan, run_dir, extra)
            if measured["rc"] != 0:
                print(f"{scan.name:<14} FAILED: {measured['stderr'].strip().splitlines()[-1:]}")
                continue
        r = evaluate(scan, run_dir, retrack_with)
        rows.append((scan.name, r))
        for s in r["survivors"]:
            if s["object"] is None:
                print(f"{scan.name:<14} {s['id']:>3} {'(no true object)':<16}")
                continue
            f = s["fps"]
            print(f"{scan.name:<14} {s['id']:>3} {s['object']:<16} {s['iou_interaction']:>9.3f} {s['iou_visible']:>7.3f} {s['interaction_frames']:>5}/{s['visible_frames']:<5} {s['wrong_frames']:>5} {'' if f is None else f'{f:.0f}':>6} {s['cpu_fps']:>7.0f} {s['pose_known']:>10.2f} {s['pose_cm']:>5.1f} {s['pose_deg']:>6.1f} {s['pose_ok']:>8.2f}")
        stage = "" if retrack_with is not None or not r["tracking_s"] else f", tracking stage {stage_throughput(r):.0f} object-frames/s"
        print(f"{scan.name:<14} objects {r['objects']}, survivors {len(r['survivors'])}, surviving duplicates {r['duplicates']}, unmatched {r['unmatched']}, handled objects missed {r['missed']}; frames/s per object median {statistics.median(r['fps_per_object']) if r['fps_per_object'] else float('nan'):.0f}{stage}" + (" (retracked alone: the suppressed tracks' take-over is missing)" if retrack_with is not None and r["suppressed"] else ""))
    if not rows:
        return
    matched = [s for _, r in rows for s in r["survivors"] if s["object"] is not None]
    print()
    if matched:
        print(f"mean IoU over interaction frames {np.nanmean([s['iou_interaction'] for s in matched]):.3f} (target >= 0.85), over visible frames {np.nanmean([s['iou_visible'] for s in matched]):.3f} (target >= 0.80)")
        print(f"in-hand poses over the interaction frames: known {np.nanmean([s['pose_known'] for s in matched]):.2f}, median error {np.nanmedian([s['pose_cm'] for s in matched]):.1f} cm / {np.nanmedian([s['pose_deg'] for s in matched]):.1f} deg (medians over objects), within 1 cm and 5 deg {np.nanmean([s['pose_ok'] for s in matched]):.2f} of the frames (mean over objects)")
    print(f"wrong-object frames {sum(s['wrong_frames'] for s in matched)} (target 0); surviving duplicates {sum(r['duplicates'] for _, r in rows)} (target 0)")
    fps = [f for _, r in rows for f in r["fps_per_object"]]
    cpu = [f for _, r in rows for f in r["cpu_fps_per_object"]]
    if fps:
        print(f"frames/s per object (wall, objects in parallel): median {statistics.median(fps):.0f}, min {min(fps):.0f} (target >= 100)")
        print(f"frames per CPU-second per object (one core): median {statistics.median(cpu):.0f}, min {min(cpu):.0f}")
    stages = [stage_throughput(r) for _, r in rows if r["tracking_s"]]
    if stages and retrack_with is None:
        print(f"tracking stage, object-frames per wall second (objects x frames / stage seconds): median {statistics.median(stages):.0f}, min {min(stages):.0f}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "tracking-benchmark.json").write_text(json.dumps({n: r for n, r in rows}, indent=2, default=float))


if __name__ == "__main__":
    main()
