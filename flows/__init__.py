"""Prefect flows (they compose tasks) and the ``pickscan`` command line.

Importing this package sets Prefect's defaults for this product before Prefect itself is imported:
telemetry off (the machines it runs on often have no network) and the embedded temporary server
unless the user points ``PREFECT_API_URL`` at a real one.
"""

import os

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
# The temporary server gets 20 s to start by default; on two busy cores it took longer and the run failed
# with "Timed out while attempting to connect to ephemeral Prefect API server" before doing anything.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
