"""A tiny synthetic capture with ground truth, generated once per session for the end-to-end tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_capture(tmp_path_factory):
    from pickscan_tasks.synth.config import preset
    from pickscan_tasks.synth.generate import generate

    return generate(preset("tiny"), tmp_path_factory.mktemp("capture") / "tiny").out
