"""The worker server's warm-up loads every kernel the candidates step calls, with the types it calls them with."""

from __future__ import annotations

import json
import subprocess
import sys

SCRIPT = r"""
import json
import numba
import numpy as np
from pickscan_tasks import kernels

def loaded():
    return {name: len(k.signatures) for name, k in vars(kernels).items() if isinstance(k, numba.core.registry.CPUDispatcher)}

before = loaded()
import pickscan_tasks.worker_warm_up  # noqa: F401
warmed = loaded()

# a frame as candidates_chunk reads it: float32 depth, float64 intrinsics and pose, float16 distances
from pickscan_tasks.candidates import candidate_mask, fingertip_mask, fingertip_static_distance
from pickscan_tasks.common import to_float32
from pickscan_tasks.config import CandidateParams
from pickscan_tasks.initial_cloud import world_points
rng = np.random.default_rng(0)
h, w = 48, 64
depth = np.full((4, h, w), 1.0, np.float32) + rng.normal(0, 1e-3, (4, h, w)).astype(np.float32)
depth[:, 8:20, 20:40] = 0.95  # an object, its outline a depth edge
depth[:, :, :3] = np.nan
K = np.array([[300.0, 0, 32], [0, 300.0, 24], [0, 0, 1]])
distance = np.zeros((4, h, w), np.float16)
distance[:, 8:20, 20:40] = 0.05
distance = to_float32(distance)
for i in range(4):
    points = world_points(depth[i], K, np.eye(4), 3.0)
    arm = np.zeros((h, w), bool); arm[20:, 25:35] = True
    moving = (distance[i] >= np.float32(np.float16(0.01))) | arm
    candidate_mask(moving, arm, points, CandidateParams(), np.array([0.0, 1.0, 0.0, 2.0]))
    fingertip_static_distance(distance[i], fingertip_mask(arm, 0.1))
print(json.dumps({"before": before, "warmed": warmed, "after": loaded()}))
"""


def test_warm_up_loads_what_a_candidates_frame_calls():
    out = json.loads(subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True).stdout)
    assert not any(out["before"].values())  # a fresh process has nothing loaded
    used = {name for name, n in out["after"].items() if n}
    assert {"back_project_into", "half_bits_to_float_bits_into", "plane_and_edges_into", "label_blobs_into", "blob_boxes_into", "grow_blob_inplace", "edge_neighbours_into"} <= used
    assert out["after"] == out["warmed"]  # nothing compiled or loaded after the warm-up
