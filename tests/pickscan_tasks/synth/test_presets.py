"""The paper presets plan captures like the paper's dataset: 10-30 s static phase, 60-90 s in all, 3 handled."""

from __future__ import annotations

import numpy as np
import pytest

from pickscan_tasks.synth.arm import plan_script
from pickscan_tasks.synth.config import preset
from pickscan_tasks.synth.scene import load_objects, place_objects


@pytest.mark.parametrize("name", ["paper-1", "paper-2", "paper-3"])
def test_paper_presets_last_60_to_90_seconds(name):
    cfg = preset(name, seed=0)
    seeds = np.random.SeedSequence(cfg.seed).spawn(6)
    rng_place, _, rng_plan = (np.random.default_rng(s) for s in seeds[:3])  # the streams generate() uses
    objects = load_objects(cfg)
    place_objects(cfg, objects, rng_place)
    script = plan_script(cfg, objects, rng_plan)
    assert 10 <= cfg.static_s <= 30 and len(cfg.handled) == 3 and 4 <= len(cfg.table_objects) <= 5
    assert 60 <= script.duration <= 90, script.duration
