"""The reconstruction stage on the tiny synthetic capture with a ground-truth `objects` group: threads, Dask, CLI."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from pickscan_tasks.config import IngestParams, ReconstructionParams
from pickscan_tasks.gt_objects import fill_objects_from_ground_truth
from pickscan_tasks.ingest import ingest_capture
from pickscan_tasks.metrics import mesh_accuracy
from pickscan_tasks.object_exports import read_poses_txt
from storage.geometry import invert_rigid
from storage.ground_truth import GroundTruth
from storage.mesh_io import load_mesh
from storage.store import ScanStore
from tests.flows.test_cli import run_cli


@pytest.fixture(scope="module")
def tiny_run(tiny_scan, tmp_path_factory):
    """A run folder whose store holds the tiny capture, the true camera poses and arm, and a true `objects` group."""
    run = tmp_path_factory.mktemp("reconstruct") / "run"
    run.mkdir()
    ingest_capture(tiny_scan.out / "scan.r3d", run / "scan.zarr", IngestParams(), "tiny-input")
    fill_objects_from_ground_truth(run / "scan.zarr", tiny_scan.out / "gt.zarr", cameras_and_arm=True)
    return run


def test_ground_truth_objects_follow_the_contracts_object_frame(tiny_scan, tiny_run):
    truth = GroundTruth.open(tiny_scan.out / "gt.zarr")
    store = ScanStore.open(tiny_run / "scan.zarr", mode="r")
    (record,) = store.root["objects"].attrs["objects"]
    k, contact, release = truth.interactions[0].tolist()
    assert (record["id"], record["start"], record["end"]) == (k, contact, release)
    poses = np.asarray(store.root["objects"][str(k)]["poses"][...])
    best = record["best_frame"]
    np.testing.assert_allclose(poses[best][:3, :3], np.eye(3), atol=1e-9)  # axes parallel to the world's
    depth = np.asarray(truth.depth[best])
    mask = (np.asarray(truth.instance[best]) == k + 1) & np.isfinite(depth)
    v, u = np.nonzero(mask)
    z = depth[v, u]
    cam = np.stack([(u - truth.K[0, 2]) / truth.K[0, 0] * z, (v - truth.K[1, 2]) / truth.K[1, 1] * z, z], axis=1)
    centroid = (cam @ truth.camera_poses[best][:3, :3].T + truth.camera_poses[best][:3, 3]).mean(axis=0)
    np.testing.assert_allclose(poses[best][:3, 3], centroid, atol=1e-6)
    # the object moves with the mesh: the object-to-mesh transform is the same in every frame
    rel = invert_rigid(truth.object_poses[k]) @ poses
    np.testing.assert_allclose(rel, np.broadcast_to(rel[0], rel.shape), atol=1e-6)
    assert np.array_equal(np.asarray(store.root["objects"][str(k)]["mask"][best]), np.asarray(truth.instance[best]) == k + 1)


def test_threads_reconstruct_and_export_every_object(prefect_server, tiny_scan, tiny_run):
    import open3d as o3d
    import trimesh

    from flows.reconstruct import reconstruct_objects

    truth = GroundTruth.open(tiny_scan.out / "gt.zarr")
    (ref,) = reconstruct_objects(tiny_run / "scan.zarr", tiny_run, None, ReconstructionParams(), "threads")
    k = int(truth.interactions[0, 0])
    assert ref.group == f"reconstruction/objects/{k}"
    store = ScanStore.open(tiny_run / "scan.zarr", mode="r")
    assert store.root["reconstruction"].attrs["complete"] and store.step_is_complete(ref.group, ref.fingerprint)
    refined = np.asarray(store.root[ref.group]["poses"][...])
    out = tiny_run / "objects" / str(k)
    # both mesh files read back, with the same geometry and colours, in trimesh and Open3D
    glb = trimesh.load(out / "mesh.glb", force="mesh")
    ply = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(glb.faces) == len(ply.triangles) > 500 and ply.has_vertex_colors()
    np.testing.assert_allclose(np.asarray(glb.vertices), np.asarray(ply.vertices), atol=1e-6)
    assert load_mesh(out / "mesh.glb").vertex_colors is not None
    # poses.txt: ob_in_cam per frame = T_wc^-1 @ T_wo; frames without a pose marked
    ob_in_cam = read_poses_txt(out / "poses.txt")
    T_wc = np.asarray(store.root["poses"]["refined"][...])
    known = np.isfinite(refined).all(axis=(1, 2))
    assert len(ob_in_cam) == store.num_frames and known.any()
    np.testing.assert_allclose(ob_in_cam[known], invert_rigid(T_wc[known]) @ refined[known], atol=1e-6)
    assert np.isnan(ob_in_cam[~known]).all()
    assert (out / "poses.txt").read_text().count("no pose") == int((~known).sum())
    # bundlesdf/: uint16 millimetre depth, masks, intrinsics, one file per frame of the span
    import cv2

    record = store.root["objects"].attrs["objects"][0]
    names = sorted(p.name for p in (out / "bundlesdf" / "depth").iterdir())
    assert names[0] == f"{record['start']:06d}.png" and len(names) == record["end"] - record["start"] + 1
    depth = cv2.imread(str(out / "bundlesdf" / "depth" / names[0]), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16
    stored = np.asarray(store.input["depth"][record["start"]])
    np.testing.assert_allclose(depth[np.isfinite(stored)], np.round(stored[np.isfinite(stored)] * 1000), atol=1)
    np.testing.assert_allclose(np.loadtxt(out / "bundlesdf" / "cam_K.txt"), store.K)
    assert set(np.unique(cv2.imread(str(out / "bundlesdf" / "masks" / names[0]), cv2.IMREAD_UNCHANGED))) <= {0, 255}
    # the mesh is near the object (a 5x7.5x5 cm foam brick): chamfer after aligning with the estimated pose
    true_mesh = load_mesh(truth.mesh_path(k))
    best = record["best_frame"]
    init = invert_rigid(truth.object_poses[k, best]) @ refined[best]
    accuracy = mesh_accuracy(np.asarray(ply.vertices), np.asarray(ply.triangles), true_mesh.vertices, true_mesh.faces, init)
    assert accuracy["chamfer_m"] < 0.02  # measured 1.3 cm: 96x128 depth, 40-250 px masks, two sides seen


def test_a_lost_bundlesdf_folder_is_exported_again_without_reconstructing(prefect_server, tiny_run):
    from flows.reconstruct import reconstruct_objects

    reconstruct_objects(tiny_run / "scan.zarr", tiny_run, None, ReconstructionParams(), "threads")  # the test above's run
    store = ScanStore.open(tiny_run / "scan.zarr", mode="r")
    assert store.root["reconstruction"].attrs["recomputed"] == [] and store.root["reconstruction"].attrs["exported"] == []
    (record,) = store.root["objects"].attrs["objects"]
    folder = tiny_run / "objects" / str(record["id"]) / "bundlesdf"
    (folder / "cam_K.txt").unlink()
    (folder / "rgb" / "999999.png").write_bytes(b"left by another export")
    reconstruct_objects(tiny_run / "scan.zarr", tiny_run, None, ReconstructionParams(), "threads")
    store = ScanStore.open(tiny_run / "scan.zarr", mode="r")
    assert store.root["reconstruction"].attrs["recomputed"] == [] and store.root["reconstruction"].attrs["exported"] == [str(record["id"])]
    frames = record["end"] - record["start"] + 1
    assert store.root[f"reconstruction/bundlesdf/{record['id']}"].attrs["frames"] == frames
    assert sorted(p.name for p in (folder / "rgb").iterdir()) == [f"{i:06d}.png" for i in range(record["start"], record["end"] + 1)]
    assert (folder / "cam_K.txt").is_file()


def test_dask_runs_the_objects_on_a_two_worker_local_cluster(prefect_server, tiny_run, tmp_path):
    from flows.reconstruct import reconstruct_objects

    run = tmp_path / "run"
    shutil.copytree(tiny_run / "scan.zarr", run / "scan.zarr")
    params = ReconstructionParams(interaction_stride=4, max_rest_frames=0)  # short: the point is the fan-out
    (ref,) = reconstruct_objects(run / "scan.zarr", run, None, params, "dask")
    store = ScanStore.open(run / "scan.zarr", mode="r")
    assert store.step_is_complete(ref.group, ref.fingerprint)
    assert store.root["reconstruction"].attrs["runner"] == "dask"
    assert (run / "objects" / ref.group.rsplit("/", 1)[1] / "mesh.ply").is_file()


def _worker_settings() -> tuple:
    import os

    import dask

    return os.environ.get("MALLOC_TRIM_THRESHOLD_"), dask.config.get("distributed.worker.profile.enabled"), dask.config.get("distributed.admin.tick.interval")


def test_the_local_clusters_workers_keep_glibcs_allocator_and_run_no_profiler(prefect_server):
    import dask
    from distributed import Client

    from flows.reconstruct import local_cluster_kwargs, start_local_cluster

    with start_local_cluster(**local_cluster_kwargs(1)) as cluster, Client(cluster) as client:
        (settings,) = client.run(_worker_settings).values()
    assert settings == (None, False, "1s")
    # Dask's own default, which the nanny would otherwise set before spawning the worker, is untouched here
    assert dask.config.get("distributed.nanny.pre-spawn-environ")["MALLOC_TRIM_THRESHOLD_"] == 65536


def test_run_rejects_bad_runner_options(tiny_run):
    from flows.reconstruct import check_runner_options
    from storage.errors import ScanInputError

    done = run_cli("run", tiny_run / "scan.zarr", "--out", tiny_run.parent / "other", "--runner", "spark")
    assert done.returncode == 2 and "--runner" in done.stderr and "spark" in done.stderr
    with pytest.raises(ScanInputError, match="needs --runner dask"):
        check_runner_options("threads", "tcp://localhost:1")
    check_runner_options("dask", "tcp://localhost:1")


def test_expected_work_is_span_frames_times_best_frame_pixels():
    from types import SimpleNamespace

    from flows.reconstruct import expected_work

    mask = np.zeros((5, 4, 6), bool)
    mask[3, 1:3, 2:5] = True  # 2 x 3 pixels in the best frame, 3
    mask[0] = True  # other frames do not count
    store = SimpleNamespace(root={"objects": {"7": {"mask": mask}}})
    assert expected_work(store, {"id": 7, "start": 10, "end": 19, "best_frame": 3}) == 10 * 6
