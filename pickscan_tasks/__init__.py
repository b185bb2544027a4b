"""One module per pipeline stage: pure algorithm functions plus thin Prefect task wrappers."""
