"""Frames encoded elsewhere (a worker process) and appended with add_encoded_frame write the same archive as add_frame."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from storage.record3d import Record3DWriter, encode_frame


def test_encoded_frames_write_the_same_archive_as_add_frame(tmp_path):
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 180], [0, 500.0, 240], [0, 0, 1]])
    frames = []
    for i in range(3):
        rgb = rng.integers(0, 256, (48, 36, 3), dtype=np.uint8)
        depth = rng.uniform(0.3, 2.0, (16, 12)).astype(np.float32)
        depth[0, 0] = np.nan
        conf = rng.integers(0, 3, (16, 12), dtype=np.uint8)
        pose = np.eye(4)
        pose[:3, 3] = [0.1 * i, 0.0, -0.2]
        frames.append((rgb, depth, conf, pose, i / 30))
    with Record3DWriter(tmp_path / "a.r3d", K, (36, 48), (12, 16), 30.0, jpeg_quality=85) as w:
        for rgb, depth, conf, pose, t in frames:
            w.add_frame(rgb, depth, pose, t, conf)
    with Record3DWriter(tmp_path / "b.r3d", K, (36, 48), (12, 16), 30.0, jpeg_quality=85) as w:
        for rgb, depth, conf, pose, t in frames:
            w.add_encoded_frame(encode_frame(rgb, depth, conf, 85), pose, t)
        with pytest.raises(ValueError, match="do not match"):
            w.add_encoded_frame(encode_frame(frames[0][0][:40], frames[0][1], None, 85), frames[0][3], 1.0)
    assert (tmp_path / "a.r3d").read_bytes() == (tmp_path / "b.r3d").read_bytes()
    with zipfile.ZipFile(tmp_path / "b.r3d") as z:
        assert {"rgbd/2.jpg", "rgbd/2.depth", "rgbd/2.conf", "metadata"} <= set(z.namelist())
