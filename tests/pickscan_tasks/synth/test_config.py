"""pickscan_tasks.synth.config: scene files and presets."""

from __future__ import annotations

import pytest

from pickscan_tasks.synth.config import DEFAULT_OBJECTS_DIR, PRESETS, load_scene, preset
from storage.errors import ScanInputError

ISSUE_YAML = """\
seed: 7
fps: 30
static_s: 12
objects_dir: {objects}
table_objects: [003_cracker_box, 025_mug, 011_banana, 061_foam_brick]
handled: [025_mug, 011_banana]
layout: random
put_down: elsewhere
depth_noise: 1.0
vio_drift: 1.0
arm: {{skin_rgb: [224, 172, 140], sleeve_rgb: [40, 60, 120]}}
"""


def test_issue_example_loads_with_relative_objects_dir(tmp_path):
    (tmp_path / "ycb").symlink_to(DEFAULT_OBJECTS_DIR)
    f = tmp_path / "scene.yaml"
    f.write_text(ISSUE_YAML.format(objects="ycb"))
    cfg = load_scene(f)
    assert cfg.objects_dir == (tmp_path / "ycb").resolve()
    assert cfg.handled == ["025_mug", "011_banana"] and cfg.fps == 30 and cfg.arm.sleeve_rgb == (40, 60, 120)
    assert load_scene(f, seed=3).seed == 3


@pytest.mark.parametrize(
    "text, message",
    [
        ("table_objects: [025_mug]\nbogus: 1\n", "bogus"),
        ("table_objects: [025_mug]\nhandled: [011_banana]\n", "not in table_objects"),
        ("table_objects: [025_mug, no_such_thing]\n", "no_such_thing"),
        ("table_objects: [025_mug]\nlayout: spiral\n", "layout"),
        ("table_objects: [025_mug]\nhandled: [025_mug]\nturns: [[yaw, 90], [tilt, 90]]\n", "270"),
        ("- just a list\n", "mapping"),
        ("table_objects: [025_mug\n", "YAML"),
    ],
)
def test_bad_scene_files_name_the_file(tmp_path, text, message):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ScanInputError, match=message) as err:
        load_scene(f)
    assert str(f) in str(err.value)


def test_every_preset_validates_and_meets_the_issue():
    for name in PRESETS:
        cfg = preset(name)
        assert cfg.fps > 0 and set(cfg.handled) <= set(cfg.table_objects)
    for name in ("paper-1", "paper-2", "paper-3"):
        cfg = preset(name)
        assert 4 <= len(cfg.table_objects) <= 5 and len(cfg.handled) == 3 and cfg.fps == 60 and 10 <= cfg.static_s <= 30
    twice = preset("twice")
    counts = {n: twice.handled.count(n) for n in twice.handled}
    assert sorted(counts.values()) == [1, 2]
    with pytest.raises(ScanInputError, match="unknown preset"):
        preset("nope")
