"""Session fixtures: the ``tiny`` preset generated once (and once more for the same-seed check)."""

from __future__ import annotations

import pytest

from pickscan_tasks.synth.config import preset
from pickscan_tasks.synth.generate import generate


@pytest.fixture(scope="session")
def tiny_cfg():
    return preset("tiny")


@pytest.fixture(scope="session")
def tiny_scan(tmp_path_factory, tiny_cfg):
    out = tmp_path_factory.mktemp("synth") / "tiny"
    return generate(tiny_cfg, out)


@pytest.fixture(scope="session")
def tiny_scan_again(tmp_path_factory, tiny_cfg):
    out = tmp_path_factory.mktemp("synth_again") / "tiny"
    return generate(tiny_cfg, out)
