"""Record3D reader and writer: round trip, conventions, streaming, and every kind of bad archive."""

from __future__ import annotations

import liblzfse
import numpy as np
import pytest

from storage.errors import ScanInputError
from storage.geometry import invert_rigid, project_points
from storage.record3d import Record3DCapture, Record3DWriter
from tests.captures import BAD_KINDS, DEPTH_SIZE, K_RGB, RGB_SIZE, capture_frames, capture_poses, make_bad_r3d, rewrite_r3d, write_test_r3d


def read_all(path, chunk=4):
    with Record3DCapture(path) as cap:
        chunks = list(cap.iter_chunks(chunk))
        return cap.info, chunks


def test_round_trip_reproduces_depth_exactly_and_poses(tmp_path):
    path = write_test_r3d(tmp_path / "a.r3d", num_frames=7)
    info, chunks = read_all(path, chunk=3)
    assert [c.start for c in chunks] == [0, 3, 6] and [len(c) for c in chunks] == [3, 3, 1]
    depth = np.concatenate([c.depth for c in chunks])
    conf = np.concatenate([c.confidence for c in chunks])
    frames = list(capture_frames(7))
    for i, (rgb, d, c) in enumerate(frames):
        np.testing.assert_array_equal(np.isnan(depth[i]), np.isnan(d))
        np.testing.assert_array_equal(depth[i][~np.isnan(d)], d[~np.isnan(d)])  # bit-exact
        np.testing.assert_array_equal(conf[i], c)
    assert np.abs(info.poses - capture_poses(7)).max() < 1e-6
    np.testing.assert_allclose(info.timestamps, 100.0 + np.arange(7) / 30.0)
    assert (info.width, info.height) == DEPTH_SIZE and info.source_resolution == RGB_SIZE
    assert info.fps == 30.0 and info.has_confidence and info.layout == "record3d"


def test_rgb_is_resized_to_depth_resolution(tmp_path):
    path = write_test_r3d(tmp_path / "a.r3d", num_frames=2)
    _, chunks = read_all(path)
    rgb = chunks[0].rgb
    assert rgb.shape == (2, DEPTH_SIZE[1], DEPTH_SIZE[0], 3) and rgb.dtype == np.uint8
    # The source red channel is (2*x + 5*i) % 256 on a 96-wide image: at 1/4 scale, column c averages
    # source columns 4c..4c+3, i.e. red = 8c + 3 (+5i), blue is the constant 40 + i (JPEG-lossy: +-4).
    expected_red = 8 * np.arange(DEPTH_SIZE[0]) + 3
    assert np.abs(rgb[0, 10, :, 0].astype(int) - expected_red).max() <= 4
    assert np.abs(rgb[1, :, :, 2].astype(int) - 41).max() <= 4


def test_intrinsics_scaled_by_real_size_ratio(tmp_path):
    path = write_test_r3d(tmp_path / "a.r3d", num_frames=1)
    info, _ = read_all(path)
    s = DEPTH_SIZE[0] / RGB_SIZE[0]  # 24/96 = 0.25 both ways
    assert info.K[0, 0] == pytest.approx(110.0 * s)
    assert info.K[1, 1] == pytest.approx(112.0 * s)  # fy kept
    assert info.K[0, 2] == pytest.approx((47.5 + 0.5) * s - 0.5)  # 11.5: centre of a 24-wide image
    assert info.K[1, 2] == pytest.approx((63.5 + 0.5) * s - 0.5)  # 15.5


def test_k_is_column_major_and_ratios_are_separate(tmp_path):
    # A 1920x1440 landscape RGB with 256x192 depth would be the same ratio; use unequal ratios on purpose.
    src = write_test_r3d(tmp_path / "a.r3d", num_frames=1)
    meta_k = [600.0, 0, 0, 0, 620.0, 0, 100.0, 150.0, 1]  # column-major: fx, fy at 0 and 4; cx, cy at 6 and 7
    dst = rewrite_r3d(src, tmp_path / "b.r3d", metadata={"K": meta_k, "w": 96, "h": 128})
    info, _ = read_all(dst)
    assert info.K[0, 0] == pytest.approx(600 * 24 / 96) and info.K[1, 1] == pytest.approx(620 * 32 / 128)
    assert info.K[0, 2] == pytest.approx(100.5 * 0.25 - 0.5) and info.K[1, 2] == pytest.approx(150.5 * 0.25 - 0.5)


def test_arkit_pose_maps_known_point_to_known_pixel(tmp_path):
    # ARKit camera at (1,2,3), rotated +90 deg about world y: it looks along world -x, with y up.
    src = write_test_r3d(tmp_path / "a.r3d", num_frames=1)
    q = [0.0, np.sqrt(0.5), 0.0, np.sqrt(0.5)]
    dst = rewrite_r3d(src, tmp_path / "b.r3d", metadata={"poses": [[*q, 1.0, 2.0, 3.0]]})
    info, _ = read_all(dst)
    K = info.K
    # 2 m ahead (world -x) and 0.4 m above: pixel column cx, row cy - fy * 0.4 / 2.
    uv = project_points(K, invert_rigid(info.poses[0]), np.array([[-1.0, 2.4, 3.0]]))
    np.testing.assert_allclose(uv, [[K[0, 2], K[1, 2] - K[1, 1] * 0.2]], atol=1e-9)
    # and 0.5 m to the camera's right (world -z when looking along -x): column cx + fx * 0.5 / 2.
    uv = project_points(K, invert_rigid(info.poses[0]), np.array([[-1.0, 2.0, 2.5]]))
    np.testing.assert_allclose(uv, [[K[0, 2] + K[0, 0] * 0.25, K[1, 2]]], atol=1e-9)


def test_missing_depth_values_become_nan(tmp_path):
    src = write_test_r3d(tmp_path / "a.r3d", num_frames=1)
    d = np.full((DEPTH_SIZE[1], DEPTH_SIZE[0]), 1.5, "<f4")
    d[0, 0], d[0, 1], d[0, 2], d[0, 3] = 0.0, -1.0, np.inf, np.nan
    dst = rewrite_r3d(src, tmp_path / "b.r3d", replace={"rgbd/0.depth": liblzfse.compress(d.tobytes())})
    _, chunks = read_all(dst)
    assert np.isnan(chunks[0].depth[0, 0, :4]).all() and (chunks[0].depth[0, 0, 4:] == 1.5).all()


def test_capture_without_confidence(tmp_path):
    path = write_test_r3d(tmp_path / "a.r3d", num_frames=2, confidence=False)
    info, chunks = read_all(path)
    assert not info.has_confidence and chunks[0].confidence is None


def test_imu_sidecar_is_found_beside_the_capture(tmp_path):
    from storage.imu import write_imu_csv

    path = write_test_r3d(tmp_path / "a.r3d", num_frames=2)
    samples = np.column_stack([np.arange(5) / 100.0, np.tile([0.0, 9.81, 0.0, 0.1, 0.2, 0.3], (5, 1))])
    write_imu_csv(tmp_path / "imu.csv", samples)
    info, _ = read_all(path)
    np.testing.assert_allclose(info.imu, samples)


def test_writer_rejects_frames_of_the_wrong_size(tmp_path):
    with Record3DWriter(tmp_path / "a.r3d", K_RGB, RGB_SIZE, DEPTH_SIZE, fps=30) as w:
        with pytest.raises(ValueError, match="frame 0"):
            w.add_frame(np.zeros((10, 10, 3), np.uint8), np.zeros((32, 24), np.float32), np.eye(4), 0.0)


# ----------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kind", BAD_KINDS)
def test_bad_archive_raises_one_precise_error(tmp_path, kind):
    path, frame, phrase = make_bad_r3d(tmp_path, kind)
    with pytest.raises(ScanInputError) as err:
        with Record3DCapture(path) as cap:
            for _ in cap.iter_chunks(2):
                pass
    message = str(err.value)
    assert phrase in message and "\n" not in message
    assert str(path) in message
    assert err.value.frame == frame
    if frame is not None:
        assert f"frame {frame}" in message
