"""The ingest flow: capture in, complete scan store out (reused when it is already current)."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from pickscan_tasks.common import StoreRef
from pickscan_tasks.config import IngestParams
from pickscan_tasks.ingest import current_store_ref, ingest_task, source_fingerprint
from storage.errors import ScanInputError

fingerprint_task = task(source_fingerprint, name="fingerprint-source", cache_policy=NO_CACHE)


@flow(name="ingest", flow_run_name="ingest {scan}")
def ingest_flow(scan: Path, out: Path, params: IngestParams = IngestParams(), overwrite: bool = False) -> StoreRef:
    """Ingest ``scan`` into the store ``out``.

    The store is reused when it is complete and was made from the same bytes with the same parameters;
    otherwise the ingest task runs with its cache refreshed (a cached reference to a store that is gone or
    was replaced would be wrong). An existing store from another capture is replaced only with ``overwrite``.
    """
    fingerprint = fingerprint_task(scan, params)
    current = current_store_ref(out, fingerprint)
    if current is not None:
        return current  # whoever made it (this flow, or storage.store.share_input from another method's run)
    if Path(out).exists() and not overwrite:
        raise ScanInputError(out, "already exists and holds another capture or other ingest parameters; pass --overwrite to replace it")
    return ingest_task.with_options(refresh_cache=True)(scan, out, params, fingerprint)
