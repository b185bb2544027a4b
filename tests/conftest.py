"""Shared fixtures: an isolated Prefect home, one Prefect test server per session, and small captures."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

# Isolate Prefect (database, cached results) from the user's ~/.prefect before anything imports it.
_PREFECT_HOME = tempfile.mkdtemp(prefix="pickscan-test-prefect-")
os.environ["PREFECT_HOME"] = _PREFECT_HOME
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
os.environ["PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL"] = "WARNING"
os.environ.pop("PREFECT_API_URL", None)

import pytest  # noqa: E402

from tests.captures import write_test_r3d  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED = REPO_ROOT.parent / "shared"
KINECT5 = SHARED / "data" / "real" / "kinect5"
KINECT5_INTRINSICS = (518.0, 519.0, 325.5, 253.5)


@pytest.fixture(scope="session")
def prefect_server():
    """One temporary Prefect server for the whole session; its API URL is exported so CLI subprocesses use it
    instead of each starting a server of their own."""
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    # generous: on a loaded 2-core machine the server has been seen to need more than 60 s to start
    with prefect_test_harness(server_startup_timeout=180):
        url = PREFECT_API_URL.value()
        os.environ["PREFECT_API_URL"] = url
        try:
            yield url
        finally:
            os.environ.pop("PREFECT_API_URL", None)


@pytest.fixture(scope="session")
def tiny_cfg():
    from pickscan_tasks.synth.config import preset

    return preset("tiny")


@pytest.fixture(scope="session")
def tiny_scan(tmp_path_factory, tiny_cfg):
    """The ``tiny`` synthetic capture with ground truth, generated once per session (two render workers)."""
    from pickscan_tasks.synth.generate import generate

    return generate(tiny_cfg, tmp_path_factory.mktemp("synth") / "tiny", workers=2)


@pytest.fixture
def small_r3d(tmp_path) -> Path:
    """A 6-frame capture: 96x128 JPEG RGB, 24x32 depth, with confidence."""
    return write_test_r3d(tmp_path / "small.r3d", num_frames=6)


def pytest_sessionfinish(session, exitstatus):
    import shutil

    shutil.rmtree(_PREFECT_HOME, ignore_errors=True)
