"""pickscan_tasks.synth.generate on the ``tiny`` preset: the ground truth agrees with itself and the issue."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from pickscan_tasks.synth.scene import footprint, polygon_gap
from storage.geometry import backproject_depth, invert_rigid
from storage.ground_truth import GroundTruth
from storage.imu import read_imu_csv
from storage.mesh_io import load_mesh
from storage.record3d import Record3DCapture


def _angle_deg(Ra, Rb):
    return np.degrees(np.linalg.norm(Rotation.from_matrix(np.einsum("nji,njk->nik", Ra, Rb)).as_rotvec(), axis=1))


def test_depth_of_object_pixels_lies_on_the_mesh(tiny_scan):
    gt = GroundTruth.open(tiny_scan.out / "gt.zarr")
    checked = 0
    for k, name in enumerate(gt.object_names):
        mesh = load_mesh(gt.mesh_path(k))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        for f in range(0, gt.num_frames, 7):
            mask = gt.instance[f] == k + 1
            if mask.sum() < 5:
                continue
            pts = backproject_depth(gt.depth[f], gt.K)[mask].astype(np.float64)
            world = pts @ gt.camera_poses[f, :3, :3].T + gt.camera_poses[f, :3, 3]
            obj = invert_rigid(gt.object_poses[k, f])
            local = world @ obj[:3, :3].T + obj[:3, 3]
            dist = scene.compute_distance(o3d.core.Tensor(local.astype(np.float32))).numpy()
            assert np.isfinite(pts).all()
            assert dist.max() < 0.002, (name, f, float(dist.max()))
            checked += int(mask.sum())
    assert checked > 5000


def test_objects_move_only_while_held_and_as_the_issue_says(tiny_scan, tiny_cfg):
    gt = GroundTruth.open(tiny_scan.out / "gt.zarr")
    assert len(gt.interactions) == len(tiny_cfg.handled)
    fps = gt.fps
    for k in range(len(gt.object_names)):
        P = gt.object_poses[k]
        held = np.zeros(gt.num_frames, bool)
        for kk, c, r in gt.interactions:
            if kk == k:
                held[c : r + 1] = True
        steps = np.abs(np.diff(P, axis=0)).max(axis=(1, 2))
        free_steps = ~(held[:-1] & held[1:])  # a step that touches a frame outside a hold
        free_steps &= ~(held[1:] & ~held[:-1])  # (entering a hold at its contact frame still has the rest pose)
        assert steps[free_steps].max(initial=0) == 0.0
    for k, c, r in gt.interactions:
        P = gt.object_poses[k, c : r + 1]
        lift = P[:, 1, 3].max() - P[0, 1, 3]
        assert lift >= 0.15
        turned = _angle_deg(P[:-1, :3, :3], P[1:, :3, :3])
        assert turned.sum() >= 265  # >= 270 deg of planned turning, sampled at the frame rate
        speed = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) * fps
        assert speed.max() <= 0.4 and turned.max() * fps <= 120
        moved = np.linalg.norm(P[-1, [0, 2], 3] - P[0, [0, 2], 3])
        assert moved >= 0.10  # put down elsewhere
        assert abs(P[-1, 1, 3] - P[0, 1, 3]) < 1e-6  # same resting height: a stable pose, upright again


def test_no_interpenetration_at_rest(tiny_scan):
    gt = GroundTruth.open(tiny_scan.out / "gt.zarr")
    meshes = [load_mesh(gt.mesh_path(k)).vertices for k in range(len(gt.object_names))]
    # in the world frame y is up: compare footprints in (x, z) after moving poses to a y-up room-like frame
    for f in (0, gt.num_frames - 1):
        prints, lowest = [], []
        for k, v in enumerate(meshes):
            pose = gt.object_poses[k, f]
            prints.append(footprint(v, pose))
            lowest.append((v @ pose[:3, :3].T + pose[:3, 3])[:, 1].min())
        assert np.ptp(lowest) < 1e-4  # all rest on one horizontal table plane
        for i in range(len(prints)):
            for j in range(i):
                assert polygon_gap(prints[i], prints[j]) > 0.005


def test_arm_is_absent_in_the_static_phase(tiny_scan, tiny_cfg):
    gt = GroundTruth.open(tiny_scan.out / "gt.zarr")
    s = gt.static_end_frame
    assert s >= int(tiny_cfg.static_s * gt.fps)
    assert not (gt.instance[:s] == 255).any()
    assert (gt.instance[s] == 255).any()
    arm_frames = [(gt.instance[f] == 255).mean() for f in range(s, gt.num_frames)]
    assert max(arm_frames) > 0.05
    # the arm enters from the bottom edge: in its first frames it touches the last image row
    first = gt.instance[s : s + 5] == 255
    assert first[:, -1, :].any()


def test_same_seed_same_bytes(tiny_scan, tiny_scan_again):
    a, b = Path(tiny_scan.out), Path(tiny_scan_again.out)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.suffix != ".r3d")
    assert len(files) > 10
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    with zipfile.ZipFile(a / "scan.r3d") as za, zipfile.ZipFile(b / "scan.r3d") as zb:
        assert za.namelist() == zb.namelist()
        for name in za.namelist():
            assert za.read(name) == zb.read(name), name


def test_r3d_reads_back_through_our_reader(tiny_scan, tiny_cfg):
    gt = GroundTruth.open(tiny_scan.out / "gt.zarr")
    with Record3DCapture(tiny_scan.out / "scan.r3d") as cap:
        info = cap.info
        assert info.num_frames == gt.num_frames and (info.width, info.height) == tiny_cfg.depth_size
        assert info.source_resolution == tiny_cfg.rgb_size
        np.testing.assert_allclose(info.K, gt.K, atol=1e-9)
        assert info.has_confidence and info.imu is not None
        # VIO poses: close to the truth but not equal (drift + jitter)
        err = np.linalg.norm(info.poses[:, :3, 3] - gt.camera_poses[:, :3, 3], axis=1)
        assert 0 < err.max() < 0.02
        assert _angle_deg(info.poses[:, :3, :3], gt.camera_poses[:, :3, :3]).max() < 0.5
        chunk = next(cap.iter_chunks(16))
    depth, conf = chunk.depth, chunk.confidence
    true = gt.depth[:16]
    assert set(np.unique(conf)) <= {0, 1, 2} and (conf == 2).mean() > 0.5
    assert (conf[np.isnan(depth)] == 0).all() and not np.isnan(depth[conf > 0]).any()  # missing => confidence 0
    good = conf == 2
    assert np.nanmedian(np.abs(depth[good] - true[good])) < 0.006
    assert chunk.rgb.shape == (16, info.height, info.width, 3) and chunk.rgb.mean() > 60


def test_imu_agrees_with_the_true_motion(tiny_scan):
    gt = GroundTruth.open(tiny_scan.out / "gt.zarr")
    imu = read_imu_csv(tiny_scan.out / "imu.csv")
    t = imu[:, 0]
    assert abs(np.median(np.diff(t)) - 0.01) < 1e-9 and t[-1] > (gt.num_frames - 2) / gt.fps
    f = np.clip(np.rint(t * gt.fps).astype(int), 0, gt.num_frames - 1)
    R = gt.camera_poses[f, :3, :3]
    acc_world = np.einsum("nij,nj->ni", R, imu[:, 1:4])
    np.testing.assert_allclose(acc_world.mean(axis=0), [0, 9.80665, 0], atol=0.1)
    # integrated gyro over each frame interval = the true relative rotation (body axes)
    errs = []
    for i in range(0, gt.num_frames - 1, 3):
        sel = (t >= i / gt.fps) & (t < (i + 1) / gt.fps)
        gyro_rot = imu[sel, 4:7].sum(axis=0) * 0.01
        true_rot = Rotation.from_matrix(gt.camera_poses[i, :3, :3].T @ gt.camera_poses[i + 1, :3, :3]).as_rotvec()
        errs.append(np.linalg.norm(gyro_rot - true_rot) * gt.fps)
    assert np.median(errs) < 0.05  # rad/s: bias + noise level, far below the motion (~0.5 rad/s)
