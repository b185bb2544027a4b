"""Imported by the worker server when it starts (the fork server's preload, :func:`pickscan_tasks.common.start_worker_server`):
runs the candidates step's compiled kernels once, on a tiny frame, so that every worker forked from the server
starts with their machine code loaded.

numba loads a kernel's cached machine code on the kernel's first call in a process, and its typing tables on
the first call of any: in each fresh worker that cost 0.5 s of the candidates step's first chunk (paper-1 s0,
32 frames: 0.60 s against 0.11 s for the next). The step forks new workers every run, so without this every
worker paid it again.
"""

from __future__ import annotations

import numpy as np

from pickscan_tasks.candidates import candidate_mask, fingertip_mask, fingertip_static_distance
from pickscan_tasks.common import to_float32
from pickscan_tasks.config import CandidateParams
from pickscan_tasks.initial_cloud import world_points

__all__ = ["warm_up_candidates"]


def warm_up_candidates() -> None:
    """One frame of the candidates step (:func:`pickscan_tasks.candidates.candidates_chunk`'s calls, with its
    array types) on a 16x16 scene: a flat wall 1 m away, an object blob above an arm entering from the bottom,
    and a table plane, so that every kernel of the step runs (back projection, float16 conversion, plane and
    depth edges, labelling, blob boxes, edge neighbours, growth)."""
    h, w = 16, 16
    K = np.array([[100.0, 0.0, w / 2], [0.0, 100.0, h / 2], [0.0, 0.0, 1.0]])  # 1 cm between pixels: no depth edges
    points = world_points(np.ones((h, w), np.float32), K, np.eye(4), 3.0)
    distance = to_float32(np.full((h, w), 0.5, np.float16))
    moving = distance >= np.float32(0.01)
    moving[:6] = False
    arm = np.zeros((h, w), bool)
    arm[11:, 6:10] = True
    moving[11:] = False
    params = CandidateParams(min_blob_fraction=0.0, arm_dilation_px=1, max_fingertip_distance_m=10.0)
    candidate_mask(moving, arm, points, params, np.array([0.0, 1.0, 0.0, 5.0]))
    fingertip_static_distance(distance, fingertip_mask(arm, params.fingertip_band))


# The fork server imports this module and dies on any error but ImportError; the warm-up only saves time.
try:
    warm_up_candidates()
except Exception:  # noqa: BLE001 - a worker then loads its kernels on first use, as without the warm-up
    pass
