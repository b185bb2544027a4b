"""The ``pickscan`` command line, run as a user runs it (a subprocess), against the session's Prefect server."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.captures import BAD_KINDS, make_bad_r3d, write_test_r3d
from tests.conftest import KINECT5, KINECT5_INTRINSICS

PICKSCAN = [sys.executable, "-m", "flows.cli"]


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    # The CLI's own console defaults apply, not the test session's.
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL"}
    env["PICKSCAN_PROGRESS"] = "0"
    return subprocess.run([*PICKSCAN, *map(str, args)], capture_output=True, text=True, env=env, cwd=cwd, timeout=300)


def test_ingest_then_info(prefect_server, tmp_path):
    scan = write_test_r3d(tmp_path / "a.r3d", num_frames=5)
    out = tmp_path / "nested" / "scan.zarr"
    done = run_cli("ingest", scan, "--out", out, "--set", "ingest.chunk_frames=2", "--json")
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert out.is_dir() and summary["store"] == str(out)
    info = json.loads(run_cli("info", out, "--json").stdout)
    assert info["frames"] == 5 and (info["width"], info["height"]) == (24, 32) and info["fps"] == 30.0
    assert info["has_confidence"] and info["has_poses"] and info["steps"] == {"input": True}
    np.testing.assert_allclose(info["K"], [[27.5, 0, 11.5], [0, 28.0, 15.5], [0, 0, 1]])
    table = run_cli("info", out)
    assert table.returncode == 0 and "frames" in table.stdout and "5" in table.stdout


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_bad_capture_gets_one_line_exit_2_and_no_store(prefect_server, tmp_path, kind):
    path, frame, phrase = make_bad_r3d(tmp_path, kind)
    out = tmp_path / "out" / "scan.zarr"
    done = run_cli("ingest", path, "--out", out)
    assert done.returncode == 2
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    assert str(path) in lines[0] and phrase in lines[0] and "Traceback" not in done.stderr
    if frame is not None:
        assert f"frame {frame}" in lines[0]
    assert not out.exists()
    if out.parent.exists():
        assert list(out.parent.iterdir()) == []  # no partial store left either


def test_info_on_something_that_is_not_a_store(tmp_path):
    done = run_cli("info", tmp_path)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "not a scan store" in done.stderr


def test_invalid_override_is_one_line(tmp_path, small_r3d):
    done = run_cli("ingest", small_r3d, "--out", tmp_path / "s.zarr", "--set", "ingest.chunk_frames=0")
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "ingest.chunk_frames" in done.stderr and "greater than or equal to 1" in done.stderr
    assert not (tmp_path / "s.zarr").exists()


def test_config_prints_resolved_parameters():
    import yaml

    done = run_cli("config", "--set", "ingest.chunk_frames=64")
    assert done.returncode == 0 and yaml.safe_load(done.stdout)["ingest"]["chunk_frames"] == 64


def test_ingest_of_the_real_kinect5_frames(prefect_server, tmp_path):
    done = run_cli("ingest", KINECT5, "--out", tmp_path / "k5.zarr", "--intrinsics", ",".join(map(str, KINECT5_INTRINSICS)), "--json")
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    assert info["frames"] == 5 and (info["width"], info["height"]) == (640, 480)
    assert info["source"] == str(KINECT5.resolve()) and info["trajectory_length_m"] == pytest.approx(2.099, abs=1e-3)
    assert 0.6 < info["depth_valid_fraction"] < 0.8  # measured 0.704: real Kinect holes


def test_intrinsics_shortcut_is_validated(tmp_path):
    done = run_cli("ingest", KINECT5, "--out", tmp_path / "s.zarr", "--intrinsics", "1,2,3")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "expected four numbers" in done.stderr
    done = run_cli("ingest", KINECT5, "--out", tmp_path / "s.zarr", "--fps", "-3")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "ingest.fps" in done.stderr


def test_full_disk_is_one_line_and_exit_1(capsys):
    import errno

    import typer

    from flows.cli import _run_guarded

    def write_chunk():
        try:
            raise OSError(errno.ENOSPC, "No space left on device", "/runs/a/scan.zarr/input/rgb/c/62")
        except OSError as exc:
            raise KeyError("input/rgb/c/62") from exc  # as zarr wraps it

    with pytest.raises(typer.Exit) as stopped:
        _run_guarded(write_chunk)
    assert stopped.value.exit_code == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no space left on device writing /runs/a/scan.zarr/input/rgb/c/62" in err
    with pytest.raises(OSError):  # any other OS error is not hidden
        _run_guarded(lambda: (_ for _ in ()).throw(OSError(errno.EACCES, "Permission denied")))
