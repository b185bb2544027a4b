"""Everything that touches bytes: the zarr scan store, capture readers and writers, exports and
content fingerprints. Nothing in this package imports Prefect."""
