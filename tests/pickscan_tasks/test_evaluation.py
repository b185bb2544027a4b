"""Hand-made cases for the evaluation's scores (pickscan_tasks/evaluation.py), on stores written here the way
ground truth (storage/ground_truth.py) and tracking and reconstruction (objects.json, objects/<id>/mask
and poses, objects/<id>/mesh.ply) write them."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr
from scipy.spatial import cKDTree

from pickscan_tasks.config import EvaluationParams
from pickscan_tasks.evaluation import (
    MaskIoUAccumulator,
    detection_counts,
    handled_objects,
    interval_ious,
    matched_values,
    mean_row,
    object_chamfer_cm,
    recon_to_truth,
    score_run,
)
from storage.errors import ScanInputError
from storage.ground_truth import GroundTruth, GroundTruthWriter
from storage.mesh_io import TexturedMesh, write_glb

NAN = math.nan


def translation(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def vertex_chamfer_m(a: TexturedMesh, b: TexturedMesh) -> float:
    """A stand-in for issue 6's measure: the symmetric mean nearest-vertex distance, metres."""
    return 0.5 * (cKDTree(b.vertices).query(a.vertices)[0].mean() + cKDTree(a.vertices).query(b.vertices)[0].mean())


CUBE = trimesh.creation.box(extents=(0.1, 0.1, 0.1))


# --- plain functions -------------------------------------------------------------------------------------


def test_accumulator_counts_frames_where_either_mask_is_non_empty():
    det = np.zeros((1, 3, 2, 2), bool)
    true = np.zeros((1, 3, 2, 2), bool)
    true[0, 0, 0, 0] = det[0, 0, 0, 0] = True  # frame 0: IoU 1
    det[0, 1, 1, 1] = True  # frame 1: only the detection, IoU 0 counts
    # frame 2: both empty, not counted
    acc = MaskIoUAccumulator(1, 1)
    acc.add(det[:, :2], true[:, :2])
    acc.add(det[:, 2:], true[:, 2:])  # chunk by chunk gives the same mean
    assert acc.mean()[0, 0] == pytest.approx(0.5)
    assert math.isnan(MaskIoUAccumulator(1, 1).mean()[0, 0])  # never seen: NaN, which never matches
    assert MaskIoUAccumulator(0, 2).mean().shape == (0, 2)


def test_detection_counts_edge_cases():
    c = detection_counts(3, 2, [(0, 1), (2, 0)])
    assert (c.true_positives, c.false_positives, c.precision, c.recall) == (2, 1, pytest.approx(2 / 3), 1.0)
    none = detection_counts(0, 2, [])
    assert math.isnan(none.precision) and none.recall == 0.0 and none.false_positives == 0
    nothing_true = detection_counts(2, 0, [])
    assert nothing_true.precision == 0.0 and math.isnan(nothing_true.recall) and nothing_true.false_positives == 2
    empty = detection_counts(0, 0, [])
    assert math.isnan(empty.precision) and math.isnan(empty.recall)
    with pytest.raises(ValueError):
        detection_counts(2, 2, [(0, 0), (0, 1)])


def test_matched_values_and_handled_objects():
    score = np.array([[0.9, 0.2], [0.1, 0.6]])
    np.testing.assert_array_equal(matched_values(score, [(1, 1)], 3), [0.0, 0.6, 0.0])
    assert handled_objects(np.array([[2, 5, 9], [0, 20, 30], [2, 40, 50]])) == [0, 2]
    assert handled_objects(np.zeros((0, 3), int)) == []
    np.testing.assert_allclose(interval_ious([(0, 9)], [(5, 14), (20, 30)]), [[1 / 3, 0.0]])
    assert interval_ious([], [(0, 1)]).shape == (0, 1)


def test_mean_row_skips_nan():
    rows = [
        {"scene": "a", "method": "ours", "level": "objects", "precision": 0.5, "recall": 1.0, "chamfer_cm": NAN},
        {"scene": "b", "method": "ours", "level": "objects", "precision": NAN, "recall": 0.0, "chamfer_cm": NAN},
        {"scene": "a", "method": "gt-arm", "level": "objects", "precision": 0.0, "recall": 0.0, "chamfer_cm": 2.0},
    ]
    rows = [r | {c: 1.0 for c in ("true_objects", "true_interactions", "detections", "true_positives", "false_positives", "mask_iou", "interaction_tiou", "runtime_s", "wall_s", "frames")} for r in rows]
    mean = mean_row(rows, "ours")
    assert mean["scene"] == "mean" and mean["precision"] == 0.5 and mean["recall"] == 0.5 and math.isnan(mean["chamfer_cm"])


def test_recon_to_truth_goes_through_the_nearest_known_frame():
    poses = np.stack([translation(1, 0, 0), np.full((4, 4), NAN), translation(3, 0, 0)])
    truth = np.stack([translation(0, 0, 0), translation(0, 5, 0), translation(2, 0, 0)])
    np.testing.assert_allclose(recon_to_truth(poses, truth, 2), translation(1, 0, 0))
    np.testing.assert_allclose(recon_to_truth(poses, truth, 1), translation(1, 0, 0))  # frame 1 unknown: frame 0 (tie -> earlier)
    with pytest.raises(ValueError):
        recon_to_truth(np.full((1, 4, 4), NAN), truth[:1], 0)


def test_chamfer_of_a_cube_moved_by_one_centimetre():
    cube = TexturedMesh(vertices=np.asarray(CUBE.vertices, float), faces=np.asarray(CUBE.faces))
    assert object_chamfer_cm(cube, cube, translation(0.01, 0, 0), vertex_chamfer_m) == pytest.approx(1.0)
    assert object_chamfer_cm(cube, cube, np.eye(4), vertex_chamfer_m) == pytest.approx(0.0)
    assert math.isnan(object_chamfer_cm(cube, cube, np.eye(4), None))


# --- a whole run ------------------------------------------------------------------------------------------

T, H, W = 4, 4, 4
A, B, C = (slice(0, 2), slice(0, 2)), (slice(2, 4), slice(2, 4)), (slice(0, 1), slice(3, 4))


def write_truth(folder: Path) -> GroundTruth:
    """Objects a, b (handled), c (not): a top-left in every frame, b bottom-right in frames 2-3 only."""
    instance = np.zeros((T, H, W), np.uint8)
    instance[:, A[0], A[1]] = 1
    instance[2:, B[0], B[1]] = 2
    instance[:, C[0], C[1]] = 3
    object_poses = np.stack([np.stack([translation(1, 2, 3)] * T)] * 3)
    writer = GroundTruthWriter(folder / "gt.zarr", num_frames=T, height=H, width=W, object_names=["a", "b", "c"], chunk_frames=2, fps=10, K=np.eye(3))
    for start in (0, 2):
        writer.write_frames(start, depth=np.ones((2, H, W), np.float32), instance=instance[start : start + 2], camera_poses=np.stack([np.eye(4)] * 2), object_poses=object_poses[:, start : start + 2])
    writer.finish(interactions=np.array([[0, 0, 1], [1, 2, 3]]), static_end_frame=0)
    (folder / "meshes").mkdir()
    for name in "abc":
        write_glb(folder / "meshes" / f"{name}.glb", TexturedMesh(vertices=np.asarray(CUBE.vertices, float), faces=np.asarray(CUBE.faces)))
    return GroundTruth.open(folder / "gt.zarr")


def write_discovery(run: Path, spans: list[tuple[int, int]]) -> None:
    run.mkdir(parents=True, exist_ok=True)
    interactions = [{"id": i, "start": a, "end": b, "best_frame": a, "stable": True} for i, (a, b) in enumerate(spans)]
    (run / "discovery.json").write_text(json.dumps({"fps": 10, "static_end_frame": 0, "interactions": interactions}))


def write_objects(run: Path) -> None:
    """Tracking's outputs: object 0 = a exactly; 1 = b in frame 2, half of it in frame 3 (IoU 1, 1/3);
    2 suppressed; 3 = c (not handled: a false positive). Object 0 has a mesh 1 cm off."""
    masks = np.zeros((4, T, H, W), bool)
    masks[0][:, A[0], A[1]] = True
    masks[1][2, B[0], B[1]] = True
    masks[1][3, 2:4, 1:3] = True  # overlaps b by 2 of 6 pixels
    masks[2][:, A[0], A[1]] = True
    masks[3][:, C[0], C[1]] = True
    root = zarr.open_group(str(run / "scan.zarr"), mode="w", zarr_format=3)
    records = []
    centroid = translation(0.0, 0.02, 0.0)  # the object frame's origin, in the mesh frame
    for i in range(4):
        g = root.require_group(f"objects/{i}")
        g.create_array("mask", data=masks[i], chunks=(2, H, W))
        g.create_array("poses", data=np.stack([translation(1, 2, 3) @ centroid] * T))
        records.append({"id": str(i), "interaction_ids": [i], "start": 0, "end": 3, "best_frame": 2, "suppressed": i == 2, "suppressed_by": "0" if i == 2 else None})
    (run / "objects.json").write_text(json.dumps({"objects": records}))
    mesh = run / "objects" / "0" / "mesh.ply"
    mesh.parent.mkdir(parents=True)
    trimesh.Trimesh(CUBE.vertices - centroid[:3, 3] + (0.01, 0, 0), CUBE.faces).export(mesh)


def test_objects_level_scores(tmp_path):
    truth = write_truth(tmp_path / "scan")
    run = tmp_path / "run"
    write_discovery(run, [(0, 1), (2, 2)])
    write_objects(run)
    scores = score_run(truth, run, EvaluationParams(), chamfer_m=vertex_chamfer_m)
    row = scores.row
    assert row["level"] == "objects" and row["true_objects"] == row["true_interactions"] == 2
    assert (row["detections"], row["true_positives"], row["false_positives"]) == (3, 2, 1)
    assert row["precision"] == pytest.approx(2 / 3) and row["recall"] == 1.0
    assert row["mask_iou"] == pytest.approx((1 + 2 / 3) / 2)  # b: frames 2-3 only (0-1 both empty)
    assert row["chamfer_cm"] == pytest.approx(1.0)  # only object 0 has a mesh
    assert row["interaction_tiou"] == pytest.approx((1 + 0.5) / 2)
    a, b = scores.objects
    assert (a["name"], a["detection"], a["chamfer_cm"]) == ("a", "0", pytest.approx(1.0))
    assert (b["name"], b["detection"], b["mask_iou"]) == ("b", "1", pytest.approx(2 / 3)) and math.isnan(b["chamfer_cm"])
    assert math.isnan(row["runtime_s"])  # no timings.json
    strict = score_run(truth, run, EvaluationParams(min_mask_iou=0.7)).row
    assert (strict["true_positives"], strict["recall"], strict["mask_iou"]) == (1, 0.5, pytest.approx(0.5))
    assert math.isnan(strict["chamfer_cm"])  # no chamfer measure given


def test_interactions_level_scores(tmp_path):
    truth = write_truth(tmp_path / "scan")
    run = tmp_path / "run"
    write_discovery(run, [(0, 1), (2, 2), (10, 12)])  # tIoU 1 with a, 0.5 with b (the threshold), a spurious one
    (run / "timings.json").write_text(json.dumps({"ingest": {"seconds": 9}, "arm": {"compute_s": 1.5}, "moving": {"compute_s": 2.0}, "total": {"seconds": 30}}))
    scores = score_run(truth, run, EvaluationParams())
    row = scores.row
    assert row["level"] == "interactions" and (row["detections"], row["true_positives"], row["false_positives"]) == (3, 2, 1)
    assert row["recall"] == 1.0 and math.isnan(row["mask_iou"]) and math.isnan(row["chamfer_cm"])
    assert row["runtime_s"] == 3.5
    assert [o["detection"] for o in scores.objects] == ["0", "1"]


def test_zero_detections_and_oracle(tmp_path):
    truth = write_truth(tmp_path / "scan")
    run = tmp_path / "run"
    write_discovery(run, [])
    row = score_run(truth, run, EvaluationParams()).row
    assert math.isnan(row["precision"]) and row["recall"] == 0.0 and row["false_positives"] == 0 and row["interaction_tiou"] == 0.0
    oracle = score_run(truth, tmp_path / "empty", EvaluationParams(), oracle=True).row
    assert oracle["level"] == "oracle" and all(math.isnan(oracle[c]) for c in ("false_positives", "precision", "recall", "mask_iou", "chamfer_cm", "interaction_tiou"))


def test_an_object_without_masks_is_bad_input(tmp_path):
    truth = write_truth(tmp_path / "scan")
    run = tmp_path / "run"
    write_discovery(run, [])
    write_objects(run)
    doc = json.loads((run / "objects.json").read_text())
    doc["objects"].append(doc["objects"][0] | {"id": "9"})
    (run / "objects.json").write_text(json.dumps(doc))
    with pytest.raises(ScanInputError, match="objects.json lists object 9, the store has no objects/9/mask"):
        score_run(truth, run, EvaluationParams())
