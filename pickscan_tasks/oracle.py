"""Seeds of the ``oracle-mask`` baseline, the analogue of the paper's SAM*: for each handled object, its true mask
in its clearest frame, handed to tracking in place of the masks discovery finds in its best frames.

The paper's SAM* picks, by hand, "one frame in which the object is clearly visible" and the SAM mask that best
matches the true mask there. Our oracle goes one step further (the true mask itself, an upper bound on
discovery) and makes "clearly visible" a rule: the frame, inside one of the object's interactions, in which
the most pixels of the object are visible (the hand hides least of it), preferring frames where the mask
does not touch the image border (a cut-off object is not clearly visible).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from prefect import task

from pickscan_tasks.common import STEP_CACHE_POLICY, StoreRef, writing_step
from storage.errors import ScanInputError
from storage.ground_truth import GroundTruth

STEP = "oracle_seeds"


def touches_border(masks: np.ndarray) -> np.ndarray:
    """(n,) whether each of n (n,h,w) bool masks has a pixel in the first or last row or column."""
    return masks[:, 0, :].any(axis=1) | masks[:, -1, :].any(axis=1) | masks[:, :, 0].any(axis=1) | masks[:, :, -1].any(axis=1)


def clearest_frame(visible_px: np.ndarray, at_border: np.ndarray) -> int:
    """Position of the clearest of n frames, or -1 when the object is visible in none.

    Args:
        visible_px: (n,) visible pixels of the object per frame.
        at_border: (n,) whether its mask touches the image border there.

    Returns:
        The position of the largest visible area among frames whose mask is off the border; if every frame
        with the object visible touches the border, the largest overall. Ties go to the earliest frame.
    """
    visible_px = np.asarray(visible_px)
    if not (visible_px > 0).any():
        return -1
    inside = (visible_px > 0) & ~np.asarray(at_border, dtype=bool)
    pool = np.where(inside, visible_px, -1) if inside.any() else visible_px
    return int(np.argmax(pool))


@dataclass
class ObjectSeed:
    """One oracle seed: true object ``object`` (index into the ground truth's ``object_names``) at ``frame``.

    Attributes:
        object: true object index k.
        interaction_ids: indices of the ground truth's interactions of that object.
        start, end: the interaction (inclusive frames) that holds ``frame``.
        frame: the clearest frame.
        visible_px: visible pixels of the object there.
        mask: (h,w) bool true mask at ``frame``.
    """

    object: int
    interaction_ids: list[int]
    start: int
    end: int
    frame: int
    visible_px: int
    mask: np.ndarray


def oracle_seeds(truth: GroundTruth, chunk_frames: int = 64) -> list[ObjectSeed]:
    """One seed per handled object (ascending object index), from its true masks inside its interactions.

    An object never visible during any of its interactions gets no seed (nothing could be tracked from it).
    Reads the instance masks of interaction frames only, ``chunk_frames`` at a time.
    """
    seeds = []
    spans = [(m, int(k), int(a), int(b)) for m, (k, a, b) in enumerate(truth.interactions.tolist())]
    for k in sorted({k for _, k, _, _ in spans}):
        frames, areas, border = [], [], []
        for _, _, a, b in (s for s in spans if s[1] == k):
            for c in range(a, b + 1, chunk_frames):
                masks = truth.object_mask(k, c, min(c + chunk_frames, b + 1))
                frames.extend(range(c, c + len(masks)))
                areas.extend(masks.reshape(len(masks), -1).sum(axis=1).tolist())
                border.extend(touches_border(masks).tolist())
        pick = clearest_frame(np.array(areas), np.array(border))
        if pick < 0:
            continue
        f = frames[pick]
        _, _, a, b = next(s for s in spans if s[1] == k and s[2] <= f <= s[3])
        seeds.append(ObjectSeed(k, [s[0] for s in spans if s[1] == k], a, b, f, int(areas[pick]), truth.object_mask(k, f, f + 1)[0]))
    return seeds


def write_oracle_seeds(inp: StoreRef, gt_path: str, fingerprint: str) -> StoreRef:
    """Write the seeds into the step group ``oracle_seeds`` of the run's store.

    Group content: ``mask`` (S,h,w) bool, seed i's true mask; attribute ``seeds``, a list of
    ``{"id", "object", "name", "interaction_ids", "start", "end", "best_frame", "visible_px"}`` where ``id`` is the
    row of ``mask`` (the tracked object's id) and ``best_frame`` the clearest frame (the fields tracking takes
    from discovery's best frames, see ``pickscan_tasks.tracking.read_seeds``).
    """
    truth = GroundTruth.open(gt_path)
    with writing_step(inp.store, STEP, {"gt_path": str(gt_path)}, fingerprint) as (store, group, extra):
        h, w = store.frame_size
        if truth.instance.shape[1:] != (h, w) or truth.num_frames != store.num_frames:
            raise ScanInputError(gt_path, f"ground truth is {truth.num_frames} frames of {truth.instance.shape[2]}x{truth.instance.shape[1]}, the scan {store.num_frames} of {w}x{h}")
        seeds = oracle_seeds(truth)
        masks = group.create_array("mask", shape=(len(seeds), h, w), chunks=(max(len(seeds), 1), h, w), dtype="bool", fill_value=False)
        if seeds:
            masks[...] = np.stack([s.mask for s in seeds])
        extra["seeds"] = [
            {"id": i, "object": s.object, "name": truth.object_names[s.object], "interaction_ids": s.interaction_ids,
             "start": s.start, "end": s.end, "best_frame": s.frame, "visible_px": s.visible_px}
            for i, s in enumerate(seeds)
        ]
    return StoreRef(store=inp.store, group=STEP, fingerprint=fingerprint)


@task(name="oracle-seeds", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def oracle_seeds_task(inp: StoreRef, gt_path: str, gt_interactions: list, fingerprint: str) -> StoreRef:
    """Prefect wrapper of :func:`write_oracle_seeds`; ``gt_interactions`` enters only the cache key (the seeds
    change when the ground truth's interactions do)."""
    return write_oracle_seeds(inp, gt_path, fingerprint)
