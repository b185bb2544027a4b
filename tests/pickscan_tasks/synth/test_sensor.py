"""pickscan_tasks.synth.sensor: the noise model, on synthetic inputs and on the tiny capture."""

from __future__ import annotations

import numpy as np

from pickscan_tasks.synth import sensor
from storage.ground_truth import GroundTruth
from storage.record3d import Record3DCapture


def _plane(z=1.0, shape=(128, 96)):
    h, w = shape
    return np.full(shape, z, np.float32), np.full(shape, 0.4, np.float32), np.ones(shape, np.float32), np.zeros(shape, bool)


def test_flat_plane_noise_has_the_model_sigma_and_correlation():
    rng = np.random.default_rng(0)
    for z in (0.5, 2.0):
        res = []
        for _ in range(20):
            d, c = sensor.lidar_depth(*_plane(z), rng, 1.0)
            assert (c == 2).all() and np.isfinite(d).all()
            res.append((d - z) / sensor.depth_sigma(z, 1.0))
        r = np.stack(res)
        assert abs(r.std() - 1.0) < 0.03 and abs(r.mean()) < 0.02
        lag1 = (r[:, :, 1:] * r[:, :, :-1]).mean() / r.var()
        assert abs(lag1 - sensor.noise_lag1_correlation()) < 0.03
    assert abs(sensor.depth_sigma(1.0, 1.0) - 0.007) < 1e-12  # 2 mm + 0.5 % of 1 m (5 mm)
    d, _ = sensor.lidar_depth(*_plane(1.0), rng, 0.0)
    assert (d == 1.0).all()


def test_edges_fly_dark_and_grazing_surfaces_drop():
    rng = np.random.default_rng(1)
    z, lum, cos, shiny = _plane(1.0)
    z[:, 48:] = 1.5
    d, c = sensor.lidar_depth(z, lum, cos, shiny, rng, 1.0)
    between = (d > 1.05) & (d < 1.45)
    assert between[:, 46:50].mean() > 0.2 and not between[:, :45].any() and not between[:, 51:].any()
    assert (c[between] == 0).all() and (c[:, 46:50] < 2).all()
    z, lum, cos, shiny = _plane(1.0)
    lum[:64] = 0.003  # black
    cos[64:, :48] = 0.05  # grazing
    d, c = sensor.lidar_depth(z, lum, cos, shiny, rng, 1.0)
    assert np.isnan(d[:64]).mean() > 0.3 and np.isnan(d[64:, :48]).mean() > 0.9 and np.isnan(d[64:, 50:]).mean() == 0
    assert (np.isnan(d) == (c == 0)).all()


def test_noise_statistics_of_the_tiny_capture_match_the_model(tiny_scan):
    gt = GroundTruth.open(tiny_scan.out / "gt.zarr")
    with Record3DCapture(tiny_scan.out / "scan.r3d") as cap:
        chunk = next(cap.iter_chunks(32))
    true = gt.depth[:32]
    good = chunk.confidence == 2
    r = np.where(good, (chunk.depth - true) / sensor.depth_sigma(true, 1.0), np.nan)
    vals = r[good]
    assert vals.size > 100000
    assert abs(np.std(vals) - 1.0) < 0.05 and abs(np.mean(vals)) < 0.03
    pair = good[:, :, 1:] & good[:, :, :-1]
    lag1 = np.mean((r[:, :, 1:] * r[:, :, :-1])[pair]) / np.var(vals)
    assert abs(lag1 - sensor.noise_lag1_correlation()) < 0.05


def test_vio_drift_is_of_the_order_of_a_centimetre_per_minute():
    T, fps = 1800, 30.0
    poses = np.tile(np.eye(4), (T, 1, 1))
    finals, angles = [], []
    for seed in range(40):
        out = sensor.vio_poses(poses, fps, np.random.default_rng(seed), 1.0)
        finals.append(np.linalg.norm(out[-1, :3, 3]))
        angles.append(np.degrees(np.arccos(np.clip((np.trace(out[-1, :3, :3]) - 1) / 2, -1, 1))))
    assert 0.005 < np.sqrt(np.mean(np.square(finals))) < 0.02
    assert 0.1 < np.sqrt(np.mean(np.square(angles))) < 1.0
    out = sensor.vio_poses(poses, fps, np.random.default_rng(0), 0.0)
    assert (out == poses).all()
