"""The per-object export writers (pickscan_tasks/object_exports.py) on hand-made cases."""

from __future__ import annotations

import errno
import shutil
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from pickscan_tasks import object_exports
from pickscan_tasks.object_exports import write_png
from storage.errors import disk_full


def test_a_png_is_written_and_reads_back(tmp_path):
    depth = np.array([[0, 1], [65535, 1234]], np.uint16)
    write_png(tmp_path / "d.png", depth)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED), depth)


def test_a_png_that_cannot_be_written_raises_and_a_full_disk_is_recognised(tmp_path, monkeypatch):
    monkeypatch.setattr(object_exports.cv2, "imwrite", lambda path, image: False)  # what OpenCV does on a full disk
    monkeypatch.setattr(shutil, "disk_usage", lambda path: SimpleNamespace(total=10**9, used=10**9 - 10**6, free=10**6))
    with pytest.raises(OSError) as full:
        write_png(tmp_path / "a.png", np.zeros((2, 2), np.uint8))
    assert full.value.errno == errno.ENOSPC and disk_full(full.value) is full.value and str(tmp_path / "a.png") in str(full.value)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: SimpleNamespace(total=10**9, used=0, free=10**9))
    with pytest.raises(OSError) as other:
        write_png(tmp_path / "b.png", np.zeros((2, 2), np.uint8))
    assert other.value.errno == errno.EIO and disk_full(other.value) is None
