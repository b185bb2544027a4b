"""Ingest speed and peak memory on iPhone-sized captures (192x256 depth, 720x960 JPEG RGB).

Writes synthetic captures of 900 and 3600 frames with our Record3D writer (cached in --work), then ingests
each several times in a fresh subprocess (so peak memory is the ingest's own) and prints frames/s and peak
RSS, as medians. Also times the whole `pickscan ingest` command once per length (Prefect start-up included).

    .venv/bin/python benchmarks/ingest.py [--work /tmp/pickscan-bench] [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from storage.record3d import Record3DWriter

RGB_SIZE, DEPTH_SIZE = (720, 960), (192, 256)

MEASURE = r"""
import json, resource, sys, time
t0 = time.perf_counter()
from storage.ingest import ingest_to_store
from storage.readers import open_capture
with open_capture(sys.argv[1]) as cap:
    n = cap.info.num_frames
    t1 = time.perf_counter()
    ingest_to_store(cap, sys.argv[2], chunk_frames=int(sys.argv[3]), input_fingerprint="bench", params={})
t2 = time.perf_counter()
print(json.dumps({"frames": n, "seconds": t2 - t1, "import_s": t1 - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def make_capture(path: Path, num_frames: int, seed: int = 0) -> None:
    """A capture with photo-like JPEGs (textured, ~100 kB each) and smooth depth with holes."""
    rng = np.random.default_rng(seed)
    w, h = RGB_SIZE
    base = cv2.GaussianBlur(rng.integers(0, 256, (h + 200, w + 200, 3), dtype=np.uint8), (0, 0), 3)
    base = cv2.addWeighted(base, 0.7, np.linspace(0, 255, w + 200, dtype=np.uint8)[None, :, None].repeat(h + 200, 0).repeat(3, 2), 0.3, 0)
    dw, dh = DEPTH_SIZE
    yy, xx = np.mgrid[0:dh, 0:dw]
    K = np.array([[700.0, 0, 359.5], [0, 700.0, 479.5], [0, 0, 1]])
    tmp = path.with_suffix(".tmp")
    with Record3DWriter(tmp, K, RGB_SIZE, DEPTH_SIZE, fps=60.0) as writer:
        for i in range(num_frames):
            ox, oy = int(100 + 90 * np.sin(i / 50)), int(100 + 90 * np.cos(i / 70))
            rgb = np.ascontiguousarray(base[oy : oy + h, ox : ox + w])
            depth = (0.6 + 0.2 * np.sin(xx / 30 + i / 40) + 0.001 * rng.standard_normal((dh, dw))).astype(np.float32)
            depth[(xx - 40 - i % 100) ** 2 + (yy - 60) ** 2 < 150] = np.nan
            pose = np.eye(4)
            pose[:3, 3] = [0.001 * i, 0, 0]
            writer.add_frame(rgb, depth, pose, i / 60.0, confidence=np.full((dh, dw), 2, np.uint8))
    tmp.rename(path)


def measure(capture: Path, out: Path, chunk_frames: int) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    done = subprocess.run([sys.executable, "-c", MEASURE, str(capture), str(out), str(chunk_frames)], capture_output=True, text=True, check=True)
    shutil.rmtree(out, ignore_errors=True)
    return json.loads(done.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("/tmp/pickscan-bench"))
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--chunk-frames", type=int, default=32)
    parser.add_argument("--lengths", type=int, nargs="+", default=[900, 3600])
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    print(f"cores available: {len(os.sched_getaffinity(0))}; chunk_frames {args.chunk_frames}; {args.runs} runs each")
    print(f"{'frames':>7} {'capture MB':>10} {'frames/s (median)':>18} {'runs':>24} {'peak RSS MB (median)':>21} {'CLI total s':>11}")
    for n in args.lengths:
        capture = args.work / f"bench-{n}.r3d"
        if not capture.exists():
            t = time.perf_counter()
            make_capture(capture, n)
            print(f"  (wrote {capture} in {time.perf_counter() - t:.1f} s)")
        results = [measure(capture, args.work / "bench.zarr", args.chunk_frames) for _ in range(args.runs)]
        fps = [r["frames"] / r["seconds"] for r in results]
        rss = [r["peak_rss_mb"] for r in results]
        out = args.work / "cli.zarr"
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "flows.cli", "ingest", str(capture), "--out", str(out), "--overwrite"], check=True, capture_output=True, env={**os.environ, "PICKSCAN_PROGRESS": "0"})
        cli_s = time.perf_counter() - t
        shutil.rmtree(out, ignore_errors=True)
        runs = ", ".join(f"{f:.0f}" for f in fps)
        print(f"{n:>7} {capture.stat().st_size / 2**20:>10.0f} {statistics.median(fps):>18.0f} {runs:>24} {statistics.median(rss):>21.0f} {cli_s:>11.1f}")


if __name__ == "__main__":
    main()
