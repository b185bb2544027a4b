"""The one-line errors of bad input and of a disk too small."""

from __future__ import annotations

import shutil
from types import SimpleNamespace

import pytest

from storage.errors import ScanInputError, require_free_space


def test_require_free_space_names_the_path_and_both_sizes(tmp_path, monkeypatch):
    seen = []

    def usage(path):
        seen.append(path)
        return SimpleNamespace(total=100 * 10**9, used=95 * 10**9, free=5 * 10**9)  # shutil.disk_usage's fields

    monkeypatch.setattr(shutil, "disk_usage", usage)
    target = tmp_path / "not" / "made" / "yet"
    require_free_space(target, 5 * 10**9, "a job")  # exactly what is free: allowed
    with pytest.raises(ScanInputError) as refused:
        require_free_space(target, 6_240_000_000, "a job")
    assert str(refused.value) == f"{target}: a job needs about 6.2 GB of disk and 5.0 GB are free: free some, or make it smaller (fewer scans or methods)"
    assert seen == [tmp_path.resolve(), tmp_path.resolve()]  # the nearest existing folder is asked
