"""An ``objects`` group made from a synthetic scan's ground truth: a perfect tracker, for testing and
benchmarking the reconstruction apart from tracking (issue 5 produces the real group).

The group follows the tracking stage's layout (pickscan_tasks/tracking.py): ``objects/<k>/mask`` (T,h,w) bool = the true instance mask of object k,
``objects/<k>/poses`` (T,4,4) object-to-world in the contract's object frame (origin at the centroid of the
object's true 3D points in its best frame, axes parallel to the world's), and attribute ``objects`` with one
record per handled object. The best frame is the frame of the object's first handling span where it covers
the most pixels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pickscan_tasks.common import writing_step
from storage.geometry import backproject_depth, transform_points
from storage.ground_truth import GroundTruth
from storage.store import ScanStore

GT_FINGERPRINT = "ground-truth"


def mesh_to_object_frame(truth: GroundTruth, k: int, best_frame: int) -> np.ndarray:
    """(4,4) transform from object k's mesh frame to the contract's object frame.

    The object frame is ``translation(c)`` in the world at ``best_frame``, with ``c`` the centroid of the true
    3D points of the object's pixels there; so it is ``translation(c)^-1 @ object_poses[k, best_frame]``.
    """
    depth = np.asarray(truth.depth[best_frame])
    mask = (np.asarray(truth.instance[best_frame]) == k + 1) & np.isfinite(depth)
    points = transform_points(truth.camera_poses[best_frame], backproject_depth(depth, truth.K)[mask].astype(np.float64))
    to_object = np.eye(4)
    to_object[:3, 3] = -points.mean(axis=0)
    return to_object @ truth.object_poses[k, best_frame]


def fill_objects_from_ground_truth(store_path: Path, gt_path: Path, *, cameras_and_arm: bool = False) -> list[dict]:
    """Write the ``objects`` group of the store at ``store_path`` from ``gt_path`` (a ``gt.zarr``).

    Args:
        cameras_and_arm: also write ``poses/refined`` (the true camera poses) and ``arm/mask`` (the true arm)
            where the store has no such group, so that a freshly ingested store can be reconstructed.

    Returns:
        The object records written.
    """
    truth = GroundTruth.open(gt_path)
    store = ScanStore.open(Path(store_path))
    if cameras_and_arm and not store.step_is_complete("poses"):
        with writing_step(str(store_path), "poses", {"source": str(gt_path)}, GT_FINGERPRINT) as (_, group, _attrs):
            group.create_array("refined", data=truth.camera_poses)
    if cameras_and_arm and not store.step_is_complete("arm"):
        with writing_step(str(store_path), "arm", {"source": str(gt_path)}, GT_FINGERPRINT) as (st, group, _attrs):
            arm = st.create_frame_array(group, "mask", "bool", st.frame_size, fill_value=False)
            for a, b in st.frame_ranges():
                arm[a:b] = np.asarray(truth.instance[a:b]) == GroundTruth.ARM_ID
    records = []
    with writing_step(str(store_path), "objects", {"source": str(gt_path)}, GT_FINGERPRINT) as (st, group, attrs):
        handled = sorted({int(k) for k in truth.interactions[:, 0]})
        for k in handled:
            rows = np.flatnonzero(truth.interactions[:, 0] == k)
            first_contact, first_release = truth.interactions[rows[0], 1:]
            sub = group.create_group(str(k))
            mask = st.create_frame_array(sub, "mask", "bool", st.frame_size, fill_value=False)
            area = np.zeros(st.num_frames, int)
            for a, b in st.frame_ranges():
                m = truth.object_mask(k, a, b)
                mask[a:b] = m
                area[a:b] = m.reshape(b - a, -1).sum(axis=1)
            best = int(first_contact + np.argmax(area[first_contact : first_release + 1]))
            sub.create_array("poses", data=truth.object_poses[k] @ np.linalg.inv(mesh_to_object_frame(truth, k, best)))
            records.append(
                {
                    "id": k,
                    "interaction_ids": [int(r) for r in rows],
                    "start": int(truth.interactions[rows, 1].min()),
                    "end": int(truth.interactions[rows, 2].max()),
                    "best_frame": best,
                    "suppressed": False,
                    "suppressed_by": None,
                }
            )
        attrs["objects"] = records
    return records
