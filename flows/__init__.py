"""Prefect flows (they compose tasks) and the ``pickscan`` command line.

Importing this package sets Prefect's defaults for this product before Prefect itself is imported:
telemetry off (the machines it runs on often have no network) and the embedded temporary server
unless the user points ``PREFECT_API_URL`` at a real one.
"""

import os

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
