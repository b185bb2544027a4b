"""What every task wrapper shares: the reference it passes on, and its cache policy."""

from __future__ import annotations

from prefect.cache_policies import INPUTS, TASK_SOURCE
from pydantic import BaseModel, ConfigDict

#: Keyed on the task's inputs and its source code, never on the run id, so that a second run with the
#: same inputs is served from the cache. Inputs are small (paths, fingerprints, parameter objects).
STEP_CACHE_POLICY = INPUTS + TASK_SOURCE


class StoreRef(BaseModel):
    """A small, JSON-serialisable pointer to a step's output in a scan store; what tasks return and persist.

    Attributes:
        store: path of the scan store.
        group: the step group inside it.
        fingerprint: the ``input_fingerprint`` recorded in that group (identifies inputs and parameters).
    """

    model_config = ConfigDict(frozen=True)

    store: str
    group: str
    fingerprint: str
