"""Session fixtures: the ``tiny`` preset generated once by two worker processes, and once more in this
process, for the same-seed check (which so also checks that the output does not depend on the workers)."""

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
    return generate(tiny_cfg, out, workers=2)


@pytest.fixture(scope="session")
def tiny_scan_again(tmp_path_factory, tiny_cfg):
    out = tmp_path_factory.mktemp("synth_again") / "tiny"
    return generate(tiny_cfg, out, workers=1)
