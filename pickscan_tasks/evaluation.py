"""Scoring a run against a synthetic scan's ground truth: the figures of the paper's results table.

What counts as a detection depends on how far the run went (column ``level`` of the results):

- ``objects``: the run has ``objects.json`` (tracking, issue 5). A detection is a non-suppressed object; it is
  matched one-to-one (Hungarian) to the true *handled* objects on their mask IoU averaged over the frames
  where either mask is non-empty, a match needing ``min_mask_iou``. Recall is over true handled objects.
- ``interactions``: the run stopped after discovery. A detection is a discovered interaction, matched to the
  true interactions (``gt.zarr`` ``interactions``) on temporal IoU; recall is over true interactions (an object
  handled twice counts twice).
- ``oracle``: the method is given the true objects (``oracle-mask``), so false positives, precision and
  recall are meaningless (the paper's "n/a" for SAM*) and stay NaN.

Undefined values are NaN (empty in the csv, "–" in results.md) and means over scans skip them: precision
with no detections (0/0: recall already says what was missed), recall with no true objects, mask IoU
without object masks, chamfer without meshes or without a chamfer function. An unmatched true object
scores 0 for mask and temporal IoU, so misses lower those means; chamfer is averaged over matched objects.

Chamfer distance itself is the reconstruction issue's (issue 6) and enters only through
:func:`object_chamfer_cm`, which takes it as a :data:`ChamferFn`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from prefect import task
from prefect.cache_policies import NO_CACHE

from pickscan_tasks.config import EvaluationParams
from pickscan_tasks.masks import masks_iou
from pickscan_tasks.metrics import match_one_to_one, temporal_iou
from storage.errors import ScanInputError
from storage.ground_truth import GroundTruth
from storage.mesh_io import TexturedMesh, load_mesh

#: Chamfer distance in metres between two meshes given in one frame (the reconstruction issue's measure).
ChamferFn = Callable[[TexturedMesh, TexturedMesh], float]

#: Columns of ``results.csv``, in order.
RESULT_COLUMNS = (
    "scene", "method", "level", "true_objects", "true_interactions", "detections", "true_positives", "false_positives",
    "precision", "recall", "mask_iou", "chamfer_cm", "interaction_tiou", "runtime_s", "wall_s", "frames", "error",
)
#: Columns of ``per_object.csv``, in order (one row per true handled object, scan and method).
OBJECT_COLUMNS = ("scene", "method", "object", "name", "interactions", "detection", "mask_iou", "chamfer_cm", "interaction_tiou")
#: Columns averaged into a method's ``mean`` row (over scans, NaN skipped).
MEAN_COLUMNS = ("true_objects", "true_interactions", "detections", "true_positives", "false_positives", "precision", "recall", "mask_iou", "chamfer_cm", "interaction_tiou", "runtime_s", "wall_s", "frames")


def handled_objects(interactions: np.ndarray) -> list[int]:
    """Indices ``k`` of the objects handled at least once, ascending, from ground-truth interactions (M,3)."""
    return sorted({int(k) for k in np.asarray(interactions).reshape(-1, 3)[:, 0]})


def interval_ious(found: Sequence[tuple[int, int]], truth: Sequence[tuple[int, int]]) -> np.ndarray:
    """(D,K) temporal IoU of inclusive frame intervals, found (rows) against true (columns)."""
    return np.array([[temporal_iou(f, t) for t in truth] for f in found], dtype=np.float64).reshape(len(found), len(truth))


class MaskIoUAccumulator:
    """Mean mask IoU of every (detection, true object) pair over the frames where either mask is non-empty,
    accumulated chunk of frames by chunk so that whole-capture masks never sit in memory.

    Args:
        num_detections: D.
        num_truth: K.
    """

    def __init__(self, num_detections: int, num_truth: int) -> None:
        self.iou_sum = np.zeros((num_detections, num_truth))
        self.frames = np.zeros((num_detections, num_truth), dtype=np.int64)

    def add(self, detections: np.ndarray, truth: np.ndarray) -> None:
        """Add one chunk of n frames: detections (D,n,h,w) bool, truth (K,n,h,w) bool, the same frames."""
        for d, det in enumerate(detections):
            for k, true in enumerate(truth):
                iou = masks_iou(det, true)  # NaN where both are empty: that frame does not count
                seen = np.isfinite(iou)
                self.iou_sum[d, k] += iou[seen].sum()
                self.frames[d, k] += int(seen.sum())

    def mean(self) -> np.ndarray:
        """(D,K) mean IoU; NaN for a pair that is empty in every frame."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.frames > 0, self.iou_sum / np.maximum(self.frames, 1), np.nan)


@dataclass(frozen=True)
class DetectionCounts:
    """Detection figures of one scan. ``precision`` = TP / detections (NaN with no detections),
    ``recall`` = TP / true (NaN with nothing true), ``false_positives`` = detections - TP."""

    detections: int
    truth: int
    true_positives: int

    @property
    def false_positives(self) -> int:
        return self.detections - self.true_positives

    @property
    def precision(self) -> float:
        return self.true_positives / self.detections if self.detections else math.nan

    @property
    def recall(self) -> float:
        return self.true_positives / self.truth if self.truth else math.nan


def detection_counts(num_detections: int, num_truth: int, pairs: Sequence[tuple[int, int]]) -> DetectionCounts:
    """Counts from a one-to-one matching ``pairs`` of ``num_detections`` detections to ``num_truth`` true things."""
    if len({d for d, _ in pairs}) != len(pairs) or len({k for _, k in pairs}) != len(pairs):
        raise ValueError(f"matching {pairs} is not one-to-one")
    return DetectionCounts(num_detections, num_truth, len(pairs))


def matched_values(score: np.ndarray, pairs: Sequence[tuple[int, int]], num_truth: int) -> np.ndarray:
    """(K,) the score of each true thing's match, 0 where it has none."""
    values = np.zeros(num_truth)
    for d, k in pairs:
        values[k] = score[d, k]
    return values


def nanmean(values: Sequence[float]) -> float:
    """Mean of the finite values; NaN when there are none (never a warning)."""
    finite = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return sum(finite) / len(finite) if finite else math.nan


#: ``level`` of a row whose run failed (its figures are NaN, ``error`` says why).
FAILED = "failed"


def failed_row(scene: str, method: str, error: str) -> dict:
    """The ``results.csv`` row of a run that failed: every figure NaN, the one-line ``error``."""
    return {"scene": scene, "method": method, "level": FAILED, "error": error} | {c: math.nan for c in MEAN_COLUMNS}


def mean_row(rows: Sequence[dict], method: str) -> dict:
    """The ``scene = mean`` row of one method: every :data:`MEAN_COLUMNS` averaged over its scans (NaN skipped),
    failed runs left out (``error`` counts them)."""
    mine = [r for r in rows if r["method"] == method and r["level"] != FAILED]
    failed = sum(r["method"] == method and r["level"] == FAILED for r in rows)
    levels = sorted({r["level"] for r in mine})
    return {"scene": "mean", "method": method, "level": "+".join(levels), "error": f"{failed} failed run(s) left out" if failed else ""} | {
        c: nanmean([r[c] for r in mine]) for c in MEAN_COLUMNS
    }


def recon_to_truth(object_poses: np.ndarray, true_poses: np.ndarray, frame: int) -> np.ndarray:
    """(4,4) transform from a reconstruction's object frame to the true mesh frame, through the world at one frame.

    Args:
        object_poses: (T,4,4) object-to-world of the detection (NaN where unknown).
        true_poses: (T,4,4) true mesh-to-world of the matched object.
        frame: the frame to go through (the detection's best frame); when its pose is unknown, the nearest
            frame with a known pose is used.

    Returns:
        ``inv(true_poses[f]) @ object_poses[f]``, which maps object-frame points (metres) to mesh-frame points.
    """
    known = np.flatnonzero(np.isfinite(object_poses).all(axis=(1, 2)) & np.isfinite(true_poses).all(axis=(1, 2)))
    if not len(known):
        raise ValueError("no frame has both a reconstructed and a true pose")
    f = int(known[np.argmin(np.abs(known - frame))])
    return np.linalg.inv(true_poses[f]) @ object_poses[f]


def object_chamfer_cm(recon: TexturedMesh, truth: TexturedMesh, recon_to_truth_pose: np.ndarray, chamfer_m: ChamferFn | None) -> float:
    """Chamfer distance in centimetres of a reconstructed mesh (object frame) to its true mesh (mesh frame).

    This is the one place where the chamfer measure is called; the reconstruction is first moved into the
    true mesh's frame by ``recon_to_truth_pose`` (4x4, see :func:`recon_to_truth`). Without a measure
    (``chamfer_m`` is None) the distance is NaN.
    """
    if chamfer_m is None:
        return math.nan
    v = recon.vertices @ recon_to_truth_pose[:3, :3].T + recon_to_truth_pose[:3, 3]
    moved = TexturedMesh(vertices=v, faces=recon.faces, uv=recon.uv, texture=recon.texture, vertex_colors=recon.vertex_colors)
    return 100.0 * float(chamfer_m(moved, truth))


# ---------------------------------------------------------------------------------------------- run outputs


def _read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ScanInputError(path, f"not valid JSON ({exc.msg} at line {exc.lineno})") from None


def run_runtime_s(run_dir: Path) -> float:
    """Seconds the run's steps took when they were computed (``compute_s`` of ``timings.json``, which a cached
    rerun keeps); ingest is excluded (every method shares it and it records no compute time). NaN without timings."""
    timings = _read_json(Path(run_dir) / "timings.json")
    if timings is None:
        return math.nan
    return float(sum(t.get("compute_s") or 0.0 for name, t in timings.items() if name not in ("ingest", "total")))


def _object_poses(store, store_path: Path, object_id: str) -> np.ndarray:
    """Refined poses when reconstruction ran (its own group), else tracking's (contract of issues 5/6)."""
    for path in (f"reconstruction/objects/{object_id}/poses", f"objects/{object_id}/poses"):
        if path in store:
            return np.asarray(store[path][...])
    raise ScanInputError(store_path, f"object {object_id} has no poses")


def detection_mask_ious(truth: GroundTruth, store: zarr.Group, store_path: Path, detection_ids: Sequence[str], handled: Sequence[int]) -> np.ndarray:
    """(D,K) mean mask IoU of the tracked objects ``objects/<id>/mask`` of ``store`` against the true objects
    ``handled`` (see :class:`MaskIoUAccumulator`), streamed chunk by chunk of the ground truth's frames."""
    for i in detection_ids:
        if f"objects/{i}/mask" not in store:
            raise ScanInputError(store_path, f"objects.json lists object {i}, the store has no objects/{i}/mask")
    accumulator = MaskIoUAccumulator(len(detection_ids), len(handled))
    step = int(truth.attrs.get("chunk_frames", 64))
    h, w = truth.instance.shape[1:]
    for a in range(0, truth.num_frames, step):
        b = min(a + step, truth.num_frames)
        instance = np.asarray(truth.instance[a:b])
        true_masks = np.stack([instance == k + 1 for k in handled]) if handled else np.zeros((0, b - a, h, w), bool)
        found = np.stack([np.asarray(store[f"objects/{i}/mask"][a:b]) for i in detection_ids]) if detection_ids else np.zeros((0, b - a, h, w), bool)
        accumulator.add(found, true_masks)
    return accumulator.mean()


@dataclass
class ScanScores:
    """Scores of one run: its ``results.csv`` row and its ``per_object.csv`` rows (without scene/method)."""

    row: dict
    objects: list[dict]


def score_run(truth: GroundTruth, run_dir: Path, params: EvaluationParams, *, oracle: bool = False, chamfer_m: ChamferFn | None = None) -> ScanScores:
    """Score the outputs in ``run_dir`` (``discovery.json``, ``objects.json``, ``scan.zarr`` ``objects/<id>/mask``,
    ``objects/<id>/mesh.ply``) against ``truth``.

    Args:
        truth: the scan's ground truth.
        run_dir: the run's output folder.
        params: matching thresholds.
        oracle: the method was given the true objects (no detection figures, see the module docstring).
        chamfer_m: the chamfer measure (metres); None leaves chamfer NaN.
    """
    run_dir = Path(run_dir)
    handled = handled_objects(truth.interactions)
    true_spans = [(int(a), int(b)) for _, a, b in truth.interactions]
    discovery = _read_json(run_dir / "discovery.json")
    objects_doc = _read_json(run_dir / "objects.json")

    # Interactions against true interactions: the figure discovery alone can be judged by.
    found = [(int(i["start"]), int(i["end"])) for i in (discovery or {}).get("interactions", [])]
    tiou = interval_ious(found, true_spans)
    tiou_pairs = match_one_to_one(tiou, params.min_temporal_iou)
    tiou_of_truth = matched_values(tiou, tiou_pairs, len(true_spans))

    mask_of_object = np.full(len(handled), math.nan)
    chamfer_of_object = np.full(len(handled), math.nan)
    detection_of_object: list[str] = [""] * len(handled)
    if objects_doc is not None:
        detections = [o for o in objects_doc["objects"] if not o.get("suppressed")]
        store = zarr.open_group(str(run_dir / "scan.zarr"), mode="r")
        mask_iou = detection_mask_ious(truth, store, run_dir / "scan.zarr", [str(o["id"]) for o in detections], handled)
        pairs = match_one_to_one(mask_iou, params.min_mask_iou)
        mask_of_object = matched_values(mask_iou, pairs, len(handled))
        for d, j in pairs:
            detection_of_object[j] = str(detections[d]["id"])
            mesh = run_dir / "objects" / str(detections[d]["id"]) / "mesh.ply"
            if mesh.is_file() and chamfer_m is not None:
                k = handled[j]
                pose = recon_to_truth(_object_poses(store, run_dir / "scan.zarr", str(detections[d]["id"])), truth.object_poses[k], int(detections[d]["best_frame"]))
                chamfer_of_object[j] = object_chamfer_cm(load_mesh(mesh), load_mesh(truth.mesh_path(k)), pose, chamfer_m)
        level, counts = "objects", detection_counts(len(detections), len(handled), pairs)
    else:
        level, counts = "interactions", detection_counts(len(found), len(true_spans), tiou_pairs)
        for d, m in tiou_pairs:
            j = handled.index(int(truth.interactions[m][0]))
            detection_of_object[j] = ";".join(filter(None, [detection_of_object[j], str((discovery or {})["interactions"][d]["id"])]))

    if oracle:
        level = "oracle"
    per_object = []
    for j, k in enumerate(handled):
        mine = [m for m, (obj, _, _) in enumerate(truth.interactions.tolist()) if obj == k]
        per_object.append({
            "object": k,
            "name": truth.object_names[k],
            "interactions": len(mine),
            "detection": detection_of_object[j],
            "mask_iou": float(mask_of_object[j]),
            "chamfer_cm": float(chamfer_of_object[j]),
            "interaction_tiou": math.nan if oracle else float(np.mean(tiou_of_truth[mine])),
        })
    row = {
        "level": level,
        "true_objects": len(handled),
        "true_interactions": len(true_spans),
        "detections": math.nan if oracle else counts.detections,
        "true_positives": math.nan if oracle else counts.true_positives,
        "false_positives": math.nan if oracle else counts.false_positives,
        "precision": math.nan if oracle else counts.precision,
        "recall": math.nan if oracle else counts.recall,
        "mask_iou": nanmean(mask_of_object) if objects_doc is not None and handled else math.nan,
        "chamfer_cm": nanmean(chamfer_of_object),
        "interaction_tiou": math.nan if oracle or not true_spans else float(np.mean(tiou_of_truth)),
        "runtime_s": run_runtime_s(run_dir),
        "frames": truth.num_frames,
        "error": "",
    }
    return ScanScores(row=row, objects=per_object)


@task(name="score-run", cache_policy=NO_CACHE)
def score_run_task(gt_path: Path, run_dir: Path, params: EvaluationParams, oracle: bool = False, chamfer_m: ChamferFn | None = None) -> ScanScores:
    """Prefect wrapper of :func:`score_run`. Not cached: its inputs are paths whose contents a rerun changes."""
    return score_run(GroundTruth.open(gt_path), run_dir, params, oracle=oracle, chamfer_m=chamfer_m)
