"""The code fingerprint a step's cache key contains (pickscan_tasks/common.py): which code it covers."""

from __future__ import annotations

from pathlib import Path

import pytest

from pickscan_tasks import common


@pytest.fixture
def own_packages(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A root with the two own packages: ``step_a`` imports ``helper`` at the top and ``storage.io`` inside a
    function; ``step_b`` imports only third-party code; ``evaluation`` imports ``step_a``."""
    files = {
        "pickscan_tasks/__init__.py": "",
        "pickscan_tasks/helper.py": "X = 1\n",
        "pickscan_tasks/step_a.py": "import numpy\nfrom pickscan_tasks.helper import X\n\ndef f():\n    from storage import io\n",
        "pickscan_tasks/step_b.py": "import numpy as np\n",
        "pickscan_tasks/evaluation.py": "from pickscan_tasks import step_a\n",
        "storage/__init__.py": "",
        "storage/io.py": "Y = 2\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    monkeypatch.setattr(common, "_ROOT", tmp_path)
    common.code_fingerprint.cache_clear()
    yield tmp_path
    common.code_fingerprint.cache_clear()
    common._imported_modules_of_version.cache_clear()


def test_code_modules_follow_own_imports_transitively_including_function_local_ones(own_packages: Path):
    assert set(common.code_modules("pickscan_tasks.step_a")) == {"pickscan_tasks", "pickscan_tasks.step_a", "pickscan_tasks.helper", "storage", "storage.io"}
    assert set(common.code_modules("pickscan_tasks.step_b")) == {"pickscan_tasks", "pickscan_tasks.step_b"}
    # ``from package import module`` names the module
    assert "pickscan_tasks.helper" in common.code_modules("pickscan_tasks.evaluation")


def test_an_edit_changes_the_fingerprint_of_the_modules_that_import_it_only(own_packages: Path):
    before = {m: common.code_fingerprint(f"pickscan_tasks.{m}") for m in ("step_a", "step_b", "evaluation")}
    (own_packages / "storage/io.py").write_text("Y = 3\n")
    common.code_fingerprint.cache_clear()
    after = {m: common.code_fingerprint(f"pickscan_tasks.{m}") for m in ("step_a", "step_b", "evaluation")}
    assert after["step_a"] != before["step_a"] and after["evaluation"] != before["evaluation"]
    assert after["step_b"] == before["step_b"]


def test_an_import_added_by_an_edit_is_followed(own_packages: Path):
    assert "storage.io" not in common.code_modules("pickscan_tasks.step_b")
    (own_packages / "pickscan_tasks/step_b.py").write_text("import numpy as np\nfrom storage import io\n")
    assert "storage.io" in common.code_modules("pickscan_tasks.step_b")


def test_editing_evaluation_code_leaves_a_step_fingerprint_alone(own_packages: Path):
    before = common.step_fingerprint("a", "pickscan_tasks.step_a", "upstream")
    (own_packages / "pickscan_tasks/evaluation.py").write_text("from pickscan_tasks import step_a\nZ = 0\n")
    common.code_fingerprint.cache_clear()
    assert common.step_fingerprint("a", "pickscan_tasks.step_a", "upstream") == before
    assert common.step_fingerprint("a", "pickscan_tasks.step_a", "other upstream") != before


def test_unknown_module_is_refused(own_packages: Path):
    with pytest.raises(ValueError, match="pickscan_tasks.missing"):
        common.code_fingerprint("pickscan_tasks.missing")


def test_the_real_processing_steps_do_not_import_the_evaluation_measures():
    for step in ("ingest", "arm", "interactions", "tracking", "reconstruction", "oracle"):
        modules = common.code_modules(f"pickscan_tasks.{step}")
        assert "pickscan_tasks.metrics" not in modules and "pickscan_tasks.evaluation" not in modules, step


def test_prefetched_frames_read_announced_frames_in_any_order_and_keep_two_batches(tmp_path):
    import numpy as np
    import zarr

    data = np.arange(20 * 2 * 3, dtype=np.int16).reshape(20, 2, 3)
    array = zarr.open_array(str(tmp_path / "a.zarr"), mode="w", shape=data.shape, chunks=(4, 2, 3), dtype="int16")
    array[:] = data
    frames = common.FramesPrefetched(array, [19, 0, 3, 7, 8, 15, 3], batch=2)  # unsorted, repeated
    assert frames.frames == [0, 3, 7, 8, 15, 19]
    # batches of two announced frames: (0, 3), (7, 8), (15, 19); a read keeps its batch and the one before
    held = []
    for f in (7, 0, 19, 3, 8, 15, 0):
        np.testing.assert_array_equal(frames[f], data[f])
        held.append(sorted(frames.loaded))
    assert held == [[1], [0], [2], [0], [0, 1], [1, 2], [0]]
    with pytest.raises(KeyError, match="frame 5 was not announced"):
        frames[5]


def _chunk_report(store_path: str, a: int, b: int, scale: int) -> tuple[int, int, int, str]:
    """A chunk worker for the test below: its range scaled, its process and the store path it was given."""
    import os

    if a == 4 and scale < 0:
        raise ValueError(f"frames {a}-{b} refused")
    return a * scale, b * scale, os.getpid(), store_path


def test_chunks_in_processes_return_in_range_order_from_other_processes(tmp_path):
    import os
    from types import SimpleNamespace

    store = SimpleNamespace(path=tmp_path / "s.zarr", num_frames=10, frame_ranges=lambda: [(0, 4), (4, 8), (8, 10)])
    seen = []
    done = common.map_chunks_in_processes(store, _chunk_report, 3, progress=seen.append, workers=2)
    assert [r[:2] for r in done.results] == [(0, 12), (12, 24), (24, 30)]
    assert {r[3] for r in done.results} == {str(tmp_path / "s.zarr")}
    assert os.getpid() not in {r[2] for r in done.results}
    assert sorted(seen) == [2, 4, 4] and done.cpu_s >= 0
    here = common.map_chunks_in_processes(store, _chunk_report, 1, workers=1)
    assert {r[2] for r in here.results} == {os.getpid()}
    with pytest.raises(ValueError, match="frames 4-8 refused"):
        common.map_chunks_in_processes(store, _chunk_report, -1, workers=2)
    # two chunks a call: ranges of whole chunks, the last one shorter
    store5 = SimpleNamespace(path=tmp_path / "s.zarr", num_frames=18, frame_ranges=lambda: [(0, 4), (4, 8), (8, 12), (12, 16), (16, 18)])
    seen = []
    pairs = common.map_chunks_in_processes(store5, _chunk_report, 1, progress=seen.append, workers=2, chunks_per_call=2)
    assert [r[:2] for r in pairs.results] == [(0, 8), (8, 16), (16, 18)] and sorted(seen) == [2, 8, 8]


def test_run_in_worker_process_returns_from_another_process_and_raises_its_errors():
    import os

    from storage.capture import default_workers

    a, b, pid, path = common.run_in_worker_process(_chunk_report, "x", 1, 2, 5)
    assert (a, b, path) == (5, 10, "x") and (pid != os.getpid()) == (default_workers() > 1)
    with pytest.raises(ValueError, match="frames 4-8 refused"):
        common.run_in_worker_process(_chunk_report, "x", 4, 8, -1)


def test_float16_conversions_equal_numpys():
    import warnings

    import numpy as np

    every_half = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16)
    np.testing.assert_array_equal(common.to_float32(every_half).view(np.uint32), every_half.astype(np.float32).view(np.uint32))
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 1 << 32, 2_000_000, dtype=np.uint64).astype(np.uint32)
    edges = np.array([0.0, -0.0, 1.0, 65504.0, 65519.99, 65520.0, 6e-8, 2.98e-8, 2.99e-8, 6.1e-5, np.inf, -np.inf, np.nan], np.float32)
    values = np.concatenate([bits.view(np.float32), edges])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy warns on the overflowing casts
        expected = values.astype(np.float16)
    got = common.to_float16(values)
    finite = ~np.isnan(expected)
    np.testing.assert_array_equal(got.view(np.uint16)[finite], expected.view(np.uint16)[finite])
    assert np.isnan(got[~finite]).all() and got.view(np.uint16)[-1] == expected.view(np.uint16)[-1]  # numpy's NaN bits
    assert common.to_float16(np.zeros((2, 3), np.float32)).shape == (2, 3)
    # a float16 image compared after conversion with the float16-rounded threshold: numpy's float16 comparison
    image = every_half[np.isfinite(every_half)]
    for rho in (0.02, 0.015, 1e-3):
        np.testing.assert_array_equal(common.to_float32(image) >= common.float16_threshold(rho), image >= rho)
