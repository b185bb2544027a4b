"""`pickscan eval` and `pickscan benchmark` end to end on tiny synthetic captures, the csv checked against an
independent recomputation from the run outputs and the ground truth."""

from __future__ import annotations

import csv
import itertools
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import zarr

from flows.benchmark import benchmark, benchmark_disk_bytes, benchmark_plan, generate_scan, parse_plan
from flows.evaluate import evaluate, find_scans, method_config, pending_runs_bytes
from pickscan_tasks.config import PickScanConfig
from pickscan_tasks.tracking import camera_points
from storage.errors import ScanInputError
from storage.ground_truth import GroundTruth
from storage.store import ScanStore
from tests.benchmark_scripts import load_benchmark
from tests.flows.test_cli import run_cli


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def number(cell: str) -> float:
    return math.nan if cell == "" else float(cell)


def best_interval_matching(found: list[tuple[int, int]], truth: list[tuple[int, int]], min_iou: float) -> list[float]:
    """For each true interval, the temporal IoU of its match, by brute force over every one-to-one assignment
    (maximising the number of matches, then their total IoU)."""

    def tiou(a, b):
        inter = len(set(range(a[0], a[1] + 1)) & set(range(b[0], b[1] + 1)))
        return inter / len(set(range(a[0], a[1] + 1)) | set(range(b[0], b[1] + 1)))

    best, best_key = [0.0] * len(truth), (-1, -1.0)
    for chosen in itertools.permutations(list(range(len(found))) + [None] * len(truth), len(truth)):
        values = [tiou(found[f], t) if f is not None else 0.0 for f, t in zip(chosen, truth)]
        values = [v if v >= min_iou else 0.0 for v in values]
        key = (sum(v > 0 for v in values), sum(values))
        if key > best_key:
            best, best_key = values, key
    return best


#: The matching threshold of these evaluations. On tiny both methods' tracks miss the object at rest before its
#: handling (their mean mask IoU is 0.2-0.3), so the default 0.5 would match nothing and leave chamfer untested.
MIN_MASK_IOU = 0.1
EVAL_SETTINGS = ("--set", f"evaluation.min_mask_iou={MIN_MASK_IOU}")


@pytest.fixture(scope="module")
def evaluated(prefect_server, tiny_scan, tmp_path_factory):
    dataset = tmp_path_factory.mktemp("dataset")
    (dataset / "tiny").symlink_to(tiny_scan.out)
    (dataset / "not-a-scan").mkdir()  # ignored: no scan.r3d and gt.zarr
    results = tmp_path_factory.mktemp("results")
    # gt-arm differs from ours only by its configuration (test_gt_arm_runs_with_the_true_arm); left out for time
    done = run_cli("eval", dataset, "--out", results, "--methods", "ours,oracle-mask", *EVAL_SETTINGS)
    assert done.returncode == 0, done.stderr
    return dataset, results, GroundTruth.open(tiny_scan.out / "gt.zarr")


def recomputed_mask_ious(run: Path, truth: GroundTruth) -> tuple[list[dict], np.ndarray]:
    """The run's detections (non-suppressed objects) and their mean mask IoU (D,K) against the true handled
    objects over the frames where either mask is non-empty, recomputed from whole-capture arrays."""
    objects = [o for o in json.loads((run / "objects.json").read_text())["objects"] if not o["suppressed"]]
    store = zarr.open_group(str(run / "scan.zarr"), mode="r")
    handled = sorted({int(k) for k, _, _ in truth.interactions})
    ious = np.zeros((len(objects), len(handled)))
    for i, o in enumerate(objects):
        mine = np.asarray(store["objects"][str(o["id"])]["mask"][...])
        for j, k in enumerate(handled):
            theirs = np.asarray(truth.instance[...]) == k + 1
            either = (mine | theirs).reshape(len(mine), -1).any(axis=1)
            inter = (mine & theirs).reshape(len(mine), -1).sum(axis=1)[either]
            union = (mine | theirs).reshape(len(mine), -1).sum(axis=1)[either]
            ious[i, j] = float(np.mean(inter / union)) if either.any() else 0.0
    return objects, ious


def test_eval_tables_agree_with_a_recomputation(evaluated):
    _, results, truth = evaluated
    rows = {(r["scene"], r["method"]): r for r in read_csv(results / "results.csv")}
    assert list(rows) == [("tiny", "ours"), ("tiny", "oracle-mask"), ("mean", "ours"), ("mean", "oracle-mask")]
    spans = [(int(a), int(b)) for _, a, b in truth.interactions]
    per_object = {r["method"]: r for r in read_csv(results / "per_object.csv")}
    assert [(r["method"], r["name"]) for r in read_csv(results / "per_object.csv")] == [(m, truth.object_names[int(truth.interactions[0][0])]) for m in ("ours", "oracle-mask")]
    for method in ("ours", "oracle-mask"):
        run = results / "runs" / "tiny" / method
        row = rows[("tiny", method)]
        # detections are the tracked objects that survived duplicate suppression, matched on mask IoU
        objects, ious = recomputed_mask_ious(run, truth)
        assert ious.shape[1] == 1  # one handled object, so the best object is the one-to-one assignment
        matched = [max((ious[i, 0] for i in range(len(objects))), default=0.0)]
        matched = [v if v >= MIN_MASK_IOU else 0.0 for v in matched]
        tp = sum(v > 0 for v in matched)
        assert number(row["mask_iou"]) == pytest.approx(np.mean(matched), abs=1e-4) == pytest.approx(number(per_object[method]["mask_iou"]), abs=1e-4)
        assert (row["chamfer_cm"] == "") == (tp == 0) and row["chamfer_cm"] == per_object[method]["chamfer_cm"]  # matched objects only
        timings = json.loads((run / "timings.json").read_text())
        assert number(row["runtime_s"]) == pytest.approx(sum(t.get("compute_s") or 0 for k, t in timings.items() if k not in ("ingest", "total")), abs=1e-3)
        mean = rows[("mean", method)]
        assert all(mean[c] == row[c] for c in ("precision", "recall", "false_positives", "interaction_tiou", "mask_iou", "chamfer_cm"))  # one scan
        if method == "oracle-mask":
            assert row["level"] == "oracle" and row["precision"] == row["false_positives"] == row["interaction_tiou"] == ""
            continue
        found = [(i["start"], i["end"]) for i in json.loads((run / "discovery.json").read_text())["interactions"]]
        per_truth = best_interval_matching(found, spans, 0.5)
        assert number(row["interaction_tiou"]) == pytest.approx(np.mean(per_truth), abs=1e-5)
        assert row["level"] == "objects"
        assert (int(row["detections"]), int(row["true_positives"]), int(row["false_positives"])) == (len(objects), tp, len(objects) - tp)
        assert number(row["recall"]) == pytest.approx(tp / len(ious.T))
        assert number(row["precision"]) == pytest.approx(tp / len(objects)) if objects else row["precision"] == ""
    assert yaml_arm_backend(results / "runs" / "tiny" / "ours") == "appearance"
    # the oracle's track starts from the true mask: on tiny it is matched and reconstructed (mask IoU 0.29 and
    # chamfer 1.88 cm measured, against ours' 0.23 and 1.97 cm)
    oracle = rows[("tiny", "oracle-mask")]
    assert number(oracle["mask_iou"]) >= MIN_MASK_IOU and 0 < number(oracle["chamfer_cm"]) < 5


def test_the_independent_recomputation_script_agrees(evaluated):
    dataset, results, _ = evaluated
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "recompute_results.py"
    done = subprocess.run([sys.executable, str(script), str(results), str(dataset), "--min-mask-iou", str(MIN_MASK_IOU)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 figure(s) differ" in done.stdout and "chamfer_cm" in done.stdout


def recomputation_script():
    return load_benchmark("recompute_results")


def test_the_recomputation_judges_a_chamfer_by_its_first_draw_then_by_the_spread_of_its_draws():
    script = recomputation_script()
    called = []

    def spread():
        called.append(True)
        return 1.55, 3.1

    assert script.chamfer_verdict(1.0, 1.04, spread)[0] == "agrees" and not called  # 4 % off: no more draws
    assert script.chamfer_verdict(1.6, 3.0, spread)[0] == "spread" and called  # two ICP minima, ours the lower
    # 5 % below the lowest draw is 1.4725 cm, above the highest 3.255 cm
    assert script.chamfer_verdict(1.47, 3.0, spread)[0] == "differs"
    assert script.chamfer_verdict(1.48, 3.0, spread)[0] == "spread"
    assert script.chamfer_verdict(3.26, 3.0, spread)[0] == "differs"
    assert script.chamfer_verdict(0.015, 0.0, lambda: (0.0, 0.0))[0] == "agrees"  # the 0.02 cm floor
    assert script.chamfer_verdict(math.nan, math.nan, spread)[0] == "agrees"
    assert script.chamfer_verdict(math.nan, 1.0, spread)[0] == "differs"


def yaml_arm_backend(run: Path) -> str:
    import yaml

    return yaml.safe_load((run / "params.yaml").read_text())["arm"]["backend"]


def test_oracle_seed_is_the_true_mask_in_the_clearest_frame(evaluated):
    _, results, truth = evaluated
    group = zarr.open_group(str(results / "runs" / "tiny" / "oracle-mask" / "scan.zarr"), mode="r")["oracle_seeds"]
    (seed,) = group.attrs["seeds"]
    (k, contact, release), = truth.interactions.tolist()
    masks = np.asarray(truth.instance[contact : release + 1]) == k + 1
    area = masks.sum(axis=(1, 2))
    off_border = ~(masks[:, 0].any(1) | masks[:, -1].any(1) | masks[:, :, 0].any(1) | masks[:, :, -1].any(1))
    expected = contact + int(np.argmax(np.where(off_border, area, -1)))
    assert (seed["object"], seed["start"], seed["end"], seed["best_frame"]) == (k, contact, release, expected)
    np.testing.assert_array_equal(group["mask"][0], masks[expected - contact])


def test_oracle_tracks_its_seeds_on_the_pipelines_own_poses(evaluated):
    _, results, _ = evaluated
    runs = results / "runs" / "tiny"
    oracle = ScanStore.open(runs / "oracle-mask" / "scan.zarr", mode="r")
    ours = zarr.open_group(str(runs / "ours" / "scan.zarr"), mode="r")
    cameras = np.asarray(oracle.root["poses"]["refined"][...])
    np.testing.assert_allclose(cameras, ours["poses"]["refined"][...], atol=1e-9)  # the same steps computed them
    assert "interactions" not in oracle.root and "best_frames" not in oracle.root and not (runs / "oracle-mask" / "discovery.json").exists()
    seeds = oracle.root["oracle_seeds"].attrs["seeds"]
    objects = json.loads((runs / "oracle-mask" / "objects.json").read_text())["objects"]
    assert [(o["id"], o["start"], o["end"], o["best_frame"], o["suppressed"]) for o in objects] == [(s["id"], s["start"], s["end"], s["best_frame"], False) for s in seeds]
    for o in objects:
        assert (runs / "oracle-mask" / "objects" / str(o["id"]) / "mesh.ply").is_file()
        # the object frame's origin is the world centroid of the *true* seed mask's points in the clearest frame
        b = o["best_frame"]
        points = camera_points(np.asarray(oracle.input["depth"][b]), oracle.K)
        under = np.asarray(oracle.root["oracle_seeds"]["mask"][o["id"]]) & np.isfinite(points[..., 2])
        centroid = (points[under].astype(np.float64) @ cameras[b][:3, :3].T + cameras[b][:3, 3]).mean(axis=0)
        np.testing.assert_allclose(oracle.root["objects"][str(o["id"])]["poses"][b][:3, 3], centroid, atol=1e-6)


def test_results_markdown_and_artifacts(evaluated, prefect_server):
    _, results, _ = evaluated
    md = (results / "results.md").read_text()
    assert "| | Method | tiny | Mean |" in md and "synthetic captures" in md and "real captures" in md
    assert "| mean chamfer distance (cm) | ours | 0.93 | 0.64 | 1.14 | 0.90 |" in md  # the paper's, as published
    assert "| precision | ours |" in md and "|  | oracle-mask | n/a | n/a |" in md
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with get_client(sync_client=True) as client:
        keys = {a.key for a in client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["eval-results", "eval-per-object", "eval-table"])))}
    assert keys == {"eval-results", "eval-per-object", "eval-table"}


def test_second_eval_reuses_the_runs(evaluated):
    dataset, results, _ = evaluated
    before = {(r["scene"], r["method"]): r for r in read_csv(results / "results.csv")}
    done = run_cli("eval", dataset, "--out", results, "--methods", "ours,oracle-mask", *EVAL_SETTINGS)
    assert done.returncode == 0, done.stderr
    for method in ("ours", "oracle-mask"):
        timings = json.loads((results / "runs" / "tiny" / method / "timings.json").read_text())
        assert all(t["cached"] for k, t in timings.items() if k not in ("ingest", "total")), method
    after = {(r["scene"], r["method"]): r for r in read_csv(results / "results.csv")}
    assert list(after) == list(before)
    for key in (("tiny", "ours"), ("tiny", "oracle-mask")):
        assert {k: v for k, v in after[key].items() if k != "wall_s"} == {k: v for k, v in before[key].items() if k != "wall_s"}


def test_methods_share_one_ingest_of_the_capture(evaluated):
    _, results, _ = evaluated
    runs = results / "runs" / "tiny"
    chunks = sorted((runs / "ours" / "scan.zarr" / "input" / "rgb").rglob("c/*/*/*/*"))
    assert chunks
    for chunk in chunks:  # oracle-mask's input chunks are ours's files, not copies
        assert (runs / "oracle-mask" / chunk.relative_to(runs / "ours")).stat().st_ino == chunk.stat().st_ino
    oracle = json.loads((runs / "oracle-mask" / "timings.json").read_text())
    assert oracle["ingest"]["frames"] == ScanStore.open(runs / "ours" / "scan.zarr", mode="r").num_frames


def test_gt_arm_runs_with_the_true_arm(tmp_path):
    cfg = method_config("gt-arm", tmp_path / "scan", PickScanConfig())
    assert cfg.arm.backend == "gt" and cfg.arm.gt_path == tmp_path / "scan" / "gt.zarr" and cfg.poses == PickScanConfig().poses
    assert method_config("ours", tmp_path, PickScanConfig()) == method_config("oracle-mask", tmp_path, PickScanConfig()) == PickScanConfig()


def test_unknown_stage_is_refused_before_any_run(evaluated, tmp_path):
    dataset, _, _ = evaluated
    with pytest.raises(ScanInputError, match="--until: stage 'meshing' is not available"):
        evaluate.fn(dataset, tmp_path / "r", until="meshing")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("args, phrase", [(["--methods", "ours,sam"], "--methods"), (["--set", "evaluation.min_mask_iou=2"], "evaluation.min_mask_iou")])
def test_bad_eval_options_are_one_line(evaluated, tmp_path, args, phrase):
    dataset, _, _ = evaluated
    done = run_cli("eval", dataset, "--out", tmp_path / "r", *args)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and phrase in done.stderr, done.stderr


def test_eval_of_a_folder_without_scans_is_one_line(prefect_server, tmp_path):
    done = run_cli("eval", tmp_path, "--out", tmp_path / "r")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "holds no scan folder" in done.stderr


def test_a_failing_scan_is_recorded_and_the_evaluation_goes_on(prefect_server, tiny_scan, tmp_path):
    dataset = tmp_path / "dataset"
    (dataset / "broken").mkdir(parents=True)
    (dataset / "tiny").symlink_to(tiny_scan.out)
    (dataset / "broken" / "scan.r3d").write_bytes(b"not a zip archive")
    (dataset / "broken" / "gt.zarr").symlink_to(tiny_scan.out / "gt.zarr")
    results = tmp_path / "results"
    done = run_cli("eval", dataset, "--out", results, "--methods", "oracle-mask", "--until", "discovery")
    assert done.returncode == 1, done.stderr
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and errors[0].startswith("error: broken / oracle-mask: ") and "scan.r3d" in errors[0]
    rows = {r["scene"]: r for r in read_csv(results / "results.csv")}
    assert list(rows) == ["broken", "tiny", "mean"]
    assert rows["broken"]["level"] == "failed" and rows["broken"]["error"] == errors[0].removeprefix("error: broken / oracle-mask: ")
    assert rows["broken"]["runtime_s"] == rows["broken"]["frames"] == ""
    assert rows["tiny"]["level"] == "oracle" and rows["tiny"]["error"] == "" and float(rows["tiny"]["frames"]) > 0
    # the mean is over the runs that worked, and says how many were left out
    assert rows["mean"]["frames"] == rows["tiny"]["frames"] and rows["mean"]["error"] == "1 failed run(s) left out"
    assert "- broken / oracle-mask: " in (results / "results.md").read_text()


def test_benchmark_plan():
    plan = benchmark_plan()
    assert len(plan) == 12 and plan[:3] == [("paper-1", 0), ("paper-1", 1), ("paper-1", 2)] and plan[-3:] == [("lego-grid", 0), ("clutter", 0), ("twice", 0)]
    assert benchmark_plan(("tiny", "paper-2"), (4, 5)) == [("tiny", 4), ("paper-2", 4), ("paper-2", 5)]
    assert parse_plan(" tiny, paper-2", "4,5") == benchmark_plan(("tiny", "paper-2"), (4, 5))
    with pytest.raises(ScanInputError, match="--seeds: 'a': expected comma-separated integers"):
        parse_plan("tiny", "a")
    with pytest.raises(ScanInputError, match="--presets: unknown preset"):
        parse_plan("tiny,nope", "0")


def test_small_benchmark_generates_then_reuses(prefect_server, tmp_path):
    out = tmp_path / "bench"
    # the oracle up to its seeds: the cheapest run there is (the plumbing of the benchmark is under test)
    done = run_cli("benchmark", "--out", out, "--presets", "tiny", "--seeds", "3", "--frames", "40", "--methods", "oracle-mask", "--until", "discovery")
    assert done.returncode == 0, done.stderr
    assert "oracle_seeds" in json.loads((out / "results" / "runs" / "tiny-s3" / "oracle-mask" / "timings.json").read_text())
    assert not (out / "results" / "runs" / "tiny-s3" / "oracle-mask" / "objects.json").exists()
    scan = out / "scans" / "tiny-s3"
    assert GroundTruth.open(scan / "gt.zarr").num_frames == 40 and json.loads((scan / "benchmark.json").read_text()) == {"preset": "tiny", "seed": 3, "frames": 40}
    rows = read_csv(out / "results" / "results.csv")
    assert [(r["scene"], r["method"]) for r in rows] == [("tiny-s3", "oracle-mask"), ("mean", "oracle-mask")]
    made = (scan / "scan.r3d").stat().st_mtime_ns
    assert generate_scan.fn("tiny", 3, 40, scan) == scan and (scan / "scan.r3d").stat().st_mtime_ns == made  # reused
    bad = run_cli("benchmark", "--out", out, "--presets", "nope")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "unknown preset" in bad.stderr


def test_find_scans_skips_hidden_leftovers_and_honours_only(tmp_path):
    for name in ("b-s0", "a-s0", ".a-s1.tmp-123", "not-a-scan"):
        (tmp_path / name / "gt.zarr").mkdir(parents=True)
        if name != "not-a-scan":
            (tmp_path / name / "scan.r3d").write_bytes(b"")
            (tmp_path / name / "gt.zarr" / "zarr.json").write_text("{}")
    assert [p.name for p in find_scans(tmp_path)] == ["a-s0", "b-s0"]
    assert [p.name for p in find_scans(tmp_path, ("b-s0",))] == ["b-s0"]
    with pytest.raises(ScanInputError, match="holds no scan folder"):
        find_scans(tmp_path / "not-a-scan")


def test_pending_runs_bytes_counts_unfinished_runs_and_one_ingest_per_scene(tmp_path):
    (tmp_path / "a" / "ours").mkdir(parents=True)
    (tmp_path / "a" / "ours" / "timings.json").write_text("{}")
    (tmp_path / "b" / "ours").mkdir(parents=True)  # started, not finished: still to write
    # a: oracle-mask shares ours' ingest, 100 px x 3.08; b: a first run 10 x 9.22 and a shared one 10 x 3.08
    assert pending_runs_bytes({"a": 100, "b": 10}, ("ours", "oracle-mask"), tmp_path) == 431
    assert pending_runs_bytes({"a": 100}, ("ours",), tmp_path) == 0


def test_benchmark_without_the_disk_it_needs_is_refused_before_generating(tmp_path, monkeypatch):
    out = tmp_path / "bench"
    # tiny at 40 frames of 96x128: a scan of 491 520 px x 9.61 and the oracle's first run x 9.22
    assert benchmark_disk_bytes(out, [("tiny", 3)], 40, ("oracle-mask",)) == 4723507 + 4531814
    monkeypatch.setattr(shutil, "disk_usage", lambda path: SimpleNamespace(total=10**9, used=10**9 - 9_000_000, free=9_000_000))
    with pytest.raises(ScanInputError, match=r"bench: the benchmark \(1 scan\(s\), 1 method\(s\)\) needs about 0.0 GB of disk and 0.0 GB are free"):
        benchmark.fn(out, [("tiny", 3)], frames=40, methods=("oracle-mask",))
    assert not out.exists()
