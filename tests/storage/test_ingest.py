"""Streaming a capture into a store: values, attributes, atomicity, and a killed ingest."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from storage.errors import ScanInputError
from storage.ingest import ingest_to_store
from storage.readers import open_capture
from storage.store import ScanStore
from tests.captures import capture_poses, rewrite_r3d, write_test_r3d


def test_ingest_writes_every_frame_and_the_metadata(tmp_path):
    path = write_test_r3d(tmp_path / "a.r3d", num_frames=9)
    with open_capture(path) as cap:
        info = cap.info
        seen = []
        store = ingest_to_store(cap, tmp_path / "s.zarr", chunk_frames=4, input_fingerprint="fp", params={"chunk_frames": 4}, progress=seen.append)
    assert seen == [4, 4, 1]
    with open_capture(path) as cap:
        chunks = list(cap.iter_chunks(9))
    g = store.input
    np.testing.assert_array_equal(g["rgb"][...], chunks[0].rgb)
    np.testing.assert_array_equal(np.isnan(g["depth"][...]), np.isnan(chunks[0].depth))
    np.testing.assert_array_equal(np.nan_to_num(g["depth"][...]), np.nan_to_num(chunks[0].depth))
    np.testing.assert_array_equal(g["confidence"][...], chunks[0].confidence)
    np.testing.assert_allclose(store.poses, capture_poses(9), atol=1e-6)
    np.testing.assert_allclose(store.K, info.K)
    assert g["rgb"].chunks[0] == 4 and store.fps == 30.0
    summary = store.summary()
    valid = np.isfinite(chunks[0].depth).mean()
    assert summary["depth_valid_fraction"] == pytest.approx(valid, abs=1e-6)
    steps = np.linalg.norm(np.diff(capture_poses(9)[:, :3, 3], axis=0), axis=1).sum()
    assert summary["trajectory_length_m"] == pytest.approx(steps, abs=1e-5)
    assert summary["duration_s"] == pytest.approx(9 / 30.0, abs=1e-4)
    assert summary["steps"] == {"input": True}


def test_bad_frame_midway_leaves_nothing_behind(tmp_path):
    good = write_test_r3d(tmp_path / "a.r3d", num_frames=12)
    bad = rewrite_r3d(good, tmp_path / "b.r3d", replace={"rgbd/9.jpg": b"not a jpeg"})
    out = tmp_path / "out" / "s.zarr"
    with open_capture(bad) as cap, pytest.raises(ScanInputError, match="frame 9: unreadable JPEG"):
        ingest_to_store(cap, out, chunk_frames=4, input_fingerprint="fp", params={})
    assert list(out.parent.iterdir()) == []  # neither the store nor its partial folder


def test_replacing_a_store_keeps_the_old_one_until_the_new_one_is_complete(tmp_path):
    out = tmp_path / "s.zarr"
    first = write_test_r3d(tmp_path / "a.r3d", num_frames=3)
    with open_capture(first) as cap:
        ingest_to_store(cap, out, chunk_frames=2, input_fingerprint="one", params={})
    bad = rewrite_r3d(write_test_r3d(tmp_path / "b.r3d", num_frames=5), tmp_path / "c.r3d", replace={"rgbd/4.jpg": b"x"})
    with open_capture(bad) as cap, pytest.raises(ScanInputError):
        ingest_to_store(cap, out, chunk_frames=2, input_fingerprint="two", params={})
    assert ScanStore.open(out).step_is_complete("input", "one")
    second = write_test_r3d(tmp_path / "d.r3d", num_frames=5)
    with open_capture(second) as cap:
        ingest_to_store(cap, out, chunk_frames=2, input_fingerprint="two", params={})
    assert ScanStore.open(out).num_frames == 5 and sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


KILL_SCRIPT = """
import sys
from storage.ingest import ingest_to_store
from storage.readers import open_capture
with open_capture(sys.argv[1]) as cap:
    ingest_to_store(cap, sys.argv[2], chunk_frames=8, input_fingerprint="fp", params={})
"""


def test_killed_ingest_never_leaves_a_complete_store(tmp_path):
    path = write_test_r3d(tmp_path / "big.r3d", num_frames=400)
    out = tmp_path / "out" / "s.zarr"
    out.parent.mkdir()
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(path), str(out)], cwd=os.getcwd())
    deadline = time.time() + 60
    partial = []
    while time.time() < deadline and not partial:  # wait until the ingest has started writing frames
        partial = [p for p in out.parent.glob(".s.zarr.partial-*") if (p / "input" / "rgb" / "c").exists()]
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert partial, "the ingest never started writing"
    assert not out.exists()
    with pytest.raises(ScanInputError, match="incomplete"):
        ScanStore.open(partial[0])
