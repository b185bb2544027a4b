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

A chamfer depends on the surface samples drawn, and on a poor mesh by more than 5 %: ICP from the same start
can end in a different local minimum for another draw (oracle-mask paper-2 s2's sugar box at 0f1f3b3: 1.63,
3.10, 1.77 and 3.11 cm over four draws of pickscan's measure). A chamfer that disagrees with the first draw is
therefore recomputed with SPREAD_DRAWS draws in all, and agrees when it lies within their range widened by the
same tolerance (a scan's mean: within the means of the objects' lowest and highest draws); such figures are
listed as agreeing "within the sample spread" and counted apart.

    .venv/bin/python benchmarks/recompute_results.py RESULTS DATASET [--min-mask-iou 0.5]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import open3d as o3d
import trimesh
import zarr
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

SAMPLES = 10_000
ICP_SCHEDULE_M = (0.04, 0.02, 0.01)
#: Chamfer tolerance (relative, absolute cm): two implementations draw different samples.
CHAMFER_TOLERANCE = (0.05, 0.02)
#: Mask IoU tolerance (relative, absolute): the csv's digits.
MASK_IOU_TOLERANCE = (1e-4, 1e-4)
#: Sample draws of a chamfer that disagrees at the first draw (the first included). Eight, not four: at 35c2df1
#: gt-arm paper-2 s1's sugar box measured 1.468 cm (seed 0 of pickscan's measure, whose 8 draws span 1.30-1.55)
#: and this script's first 4 draws spanned only 1.27-1.38; its 8 span 1.27-1.52.
SPREAD_DRAWS = 8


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


def chamfer_cm(recon: Path, truth: Path, recon_to_truth: np.ndarray, draw: int = 0) -> float:
    est = surface_samples(trimesh.load(str(recon), force="mesh"), 11 + 2 * draw)
    ref = surface_samples(trimesh.load(str(truth), force="mesh"), 12 + 2 * draw)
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


class ObjectFigures:
    """One true object's recomputed figures: the mask IoU of its match (0 when unmatched) and its chamfer (NaN
    without a matched mesh), with further sample draws of the chamfer computed on request."""

    def __init__(self, mask_iou: float = 0.0, chamfer_inputs: tuple[Path, Path, np.ndarray] | None = None) -> None:
        self.mask_iou = mask_iou
        self._inputs = chamfer_inputs
        self._draws = [chamfer_cm(*chamfer_inputs)] if chamfer_inputs else [math.nan]

    @property
    def chamfer_cm(self) -> float:
        """The chamfer at the first draw."""
        return self._draws[0]

    def chamfer_draws(self) -> list[float]:
        """The chamfer at every one of SPREAD_DRAWS draws (one NaN without a matched mesh)."""
        if self._inputs is not None:
            self._draws += [chamfer_cm(*self._inputs, draw=i) for i in range(len(self._draws), SPREAD_DRAWS)]
        return self._draws

    def chamfer_range(self) -> tuple[float, float]:
        """The lowest and highest chamfer over the SPREAD_DRAWS draws."""
        draws = self.chamfer_draws()
        return min(draws), max(draws)


def object_poses(store: zarr.Group, i: str) -> np.ndarray:
    for path in (f"reconstruction/objects/{i}/poses", f"objects/{i}/poses"):
        if path in store:
            return np.asarray(store[path][...])
    raise SystemExit(f"error: object {i} has no poses")


def recompute(run: Path, scan: Path, min_iou: float) -> tuple[dict, dict[int, ObjectFigures]]:
    gt = zarr.open_group(str(scan / "gt.zarr"), mode="r")
    names = list(gt.attrs["object_names"])
    handled = sorted({int(k) for k in np.asarray(gt["interactions"][...]).reshape(-1, 3)[:, 0]})
    objects = [o for o in json.loads((run / "objects.json").read_text())["objects"] if not o.get("suppressed")]
    store = zarr.open_group(str(run / "scan.zarr"), mode="r")
    ids = [str(o["id"]) for o in objects]
    iou = mean_mask_ious(store, ids, gt["instance"], handled)
    pairs = matches(iou, min_iou)
    true_poses = np.asarray(gt["object_poses"][...])
    per_object = {k: ObjectFigures() for k in handled}
    for d, j in pairs:
        k = handled[j]
        mesh = run / "objects" / ids[d] / "mesh.ply"
        chamfer_inputs = None
        if mesh.is_file():
            est = object_poses(store, ids[d])
            known = np.flatnonzero(np.isfinite(est).all(axis=(1, 2)) & np.isfinite(true_poses[k]).all(axis=(1, 2)))
            f = int(known[np.argmin(np.abs(known - int(objects[d]["best_frame"])))])
            chamfer_inputs = (mesh, scan / "meshes" / f"{names[k]}.glb", np.linalg.inv(true_poses[k, f]) @ est[f])
        per_object[k] = ObjectFigures(float(iou[d, j]), chamfer_inputs)
    tp = len(pairs)
    chamfers = [o.chamfer_cm for o in per_object.values() if np.isfinite(o.chamfer_cm)]
    row = {
        "detections": len(objects),
        "false_positives": len(objects) - tp,
        "precision": tp / len(objects) if objects else math.nan,
        "recall": tp / len(handled) if handled else math.nan,
        "mask_iou": float(np.mean([o.mask_iou for o in per_object.values()])) if handled else math.nan,
        "chamfer_cm": float(np.mean(chamfers)) if chamfers else math.nan,
    }
    return row, per_object


def number(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def close(a: float, b: float, rel: float, abs_: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= max(abs_, rel * abs(b))


def within_spread(value: float, low: float, high: float, rel: float, abs_: float) -> bool:
    """``value`` lies in ``[low, high]`` widened by the tolerance (``rel`` of the bound, at least ``abs_``)."""
    return low - max(abs_, rel * abs(low)) <= value <= high + max(abs_, rel * abs(high))


def mean_chamfer_spread(per_object: dict[int, ObjectFigures]) -> tuple[float, float]:
    """A scan's mean chamfer with every object at its lowest draw, and at its highest."""
    ranges = np.array([o.chamfer_range() for o in per_object.values() if np.isfinite(o.chamfer_cm)])
    return float(ranges[:, 0].mean()), float(ranges[:, 1].mean())


def chamfer_verdict(ours: float, first: float, spread: Callable[[], tuple[float, float]]) -> tuple[str, str]:
    """``("agrees" | "spread" | "differs", note)`` for one chamfer figure: close to the first draw, else within the
    draws' range (``spread`` computes it only when needed)."""
    if close(first, ours, *CHAMFER_TOLERANCE):
        return "agrees", ""
    if math.isnan(ours) or math.isnan(first):
        return "differs", ""
    low, high = spread()
    if within_spread(ours, low, high, *CHAMFER_TOLERANCE):
        return "spread", f"  within the sample spread [{low:.4f}, {high:.4f}] of {SPREAD_DRAWS} draws"
    return "differs", f"  DIFFERS (sample spread [{low:.4f}, {high:.4f}] of {SPREAD_DRAWS} draws)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--min-mask-iou", type=float, default=0.5, help="the evaluation's evaluation.min_mask_iou")
    args = parser.parse_args()
    rows = [r for r in csv.DictReader((args.results / "results.csv").open()) if r["scene"] != "mean"]
    objects = list(csv.DictReader((args.results / "per_object.csv").open()))
    print(f"{'scene':<14} {'method':<12} {'figure':<16} {'results.csv':>11} {'recomputed':>10}")
    verdicts = {"agrees": 0, "spread": 0, "differs": 0}

    def report(scene: str, method: str, figure: str, ours: float, recomputed: float, verdict: str, note: str = "") -> None:
        verdicts[verdict] += 1
        print(f"{scene:<14} {method:<12} {figure:<16} {ours:>11.4f} {recomputed:>10.4f}{note or ('  DIFFERS' if verdict == 'differs' else '')}")

    for r in rows:
        run = args.results / "runs" / r["scene"] / r["method"]
        if r["level"] == "failed" or not (run / "objects.json").is_file():
            continue  # a failed run has no figures to check
        row, per_object = recompute(run, args.dataset / r["scene"], args.min_mask_iou)
        checks = [("mask_iou", *MASK_IOU_TOLERANCE)]
        if r["level"] != "oracle":
            checks = [("detections", 0, 0), ("false_positives", 0, 0), ("precision", 0, 1e-5), ("recall", 0, 1e-5), *checks]  # csv: 6 digits
        for name, rel, abs_ in checks:
            report(r["scene"], r["method"], name, number(r[name]), row[name], "agrees" if close(row[name], number(r[name]), rel, abs_) else "differs")
        ours = number(r["chamfer_cm"])
        report(r["scene"], r["method"], "chamfer_cm", ours, row["chamfer_cm"], *chamfer_verdict(ours, row["chamfer_cm"], lambda: mean_chamfer_spread(per_object)))
        for o in (o for o in objects if o["scene"] == r["scene"] and o["method"] == r["method"]):
            figures = per_object[int(o["object"])]
            label = o["name"][:10] + " "
            report("", "", label + "mask_", number(o["mask_iou"]), figures.mask_iou, "agrees" if close(figures.mask_iou, number(o["mask_iou"]), *MASK_IOU_TOLERANCE) else "differs")
            ours = number(o["chamfer_cm"])
            report("", "", label + "chamf", ours, figures.chamfer_cm, *chamfer_verdict(ours, figures.chamfer_cm, figures.chamfer_range))
    print(f"{verdicts['differs']} figure(s) differ; {verdicts['agrees']} agree at the first draw, {verdicts['spread']} within the sample spread")
    sys.exit(1 if verdicts["differs"] else 0)


if __name__ == "__main__":
    main()
