"""The scan store: layout, schema check, write-then-mark step groups."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from storage.store import INPUT_GROUP, ScanStore, StoreError


def _store(tmp_path, T=5, h=4, w=3, chunk=2):
    s = ScanStore.create(tmp_path / "s.zarr", num_frames=T, height=h, width=w, chunk_frames=chunk, has_confidence=True, has_masks=False, num_imu=7)
    s.input.attrs["fps"] = 30.0
    s.input["K"][...] = np.eye(3)
    s.input["timestamps"][...] = np.arange(T) / 30.0
    return s


def test_layout_names_dtypes_and_frame_chunks(tmp_path):
    s = _store(tmp_path)
    g = s.input
    assert {name for name, _ in g.arrays()} == {"rgb", "depth", "confidence", "K", "poses", "timestamps", "imu"}
    assert g["rgb"].shape == (5, 4, 3, 3) and g["rgb"].dtype == np.uint8 and g["rgb"].chunks == (2, 4, 3, 3)
    assert g["depth"].dtype == np.float32 and np.isnan(g["depth"][0]).all()  # unwritten depth reads as missing
    assert g["imu"].shape == (7, 7) and g["poses"].shape == (5, 4, 4)
    assert list(s.frame_ranges()) == [(0, 2), (2, 4), (4, 5)]


def test_incomplete_input_cannot_be_opened(tmp_path):
    _store(tmp_path)
    with pytest.raises(StoreError, match="input group is incomplete"):
        ScanStore.open(tmp_path / "s.zarr")


def test_schema_check_names_the_bad_array(tmp_path):
    s = _store(tmp_path)
    s.mark_complete(INPUT_GROUP)
    ScanStore.open(tmp_path / "s.zarr")  # fine as created
    del s.input["timestamps"]
    s.input.create_array("timestamps", shape=(4,), dtype="float64")
    with pytest.raises(StoreError, match=r"array input/timestamps is float64\[4\], expected float64\[5\]"):
        ScanStore.open(tmp_path / "s.zarr")
    del s.input["K"]
    with pytest.raises(StoreError, match="array input/K is missing"):
        ScanStore.open(tmp_path / "s.zarr")


def test_not_a_store(tmp_path):
    with pytest.raises(StoreError, match="not a scan store"):
        ScanStore.open(tmp_path)


def test_step_group_is_complete_only_after_mark(tmp_path):
    s = _store(tmp_path)
    s.mark_complete(INPUT_GROUP)
    g = s.begin_step("moving", params={"rho_m": 0.02}, input_fingerprint="abc")
    arr = s.create_frame_array(g, "distance", "float16", (4, 3), fill_value=np.nan)
    assert arr.chunks == (2, 4, 3)
    arr[0:2] = 1.0
    assert not s.step_is_complete("moving")
    reopened = ScanStore.open(tmp_path / "s.zarr")
    assert reopened.steps() == {"input": True, "moving": False}
    s.mark_complete("moving", frames=5)
    assert s.step_is_complete("moving") and s.step_is_complete("moving", "abc") and not s.step_is_complete("moving", "xyz")
    attrs = dict(zarr.open_group(str(tmp_path / "s.zarr"), mode="r")["moving"].attrs)
    assert attrs["params"] == {"rho_m": 0.02} and attrs["frames"] == 5 and attrs["complete"] is True and attrs["code_version"]
    # Starting the step again discards the old outputs and the mark.
    s.begin_step("moving", params={"rho_m": 0.03}, input_fingerprint="def")
    assert not s.step_is_complete("moving") and "distance" not in s.root["moving"]


def test_shared_input_links_the_chunks_and_copies_the_metadata(tmp_path):
    from storage.store import share_input

    s = _store(tmp_path)
    s.input["depth"][...] = np.arange(5 * 4 * 3, dtype=np.float32).reshape(5, 4, 3)
    s.mark_complete(INPUT_GROUP)
    s.begin_step("moving", params={}, input_fingerprint="f")  # a step of the source: not shared
    target = tmp_path / "runs" / "b.zarr"
    target.mkdir(parents=True)
    (target / "stale").write_text("replaced")
    share_input(tmp_path / "s.zarr", target)

    shared = ScanStore.open(target)
    assert list(shared.steps()) == [INPUT_GROUP] and not (target / "stale").exists()
    np.testing.assert_array_equal(shared.input["depth"][...], s.input["depth"][...])
    chunk = next((tmp_path / "s.zarr" / INPUT_GROUP / "depth").rglob("c/*/*/*"))
    twin = target / chunk.relative_to(tmp_path / "s.zarr")
    assert twin.stat().st_ino == chunk.stat().st_ino  # one file on disk
    meta = target / INPUT_GROUP / "zarr.json"
    assert meta.stat().st_ino != (tmp_path / "s.zarr" / INPUT_GROUP / "zarr.json").stat().st_ino
    shared.input.attrs["note"] = "mine"  # attributes are rewritten in place: the source's must not change
    assert "note" not in ScanStore.open(tmp_path / "s.zarr").input.attrs
    assert not list(tmp_path.glob("runs/.b.zarr.partial-*"))


def test_sharing_an_incomplete_input_is_refused(tmp_path):
    from storage.store import share_input

    _store(tmp_path)
    with pytest.raises(StoreError, match="input group is incomplete"):
        share_input(tmp_path / "s.zarr", tmp_path / "b.zarr")
    assert not (tmp_path / "b.zarr").exists()
