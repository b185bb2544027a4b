"""Hand-made cases for the oracle-mask seeds (pickscan_tasks/oracle.py)."""

from __future__ import annotations

import numpy as np

from pickscan_tasks.oracle import clearest_frame, oracle_seeds, touches_border
from storage.ground_truth import GroundTruth, GroundTruthWriter


def test_touches_border():
    m = np.zeros((3, 4, 4), bool)
    m[0, 1:3, 1:3] = True
    m[1, 0, 2] = True
    m[2, 2, 3] = True
    np.testing.assert_array_equal(touches_border(m), [False, True, True])


def test_clearest_frame_prefers_masks_off_the_border():
    assert clearest_frame(np.array([2, 9, 5, 5]), np.array([False, True, False, False])) == 2  # 9 is cut off; tie -> earlier
    assert clearest_frame(np.array([1, 3]), np.array([True, True])) == 1  # all at the border: the largest
    assert clearest_frame(np.array([0, 0]), np.array([False, False])) == -1
    assert clearest_frame(np.array([0, 4]), np.array([False, True])) == 1  # an empty frame is not "off the border"


def test_one_seed_per_handled_visible_object(tmp_path):
    T, H, W = 6, 5, 5
    inst = np.zeros((T, H, W), np.uint8)
    # object 0, handled in frames 1-4: 2 px, 4 px at the border, 3 px inside, none; 9 px in frame 5 (not held)
    inst[1, 2, 1:3] = 1
    inst[2, 0, 0:4] = 1
    inst[3, 2, 1:4] = 1
    inst[5, 1:4, 1:4] = 1
    # object 1, handled in frames 0-1 and 3-5, only ever at the border: 1 px in frame 0, 2 px in frame 5
    inst[0, 4, 0] = 2
    inst[5, 4, 3:5] = 2
    # object 2 is handled in frame 2 but never visible
    writer = GroundTruthWriter(tmp_path / "gt.zarr", num_frames=T, height=H, width=W, object_names=["a", "b", "c"], chunk_frames=4, fps=10, K=np.eye(3))
    for start in (0, 4):
        n = min(4, T - start)
        writer.write_frames(start, depth=np.ones((n, H, W), np.float32), instance=inst[start : start + n], camera_poses=np.stack([np.eye(4)] * n), object_poses=np.zeros((3, n, 4, 4)))
    writer.finish(interactions=np.array([[0, 1, 4], [1, 0, 1], [1, 3, 5], [2, 2, 2]]), static_end_frame=0)
    seeds = oracle_seeds(GroundTruth.open(tmp_path / "gt.zarr"), chunk_frames=2)
    assert [(s.object, s.frame, s.visible_px, s.start, s.end, s.interaction_ids) for s in seeds] == [(0, 3, 3, 1, 4, [0]), (1, 5, 2, 3, 5, [1, 2])]
    np.testing.assert_array_equal(seeds[0].mask, inst[3] == 1)
