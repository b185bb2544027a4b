"""Recompute an evaluation's tables from the exported masks and meshes, independently of pickscan's scoring code.

`pickscan eval` / `pickscan benchmark` write RESULTS/results.csv and per_object.csv from
pickscan_tasks.evaluation. This script reads only the run outputs (objects.json, the store's
objects/<id>/mask and poses, objects/<id>/mesh.ply) and the ground truth files (gt.zarr arrays read with
zarr, meshes/<name>.glb), and recomputes with its own code: mean mask IoU per detection and true object
over the frames where either mask is non-empty, a one-to-one matching (scipy's linear_sum_assignment, a match
needing IoU >= --min-mask-iou, 0.5 by default), false positives, precision, recall, and chamfer distance (trimesh surface samples, 10 000
per mesh, Open3D point-to-point ICP within 4, 2 and 1 cm in turn from the pose at the detection's best frame, two-way mean
of nearest-neighbour distances). It prints both figures side by side and exits with status 1 when they
disagree by more than the tolerances (precision and recall 1e-5, the csv's 6 digits; mask IoU 1e-4; chamfer
5 % or 0.02 cm: different samples).

    .venv/bin/python benchmarks/recompute_results.py RESULTS DATASET [--min-mask-iou 0.5]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
import zarr
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

SAMPLES = 10_000
ICP_SCHEDULE_M = (0.04, 0.02, 0.01)


def mean_mask_ious(store: zarr.Group, ids: list[str], instance: zarr.Array, handled: list[int]) -> np.ndarray:
    """(D,K) IoU averaged over the frames where the detection's or the true object's mask is non-empty."""
    total = np.zeros((len(ids), len(handled)))
    frames = np.zeros((len(ids), len(handled)))
    T = instance.shape[0]
    for a in range(0, T, 128):
        b = min(T, a + 128)
        inst = np.asarray(instance[a:b])
        for d, i in enumerate(ids):
            found = np.asarray(store[f"objects/{i}/mask"][a:b]).reshape(b - a, -1)
            for j, k in enumerate(handled):
                true = (inst == k + 1).reshape(b - a, -1)
                union = (found | true).sum(axis=1)
                inter = (found & true).sum(axis=1)
                seen = union > 0
                total[d, j] += (inter[seen] / union[seen]).sum()
                frames[d, j] += seen.sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(frames > 0, total / frames, np.nan)


def matches(iou: np.ndarray, min_iou: float) -> list[tuple[int, int]]:
    """One-to-one pairs maximising the summed IoU, each pair at least ``min_iou``."""
    if iou.size == 0:
        return []
    score = np.nan_to_num(iou, nan=0.0)
    score = np.where(score >= min_iou, score, 0.0)
    rows, cols = linear_sum_assignment(-score)
    return [(int(r), int(c)) for r, c in zip(rows, cols) if score[r, c] >= min_iou]


def surface_samples(mesh: trimesh.Trimesh, seed: int) -> np.ndarray:
    points, _ = trimesh.sample.sample_surface(mesh, SAMPLES, seed=seed)
    return np.asarray(points)


def chamfer_cm(recon: Path, truth: Path, recon_to_truth: np.ndarray) -> float:
    est = surface_samples(trimesh.load(str(recon), force="mesh"), 11)
    ref = surface_samples(trimesh.load(str(truth), force="mesh"), 12)
    source, target = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    source.points, target.points = o3d.utility.Vector3dVector(est), o3d.utility.Vector3dVector(ref)
    # the measure's own definition: point-to-point ICP within 4, then 2, then 1 cm, each up to 50 iterations from
    # the last one's result (Open3D stops at 30 by default)
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(relative_fitness=1e-12, relative_rmse=1e-12, max_iteration=50)
    transform = recon_to_truth
    for max_distance in ICP_SCHEDULE_M:
        transform = o3d.pipelines.registration.registration_icp(source, target, max_distance, transform, o3d.pipelines.registration.TransformationEstimationPointToPoint(), criteria).transformation
    moved = est @ transform[:3, :3].T + transform[:3, 3]
    d1, _ = cKDTree(ref).query(moved)
    d2, _ = cKDTree(moved).query(ref)
    return 100.0 * (d1.mean() + d2.mean()) / 2


def object_poses(store: zarr.Group, i: str) -> np.ndarray:
    for path in (f"reconstruction/objects/{i}/poses", f"objects/{i}/poses"):
        if path in store:
            return np.asarray(store[path][...])
    raise SystemExit(f"error: object {i} has no poses")


def recompute(run: Path, scan: Path, min_iou: float) -> tuple[dict, dict[int, tuple[float, float]]]:
    gt = zarr.open_group(str(scan / "gt.zarr"), mode="r")
    names = list(gt.attrs["object_names"])
    handled = sorted({int(k) for k in np.asarray(gt["interactions"][...]).reshape(-1, 3)[:, 0]})
    objects = [o for o in json.loads((run / "objects.json").read_text())["objects"] if not o.get("suppressed")]
    store = zarr.open_group(str(run / "scan.zarr"), mode="r")
    ids = [str(o["id"]) for o in objects]
    iou = mean_mask_ious(store, ids, gt["instance"], handled)
    pairs = matches(iou, min_iou)
    true_poses = np.asarray(gt["object_poses"][...])
    per_object: dict[int, tuple[float, float]] = {k: (0.0, math.nan) for k in handled}
    for d, j in pairs:
        k = handled[j]
        mesh = run / "objects" / ids[d] / "mesh.ply"
        chamfer = math.nan
        if mesh.is_file():
            est = object_poses(store, ids[d])
            known = np.flatnonzero(np.isfinite(est).all(axis=(1, 2)) & np.isfinite(true_poses[k]).all(axis=(1, 2)))
            f = int(known[np.argmin(np.abs(known - int(objects[d]["best_frame"])))])
            chamfer = chamfer_cm(mesh, scan / "meshes" / f"{names[k]}.glb", np.linalg.inv(true_poses[k, f]) @ est[f])
        per_object[k] = (float(iou[d, j]), chamfer)
    tp = len(pairs)
    chamfers = [c for _, c in per_object.values() if np.isfinite(c)]
    row = {
        "detections": len(objects),
        "false_positives": len(objects) - tp,
        "precision": tp / len(objects) if objects else math.nan,
        "recall": tp / len(handled) if handled else math.nan,
        "mask_iou": float(np.mean([m for m, _ in per_object.values()])) if handled else math.nan,
        "chamfer_cm": float(np.mean(chamfers)) if chamfers else math.nan,
    }
    return row, per_object


def number(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def close(a: float, b: float, rel: float, abs_: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= max(abs_, rel * abs(b))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--min-mask-iou", type=float, default=0.5, help="the evaluation's evaluation.min_mask_iou")
    args = parser.parse_args()
    rows = [r for r in csv.DictReader((args.results / "results.csv").open()) if r["scene"] != "mean"]
    objects = list(csv.DictReader((args.results / "per_object.csv").open()))
    print(f"{'scene':<14} {'method':<12} {'figure':<16} {'results.csv':>11} {'recomputed':>10}")
    bad = 0
    for r in rows:
        run = args.results / "runs" / r["scene"] / r["method"]
        if r["level"] == "failed" or not (run / "objects.json").is_file():
            continue  # a failed run has no figures to check
        row, per_object = recompute(run, args.dataset / r["scene"], args.min_mask_iou)
        oracle = r["level"] == "oracle"
        checks = [("mask_iou", 1e-4, 1e-4), ("chamfer_cm", 0.05, 0.02)]
        if not oracle:
            checks = [("detections", 0, 0), ("false_positives", 0, 0), ("precision", 0, 1e-5), ("recall", 0, 1e-5), *checks]  # csv: 6 digits
        for name, rel, abs_ in checks:
            ok = close(row[name], number(r[name]), rel, abs_)
            bad += not ok
            print(f"{r['scene']:<14} {r['method']:<12} {name:<16} {number(r[name]):>11.4f} {row[name]:>10.4f}{'' if ok else '  DIFFERS'}")
        for o in (o for o in objects if o["scene"] == r["scene"] and o["method"] == r["method"]):
            mask, chamfer = per_object[int(o["object"])]
            for name, value, rel, abs_ in (("mask_iou", mask, 1e-4, 1e-4), ("chamfer_cm", chamfer, 0.05, 0.02)):
                ok = close(value, number(o[name]), rel, abs_)
                bad += not ok
                print(f"{'':<14} {'':<12} {o['name'][:10] + ' ' + name[:5]:<16} {number(o[name]):>11.4f} {value:>10.4f}{'' if ok else '  DIFFERS'}")
    print(f"{bad} figure(s) differ")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
