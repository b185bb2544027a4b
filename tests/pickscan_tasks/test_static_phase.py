"""The end of the static phase on a hand-made sequence: a floor, then a "hand" entering from the bottom."""

from __future__ import annotations

import numpy as np

from pickscan_tasks.config import InitialCloudParams, MovingParams, StaticParams
from pickscan_tasks.static_phase import border_connected, find_static_end
from tests.pickscan_tasks.test_moving import K, _wall_depth


def test_border_connected_keeps_components_touching_the_edge():
    m = np.zeros((6, 6), bool)
    m[4:6, 1:3] = True  # touches the bottom
    m[1:3, 2:4] = True  # floats inside
    out = border_connected(m)
    assert out[4:6, 1:3].all() and not out[1:3, 2:4].any()


def test_static_end_is_the_first_frame_with_an_arm():
    T, fps = 60, 10.0
    depth = np.repeat(_wall_depth()[None], T, axis=0)
    depth[37:, 16:24, 12:20] = 0.7  # from frame 37 something is in front of the wall at the bottom edge
    poses = np.repeat(np.eye(4)[None], T, axis=0)
    params = StaticParams(bootstrap_s=1.0, min_consecutive=3)
    end = find_static_end(lambda a, b: depth[a:b], T, poses, K, fps, params, InitialCloudParams(), MovingParams(), subsample=1)
    assert end == 37


def test_no_arm_means_the_static_phase_never_ends():
    T = 30
    depth = np.repeat(_wall_depth()[None], T, axis=0)
    poses = np.repeat(np.eye(4)[None], T, axis=0)
    assert find_static_end(lambda a, b: depth[a:b], T, poses, K, 10.0, StaticParams(bootstrap_s=1.0), InitialCloudParams(), MovingParams(), subsample=1) == T
