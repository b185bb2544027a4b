"""The ingest flow on a real (test) Prefect server: caching, refresh when the store is gone, overwrite rule."""

from __future__ import annotations

import shutil

import pytest

import pickscan_tasks.ingest as ingest_module
from pickscan_tasks.config import IngestParams
from storage.errors import ScanInputError
from storage.store import ScanStore
from tests.captures import write_test_r3d


@pytest.fixture
def counted_ingest(monkeypatch):
    """Count the real ingests (the work behind the task), to tell cache hits from runs."""
    calls = []
    real = ingest_module.ingest_capture

    def counting(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(ingest_module, "ingest_capture", counting)
    return calls


def test_second_run_is_served_from_the_cache(prefect_server, tmp_path, counted_ingest):
    from flows.ingest import ingest_flow

    scan = write_test_r3d(tmp_path / "a.r3d", num_frames=5)
    out = tmp_path / "s.zarr"
    ref1 = ingest_flow(scan, out, IngestParams(chunk_frames=2))
    assert len(counted_ingest) == 1 and ScanStore.open(out).num_frames == 5
    ref2 = ingest_flow(scan, out, IngestParams(chunk_frames=2))
    assert len(counted_ingest) == 1 and ref2 == ref1  # cached: nothing recomputed

    shutil.rmtree(out)  # a cached reference to a store that is gone must not be trusted
    ingest_flow(scan, out, IngestParams(chunk_frames=2))
    assert len(counted_ingest) == 2 and ScanStore.open(out).num_frames == 5

    with pytest.raises(ScanInputError, match="pass --overwrite"):
        ingest_flow(scan, out, IngestParams(chunk_frames=3))  # other parameters: would replace the store
    ingest_flow(scan, out, IngestParams(chunk_frames=3), overwrite=True)
    assert len(counted_ingest) == 3 and ScanStore.open(out).chunk_frames == 3


def test_changed_capture_bytes_are_ingested_again(prefect_server, tmp_path, counted_ingest):
    from flows.ingest import ingest_flow

    scan = write_test_r3d(tmp_path / "a.r3d", num_frames=4)
    out = tmp_path / "s.zarr"
    ingest_flow(scan, out, IngestParams())
    write_test_r3d(scan, num_frames=6, seed=1)  # same path, new content
    ingest_flow(scan, out, IngestParams(), overwrite=True)
    assert len(counted_ingest) == 2 and ScanStore.open(out).num_frames == 6


def test_bad_input_fails_once_without_retry(prefect_server, tmp_path, counted_ingest):
    from flows.ingest import ingest_flow
    from tests.captures import make_bad_r3d

    path, frame, phrase = make_bad_r3d(tmp_path, "bad-jpeg")
    with pytest.raises(ScanInputError, match=phrase):
        ingest_flow(path, tmp_path / "s.zarr", IngestParams())
    assert len(counted_ingest) == 1  # retries are for I/O failures, not for a bad capture
    assert not (tmp_path / "s.zarr").exists()
