"""`pickscan run --until tracking` end to end on a tiny synthetic capture, against its ground truth."""

from __future__ import annotations

import json

import numpy as np
import yaml

from pickscan_tasks.masks import masks_iou
from pickscan_tasks.metrics import temporal_iou
from storage.ground_truth import GroundTruth
from storage.store import ScanStore
from tests.flows.test_cli import run_cli


def test_run_discovers_and_tracks_the_handled_object_and_caches_every_step(prefect_server, tiny_scan, tmp_path):
    tiny_capture = tiny_scan.out
    gt = GroundTruth.open(tiny_capture / "gt.zarr")
    out = tmp_path / "run"
    done = run_cli("run", tiny_capture / "scan.r3d", "--out", out, "--until", "tracking")
    assert done.returncode == 0, done.stderr
    discovery = json.loads((out / "discovery.json").read_text())
    assert set(discovery) == {"fps", "static_end_frame", "interactions"} and discovery["fps"] == gt.fps
    assert abs(discovery["static_end_frame"] - gt.static_end_frame) <= 3
    (k, contact, release), = gt.interactions.tolist()  # tiny: one object handled once
    found = discovery["interactions"]
    assert len(found) == 1
    assert temporal_iou((found[0]["start"], found[0]["end"]), (contact, release)) >= 0.5  # measured 0.74 (frames 59-116 of 48-125)
    assert found[0]["start"] <= found[0]["best_frame"] <= found[0]["end"]
    store = ScanStore.open(out / "scan.zarr", mode="r")
    for group, name, dtype in [("arm", "mask", "bool"), ("candidates", "mask", "bool"), ("moving", "distance", "float16")]:
        arr = store.root[group][name]
        assert arr.shape == (gt.num_frames, *store.frame_size) and str(arr.dtype) == dtype
    assert store.root["poses"]["refined"].shape == (gt.num_frames, 4, 4)
    assert yaml.safe_load((out / "params.yaml").read_text())["best_frame"]["iou_threshold"] == 0.75
    # tracking: one object, its masks and poses in the store, the object frame of the contract
    (record,) = json.loads((out / "objects.json").read_text())["objects"]
    assert record == {"id": 0, "interaction_ids": [0], "start": found[0]["start"], "end": found[0]["end"], "best_frame": found[0]["best_frame"], "suppressed": False, "suppressed_by": None}
    assert store.root["objects"].attrs["objects"] == [record] and store.step_is_complete("objects")
    masks, poses = np.asarray(store.root["objects"]["0"]["mask"][...]), np.asarray(store.root["objects"]["0"]["poses"][...])
    assert masks.shape == (gt.num_frames, *store.frame_size) and poses.shape == (gt.num_frames, 4, 4)
    best = record["best_frame"]
    assert np.allclose(poses[best][:3, :3], np.eye(3)) and np.isfinite(poses[best]).all()  # translation(centroid)
    truth = gt.object_mask(k)
    visible = truth.reshape(len(truth), -1).sum(axis=1) >= 20
    iou = np.nan_to_num(masks_iou(masks, truth))
    assert iou[visible].mean() >= 0.1  # measured 0.12: the 96x128 depth gives the brick a model of ~40 voxels (README)
    first = json.loads((out / "timings.json").read_text())
    assert not any(t.get("cached") for t in first.values())

    again = run_cli("run", tiny_capture / "scan.r3d", "--out", out, "--until", "tracking")
    assert again.returncode == 0, again.stderr
    second = json.loads((out / "timings.json").read_text())
    steps = [k for k in second if k not in ("ingest", "total")]
    assert all(second[k]["cached"] for k in steps) and len(steps) == 10  # camera, the eight discovery steps, objects

    # odometry's parameters do not concern a capture with poses: changing them reruns nothing
    late = run_cli("run", tiny_capture / "scan.r3d", "--out", out, "--until", "tracking", "--set", "best_frame.iou_threshold=0.6", "--set", "odometry.rate_hz=10")
    assert late.returncode == 0, late.stderr
    third = json.loads((out / "timings.json").read_text())
    assert [k for k in steps if not third[k]["cached"]] == ["best_frames", "objects"]  # only the steps after the change


def test_unknown_stage_is_a_one_line_error(tmp_path, small_r3d):
    done = run_cli("run", small_r3d, "--out", tmp_path / "run", "--until", "meshing")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "not available" in done.stderr


def _write_bundlesdf(store: ScanStore, root):
    """The store's frames as a BundleSDF folder: RGB PNGs, uint16 millimetre depth PNGs, cam_K.txt; no poses."""
    import cv2
    import numpy as np

    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    np.savetxt(root / "cam_K.txt", store.K)
    for i in range(store.num_frames):
        depth = np.nan_to_num(store.input["depth"][i] * 1000.0, nan=0.0)
        assert cv2.imwrite(str(root / "rgb" / f"{i:05d}.png"), store.input["rgb"][i][..., ::-1])
        assert cv2.imwrite(str(root / "depth" / f"{i:05d}.png"), np.clip(np.rint(depth), 0, 65535).astype(np.uint16))


def test_run_on_a_pose_less_bundlesdf_folder_estimates_the_poses(prefect_server, tiny_scan, tmp_path):
    from storage.ingest import ingest_to_store
    from storage.readers import open_capture

    source = ingest_to_store(open_capture(tiny_scan.out / "scan.r3d"), tmp_path / "source.zarr", chunk_frames=16, input_fingerprint="t", params={})
    folder = tmp_path / "bundlesdf"
    _write_bundlesdf(source, folder)
    out = tmp_path / "run"
    done = run_cli("run", folder, "--out", out, "--until", "discovery", "--set", f"ingest.fps={source.fps}")
    assert done.returncode == 0, done.stderr
    store = ScanStore.open(out / "scan.zarr", mode="r")
    assert not store.input.attrs["has_poses"]
    camera = store.root["camera"]
    assert camera.attrs["source"] == "rgbd-odometry" and camera.attrs["world"] == "first-camera"  # no IMU in BundleSDF
    assert store.root["poses"]["refined"].shape == (source.num_frames, 4, 4)
    discovery = json.loads((out / "discovery.json").read_text())
    assert discovery["fps"] == source.fps
