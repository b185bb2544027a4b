"""The ``tiny`` preset generated once more, in this process, for the same-seed check against the session's
``tiny_scan`` (made by two worker processes; see tests/conftest.py), which so also checks that the output
does not depend on the workers."""

from __future__ import annotations

import pytest

from pickscan_tasks.synth.generate import generate


@pytest.fixture(scope="session")
def tiny_scan_again(tmp_path_factory, tiny_cfg):
    out = tmp_path_factory.mktemp("synth_again") / "tiny"
    return generate(tiny_cfg, out, workers=1)
