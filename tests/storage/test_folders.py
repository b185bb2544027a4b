"""Folder readers: the real kinect5 frames (posed folder) and BundleSDF-style folders."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from storage.errors import ScanInputError
from storage.folders import open_bundlesdf_folder, open_posed_folder
from storage.geometry import backproject_depth, invert_rigid, project_points, transform_points
from storage.readers import detect_layout, open_capture
from tests.conftest import KINECT5, KINECT5_INTRINSICS


def _kinect5():
    cap = open_posed_folder(KINECT5, intrinsics=KINECT5_INTRINSICS)
    return cap.info, next(cap.iter_chunks(16))


def test_kinect5_reads_with_its_poses_and_intrinsics():
    info, chunk = _kinect5()
    assert info.num_frames == 5 and (info.width, info.height) == (640, 480)
    np.testing.assert_allclose(info.K, [[518.0, 0, 325.5], [0, 519.0, 253.5], [0, 0, 1]])
    # pose.txt line 1: tx ty tz = -0.228993 0.00645704 0.0287837
    np.testing.assert_allclose(info.poses[0, :3, 3], [-0.228993, 0.00645704, 0.0287837])
    assert chunk.depth.dtype == np.float32 and chunk.rgb.shape == (5, 480, 640, 3)
    # depth 0 in the PGM is missing depth; the rest is millimetres
    raw = cv2.imread(str(KINECT5 / "depth" / "1.pgm"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(np.isnan(chunk.depth[0]), raw == 0)
    np.testing.assert_allclose(chunk.depth[0][raw > 0], raw[raw > 0] / 1000.0, rtol=1e-6)


def _pair_disagreement(depth, K, poses, gate=0.10):
    """Median |z_projected - z_observed| over points of frame i seen in frame j (within ``gate``), all pairs."""
    residuals, shared = [], []
    h, w = depth.shape[1:]
    for i in range(len(depth)):
        pts = backproject_depth(depth[i], K).reshape(-1, 3)
        world = transform_points(poses[i], pts[np.isfinite(pts[:, 2])])
        for j in range(len(depth)):
            if i == j:
                continue
            to_j = invert_rigid(poses[j])
            z = transform_points(to_j, world)[:, 2]
            u, v = np.round(project_points(K, to_j, world)).T
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            r = z[inside] - depth[j][v[inside].astype(int), u[inside].astype(int)]
            r = np.abs(r[np.isfinite(r)])
            residuals.append(r[r < gate])
            shared.append((r < gate).mean())
    return float(np.median(np.concatenate(residuals))), float(np.mean(shared))


def test_kinect5_frames_agree_on_shared_surfaces():
    info, chunk = _kinect5()
    median, shared = _pair_disagreement(chunk.depth, info.K, info.poses)
    print(f"kinect5 back-projection: median disagreement {100 * median:.2f} cm, {100 * shared:.1f} % of overlapping points within 10 cm")
    # Measured: 2.95 cm and 55 %, the scale of Kinect v1 noise at the 2.9 m median depth of these frames.
    assert median < 0.04 and shared > 0.45
    # The same frames with the poses read as world-to-camera disagree: this pins camera-to-world.
    _, shared_wrong = _pair_disagreement(chunk.depth, info.K, invert_rigid(info.poses))
    assert shared_wrong < 0.1


def test_posed_folder_intrinsics_from_yaml_and_missing_poses_flagged(tmp_path):
    root = tmp_path / "cap"
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(3):
        cv2.imwrite(str(root / "color" / f"{i}.png"), np.full((4, 6, 3), 10 * i, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{i}.png"), np.full((4, 6), 1500, np.uint16))
    (root / "intrinsics.yaml").write_text("fx: 5\nfy: 6\ncx: 2.5\ncy: 1.5\ndepth_scale: 5000\nfps: 15\n")
    cap = open_capture(root)
    assert cap.info.poses is None and cap.info.fps == 15.0
    np.testing.assert_allclose(cap.info.K, [[5, 0, 2.5], [0, 6, 1.5], [0, 0, 1]])
    chunk = next(cap.iter_chunks(8))
    np.testing.assert_allclose(chunk.depth, 0.3)  # 1500 / 5000


def test_posed_folder_without_intrinsics_is_an_error(tmp_path):
    root = tmp_path / "cap"
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    with pytest.raises(ScanInputError, match="no intrinsics"):
        open_posed_folder(root)


def test_pose_txt_count_and_rigidity_are_checked(tmp_path):
    root = tmp_path / "cap"
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(2):
        cv2.imwrite(str(root / "color" / f"{i}.png"), np.zeros((4, 6, 3), np.uint8))
        cv2.imwrite(str(root / "depth" / f"{i}.png"), np.zeros((4, 6), np.uint16))
    (root / "pose.txt").write_text("0 0 0 0 0 0 1\n")
    with pytest.raises(ScanInputError, match=r"frame 1: frame counts disagree \(2 images, 1 poses\)"):
        open_posed_folder(root, intrinsics=(1, 1, 1, 1))
    (root / "pose.txt").write_text("0 0 0 0 0 0 1\n0 0 0 0 0 0 3\n")
    with pytest.raises(ScanInputError, match="frame 1: pose is not rigid"):
        open_posed_folder(root, intrinsics=(1, 1, 1, 1))


def _bundlesdf(tmp_path, n=4, masks=True):
    root = tmp_path / "bsdf"
    for sub in ("rgb", "depth") + (("masks",) if masks else ()):
        (root / sub).mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(root / "rgb" / f"{i:05d}.png"), np.full((8, 10, 3), (0, 0, 200), np.uint8))  # BGR red
        d = np.full((8, 10), 800 + i, np.uint16)
        d[0, 0] = 0
        cv2.imwrite(str(root / "depth" / f"{i:05d}.png"), d)
        if masks:
            m = np.zeros((8, 10), np.uint8)
            m[2:4, 3:6] = 1  # BundleSDF masks are 0/1
            cv2.imwrite(str(root / "masks" / f"{i:05d}.png"), m)
    np.savetxt(root / "cam_K.txt", [[9.0, 0, 4.5], [0, 9.5, 3.5], [0, 0, 1]], fmt="%.5e")
    return root


def test_bundlesdf_folder_reads_depth_masks_and_has_no_poses(tmp_path):
    root = _bundlesdf(tmp_path)
    assert detect_layout(root) == "bundlesdf"
    cap = open_bundlesdf_folder(root, fps=10)
    assert cap.info.poses is None and cap.info.has_masks and cap.info.fps == 10.0
    np.testing.assert_allclose(cap.info.K, [[9.0, 0, 4.5], [0, 9.5, 3.5], [0, 0, 1]])
    chunk = next(cap.iter_chunks(3))
    assert len(chunk) == 3
    assert np.isnan(chunk.depth[0, 0, 0]) and chunk.depth[2, 1, 1] == pytest.approx(0.802)
    assert (chunk.rgb[0, 0, 0] == [200, 0, 0]).all()  # read as RGB
    assert chunk.masks.sum() == 3 * 6 and chunk.masks[0, 2:4, 3:6].all()


def test_bundlesdf_mismatched_frames_are_an_error(tmp_path):
    root = _bundlesdf(tmp_path)
    (root / "depth" / "00002.png").unlink()
    with pytest.raises(ScanInputError, match=r"frame 2: frame files disagree between rgb/ and depth/ \(4 rgb, 3 depth"):
        open_bundlesdf_folder(root)


def test_eight_bit_depth_is_an_error(tmp_path):
    root = _bundlesdf(tmp_path, n=1, masks=False)
    cv2.imwrite(str(root / "depth" / "00000.png"), np.zeros((8, 10), np.uint8))
    cap = open_bundlesdf_folder(root)
    with pytest.raises(ScanInputError, match="frame 0: depth image is uint8"):
        next(cap.iter_chunks(1))


def test_unknown_folder_is_an_error(tmp_path):
    with pytest.raises(ScanInputError, match="not a capture"):
        detect_layout(tmp_path)
