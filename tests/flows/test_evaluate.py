"""`pickscan eval` and `pickscan benchmark` end to end on tiny synthetic captures, the csv checked against an
independent recomputation from the run outputs and the ground truth."""

from __future__ import annotations

import csv
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import zarr

from flows.benchmark import benchmark_plan, generate_scan, parse_plan
from flows.evaluate import evaluate, method_config
from pickscan_tasks.config import PickScanConfig
from storage.errors import ScanInputError
from storage.ground_truth import GroundTruth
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


@pytest.fixture(scope="module")
def evaluated(prefect_server, tiny_scan, tmp_path_factory):
    dataset = tmp_path_factory.mktemp("dataset")
    (dataset / "tiny").symlink_to(tiny_scan.out)
    (dataset / "not-a-scan").mkdir()  # ignored: no scan.r3d and gt.zarr
    results = tmp_path_factory.mktemp("results")
    # gt-arm differs from ours only by its configuration (test_gt_arm_runs_with_the_true_arm); left out for time
    done = run_cli("eval", dataset, "--out", results, "--methods", "ours,oracle-mask")
    assert done.returncode == 0, done.stderr
    return dataset, results, GroundTruth.open(tiny_scan.out / "gt.zarr")


def test_eval_tables_agree_with_a_recomputation(evaluated):
    _, results, truth = evaluated
    rows = {(r["scene"], r["method"]): r for r in read_csv(results / "results.csv")}
    assert list(rows) == [("tiny", "ours"), ("tiny", "oracle-mask"), ("mean", "ours"), ("mean", "oracle-mask")]
    spans = [(int(a), int(b)) for _, a, b in truth.interactions]
    for method in ("ours",):
        run = results / "runs" / "tiny" / method
        row = rows[("tiny", method)]
        found = [(i["start"], i["end"]) for i in json.loads((run / "discovery.json").read_text())["interactions"]]
        per_truth = best_interval_matching(found, spans, 0.5)
        assert number(row["interaction_tiou"]) == pytest.approx(np.mean(per_truth), abs=1e-5)
        # detections are the tracked objects that survived duplicate suppression, matched on mask IoU
        assert row["level"] == "objects"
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
        assert len(handled) == 1  # so the best object is the one-to-one assignment
        matched = [max((ious[i, 0] for i in range(len(objects))), default=0.0)]
        matched = [v if v >= 0.5 else 0.0 for v in matched]
        tp = sum(v > 0 for v in matched)
        assert (int(row["detections"]), int(row["true_positives"]), int(row["false_positives"])) == (len(objects), tp, len(objects) - tp)
        assert number(row["recall"]) == pytest.approx(tp / len(handled))
        assert number(row["precision"]) == pytest.approx(tp / len(objects)) if objects else row["precision"] == ""
        assert number(row["mask_iou"]) == pytest.approx(np.mean(matched), abs=1e-4)
        timings = json.loads((run / "timings.json").read_text())
        assert number(row["runtime_s"]) == pytest.approx(sum(t.get("compute_s") or 0 for k, t in timings.items() if k not in ("ingest", "total")), abs=1e-3)
        assert (row["chamfer_cm"] == "") == (tp == 0)  # chamfer over matched objects only
        mean = rows[("mean", method)]
        assert all(mean[c] == row[c] for c in ("precision", "recall", "false_positives", "interaction_tiou", "mask_iou"))  # one scan
    assert yaml_arm_backend(results / "runs" / "tiny" / "ours") == "appearance"
    oracle = rows[("tiny", "oracle-mask")]
    assert oracle["level"] == "oracle" and oracle["precision"] == oracle["false_positives"] == oracle["interaction_tiou"] == ""
    per_object = read_csv(results / "per_object.csv")
    assert [(r["method"], r["name"]) for r in per_object] == [(m, truth.object_names[int(truth.interactions[0][0])]) for m in ("ours", "oracle-mask")]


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
    done = run_cli("eval", dataset, "--out", results, "--methods", "ours")
    assert done.returncode == 0, done.stderr
    timings = json.loads((results / "runs" / "tiny" / "ours" / "timings.json").read_text())
    assert all(t["cached"] for k, t in timings.items() if k not in ("ingest", "total"))
    after = {(r["scene"], r["method"]): r for r in read_csv(results / "results.csv")}
    assert list(after) == [("tiny", "ours"), ("mean", "ours")]
    assert {k: v for k, v in after[("tiny", "ours")].items() if k != "wall_s"} == {k: v for k, v in before[("tiny", "ours")].items() if k != "wall_s"}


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
    done = run_cli("benchmark", "--out", out, "--presets", "tiny", "--seeds", "3", "--frames", "40", "--methods", "oracle-mask")
    assert done.returncode == 0, done.stderr
    scan = out / "scans" / "tiny-s3"
    assert GroundTruth.open(scan / "gt.zarr").num_frames == 40 and json.loads((scan / "benchmark.json").read_text()) == {"preset": "tiny", "seed": 3, "frames": 40}
    rows = read_csv(out / "results" / "results.csv")
    assert [(r["scene"], r["method"]) for r in rows] == [("tiny-s3", "oracle-mask"), ("mean", "oracle-mask")]
    made = (scan / "scan.r3d").stat().st_mtime_ns
    assert generate_scan.fn("tiny", 3, 40, scan) == scan and (scan / "scan.r3d").stat().st_mtime_ns == made  # reused
    bad = run_cli("benchmark", "--out", out, "--presets", "nope")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "unknown preset" in bad.stderr
