"""The evaluation's tables (pickscan_tasks/results_tables.py): csv cells and the paper's layout."""

from __future__ import annotations

import csv
import math
from datetime import datetime, timezone

from pickscan_tasks.results_tables import format_value, results_markdown, write_csv

NAN = math.nan


def row(scene, method, **values):
    base = dict.fromkeys(("chamfer_cm", "false_positives", "precision", "recall", "mask_iou", "interaction_tiou", "runtime_s"), NAN)
    return {"scene": scene, "method": method, "level": "interactions"} | base | values


def test_cells():
    assert format_value(NAN, "percent") == "–" and format_value(0.7833, "percent") == "78.3 %" and format_value(0.904, "{:.2f}") == "0.90"


def test_csv_leaves_undefined_cells_empty(tmp_path):
    write_csv(tmp_path / "r.csv", [{"scene": "a", "precision": NAN, "recall": 1.0, "n": 3}], ("scene", "precision", "recall", "n"))
    (line,) = list(csv.DictReader(open(tmp_path / "r.csv")))
    assert line == {"scene": "a", "precision": "", "recall": "1", "n": "3"}


def test_markdown_has_the_papers_layout():
    rows = [
        row("s1", "ours", precision=1.0, recall=0.5, false_positives=0),
        row("s2", "ours", precision=NAN, recall=0.0, false_positives=0),
        row("s1", "oracle-mask", level="oracle"),
        row("mean", "ours", precision=1.0, recall=0.25, false_positives=0.0),
        row("mean", "oracle-mask", level="oracle"),
    ]
    md = results_markdown(rows, dataset="dev", methods=("ours", "oracle-mask"), when=datetime(2026, 12, 12, 17, 0, tzinfo=timezone.utc), machine="test CPU, 2 cores")
    lines = md.splitlines()
    assert "2026-12-12 17:00 UTC on test CPU, 2 cores" in md and "synthetic captures" in md and "real captures" in md
    assert "| | Method | s1 | s2 | Mean |" in lines
    assert "| precision | ours | 100.0 % | – | 100.0 % |" in lines  # no detections in s2: undefined
    assert "| recall | ours | 50.0 % | 0.0 % | 25.0 % |" in lines
    assert "|  | oracle-mask | n/a | n/a | n/a |" in lines  # false positives of the oracle: meaningless
    assert "|  | oracle-mask | – | – | – |" in lines  # its chamfer: not available (oracle-mask has no s2 row either)
    assert "| precision | ours | 100 % | 75 % | 60 % | 78.3 % |" in lines and "|  | Co-Fusion | 2.19 | 2.13 | 5.68 | 3.33 |" in lines
