"""Speed of scoring at the objects level (pickscan_tasks.evaluation.score_run) on a full-length synthetic scan.

Tracking does not exist yet, so this writes a stand-in tracking output per the contract (objects.json and
``objects/<id>/mask`` in a scan store): the true masks of the handled objects, plus one not-handled object as
a false positive. It then scores it several times and prints the median time and the scores, which must be
mask IoU 1, recall 1 and precision H/(H+1).

    .venv/bin/python benchmarks/evaluation.py /tmp/bench/paper-1-s0 [--runs 3] [--work /tmp/eval-bench]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import time
from pathlib import Path

import numpy as np
import zarr

from pickscan_tasks.config import EvaluationParams
from pickscan_tasks.evaluation import handled_objects, score_run
from storage.ground_truth import GroundTruth


def write_standin_run(truth: GroundTruth, run: Path) -> int:
    """Objects = true masks of the handled objects and of one other object; returns the number of objects."""
    handled = handled_objects(truth.interactions)
    others = [k for k in range(len(truth.object_names)) if k not in handled]
    chosen = handled + others[:1]
    shutil.rmtree(run, ignore_errors=True)
    root = zarr.open_group(str(run / "scan.zarr"), mode="w", zarr_format=3)
    T, h, w = truth.instance.shape
    c = int(truth.attrs.get("chunk_frames", 32))
    arrays = [root.create_array(f"objects/{i}/mask", shape=(T, h, w), chunks=(c, h, w), dtype="bool", fill_value=False) for i in range(len(chosen))]
    for a in range(0, T, c):
        instance = np.asarray(truth.instance[a : a + c])
        for arr, k in zip(arrays, chosen):
            arr[a : a + len(instance)] = instance == k + 1
    records = [{"id": str(i), "interaction_ids": [], "start": 0, "end": T - 1, "best_frame": 0, "suppressed": False, "suppressed_by": None} for i in range(len(chosen))]
    (run / "objects.json").write_text(json.dumps({"objects": records}))
    return len(chosen)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scan", type=Path)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--work", type=Path, default=Path("/tmp/eval-bench"))
    args = parser.parse_args()
    truth = GroundTruth.open(args.scan / "gt.zarr")
    n = write_standin_run(truth, args.work)
    seconds, row = [], {}
    for _ in range(args.runs):
        started = time.perf_counter()
        row = score_run(truth, args.work, EvaluationParams()).row
        seconds.append(time.perf_counter() - started)
    T, h, w = truth.instance.shape
    print(f"{args.scan.name}: {T} frames of {w}x{h}, {n} objects x {row['true_objects']} true objects")
    print(f"score_run: median {statistics.median(seconds):.2f} s ({', '.join(f'{s:.2f}' for s in seconds)}), {T / statistics.median(seconds):.0f} frames/s")
    print(f"precision {row['precision']:.3f}, recall {row['recall']:.3f}, mask IoU {row['mask_iou']:.3f}, false positives {row['false_positives']}")


if __name__ == "__main__":
    main()
