"""The evaluation's tables: ``results.csv``, ``per_object.csv`` and ``results.md`` in the paper's layout.

``results.md`` follows the paper's results table (Table "Evaluation results on our custom dataset"): one
column per scene and one for the mean, a block of rows per measure, a row per method in each block. Beside
it go the paper's published numbers, which are from real captures, while ours are from synthetic ones.
In the csv files an undefined value (NaN) is an empty cell; in the markdown "–" means undefined or not
available (see :mod:`pickscan_tasks.evaluation`), "n/a" that the measure has no meaning for the method.
"""

from __future__ import annotations

import csv
import math
import os
import platform
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path

from pickscan_tasks.evaluation import FAILED

#: Measures of results.md: (column of results.csv, row label, how a value is shown).
MEASURES = (
    ("chamfer_cm", "mean chamfer distance (cm)", "{:.2f}"),
    ("false_positives", "false positives", "{:.1f}"),
    ("precision", "precision", "percent"),
    ("recall", "recall", "percent"),
    ("mask_iou", "mask IoU", "{:.2f}"),
    ("interaction_tiou", "interaction temporal IoU", "{:.2f}"),
    ("runtime_s", "run time (s)", "{:.1f}"),
)
#: Measures that have no meaning for a method given the true objects (the paper's n/a for SAM*).
ORACLE_NA = ("false_positives", "precision", "recall", "interaction_tiou")

#: The paper's Table of results (real iPhone 12 Pro captures, 3 scenes), as published:
#: measure -> method -> (scene 1, scene 2, scene 3, mean), as printed there.
PAPER_RESULTS: dict[str, dict[str, tuple[str, ...]]] = {
    "mean chamfer distance (cm)": {"ours": ("0.93", "0.64", "1.14", "0.90"), "SAM*": ("1.16", "1.37", "0.98", "1.17"), "Co-Fusion": ("2.19", "2.13", "5.68", "3.33")},
    "false positives": {"ours": ("0.0", "1.0", "2.0", "1.0"), "SAM*": ("n/a",) * 4, "Co-Fusion": ("63.0", "126.0", "113.0", "100.7")},
    "precision": {"ours": ("100 %", "75 %", "60 %", "78.3 %"), "SAM*": ("n/a",) * 4, "Co-Fusion": ("20.3 %", "8.4 %", "4.2 %", "10.9 %")},
    "recall": {"ours": ("100 %",) * 4, "SAM*": ("n/a",) * 4, "Co-Fusion": ("100 %",) * 4},
}


def _cell(value: object) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def write_csv(path: Path, rows: Sequence[dict], columns: Sequence[str]) -> None:
    """Write ``rows`` (dicts holding every column) as CSV with a header; NaN and None become empty cells."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_cell(row[c]) for c in columns])


def format_value(value: float, style: str) -> str:
    """One table cell: "–" for NaN, a percentage for ``style == "percent"``, else ``style.format(value)``."""
    if value is None or math.isnan(value):
        return "–"
    return f"{100 * value:.1f} %" if style == "percent" else style.format(value)


def machine_description() -> str:
    """CPU model, logical cores and memory of this machine, e.g. ``"AMD EPYC 7B13, 2 cores, 7.8 GB RAM"``."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory = ""
    try:
        kb = next(int(line.split()[1]) for line in Path("/proc/meminfo").read_text().splitlines() if line.startswith("MemTotal"))
        memory = f", {kb / 1024**2:.1f} GB RAM"
    except (OSError, StopIteration):
        pass
    return f"{model}, {os.cpu_count()} cores{memory}"


def results_markdown(rows: Sequence[dict], *, dataset: str, methods: Sequence[str], when: datetime | None = None, machine: str | None = None) -> str:
    """``results.md``: our table (scenes as columns, mean last) beside the paper's published one.

    Args:
        rows: the rows of ``results.csv`` (every scan and method, and each method's ``mean`` row).
        dataset: what was evaluated (shown in the heading).
        methods: method order of the table.
        when: date of the evaluation (default now, UTC).
        machine: hardware description (default :func:`machine_description`).
    """
    when = when or datetime.now(timezone.utc)
    scenes = [s for s in dict.fromkeys(r["scene"] for r in rows) if s != "mean"]
    value = {(r["scene"], r["method"]): r for r in rows}
    lines = [
        f"# PickScan evaluation: {dataset}",
        "",
        f"{len(scenes)} scan(s), evaluated {when:%Y-%m-%d %H:%M} UTC on {machine or machine_description()}.",
        "Ours are measured on **synthetic captures** (PickScan-Synth, exact ground truth); the paper's, below, on",
        "**real captures** (iPhone 12 Pro, hand-aligned scanned models). The two are not the same experiment.",
        "\"–\": undefined or not available (e.g. no object masks or meshes in a run that stopped after discovery, or",
        "precision with no detection); \"n/a\": meaningless for a method given the true objects (oracle-mask).",
        "",
        "| | Method | " + " | ".join(scenes) + " | Mean |",
        "|---|---|" + "---|" * (len(scenes) + 1),
    ]
    for column, label, style in MEASURES:
        for i, method in enumerate(methods):
            cells = []
            for scene in [*scenes, "mean"]:
                row = value.get((scene, method))
                if method == "oracle-mask" and column in ORACLE_NA:
                    cells.append("n/a")
                else:
                    cells.append(format_value(row[column], style) if row else "–")
            lines.append(f"| {label if i == 0 else ''} | {method} | " + " | ".join(cells) + " |")
    levels = sorted({r["level"] for r in rows if r["scene"] != "mean" and r["level"] != FAILED})
    failed = [r for r in rows if r["level"] == FAILED]
    if failed:
        lines += ["", "Failed runs, left out of the means (\"–\" in their columns):", ""]
        lines += [f"- {r['scene']} / {r['method']}: {r['error']}" for r in failed]
    lines += [
        "",
        f"Detections were matched at level(s): {', '.join(levels)} (objects: mask IoU; interactions: temporal IoU; "
        "see `pickscan_tasks/evaluation.py`). Run time: the method's processing steps as computed, ingest excluded.",
        "",
        "## Published: the PickScan paper's results table (real captures)",
        "",
        "| | Method | Scene 1 | Scene 2 | Scene 3 | Mean |",
        "|---|---|---|---|---|---|",
    ]
    for label, by_method in PAPER_RESULTS.items():
        for i, (method, values) in enumerate(by_method.items()):
            lines.append(f"| {label if i == 0 else ''} | {method} | " + " | ".join(values) + " |")
    return "\n".join(lines) + "\n"
