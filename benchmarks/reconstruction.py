"""Per-object reconstruction accuracy and speed on the developer benchmark (synthetic scans with ground truth).

Tracking is isolated: every object's masks and tracker poses come from the ground truth (a perfect tracker,
``pickscan_tasks.gt_objects``). Camera poses and arm masks come from discovery when ``RUNS/<scan>/scan.zarr``
holds them (``pickscan run SCAN --out RUNS/<scan>``), else from the ground truth too (said in the output).

    python benchmarks/reconstruction.py /tmp/bench/twice-s0 /tmp/bench/paper-1-s0 --runs /tmp/reconstruction-runs [--repeats 3]
        [--speedup] [--render DIR] [--set reconstruction.KEY=VALUE ...]

Per object: two-way chamfer (cm) and F-score at 5 mm after aligning with the estimated pose and ICP, median
per-frame pose error (deg, cm) after the one fixed mesh-frame alignment (fitted over all frames; in brackets the
alignment at the best frame alone), seconds (median of ``--repeats``) and
frames. ``--speedup``: the scan's objects (first three) sequentially (one worker) and on two workers (threads, a
two-process Dask LocalCluster that the stage starts, and one already running), wall time of the whole stage.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pickscan_tasks.config import IngestParams, ReconstructionParams, load_config  # noqa: E402
from pickscan_tasks.gt_objects import fill_objects_from_ground_truth  # noqa: E402
from pickscan_tasks.ingest import ingest_capture  # noqa: E402
from pickscan_tasks.metrics import fit_object_alignment, mesh_accuracy, object_pose_errors  # noqa: E402
from pickscan_tasks.reconstruction import object_records, reconstruct_stored_object  # noqa: E402
from storage.geometry import invert_rigid  # noqa: E402
from storage.ground_truth import GroundTruth  # noqa: E402
from storage.mesh_io import load_mesh  # noqa: E402
from storage.store import ScanStore  # noqa: E402


def prepare_store(scan_dir: Path, runs: Path) -> tuple[Path, str]:
    """The store to reconstruct from, with a ground-truth ``objects`` group; and where its cameras/arm come from."""
    run = runs / scan_dir.name
    store_path = run / "scan.zarr"
    if (store_path / "zarr.json").is_file():
        store = ScanStore.open(store_path, mode="r")
        if store.step_is_complete("poses") and store.step_is_complete("arm"):
            source = "discovery" if store.root["poses"].attrs.get("input_fingerprint") != "ground-truth" else "ground truth"
            fill_objects_from_ground_truth(store_path, scan_dir / "gt.zarr")
            return store_path, source
    bench_run = runs / f"{scan_dir.name}-gtcams"
    store_path = bench_run / "scan.zarr"
    if not (store_path / "zarr.json").is_file():
        shutil.rmtree(bench_run, ignore_errors=True)
        bench_run.mkdir(parents=True)
        ingest_capture(scan_dir / "scan.r3d", store_path, IngestParams(), f"bench-{scan_dir.name}")
    fill_objects_from_ground_truth(store_path, scan_dir / "gt.zarr", cameras_and_arm=True)
    return store_path, "ground truth"


def render_png(meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]], path: Path, size: int = 240) -> None:
    """Ray-cast each mesh (a row) from three directions (columns), shaded by the view angle, vertex colours
    where given (grey otherwise), into one PNG."""
    import cv2
    import open3d as o3d

    rows = []
    for vertices, faces, colors in meshes:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
        centre = vertices.mean(axis=0)
        radius = np.linalg.norm(vertices - centre, axis=1).max()
        images = []
        for direction in ((0.6, 0.6, 0.5), (-0.6, 0.4, -0.5), (0.0, -0.7, 0.4)):
            eye = centre + np.asarray(direction) / np.linalg.norm(direction) * radius * 3
            rays = scene.create_rays_pinhole(fov_deg=40, center=centre.tolist(), eye=eye.tolist(), up=[0, 1, 0], width_px=size, height_px=size)
            hit = scene.cast_rays(rays)
            ok = np.isfinite(hit["t_hit"].numpy())
            d = rays.numpy()[..., 3:]
            shade = np.abs((hit["primitive_normals"].numpy() * d / np.linalg.norm(d, axis=-1, keepdims=True)).sum(-1))
            base = colors[faces[hit["primitive_ids"].numpy()[ok]]].mean(axis=1) if colors is not None else np.full((ok.sum(), 3), 190.0)
            image = np.full((size, size, 3), 255.0)
            image[ok] = base * (0.35 + 0.65 * shade[ok, None])
            images.append(image)
        rows.append(np.concatenate(images, axis=1))
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(rows, axis=0).astype(np.uint8), cv2.COLOR_RGB2BGR))


def measure_object(store: ScanStore, truth: GroundTruth, record: dict, params: ReconstructionParams, repeats: int, render: Path | None, label: str) -> dict:
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        result = reconstruct_stored_object(store, record, params)
        seconds.append(time.perf_counter() - started)
    k, best = int(record["id"]), int(record["best_frame"])
    true_mesh = load_mesh(truth.mesh_path(k))
    init = invert_rigid(truth.object_poses[k, best]) @ result.T_wo[best]
    accuracy = mesh_accuracy(result.vertices, result.faces, true_mesh.vertices, true_mesh.faces, init)
    # The object frame is fixed to the mesh frame by the least-squares fit over all frames; the ICP-refined mesh
    # alignment is not used because it may turn a symmetric object (a mug, a box) about its axis and add that
    # turn to every frame's error. The alignment at the best frame alone (the estimate's reference node) is
    # printed beside it: it carries that one frame's error into every other.
    dt, dr = object_pose_errors(result.T_wo, truth.object_poses[k], fit_object_alignment(result.T_wo, truth.object_poses[k]))
    dt_best, dr_best = object_pose_errors(result.T_wo, truth.object_poses[k], init)
    if render is not None:
        render.mkdir(parents=True, exist_ok=True)
        render_png([(result.vertices, result.faces, result.vertex_colors), (true_mesh.vertices, true_mesh.faces, None)], render / f"{label}-object{k}.png")
    return {
        "object": f"{k} {truth.object_names[k]}",
        "chamfer_cm": 100 * accuracy["chamfer_m"],
        "f5mm": accuracy["f_score"],
        "pose_deg": float(np.nanmedian(dr)),
        "pose_cm": 100 * float(np.nanmedian(dt)),
        "pose_deg_best": float(np.nanmedian(dr_best)),
        "pose_cm_best": 100 * float(np.nanmedian(dt_best)),
        "seconds": statistics.median(seconds),
        "span_frames": record["end"] - record["start"] + 1,
        "fused": result.stats["frames_tracked"],
        "lost": result.stats["frames_lost"],
        "unregistered": result.stats["frames_unregistered"],
        "loops": result.stats["loop_closures"],
    }


def speedup(store_path: Path, object_ids: list[str], params: ReconstructionParams, repeats: int) -> dict:
    """Median wall seconds of the reconstruction stage over ``repeats``: sequentially, on two threads, on a Dask
    LocalCluster of two processes started by the stage (``--runner dask``, its start-up included) and on such a
    cluster already running (``--dask-address``; its workers have imported the task module, as after a first job).

    The running cluster is started just before its own timing and closed after it: an idle cluster's workers
    and scheduler keep part of a core busy, which slowed the other configurations' timings."""
    from distributed import Client

    from flows.reconstruct import local_cluster_kwargs, reconstruct_objects, start_local_cluster

    times: dict[str, list[float]] = {"sequential": [], "threads x2": [], "dask x2": [], "dask x2 running": []}
    for _ in range(repeats):
        for name, runner, workers in (("sequential", "threads", 1), ("threads x2", "threads", 2), ("dask x2", "dask", 2), ("dask x2 running", "dask", 2)):
            out = store_path.parent / f"speedup-{name.replace(' ', '-')}"
            shutil.rmtree(out, ignore_errors=True)
            with contextlib.ExitStack() as running:
                address = None
                if name == "dask x2 running":
                    cluster = running.enter_context(start_local_cluster(**local_cluster_kwargs(2)))
                    running.enter_context(Client(cluster)).run(__import__, "pickscan_tasks.reconstruction")
                    address = cluster.scheduler_address
                started = time.perf_counter()
                # a fresh output folder changes every object's fingerprint, so nothing comes from the cache
                reconstruct_objects(store_path, out, object_ids, params, runner, address, workers=workers)
                times[name].append(time.perf_counter() - started)
            print(f"  {name}: {times[name][-1]:.1f} s", flush=True)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scans", nargs="+", type=Path)
    parser.add_argument("--runs", type=Path, default=Path("/tmp/reconstruction-runs"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--speedup", action="store_true")
    parser.add_argument("--speedup-only", action="store_true", help="skip the per-object accuracy table")
    parser.add_argument("--render", type=Path)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="reconstruction.KEY=VALUE")
    args = parser.parse_args()
    params = load_config(None, args.overrides).reconstruction
    print("Tracking isolated: object masks and tracker poses are the ground truth (a perfect tracker).")
    if args.overrides:
        print("parameters: " + ", ".join(args.overrides))
    rows = []
    for scan_dir in args.scans:
        store_path, cameras = prepare_store(scan_dir, args.runs)
        store = ScanStore.open(store_path, mode="r")
        truth = GroundTruth.open(scan_dir / "gt.zarr")
        print(f"\n{scan_dir.name}: {store.num_frames} frames at {store.fps:g} fps; camera poses and arm from {cameras}")
        print(f"{'object':<22} {'chamfer cm':>10} {'F@5mm':>6} {'pose deg':>13} {'pose cm':>13} {'s/object':>8} {'span':>5} {'fused':>5} {'lost':>4} {'unreg':>5} {'loops':>5}")
        records = object_records(store)
        for record in [] if args.speedup_only else records:
            row = measure_object(store, truth, record, params, args.repeats, args.render, scan_dir.name)
            rows.append(row)
            print(f"{row['object']:<22} {row['chamfer_cm']:>10.3f} {row['f5mm']:>6.3f} {row['pose_deg']:>6.2f} ({row['pose_deg_best']:>4.2f}) {row['pose_cm']:>6.2f} ({row['pose_cm_best']:>4.2f}) {row['seconds']:>8.1f} {row['span_frames']:>5} {row['fused']:>5} {row['lost']:>4} {row['unregistered']:>5} {row['loops']:>5}")
        if (args.speedup or args.speedup_only) and len(records) >= 2:
            ids = [str(r["id"]) for r in records[:3]]
            t = speedup(store_path, ids, params, args.repeats)
            print(f"stage wall time for objects {ids} (median of {args.repeats}): " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items()))
            print("  ratio to sequential: " + ", ".join(f"{k} {v / t['sequential']:.2f}x" for k, v in t.items() if k != "sequential"))
    if rows:
        chamfers = [r["chamfer_cm"] for r in rows]
        print(f"\nall objects: mean chamfer {np.mean(chamfers):.3f} cm (target <= 0.6), worst {max(chamfers):.3f} cm (target <= 1.0); "
              f"median pose error {np.median([r['pose_deg'] for r in rows]):.2f} deg, {np.median([r['pose_cm'] for r in rows]):.2f} cm")


if __name__ == "__main__":
    main()
