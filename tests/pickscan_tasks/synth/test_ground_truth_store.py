"""storage.ground_truth: the gt.zarr writer and reader."""

from __future__ import annotations

import numpy as np
import pytest

from storage.errors import ScanInputError
from storage.ground_truth import GroundTruth, GroundTruthWriter


def _write(path, T=5, chunk=2, finish=True):
    w = GroundTruthWriter(path, num_frames=T, height=4, width=3, object_names=["a", "b"], chunk_frames=chunk, fps=30.0, K=np.diag([100.0, 100.0, 1.0]))
    for s in range(0, T, chunk):
        n = min(chunk, T - s)
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, 0, 3] = np.arange(s, s + n)
        w.write_frames(s, depth=np.full((n, 4, 3), 0.5 + s, np.float32), instance=np.full((n, 4, 3), s, np.uint8), camera_poses=poses, object_poses=np.stack([poses, 2 * poses]))
    if finish:
        w.finish(interactions=[[1, 1, 3]], static_end_frame=2)
    return w


def test_round_trip(tmp_path):
    _write(tmp_path / "gt.zarr")
    gt = GroundTruth.open(tmp_path / "gt.zarr")
    assert gt.num_frames == 5 and gt.fps == 30.0 and gt.static_end_frame == 2
    assert gt.object_names == ["a", "b"]
    np.testing.assert_array_equal(gt.interactions, [[1, 1, 3]])
    np.testing.assert_array_equal(gt.camera_poses[:, 0, 3], [0, 1, 2, 3, 4])
    assert gt.object_poses.shape == (2, 5, 4, 4) and gt.object_poses[1, 3, 0, 3] == 6.0
    assert gt.depth[4, 0, 0] == pytest.approx(4.5)
    assert gt.object_mask(0, 2, 4).sum() == 0 and gt.instance.chunks == (2, 4, 3)
    assert gt.mesh_path(1).name == "b.glb"


def test_unaligned_write_is_refused(tmp_path):
    w = GroundTruthWriter(tmp_path / "gt.zarr", num_frames=5, height=2, width=2, object_names=["a"], chunk_frames=2, fps=10, K=np.eye(3))
    with pytest.raises(ValueError, match="chunk-aligned"):
        w.write_frames(1, depth=np.zeros((2, 2, 2)), instance=np.zeros((2, 2, 2)), camera_poses=np.zeros((2, 4, 4)), object_poses=np.zeros((1, 2, 4, 4)))


def test_incomplete_store_is_refused(tmp_path):
    _write(tmp_path / "gt.zarr", finish=False)
    with pytest.raises(ScanInputError, match="incomplete"):
        GroundTruth.open(tmp_path / "gt.zarr")
    with pytest.raises(ScanInputError, match="no zarr.json"):
        GroundTruth.open(tmp_path / "missing.zarr")
