"""pickscan_tasks.synth.scene: resting poses stand the way people put things down."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pickscan_tasks.synth.scene import MIN_REST_PROBABILITY, choose_rest_pose
from storage.ground_truth import GroundTruth


def _pose(rotvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    return T


def test_the_most_upright_reasonably_probable_pose_wins():
    side, upside_down, upright = _pose([np.pi / 2, 0, 0]), _pose([np.pi, 0, 0]), _pose([0, 0, 0.3])
    transforms = np.stack([side, upside_down, upright])
    z = np.array([0.0, 0.0, 1.0])
    # a mug: lying on its side is most probable, upside down next, upright least; upright wins
    assert choose_rest_pose(transforms, [0.5, 0.3, 0.2], z) == 2
    # too improbable an upright pose is not used: the next most upright one is (here: on its side)
    assert choose_rest_pose(transforms, [0.5, 0.5 - MIN_REST_PROBABILITY / 2, MIN_REST_PROBABILITY / 2], z) == 0
    # the up axis is the mesh's own: for a y-up mesh, a pose turning +y to vertical wins
    y_up = _pose([np.pi / 2, 0, 0])  # maps +y to +z
    assert choose_rest_pose(np.stack([upright, y_up]), [0.6, 0.4], np.array([0.0, 1.0, 0.0])) == 1
    # equally upright poses: the more probable one
    assert choose_rest_pose(np.stack([upright, _pose([0, 0, 1.0])]), [0.3, 0.4], z) == 1
    # nothing probable enough: all poses are candidates
    assert choose_rest_pose(transforms, [0.01, 0.01, 0.01], z) == 2


def test_mugs_stand_upright_in_the_tiny_capture(tiny_scan, tiny_cfg):
    gt = GroundTruth.open(tiny_scan.out / "gt.zarr")
    k = gt.object_names.index("025_mug")
    up_in_world = gt.object_poses[k, 0, :3, :3] @ tiny_cfg.mesh_up_vector()
    assert up_in_world[1] > 0.999  # the world is y-up; the YCB mesh is z-up
