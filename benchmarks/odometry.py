"""RGB-D odometry on synthetic captures with their poses dropped: speed and trajectory error.

For each scan folder (``scan.r3d`` + ``gt.zarr``) given, the capture is ingested once (store cached under
``--work``), the camera poses are estimated by :func:`pickscan_tasks.odometry.estimate_poses` as if the capture
had none, and the script prints frames/s (median of ``--runs`` runs) and the trajectory error after a rigid
alignment to the truth (:func:`pickscan_tasks.metrics.align_trajectory`): median and max translation (cm) and
rotation (degrees), beside the error of the device (VIO) poses, which live in the true world already.
The estimated poses are saved as ``--work/<scan>.odometry-poses.npy``.

    .venv/bin/python benchmarks/odometry.py /tmp/bench/paper-1-s0 --work /tmp/odometry-runs [--frames 1800] [--set method=hybrid]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import yaml

from pickscan_tasks.config import OdometryParams
from pickscan_tasks.metrics import align_trajectory, trajectory_errors
from pickscan_tasks.odometry import estimate_poses, sequential_reader
from storage.ground_truth import GroundTruth
from storage.ingest import ingest_to_store
from storage.readers import open_capture
from storage.store import ScanStore


def _store(scan: Path, work: Path) -> ScanStore:
    out = work / f"{scan.name}.zarr"
    if not (out / "zarr.json").is_file():
        ingest_to_store(open_capture(scan / "scan.r3d"), out, chunk_frames=32, input_fingerprint="benchmark", params={})
    return ScanStore.open(out, mode="r")


def _errors(poses: np.ndarray, truth: np.ndarray) -> str:
    dt, dr = trajectory_errors(poses, truth)
    return f"{100 * np.median(dt):6.2f} {100 * dt.max():6.2f} {np.median(dr):6.2f} {dr.max():6.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scans", nargs="+", type=Path)
    parser.add_argument("--work", type=Path, default=Path("/tmp/odometry-runs"))
    parser.add_argument("--frames", type=int, default=None, help="only the first N frames")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--no-imu", action="store_true", help="ignore the IMU (constant-velocity prior, first-camera world)")
    parser.add_argument("--set", action="append", default=[], help="odometry parameter, key=value")
    args = parser.parse_args()
    params = OdometryParams(**{k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.set)})
    args.work.mkdir(parents=True, exist_ok=True)
    print(f"odometry parameters: {params.model_dump(mode='json')}" + (" (IMU ignored)" if args.no_imu else ""))
    print(f"{'scan':<14} {'frames':>6} {'frames/s (runs)':<26} {'odometry: t median/max cm, r median/max deg':<44} {'device (VIO): same':<28} keyframes, on prior")
    for scan in args.scans:
        store = _store(scan, args.work)
        n = store.num_frames if args.frames is None else min(args.frames, store.num_frames)
        truth = GroundTruth.open(scan / "gt.zarr").camera_poses[:n]
        imu = None if args.no_imu or "imu" not in store.input else np.asarray(store.input["imu"][...])
        speeds = []
        for _ in range(args.runs):
            started = time.perf_counter()
            poses, summary = estimate_poses(sequential_reader(store), store.timestamps[:n], store.fps, store.K, imu, params)
            speeds.append(n / (time.perf_counter() - started))
        runs = ", ".join(f"{s:.0f}" for s in speeds)
        estimate = align_trajectory(poses, truth)
        np.save(args.work / f"{scan.name}.odometry-poses.npy", poses)
        print(f"{scan.name:<14} {n:>6} {statistics.median(speeds):6.1f} ({runs}){'':<{max(0, 17 - len(runs))}} {_errors(estimate, truth):<44} {_errors(store.poses[:n], truth):<28} {summary['keyframes']}, {summary['steps_on_prior']}")


if __name__ == "__main__":
    main()
