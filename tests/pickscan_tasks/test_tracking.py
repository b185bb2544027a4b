"""The geometric tracker: convention pins of its pieces, and a whole track on a hand-made scene (an object
lifted, put down elsewhere, then left behind by the camera)."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from scipy import ndimage

from pickscan_tasks.arm import LUMA_BINS, ColourModel, colour_bins
from pickscan_tasks.config import TrackingParams
from pickscan_tasks.masks import dilate_square
from pickscan_tasks.tracking import (
    Frame,
    GeometricTracker,
    IntensityImage,
    ObjectModel,
    Photometric,
    TrackSeed,
    VideoSource,
    _responsible,
    camera_points,
    coloured_icp_to_segment,
    grow_by_colour,
    held_by_colour,
    icp_to_segment,
    image_normals,
    in_front_of,
    largest_cluster,
    learn_object_colours,
    lexicographic_codes,
    orthonormalised,
    render_depth,
)
from storage.store import ScanStore
from tests.poses import turn_z

K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
H, W = 48, 64


def test_render_depth_puts_a_point_at_its_pixel_with_its_depth():
    depth, raw = render_depth(np.array([[0.0, 0.0, 2.0], [0.5, 0.0, 1.0]]), K, H, W, spacing_m=0.001)
    # (0,0,2) projects to the principal point (31.5, 23.5), rounded to (32, 24) (numpy rounds half to even)
    assert raw[24, 32] == 2.0 and raw[24, 62] == 1.0  # u = 60 * 0.5 / 1 + 31.5 = 61.5 -> 62
    assert np.isinf(raw).sum() == H * W - 2
    assert depth[24, 32] == 2.0 and np.isfinite(depth[23:26, 31:34]).all()  # splatted to 3x3 (at least radius 1)
    assert np.isinf(depth[0, 0])  # far from both points: nothing, and no FLT_MAX from OpenCV's padding


def test_image_normals_of_a_fronto_parallel_plane_face_the_camera():
    rays = np.stack([*np.meshgrid((np.arange(W) - K[0, 2]) / K[0, 0], (np.arange(H) - K[1, 2]) / K[1, 1]), np.ones((H, W))], axis=-1)
    normals = image_normals((rays * 1.5).astype(np.float32))
    assert np.allclose(normals[1:-1, 1:-1], [0, 0, -1], atol=1e-5)
    assert np.isnan(normals[0]).all() and np.isnan(normals[:, -1]).all()  # no central difference at the border


def _box_points(size=(0.10, 0.06, 0.04), step=0.004) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on the surface of an axis-aligned box centred at the origin."""
    half = np.asarray(size) / 2
    pts, nrm = [], []
    for axis in range(3):
        for sign in (-1, 1):
            a, b = [i for i in range(3) if i != axis]
            ga, gb = np.meshgrid(np.arange(-half[a], half[a] + 1e-9, step), np.arange(-half[b], half[b] + 1e-9, step))
            p = np.zeros((ga.size, 3))
            p[:, a], p[:, b], p[:, axis] = ga.ravel(), gb.ravel(), sign * half[axis]
            n = np.zeros_like(p)
            n[:, axis] = sign
            pts.append(p)
            nrm.append(n)
    return np.concatenate(pts), np.concatenate(nrm)


def test_icp_to_segment_recovers_a_small_motion_of_a_box():
    pts, _ = _box_points(step=0.004)  # the model, sparser than the measurement
    dense, dense_n = _box_points(step=0.0015)
    truth = np.eye(4)
    c, s = np.cos(np.radians(5)), np.sin(np.radians(5))
    truth[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    truth[:3, 3] = [0.01, -0.005, 0.6]
    target = dense @ truth[:3, :3].T + truth[:3, 3]
    init = np.eye(4)
    init[:3, 3] = [0.0, 0.0, 0.6]
    res = icp_to_segment(pts, init, target, dense_n @ truth[:3, :3].T, iterations=30, gate_m=0.03, point_weight=0.3)
    assert np.abs(res.pose[:3, 3] - truth[:3, 3]).max() < 1e-3  # within the measurement's point spacing
    assert np.abs(res.pose[:3, :3] - truth[:3, :3]).max() < 1e-2
    assert res.inliers == len(pts)


def _striped_cylinder(step_deg: float, turn_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, radial normals and RGB of a cylinder (radius 3 cm, height 10 cm, axis z) whose colour turns with
    the angle (six stripes of brightness: Open3D's coloured ICP compares intensities), the texture turned by ``turn_deg`` about the axis: the surface does not move."""
    a, z = np.meshgrid(np.radians(np.arange(0.0, 360.0, step_deg)), np.arange(-0.05, 0.05, 0.003))
    a, z = a.ravel(), z.ravel()
    points = np.stack([0.03 * np.cos(a), 0.03 * np.sin(a), z], axis=1)
    normals = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    shade = 0.5 + 0.4 * np.sin(6 * (a - np.radians(turn_deg)))
    return points, normals, np.stack([shade, 0.8 * shade, 0.2 + 0.0 * a], axis=1)


def test_coloured_icp_holds_a_turn_about_a_symmetry_axis_that_depth_alone_does_not():
    model, _, model_rgb = _striped_cylinder(3.0, 0.0)
    # the same cylinder measured densely, 0.6 m in front of the camera, turned 6 degrees about its axis: its
    # surface is where it was, only the stripes moved
    dense, dense_n, dense_rgb = _striped_cylinder(1.0, 6.0)
    at = turn_z(0.0, (0.0, 0.0, 0.6))
    target = dense + at[:3, 3]
    truth = at @ turn_z(6.0)
    depth_only = icp_to_segment(model, at, target, dense_n, iterations=30, gate_m=0.03, point_weight=0.3)
    coloured = coloured_icp_to_segment(model, at, target, dense_n, (model_rgb, dense_rgb), iterations=30, gate_m=0.03, lambda_geometric=0.968)

    def turn_error_deg(pose: np.ndarray) -> float:
        d = pose[:3, :3].T @ truth[:3, :3]
        return float(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))

    assert turn_error_deg(depth_only.pose) > 5.0  # nothing in the depth says it turned
    assert turn_error_deg(coloured.pose) < 1.0
    assert np.abs(coloured.pose[:3, 3] - truth[:3, 3]).max() < 1e-3
    assert coloured.inliers == len(model)
    # no target within the gate: a failed fit, not an exception
    far = coloured_icp_to_segment(model, at, target + 1.0, dense_n, (model_rgb, dense_rgb), iterations=5, gate_m=0.03, lambda_geometric=0.968)
    assert far.inliers == 0 and np.array_equal(far.pose, at)


def _imaged_striped_cylinder(obj_to_cam: np.ndarray, camera: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """The (h,w,3) uint8 image and (h,w,3) camera-frame points (NaN off the object) of :func:`_striped_cylinder`'s
    cylinder (stripes unturned) at ``obj_to_cam``, by ray casting its side."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - camera[0, 2]) / camera[0, 0], (v - camera[1, 2]) / camera[1, 1], np.ones_like(u)], axis=-1)
    R, t = obj_to_cam[:3, :3], obj_to_cam[:3, 3]
    o, d = -t @ R, rays @ R  # the camera centre and the rays in the object frame
    # nearer root of |(o + s d)_xy| = 0.03
    qa = (d[..., :2] ** 2).sum(axis=-1)
    qb = 2 * (o[:2] * d[..., :2]).sum(axis=-1)
    qc = (o[:2] ** 2).sum() - 0.03**2
    disc = qb**2 - 4 * qa * qc
    with np.errstate(invalid="ignore"):
        s = (-qb - np.sqrt(disc)) / (2 * qa)
    hit = o + s[..., None] * d
    seen = (disc > 0) & (np.abs(hit[..., 2]) < 0.05)
    shade = 0.5 + 0.4 * np.sin(6 * np.arctan2(hit[..., 1], hit[..., 0]))
    rgb = np.stack([shade, 0.8 * shade, np.full_like(shade, 0.2)], axis=-1)
    rgb[~seen] = 0.3
    points = np.where(seen[..., None], s[..., None] * rays, np.nan)
    return np.round(rgb * 255).astype(np.uint8), points


def test_photometric_residual_holds_a_turn_about_a_symmetry_axis_and_leaves_a_flat_fit_alone():
    camera = np.array([[300.0, 0.0, 79.5], [0.0, 300.0, 59.5], [0.0, 0.0, 1.0]])
    # axis along the image's rows, 0.6 m away; the measured cylinder is turned 6 degrees about its axis
    at = np.eye(4)
    at[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    at[:3, 3] = [0.0, 0.0, 0.6]
    truth = at @ turn_z(6.0)
    rgb, points = _imaged_striped_cylinder(truth, camera, 120, 160)
    seen = np.isfinite(points[..., 2])
    target = points[seen]
    target_normals = image_normals(points, seen)[seen]
    model, model_normals, model_rgb = _striped_cylinder(3.0, 0.0)
    front = ((model_normals @ at[:3, :3].T) * (model @ at[:3, :3].T + at[:3, 3])).sum(axis=1) < 0
    model, model_rgb = model[front], model_rgb[front]
    # unblurred: these model intensities are exact, not means over voxels (blurred by 1 px the fit stops 1.9 deg short)
    photometric = Photometric(model_rgb.mean(axis=1), IntensityImage.of(rgb, camera, 0.0), weight=0.01, huber=0.05)

    def turn_error_deg(pose: np.ndarray) -> float:
        d = pose[:3, :3].T @ truth[:3, :3]
        return float(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))

    depth_only = icp_to_segment(model, at, target, target_normals, iterations=30, gate_m=0.03, point_weight=0.3)
    textured = icp_to_segment(model, at, target, target_normals, iterations=30, gate_m=0.03, point_weight=0.3, photometric=photometric)
    assert turn_error_deg(depth_only.pose) > 5.0  # nothing in the depth says it turned
    assert turn_error_deg(textured.pose) < 1.0
    assert np.abs(textured.pose[:3, 3] - truth[:3, 3]).max() < 1e-3

    # an untextured model (one intensity, a flat image) adds no gradient: the depth-only fit, to the bit
    flat = Photometric(np.full(len(model), 0.5), IntensityImage.of(np.full_like(rgb, 127), camera, 1.0), weight=0.01, huber=0.05)
    untextured = icp_to_segment(model, at, target, target_normals, iterations=30, gate_m=0.03, point_weight=0.3, photometric=flat)
    np.testing.assert_array_equal(untextured.pose, depth_only.pose)


def test_object_model_colours_are_each_voxels_mean_weighted_by_observations():
    model = ObjectModel(voxel_m=0.01, min_views=1, coloured=True)
    up = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    model.add(np.array([[0.001, 0.001, 0.001], [0.5, 0.5, 0.5]]), up, weight=3, colours=np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    model.add(np.array([[0.002, 0.002, 0.002]]), up[:1], colours=np.array([[0.0, 1.0, 0.0]]))
    model.rebuild()
    order = np.argsort(model.points[:, 0])
    np.testing.assert_allclose(model.colours[order], [[0.75, 0.25, 0.0], [0.0, 0.0, 1.0]])  # (3 red + 1 green) / 4


def test_object_model_keeps_voxels_seen_often_enough():
    model = ObjectModel(voxel_m=0.01, min_views=2)
    up = np.array([[0.0, 0.0, 1.0]])
    model.add(np.array([[0.001, 0.001, 0.001]]), up)
    model.rebuild()
    assert len(model) == 0  # one observation < min_views
    model.add(np.array([[0.009, 0.002, 0.003]]), up)  # same voxel
    model.add(np.array([[0.5, 0.5, 0.5], [np.nan, 0.0, 0.0]]), np.array([[1.0, 0, 0], [1.0, 0, 0]]), weight=2)
    model.rebuild()
    assert np.allclose(np.sort(model.points, axis=0), [[0.005, 0.005, 0.005], [0.505, 0.505, 0.505]])  # voxel centres
    assert np.allclose(model.normals[np.argmin(model.points[:, 0])], [0, 0, 1])


def test_lexicographic_codes_order_rows_as_numpy_does_and_give_up_beyond_their_range():
    keys = np.array([[0, 0, 1], [-1, 5, 0], [0, -3, 7], [0, 0, 1], [-1, 4, 9]], np.int64)
    codes = lexicographic_codes(keys)
    # shifted by the minimum (-1, -3, 0): rows become (1,3,1), (0,8,0), (1,0,7), (1,3,1), (0,7,9)
    assert codes[0] == (1 << 42) | (3 << 21) | 1 and codes[0] == codes[3]
    np.testing.assert_array_equal(np.argsort(codes, kind="stable"), [4, 1, 2, 0, 3])  # (-1,4,9) < (-1,5,0) < (0,-3,7) < (0,0,1)
    assert lexicographic_codes(np.array([[0, 0, 0], [0, 1 << 21, 0]], np.int64)) is None
    assert lexicographic_codes(np.zeros((0, 3), np.int64)) is None


@pytest.mark.parametrize("spread", [0.05, 1e5])  # 1e5 m: beyond the codes' range at 1 cm, numpy's row sort instead
def test_object_model_voxels_are_those_of_numpys_row_unique(spread):
    rng = np.random.default_rng(1)
    model = ObjectModel(voxel_m=0.01, min_views=1)
    batches = [rng.uniform(-0.05, 0.05, (500, 3)) for _ in range(3)]
    batches[1][0] = [spread, 0.0, -spread]
    normals = np.tile([0.0, 0.0, 1.0], (500, 1))
    for points in batches:
        model.add(points, normals)
    model.rebuild()
    keys = np.floor(np.concatenate(batches) / 0.01).astype(np.int64)
    expected, counts = np.unique(keys, axis=0, return_counts=True)
    np.testing.assert_allclose(model.points, (expected + 0.5) * 0.01)
    np.testing.assert_array_equal(model._counts, counts)


def test_seeds_of_discovery_and_of_the_oracle_point_at_their_masks():
    from types import SimpleNamespace

    import zarr

    from pickscan_tasks.tracking import read_seeds

    root = zarr.open_group(zarr.storage.MemoryStore(), mode="w")
    root.create_group("best_frames").attrs["interactions"] = [{"id": 3, "start": 10, "end": 40, "best_frame": 22, "stable": False, "iou": 0.5}]
    root.create_group("oracle_seeds").attrs["seeds"] = [{"id": 0, "object": 7, "name": "mug", "interaction_ids": [0, 2], "start": 5, "end": 9, "best_frame": 6, "visible_px": 80}]
    store = SimpleNamespace(root=root)
    # discovery: the candidate mask at the best frame; the oracle: its own row of oracle_seeds/mask
    assert read_seeds(store, "best_frames") == [{"id": 3, "start": 10, "end": 40, "best_frame": 22, "stable": False, "iou": 0.5, "mask": ["candidates/mask", 22]}]
    assert read_seeds(store, "oracle_seeds") == [{"id": 0, "start": 5, "end": 9, "best_frame": 6, "stable": True, "iou": None, "mask": ["oracle_seeds/mask", 0]}]
    with pytest.raises(ValueError, match="'candidates' is not a seed step"):
        read_seeds(store, "candidates")


def test_largest_cluster_follows_chains_of_neighbours():
    chain = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0]])  # 1 cm steps: one piece
    apart = np.array([[0.10, 0, 0], [0.10, 0.01, 0]])  # 7 cm from the chain's end
    assert largest_cluster(np.concatenate([apart, chain]), link_m=0.015).tolist() == [2, 3, 4, 5]
    assert largest_cluster(chain, link_m=0.005).size == 1  # no links: one point is the largest piece
    assert largest_cluster(np.zeros((0, 3)), link_m=0.015).size == 0


def _colour_case() -> tuple[np.ndarray, np.ndarray]:
    """A 14x14 image: a red 6x6 square (rows and columns 3..8) and a red 2x2 blob (rows 11..12, columns
    11..12) on a beige ground; and the square's true mask."""
    rgb = np.zeros((14, 14, 3), np.uint8)
    rgb[:] = WALL_RGB
    rgb[3:9, 3:9] = OBJECT_RGB
    rgb[11:13, 11:13] = OBJECT_RGB
    truth = np.zeros((14, 14), bool)
    truth[3:9, 3:9] = True
    return rgb, truth


def test_grow_by_colour_takes_the_outline_back_and_nothing_apart():
    rgb, truth = _colour_case()
    none = np.zeros_like(truth)
    colours = learn_object_colours(rgb, truth, none, (2, 4), bins=32)
    inner = np.zeros_like(truth)
    inner[4:8, 4:8] = True  # the depth missed the square's outline
    inner[5, 5] = False  # and one pixel inside it
    assert (grow_by_colour(inner, rgb, none, colours, ring_px=2, min_log_odds=0.5) == truth).all()  # the blob is 3 px away
    excluded = np.zeros_like(truth)
    excluded[3, 3:9] = True  # an arm over the top row
    assert (grow_by_colour(inner, rgb, excluded, colours, ring_px=2, min_log_odds=0.5) == (truth & ~excluded)).all()
    filled = inner.copy()
    filled[5, 5] = True
    assert (grow_by_colour(inner, rgb, none, colours, ring_px=0, min_log_odds=0.5) == filled).all()  # no growth, holes filled
    assert learn_object_colours(rgb, none, none, (2, 4), bins=32) is None  # no object sample


def test_the_hand_is_among_the_surroundings_of_the_colour_model():
    # a shaded finger has a colour the object shows too (a dark stripe); where the arm mask misses it, it
    # must not join the object
    shade = (150, 100, 80)
    rgb, truth = _colour_case()
    rgb[3:9, 5] = shade  # the object's dark stripe: 6 of its 36 pixels
    arm = np.zeros_like(truth)
    arm[2:10, 10:13] = True
    rgb[arm] = shade
    colours = learn_object_colours(rgb, truth, arm, (2, 4), bins=32)
    frame = rgb.copy()
    frame[3:9, 9] = shade  # a finger against the object's right side that the arm mask missed
    grown = grow_by_colour(truth, frame, np.zeros_like(truth), colours, ring_px=2, min_log_odds=0.5)
    assert (grown == truth).all()


def test_held_by_colour_is_the_moved_object_coloured_piece_at_the_hand():
    rgb, truth = _colour_case()
    none = np.zeros_like(truth)
    colours = learn_object_colours(rgb, truth, none, (2, 4), bins=32)
    arm = np.zeros_like(truth)
    arm[3:9, 10:12] = True  # a hand 2 px right of the square
    moved = np.ones_like(truth)
    held = held_by_colour(rgb, moved, arm, arm, colours, reach_px=2, min_log_odds=0.5)
    assert (held == truth).all()  # the blob at rows 11..12 touches no hand
    still = moved.copy()
    still[3:9, 3:6] = False  # the left half is where the initial scene saw it
    assert (held_by_colour(rgb, still, arm, arm, colours, reach_px=2, min_log_odds=0.5) == (truth & still)).all()
    assert not held_by_colour(rgb, moved, none, none, colours, reach_px=2, min_log_odds=0.5).any()  # no hand, nothing held
    hand = arm.copy()
    hand[6:] = False  # the arm from row 6 down is forearm: the hand above still touches the square
    assert (held_by_colour(rgb, moved, arm, hand, colours, reach_px=2, min_log_odds=0.5) == truth).all()
    hand[:] = False
    hand[0:2, 10:12] = True  # the hand above the square's rows: the square touches only the forearm
    assert not held_by_colour(rgb, moved, arm, hand, colours, reach_px=1, min_log_odds=0.5).any()


def test_in_front_of_is_nearer_than_the_masks_nearest_by_the_margin_beyond_the_bleed():
    depth = np.full((7, 12), 1.0, np.float32)
    mask = np.zeros((7, 12), bool)
    mask[2:5, 1:4] = True  # 9 pixels at 1.0 m: the 5th percentile is 1.0
    depth[:, 6] = 0.90  # 10 cm nearer, 3 px beyond the mask's edge
    depth[:, 8] = 0.97  # 3 cm nearer: within the 5 cm margin
    depth[:, 4] = 0.50  # next to the mask, where an occluder's depth bleeds over the outline
    depth[0, 10] = np.nan
    expected = np.zeros_like(mask)
    expected[:, 6] = True
    expected[[0, 6], 4] = True  # the 1-px bleed around the mask covers rows 1..5 of column 4
    assert (in_front_of(mask, depth, margin_m=0.05, bleed_px=1) == expected).all()
    expected[:, 4] = False  # a 2-px bleed covers all its rows
    assert (in_front_of(mask, depth, margin_m=0.05, bleed_px=2) == expected).all()
    no_depth = depth.copy()
    no_depth[mask] = np.nan
    assert not in_front_of(mask, no_depth, margin_m=0.05, bleed_px=1).any()


def _arm_colours(scores: dict[tuple[int, int, int], float]) -> ColourModel:
    """An arm colour model giving each listed RGB colour its log-odds and every other colour -5."""
    log_odds = np.full(LUMA_BINS * 32 * 32, -5.0, np.float32)
    for rgb, value in scores.items():
        log_odds[colour_bins(np.array([rgb], np.uint8), 32)[0]] = value
    return ColourModel(log_odds, 32)


class _OneFrameVideo:
    """A VideoSource stand-in whose every frame is ``frame``."""

    def __init__(self, frame: Frame, arm_colours: ColourModel | None) -> None:
        self._frame, self.arm_colours = frame, arm_colours

    def frame(self, t: int) -> Frame:
        return self._frame


def test_the_hand_is_told_from_the_object_by_colour():
    skin, finger, red, lit = (200, 150, 120), (150, 100, 80), (180, 30, 30), (230, 170, 160)
    arm_model = _arm_colours({skin: 2.0, finger: 1.0, red: -3.0, lit: 1.0})
    rgb = np.zeros((H, W, 3), np.uint8)
    arm = np.zeros((H, W), bool)
    arm[20:30, 40:44] = True  # the arm mask: skin, and a finger it caught
    rgb[20:30, 40:44] = skin
    rgb[28:30, 40:44] = finger
    candidate = np.zeros((H, W), bool)
    candidate[18:32, 28:40] = True  # the object (red, its lit corner) and fingers the arm mask missed
    rgb[18:32, 28:40] = red
    rgb[18:21, 28:31] = lit
    rgb[22:28, 34:40] = finger  # as common in the seed as in the arm mask: without the seed's cleaning, the object's
    rgb[2:5, 40:44] = finger  # finger-coloured, but further than hand_reach_px from the arm
    frame = Frame(depth=None, arm=arm, candidate=candidate, distance=None, camera=None, rgb=rgb)
    seed = TrackSeed(id=0, start=0, end=3, best_frame=1, mask=candidate)
    tracker = _tracker(hand_reach_px=6, hand_arm_log_odds=0.5, hand_log_odds=0.0)
    colours = tracker._hand_colours(_OneFrameVideo(frame, arm_model), seed, None)
    hand = tracker._hand(frame, colours)
    expected = np.zeros((H, W), bool)
    expected[22:28, 34:40] = True  # arm-coloured (1.0 > 0.5) and, against the seed's non-arm-coloured pixels, the hand's
    expected[20:30, 40:44] = True  # the arm mask's own pixels (no object's anyway)
    assert (hand == expected).all()
    # the lit corner is arm-coloured too, but the arm mask never shows it: as much the object's as the hand's (0)
    assert not hand[18:21, 28:31].any()
    assert tracker._hand_colours(_OneFrameVideo(frame, None), seed, None) is None  # no arm colour model (gt, onnx)
    assert not tracker._hand(frame, None).any()


def test_what_the_hand_holds_is_at_the_hands_depth():
    rgb, truth = _colour_case()
    colours = learn_object_colours(rgb, truth, np.zeros_like(truth), (2, 4), bins=32)
    arm = np.zeros_like(truth)
    arm[3:9, 10:12] = True  # the hand, right of the square, at 0.5 m
    depth = np.full(truth.shape, 2.0, np.float32)  # a wall behind, off the initial scene like the held object
    depth[arm] = 0.5
    depth[truth] = 0.6
    frame = rgb.copy()
    frame[9:14, 10:14] = frame[5, 5]  # object-coloured wall right below the hand
    moved_everywhere = np.full(truth.shape, 1.0, np.float16)
    f = Frame(depth=depth, arm=arm, candidate=np.zeros_like(truth), distance=moved_everywhere, camera=None, rgb=frame)
    tracker = _tracker(arm_dilation_px=0, held_reach_px=2, colour_min_log_odds=0.5, min_mask_px=1, hand_band=1.0)
    wall = np.zeros_like(truth)
    wall[9:14, 10:14] = True
    assert (tracker._held(None, f, colours, None) == truth).all()  # the wall, 1.5 m behind the hand, is not held
    assert (_tracker(arm_dilation_px=0, held_reach_px=2, colour_min_log_odds=0.5, min_mask_px=1, hand_band=1.0, held_depth_m=2.0)._held(None, f, colours, None) == truth | wall).all()
    # the candidate blob at the fingertips can take in the unseen wall too: it keeps the hand's depth
    f.candidate = truth | wall
    assert (tracker._with_candidate(f, None, None) == truth).all()
    f.depth = np.where(arm, np.nan, depth).astype(np.float32)  # a hand without depth: nothing to compare with
    assert (tracker._with_candidate(f, None, None) == truth | wall).all()



class _IntrinsicsVideo:
    """A VideoSource stand-in with intrinsics and size only."""

    def __init__(self, K: np.ndarray, h: int, w: int) -> None:
        self.K, self.h, self.w = K, h, w


def test_a_held_piece_on_what_rests_beside_the_object_is_not_held():
    rgb, truth = _colour_case()
    colours = learn_object_colours(rgb, truth, np.zeros_like(truth), (2, 4), bins=32)
    arm = np.zeros_like(truth)
    arm[3:9, 10:12] = True  # the hand, right of the square
    neighbour = np.zeros_like(truth)
    neighbour[9:13, 10:14] = True  # an object of its colour resting below the hand (and the blob), 16 pixels
    rgb[neighbour] = OBJECT_RGB
    depth = np.full(truth.shape, 0.55, np.float32)
    f = Frame(depth=depth, arm=arm, candidate=np.zeros_like(truth), distance=np.full(truth.shape, 1.0, np.float16), camera=np.eye(4), rgb=rgb)
    video = _IntrinsicsVideo(np.array([[20.0, 0.0, 6.5], [0.0, 20.0, 6.5], [0.0, 0.0, 1.0]]), 14, 14)
    points = camera_points(depth, video.K)

    def resting(rows: slice) -> ObjectModel:
        """The world points (camera = world) of the neighbour's pixels in ``rows``."""
        seen = np.zeros_like(truth)
        seen[rows] = neighbour[rows]
        model = ObjectModel(0.001, 1)
        model.add(points[seen].astype(np.float64), np.tile([0.0, 0.0, -1.0], (int(seen.sum()), 1)))
        model.rebuild()
        return model

    tracker = _tracker(arm_dilation_px=0, held_reach_px=2, colour_min_log_odds=0.5, min_mask_px=1, hand_band=1.0)
    assert (tracker._held(video, f, colours, None) == truth | neighbour).all()  # nothing known beside it: both held
    assert (tracker._held(video, f, colours, resting(slice(9, 13))) == truth).all()
    assert (tracker._held(video, f, colours, resting(slice(9, 11))) == truth).all()  # 8 of its 16 pixels on it
    assert (tracker._held(video, f, colours, resting(slice(9, 10))) == truth | neighbour).all()  # 4 of 16: below 0.5
    far = ObjectModel(0.001, 1)
    far.add(points[neighbour].astype(np.float64) + [0.0, 0.0, 0.05], np.tile([0.0, 0.0, -1.0], (16, 1)))
    far.rebuild()
    assert (tracker._held(video, f, colours, far) == truth | neighbour).all()  # 5 cm behind: not its surface

# ------------------------------------------------------------------ resting places from per-point view states
# states: rows are frames in time order, columns points; 1 seen on the point, -1 seen through it, 0 not seen


def _tracker(**overrides) -> GeometricTracker:
    return GeometricTracker(TrackingParams(**overrides), rho_m=0.02)


def test_nearest_piece_prefers_a_large_piece_near_the_centre_to_the_largest():
    from pickscan_tasks.tracking import ObjectModel

    def place(points: np.ndarray) -> ObjectModel:
        m = ObjectModel(0.001, 1)
        m.add(points, np.tile([0.0, 0.0, 1.0], (len(points), 1)))
        m.rebuild()
        return m

    line = lambda x0, n: np.stack([x0 + 0.01 * np.arange(n), np.zeros(n), np.zeros(n)], axis=1)  # noqa: E731
    # a 10-point piece from x = 0.3 m, a 6-point piece from 0, a 2-point piece at -0.1 m; the centre is at 0
    points = np.concatenate([line(0.3, 10), line(0.0, 6), line(-0.1, 2)])
    centre = np.zeros(3)
    # 6 >= 0.5 * 10 competes and is nearest; the 2-point piece is too small to compete
    assert len(_tracker()._nearest_piece([(place(points), centre, None)], 0.5)) == 6
    # only the largest competes (the place after: fraction 1)
    assert len(_tracker()._nearest_piece([(place(points), centre, None)], 0.7)) == 10
    # everything competes: with the centre at x = -0.08 m the 2-point piece (0.01 m) beats the 6-point one (0.08 m)
    assert len(_tracker()._nearest_piece([(place(points), np.array([-0.08, 0, 0]), None)], 0.0)) == 2
    # over two places the piece nearest to its own place's centre wins: 10 points at 0 m beat 6 at 0.028 m
    assert len(_tracker()._nearest_piece([(place(points), np.array([-0.02, 0.02, 0]), None), (place(line(0.3, 10)), np.array([0.3, 0, 0]), None)], 0.0)) == 10
    assert _tracker()._nearest_piece([(place(np.zeros((0, 3))), centre, None)], 0.5) is None


def test_only_pieces_of_the_objects_colour_compete_for_the_place_after_if_any_is():
    from pickscan_tasks.tracking import ObjectModel

    red, yellow = np.array([200, 30, 30], np.uint8), np.array([220, 200, 40], np.uint8)
    colours = ColourModel.learn(np.tile(red, (50, 1)), np.tile(yellow, (50, 1)), 8)  # the object red, around it yellow
    place = ObjectModel(0.001, 1, coloured=True)
    line = lambda x0, n: np.stack([x0 + 0.01 * np.arange(n), np.zeros(n), np.zeros(n)], axis=1)  # noqa: E731
    # a red 4-point piece (one point yellow: 3/4 of the object's colour) and a yellow 10-point one (the next
    # object lifted into view); the place after takes the largest piece (fraction 1)
    rgb = np.concatenate([np.tile(red / 255.0, (3, 1)), [yellow / 255.0], np.tile(yellow / 255.0, (10, 1))])
    place.add(np.concatenate([line(0.0, 4), line(0.3, 10)]), np.tile([0.0, 0.0, 1.0], (14, 1)), colours=rgb)
    place.rebuild()
    tracker = _tracker(place_colour_fraction=0.5)
    chosen = tracker._nearest_piece([(place, np.zeros(3), None)], 1.0, colours)
    assert len(chosen) == 4 and chosen.points[:, 0].max() < 0.05
    np.testing.assert_allclose(np.sort(chosen.colours[:, 1]), np.sort(rgb[:4, 1]))  # the subset keeps its colours
    assert len(tracker._nearest_piece([(place, np.zeros(3), None)], 1.0)) == 10  # no colours: the largest
    # 3/4 of the red piece's points are red: asked for more, no piece qualifies and all compete again
    assert len(_tracker(place_colour_fraction=0.8)._nearest_piece([(place, np.zeros(3), None)], 1.0, colours)) == 10


def test_the_piece_vanishing_most_clearly_wins_over_a_nearer_one():
    from pickscan_tasks.tracking import ObjectModel

    place = ObjectModel(0.001, 1)
    line = lambda x0, n: np.stack([x0 + 0.01 * np.arange(n), np.zeros(n), np.zeros(n)], axis=1)  # noqa: E731
    place.add(np.concatenate([line(0.0, 6), line(0.3, 8)]), np.tile([0.0, 0.0, 1.0], (14, 1)))
    place.rebuild()
    # the 6-point piece at the centre is a neighbour seen through now and then (0.6), the 8 points 30 cm off
    # were seen through in every view (1.0): the object's place, although the track starts farther from it
    strength = np.where(place.points[:, 0] < 0.2, 0.6, 1.0)
    chosen = _tracker()._nearest_piece([(place, np.zeros(3), strength)], 0.5)
    assert len(chosen) == 8 and chosen.points[:, 0].min() > 0.29
    # equal strengths: the nearest
    assert len(_tracker()._nearest_piece([(place, np.zeros(3), np.ones(14))], 0.5)) == 6


def test_vanished_points_are_seen_through_from_the_first_time_they_are():
    states = np.array([
        [1, 1, 1, -1],
        [-1, 1, -1, 0],
        [-1, 1, 1, 1],
        [-1, -1, 1, 1],
    ], np.int8)
    # 0: through 3 of 3 from frame 1; 1: through once; 2: through 1 of 3 (then on twice); 3: through 1 of 3
    vanished, strength = _tracker(vanish_min_frames=2, vanish_fraction=0.5)._vanishing(states)
    assert vanished.tolist() == [True, False, False, False]
    np.testing.assert_allclose(strength, [1.0, 1.0, 1 / 3, 1 / 3])
    assert _tracker(vanish_min_frames=1, vanish_fraction=0.3)._vanishing(states)[0].tolist() == [True, True, True, True]
    assert _tracker(vanish_min_frames=1, vanish_fraction=0.5)._vanishing(np.zeros((3, 2), np.int8))[1].tolist() == [0.0, 0.0]  # never seen


def test_still_there_needs_the_last_view_on_and_no_flicker():
    states = np.array([
        [1, 1, 1, 0, 1],
        [1, -1, 1, 0, -1],
        [1, 0, -1, 0, 1],
        [0, 0, 1, 0, 1],
        [1, 0, 0, 0, 1],
    ], np.int8)
    # 0: steady on; 1: last seen through (taken earlier); 2: on at its last view, through 1 of 4 views;
    # 3: never seen; 4: on at its last view, through 1 of 5 views
    on_scene = np.zeros(5, bool)
    assert _tracker(flicker_fraction=0.2)._still_there(states, 0, on_scene).tolist() == [True, False, False, False, True]
    assert _tracker(flicker_fraction=0.25)._still_there(states, 0, on_scene).tolist() == [True, False, True, False, True]
    # none of them is seen through before it is first seen on: off the initial scene changes nothing
    assert _tracker(flicker_fraction=0.2)._still_there(states, 0, ~on_scene).tolist() == [True, False, False, False, True]


def test_still_there_counts_a_put_down_from_its_first_view_on():
    states = np.array([
        [-1, -1, -1, -1],
        [-1, -1, 0, -1],
        [1, -1, 1, -1],
        [1, 1, 1, 1],
        [1, 1, -1, 1],
        [1, 1, 1, 1],
    ], np.int8)
    # 0: empty twice, then on for 4 frames; 1: empty 3 times, on for the last 3; 2: empty once, on 3 of 4
    # views since (through 1 of 4); 3: empty three times, on 3 of 3 views since frame 3
    off = np.ones(4, bool)
    assert _tracker(flicker_fraction=0.2)._still_there(states, 0, off).tolist() == [True, True, False, True]
    assert _tracker(flicker_fraction=0.25)._still_there(states, 0, off).tolist() == [True, True, True, True]
    # put down for less than 4 frames before the window ends: the hand reaching in, not an object
    assert _tracker(flicker_fraction=0.25)._still_there(states, 4, off).tolist() == [True, False, True, False]
    # on the initial scene a point first seen through is a neighbour's outline: every view counts
    assert _tracker(flicker_fraction=0.25)._still_there(states, 0, ~off).tolist() == [False, False, False, False]


def test_arrived_points_are_new_with_the_put_down():
    after = np.array([
        [-1, 1, -1, 1, 1, 0],
        [-1, 1, -1, 1, -1, 1],
        [1, 1, -1, 1, -1, 1],
        [1, 1, 1, 1, -1, 1],
        [1, 1, 1, 1, -1, 1],
    ], np.int8)
    before = np.array([
        [-1, -1, -1, 1, -1, 0],
        [0, -1, -1, 0, -1, 0],
    ], np.int8)
    # 0: empty in frames 0-1 (within 2), then on: the put-down; 1: on from the start, room before: arrived;
    # 2: still empty at frame 2, after the first 2 frames: a later arrival; 3: on before too: rested there
    # already; 4: on at once, taken again later: arrived all the same; 5: never seen before: scenery
    assert _tracker()._arrived(after, before, within=2).tolist() == [True, True, False, False, True, False]
    # seen empty in frame 1, past a 1-frame allowance: 0 arrives too late; with 3 frames 2 arrives in time
    assert _tracker()._arrived(after, before, within=1).tolist() == [False, True, False, False, True, False]
    assert _tracker()._arrived(after, before, within=3).tolist() == [True, True, True, False, True, False]


def test_responsible_interaction_is_the_first_not_yet_ended():
    members = [{"id": 4, "start": 10, "end": 20}, {"id": 7, "start": 50, "end": 60}]
    assert _responsible(members, np.array([0, 20, 21, 60, 99])).tolist() == [0, 0, 1, 1, 1]


# ------------------------------------------------------------------ a whole track on a hand-made scene

FPS, T, START, END, BEST = 10.0, 70, 24, 38, 31
SQUARE = 0.05  # half-width of the object's front face, metres
WALL_Z, OBJECT_Z = 1.0, 0.5
OBJECT_RGB, WALL_RGB = (200, 30, 30), (180, 150, 110)


def _object_offset(t: int) -> float:
    """Height of the object: it rests, is lifted 15 cm during the interaction, then rests there."""
    return 0.15 * float(np.clip((t - START) / (END - START), 0.0, 1.0))


def _camera(t: int) -> np.ndarray:
    """The camera looks along +z; after the interaction it pans 0.6 m sideways, leaving the object behind."""
    pose = np.eye(4)
    pose[0, 3] = 0.6 * float(np.clip((t - 50) / 12, 0.0, 1.0))
    return pose


class _Scene:
    """A VideoSource stand-in: a square slab (the object) in front of a wall; no arm. The candidate mask is the
    object during the interaction; the distance to the initial scene is large wherever the object is not at
    its first place."""

    K, num_frames, h, w, chunk, fps = K, T, H, W, 16, FPS
    table_plane = None  # no table under the wall scene
    arm_colours = None  # no arm, no arm colour model

    def __init__(self) -> None:
        self.cameras = np.stack([_camera(t) for t in range(T)])

    def plane_xy(self, t: int, z: float = OBJECT_Z) -> tuple[np.ndarray, np.ndarray]:
        """(h,w) world x and y where frame ``t``'s pixel rays meet the plane at depth ``z`` (metres)."""
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        return (u - K[0, 2]) / K[0, 0] * z + self.cameras[t][0, 3], (v - K[1, 2]) / K[1, 1] * z

    def truth(self, t: int) -> np.ndarray:
        x, y = self.plane_xy(t)
        return (np.abs(x) <= SQUARE) & (np.abs(y + _object_offset(t)) <= SQUARE)  # y points down: lifted = -y

    def scene_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance to the initial scene: the wall's plane, or the object's front face at its first place."""
        x, y, z = points.T
        to_face = np.linalg.norm(np.stack([np.maximum(np.abs(x) - SQUARE, 0), np.maximum(np.abs(y) - SQUARE, 0), z - OBJECT_Z]), axis=0)
        return np.minimum(np.abs(z - WALL_Z), to_face)

    def kept(self, frames, names=("depth", "arm")):
        """The frames are made when asked for: nothing to keep."""
        return contextlib.nullcontext()

    def frame(self, t: int) -> Frame:
        obj = self.truth(t)
        depth = np.where(obj, OBJECT_Z, WALL_Z).astype(np.float32)
        moved = obj & (t >= START)
        return Frame(
            depth=depth,
            arm=np.zeros((H, W), bool),
            candidate=obj & (START <= t <= END),
            distance=np.where(moved, 0.5, 0.0).astype(np.float16),
            camera=self.cameras[t],
            rgb=np.where(obj[..., None], OBJECT_RGB, WALL_RGB).astype(np.uint8),
        )


def test_tracks_an_object_lifted_put_down_and_left_out_of_view():
    scene = _Scene()
    masks = np.zeros((T, H, W), bool)

    def write(a: int, m: np.ndarray) -> None:
        assert a % scene.chunk == 0  # chunk-aligned writes
        masks[a : a + len(m)] = m

    params = TrackingParams(place_window_s=1.0)
    poses = GeometricTracker(params, rho_m=0.02).track(scene, TrackSeed(id=0, start=START, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate), write)
    truth = np.stack([scene.truth(t) for t in range(T)])
    visible = truth.reshape(T, -1).sum(axis=1) >= 20
    inter = (masks & truth).reshape(T, -1).sum(axis=1)
    union = (masks | truth).reshape(T, -1).sum(axis=1)
    iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
    assert iou[visible].min() >= 0.9  # measured 1.00 on this noiseless scene
    gone = truth.reshape(T, -1).sum(axis=1) == 0
    assert gone[-5:].all() and not masks[gone].any()  # out of view: empty, not wrong
    # the object frame: origin at the best frame's centroid, axes parallel to the world's
    centroid = np.array([0.0, -_object_offset(BEST), OBJECT_Z])
    assert np.allclose(poses[BEST][:3, :3], np.eye(3)) and np.abs(poses[BEST][:3, 3] - centroid).max() < 2e-3
    lifted = poses[END][:3, 3] - poses[START][:3, 3]
    assert lifted == pytest.approx([0.0, -0.15, 0.0], abs=0.01)  # tracked through the interaction (measured -0.154)


def _track(scene: _Scene, seed: TrackSeed, params: TrackingParams) -> tuple[np.ndarray, np.ndarray]:
    """(T,h,w) masks and the per-frame IoU with the truth (1 where both are empty)."""
    masks = np.zeros((T, H, W), bool)

    def write(a: int, m: np.ndarray) -> None:
        masks[a : a + len(m)] = m

    GeometricTracker(params, rho_m=0.02).track(scene, seed, write)
    truth = np.stack([scene.truth(t) for t in range(T)])
    union = (masks | truth).reshape(T, -1).sum(axis=1)
    return masks, np.where(union > 0, (masks & truth).reshape(T, -1).sum(axis=1) / np.maximum(union, 1), 1.0)


def test_a_detected_span_starting_before_the_lift_keeps_the_resting_mask():
    # discovery opened the interaction 6 frames before the hand lifts the object: no candidate and no motion
    # there, so no pose; the object still rests in its place and its mask must not be empty
    scene = _Scene()
    _, iou = _track(scene, TrackSeed(id=0, start=START - 6, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate), TrackingParams(place_window_s=1.0))
    assert iou[START - 6 : START].min() >= 0.9  # measured 1.00; empty masks (0.00) before the fallback


class _PeekingScene(_Scene):
    """The camera looks 0.27 m to the side from frame 8 until the interaction: the object is half out of the
    image in the seconds before the hand takes it, in full view before that."""

    def __init__(self) -> None:
        super().__init__()
        self.cameras[8:START, 0, 3] += 0.27


def test_the_resting_place_is_learnt_from_the_whole_rest_not_only_the_last_seconds():
    scene = _PeekingScene()
    seed = TrackSeed(id=0, start=START, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate)
    _, iou = _track(scene, seed, TrackingParams())
    assert iou[:8].min() >= 0.9  # measured 1.00
    _, iou_short = _track(scene, seed, TrackingParams(place_window_s=1.0, colour_ring_px=0))
    assert iou_short[:8].max() < 0.7  # the part seen in the last second only (measured 0.42 without colour)


class _FlickeringNeighbourScene(_Scene):
    """A second slab stands 1.5 cm beside the object, never moved; every 4th frame its depth drops out to the
    wall behind (as a table's depth does now and then at a grazing angle)."""

    def neighbour(self, t: int) -> np.ndarray:
        x, y = self.plane_xy(t)
        return (x >= SQUARE + 0.015) & (x <= SQUARE + 0.04) & (np.abs(y) <= SQUARE)

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        if t % 4:
            f.depth[self.neighbour(t)] = OBJECT_Z
        return f


def test_a_neighbour_seen_through_now_and_then_is_not_part_of_the_resting_place():
    scene = _FlickeringNeighbourScene()
    masks, iou = _track(scene, TrackSeed(id=0, start=START, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate), TrackingParams())
    solid = [t for t in range(START) if t % 4]
    assert not any((masks[t] & scene.neighbour(t)).any() for t in solid)
    assert iou[solid].min() >= 0.9  # measured 1.00


class _MixedOutlineScene(_Scene):
    """The object's outline pixels (one pixel wide) carry the wall's depth, as mixed pixels at a silhouette do."""

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        obj = self.truth(t)
        outline = obj & ~ndimage.binary_erosion(obj)
        f.depth[outline] = WALL_Z
        f.distance[outline] = 0.0
        return f


def test_the_outline_without_depth_is_taken_back_by_colour():
    scene = _MixedOutlineScene()
    seed = TrackSeed(id=0, start=START, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate)
    resting = [t for t in range(T) if not START <= t <= END and scene.truth(t).sum() >= 100]  # in full view
    _, iou = _track(scene, seed, TrackingParams(place_window_s=1.0))
    assert iou[resting].min() >= 0.9  # measured 1.00
    _, depth_only = _track(scene, seed, TrackingParams(place_window_s=1.0, colour_ring_px=0))
    assert depth_only[resting].max() < 0.9  # the outline missed


def _hand_right_of(obj: np.ndarray) -> np.ndarray:
    """A 5-pixel-wide hand touching the right side of the object's silhouette, over its rows."""
    hand = np.zeros_like(obj)
    if obj.any():
        right = np.flatnonzero(obj.any(axis=0)).max()
        hand[obj.any(axis=1), right + 1 : right + 6] = True
    return hand


def _paint_hand(f: Frame, hand: np.ndarray) -> Frame:
    """The hand in the frame: skin-coloured, 10 cm in front of the object, in the arm mask."""
    f.depth[hand] = OBJECT_Z - 0.1
    f.rgb[hand] = (224, 172, 140)
    f.arm[hand] = True
    return f


class _HandBesideScene(_Scene):
    """Before the interaction a hand (skin-coloured, 10 cm in front of the object) stands right of the
    object, touching its silhouette."""

    def hand(self, t: int) -> np.ndarray:
        obj = self.truth(t)
        return np.zeros_like(obj) if t >= START else _hand_right_of(obj)

    def frame(self, t: int) -> Frame:
        return _paint_hand(super().frame(t), self.hand(t))


def test_the_mask_reaches_the_hand_it_touches():
    # the depth mask keeps a margin from the (dilated) arm; colour takes the object's pixels back up to the arm
    scene = _HandBesideScene()
    seed = TrackSeed(id=0, start=START, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate)
    touched = [t for t in range(START) if scene.hand(t).any()]
    _, iou = _track(scene, seed, TrackingParams(place_window_s=1.0))
    assert iou[touched].min() >= 0.95  # measured 1.00
    _, depth_only = _track(scene, seed, TrackingParams(place_window_s=1.0, colour_ring_px=0))
    assert depth_only[touched].max() < 0.95


class _PushedScene(_Scene):
    """The hand, standing right of the object, pushes it 6 cm away from the camera during the interaction."""

    def depth_of_object(self, t: int) -> float:
        return OBJECT_Z + 0.06 * float(np.clip((t - START) / (END - START), 0.0, 1.0))

    def truth(self, t: int) -> np.ndarray:
        z = self.depth_of_object(t)
        x, y = self.plane_xy(t, z)
        return (np.abs(x) <= SQUARE) & (np.abs(y) <= SQUARE)

    def hand(self, t: int) -> np.ndarray:
        obj = self.truth(t)
        return _hand_right_of(obj) if START <= t <= END else np.zeros_like(obj)

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        f.depth[self.truth(t)] = self.depth_of_object(t)
        return _paint_hand(f, self.hand(t))


def test_a_detected_span_starting_late_keeps_the_object_in_the_hand():
    # discovery opened the interaction 6 frames after the push began; from 1 cm back the place is seen through
    scene = _PushedScene()
    seed = TrackSeed(id=0, start=START + 6, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate)
    late = [START + 3, START + 4, START + 5]
    _, iou = _track(scene, seed, TrackingParams(place_window_s=1.0))
    assert iou[late].min() >= 0.9  # measured 1.00
    # the in-hand track's extension past the detected start alone finds it (measured 1.00) ...
    _, extended = _track(scene, seed, TrackingParams(place_window_s=1.0, held_margin_s=0.0))
    assert extended[late].min() >= 0.9
    # ... as does the held colour margin alone; with neither the place is seen through and the mask is empty
    _, held = _track(scene, seed, TrackingParams(place_window_s=1.0, extend_s=0.0))
    assert held[late].min() >= 0.9
    _, neither = _track(scene, seed, TrackingParams(place_window_s=1.0, held_margin_s=0.0, extend_s=0.0))
    assert neither[late].max() < 0.5


class _CarriedScene(_Scene):
    """From frame 24 the hand (below the object, touching it) takes the object 20 cm sideways and 10 cm up
    within 4 frames, holds it there until frame 44 and puts it down, 20 cm beside its first place, by frame
    47."""

    @staticmethod
    def offset(t: int) -> tuple[float, float]:
        """(x, y) of the object, metres (y down: up is -y)."""
        ramp = float(np.clip((t - START) / 4, 0.0, 1.0))
        down = float(np.clip((t - 44) / 3, 0.0, 1.0))
        return 0.2 * ramp, -0.1 * ramp * (1.0 - down)

    def truth(self, t: int) -> np.ndarray:
        ox, oy = self.offset(t)
        x, y = self.plane_xy(t)
        return (np.abs(x - ox) <= SQUARE) & (np.abs(y - oy) <= SQUARE)

    def hand(self, t: int) -> np.ndarray:
        obj = self.truth(t)
        hand = np.zeros_like(obj)
        if START <= t < 47 and obj.any():
            bottom = np.flatnonzero(obj.any(axis=1)).max()
            hand[bottom + 1 : bottom + 6, obj.any(axis=0)] = True
        return hand

    def frame(self, t: int) -> Frame:
        return _paint_hand(super().frame(t), self.hand(t))


def test_the_object_stays_in_the_hand_from_the_detected_end_until_it_is_put_down():
    # discovery closed the interaction at frame 30, while the hand holds the object up beside its new place
    # for 1.4 s more; without the in-hand track's extension, the held pieces keep it until the put-down (the
    # windows that learn the places begin 1.6 s after the detected end: the hand holding the object still
    # in the air is no place)
    scene = _CarriedScene()
    seed = TrackSeed(id=0, start=START, end=30, best_frame=28, mask=scene.truth(28))
    params = dict(place_window_s=2.0, place_guard_s=1.6, extend_s=0.0)
    _, iou = _track(scene, seed, TrackingParams(**params))
    assert iou[START:56].min() >= 0.9  # measured 1.00: in the hand, put down, at its new place
    _, short = _track(scene, seed, TrackingParams(**params, held_margin_s=1.0))
    assert short[31:41].min() >= 0.9 and short[41:45].max() < 0.5  # held for 1 s only


class _RedOccluderScene(_Scene):
    """Frames 5-15: a slab of the object's colour, 25 cm in front of it, covers the right third of the object
    and 10 cm to its right (another object carried past)."""

    def occluder(self, t: int) -> np.ndarray:
        x, y = self.plane_xy(t)
        return (5 <= t <= 15) & (x >= SQUARE / 3) & (x <= SQUARE + 0.1) & (np.abs(y) <= SQUARE)

    def truth(self, t: int) -> np.ndarray:
        return super().truth(t) & ~self.occluder(t)

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        front = self.occluder(t)
        f.depth[front] = OBJECT_Z - 0.25
        f.rgb[front] = OBJECT_RGB
        return f


def test_the_colour_growth_does_not_climb_onto_an_occluder_of_the_objects_colour():
    scene = _RedOccluderScene()
    seed = TrackSeed(id=0, start=START, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate)
    passing = list(range(5, 16))
    rows = int(scene.truth(0).any(axis=1).sum())
    masks, iou = _track(scene, seed, TrackingParams())
    # only the bleed: the occluder's pixels within colour_front_bleed_px (3) of the mask (measured 36, IoU 0.73)
    assert max((masks[t] & scene.occluder(t)).sum() for t in passing) <= 3 * rows and iou[passing].min() >= 0.7
    masks, iou = _track(scene, seed, TrackingParams(colour_front_m=10.0))
    # without the depth gate the growth takes the occluder up to colour_ring_px (measured 144, IoU 0.40)
    assert min((masks[t] & scene.occluder(t)).sum() for t in passing) > 100 and iou[passing].max() < 0.5


def test_a_duplicates_poses_are_reexpressed_in_the_survivors_object_frame():
    from pickscan_tasks.tracking import _reframed

    def translation(x: float) -> np.ndarray:
        m = np.eye(4)
        m[0, 3] = x
        return m

    # one object; the survivor's frame origin sits 2 cm beside the duplicate's; it moves +1 m at frame 3
    own = np.stack([translation(0.02)] * 3 + [np.full((4, 4), np.nan)] * 2)
    other = np.stack([translation(0.0)] * 3 + [translation(1.0)] * 2)
    out = _reframed(other, own, np.array([3, 4]))
    assert np.allclose(out[:, 0, 3], 1.02)  # the survivor's origin moved with the object
    assert np.isnan(_reframed(other, np.full_like(own, np.nan), np.array([3]))).all()  # no common frame: unknown


def test_orthonormalised_poses_survive_constant_velocity_chains():
    from scipy.spatial.transform import Rotation

    from storage.geometry import invert_rigid

    def pose(rotvec, t):
        m = np.eye(4)
        m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
        m[:3, 3] = t
        return m

    def chain(fix, frames=300):
        before, prev = pose([0, 0, 0], [0, 0, 0]), pose([0.01, 0.02, 0.0], [0.001, 0.0, 0.0])
        prev[:3, :3] *= 1 + 1e-12  # the rounding error of one ICP step
        for _ in range(frames):
            before, prev = prev, (orthonormalised if fix else np.asarray)(prev @ invert_rigid(before) @ prev)
        return np.abs(prev[:3, :3].T @ prev[:3, :3] - np.eye(3)).max()

    assert not chain(fix=False) < 1  # unchecked, the drift compounds (measured: > 1 after 30 frames)
    assert chain(fix=True) < 1e-12
    # the nearest rotation of a rotation is itself; a reflection's is a proper rotation; translation is kept
    r = pose([0.3, -0.2, 0.1], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(orthonormalised(r), r, atol=1e-12)
    flipped = r.copy()
    flipped[:3, 0] *= -1
    assert np.linalg.det(orthonormalised(flipped)[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_array_equal(orthonormalised(flipped)[:3, 3], [1.0, 2.0, 3.0])


def test_holes_in_the_depth_of_an_occluder_are_not_the_objects():
    """Missing depth inside the silhouette is the object's unless its outline is more occluder than object."""
    from pickscan_tasks.tracking import _View

    h, w = 12, 16
    rendered = np.full((h, w), np.inf, np.float32)
    rendered[2:10, 2:14] = 1.0  # the object's silhouette, 1 m away
    z = np.full((h, w), 1.0, np.float32)  # its surface where seen
    z[2:10, 8:14] = 0.8  # the right half is behind an occluder 20 cm in front
    z[4:7, 10:13] = np.nan  # a hole in the occluder's depth
    z[4:6, 4:6] = np.nan  # a hole in the object's own depth
    z[0:2, 6:9] = np.nan  # a hole outside the silhouette, beside it
    points = np.dstack([np.zeros_like(z), np.zeros_like(z), z])
    view = _View(box=(slice(0, h), slice(0, w)), K=np.eye(3), rendered=rendered, points=points, arm=np.zeros((h, w), bool), candidate=np.zeros((h, w), bool), moved=np.ones((h, w), bool))
    near = np.isfinite(rendered) & (np.abs(z - 1.0) <= 0.01)
    holes = ~np.isfinite(z) & np.isfinite(rendered)
    occluded = _tracker()._occluder_holes(view, holes, near)
    assert occluded[4:7, 10:13].all() and occluded.sum() == 9  # only the occluder's hole
    # with nothing in front, no hole is taken away
    view.points = np.dstack([np.zeros_like(z), np.zeros_like(z), np.where(np.isfinite(z), 1.0, np.nan).astype(np.float32)])
    assert not _tracker()._occluder_holes(view, holes, np.isfinite(rendered) & np.isfinite(view.points[..., 2])).any()



class _PassingInFrontScene(_Scene):
    """In frames 4-10, while the object rests, something of its colour passes in front of it on the right
    (``front_z`` from the camera, moved: off the initial scene) whose depth is lost where it covers the
    object's right edge and beside it (columns 34-45), and measured around that (a 3-pixel frame of it)."""

    def __init__(self, front_z: float) -> None:
        super().__init__()
        self.front_z = front_z

    def passing(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(h,w) bool: the pixels without depth, and the measured frame around them."""
        lost, seen = np.zeros((H, W), bool), np.zeros((H, W), bool)
        if 4 <= t <= 10:
            seen[15:33, 34:49] = True
            lost[18:30, 34:46] = True
        return lost, seen & ~lost

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        lost, seen = self.passing(t)
        f.depth[seen], f.distance[seen], f.rgb[seen] = self.front_z, 0.5, (120, 120, 120)
        f.depth[lost], f.distance[lost], f.rgb[lost] = np.nan, np.nan, OBJECT_RGB
        return f


@pytest.mark.parametrize("front_z", [0.3, OBJECT_Z - 0.03])
def test_the_colour_growth_leaves_the_lost_depth_of_what_passes_in_front(front_z, monkeypatch):
    # 3 cm in front is nearer than the object by less than colour_front_m: moved since the static phase, it
    # is not the resting object's all the same
    import pickscan_tasks.tracking as tracking

    scene = _PassingInFrontScene(front_z)
    seed = TrackSeed(id=0, start=START, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate)
    visible = list(range(4, 11))
    lost = [scene.passing(t)[0] & ~scene.truth(t) for t in visible]  # 96 pixels a frame
    masks, iou = _track(scene, seed, TrackingParams())
    assert not any((masks[t] & off).any() for t, off in zip(visible, lost)) and iou[visible].min() >= 0.9  # measured 1.00
    # taking every object-coloured pixel without depth, the growth took the lost depth beside the object too
    monkeypatch.setattr(tracking, "occluder_holes", lambda holes, front, own: np.zeros_like(holes))
    masks, iou = _track(scene, seed, TrackingParams())
    assert all((masks[t] & off).sum() >= 0.9 * off.sum() for t, off in zip(visible, lost)) and iou[visible].max() < 0.7

class _ReachingPastScene(_Scene):
    """The detected span starts 6 frames before the lift; in them the blob at the fingertips is a green object,
    moved there earlier (off the initial scene), to the right of the red object still resting in its place."""

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        if START - 6 <= t < START:
            other = np.zeros((H, W), bool)
            other[20:28, 52:60] = True
            f.depth[other], f.distance[other], f.rgb[other] = OBJECT_Z, 0.5, (30, 200, 30)
            f.candidate = other
        return f


def test_a_candidate_not_of_the_objects_colour_is_not_taken_for_it():
    scene = _ReachingPastScene()
    seed = TrackSeed(id=0, start=START - 6, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate)
    masks, iou = _track(scene, seed, TrackingParams(place_window_s=1.0))
    assert iou[START - 6 : START].min() >= 0.9  # measured 1.00: the object in its place
    # taking every candidate, the tracker followed the green one: the mask was on it, not on the object
    masks, iou = _track(scene, seed, TrackingParams(place_window_s=1.0, candidate_colour_fraction=0.0))
    assert iou[START - 6 : START].max() == 0.0 and masks[START - 6 : START, 20:28, 52:60].all()


class _CarriedApartScene(_CarriedScene):
    """The carried object is the candidate while it is in the hand (until frame 47); with ``blob`` the
    candidate after frame 38 is a wall-coloured blob at the top left instead."""

    blob = False

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        f.candidate = self.truth(t) & (START <= t < 47)
        if self.blob and t > 38:
            f.candidate = np.zeros((H, W), bool)
            f.candidate[:8, :8] = True
        return f


def test_a_carried_object_the_held_pieces_miss_is_the_candidate_of_its_colour():
    # no held piece reaches the hand (held_reach_px=0: none can, the arm is never part of one), so past the
    # detected end the candidate at the fingertips shows the carried object, when it is of its colour
    scene = _CarriedApartScene()
    seed = TrackSeed(id=0, start=START, end=30, best_frame=28, mask=scene.truth(28))
    params = TrackingParams(place_window_s=2.0, place_guard_s=1.6, extend_s=0.0, held_reach_px=0)
    masks, iou = _track(scene, seed, params)
    assert iou[31:45].min() >= 0.9  # measured 1.00; 0.00 when only the held pieces counted
    scene.blob = True
    masks, iou = _track(scene, seed, params)
    assert iou[31:39].min() >= 0.9 and not masks[39:45].any()  # the wall-coloured blob is not taken


class _ReachingOnScene(_Scene):
    """The detected span runs 6 frames past the put-down; in them the hand reaches for something else (the
    candidate is a blob on the wall) and the object, still again, is not moving (no pose from ICP)."""

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        if END < t <= END + 6:
            f.distance = np.zeros((H, W), np.float16)
            f.candidate = np.zeros((H, W), bool)
            f.candidate[:8, :8] = True
        return f


def test_after_the_put_down_the_resting_mask_wins_over_a_candidate_elsewhere():
    scene = _ReachingOnScene()
    _, iou = _track(scene, TrackSeed(id=0, start=START, end=END + 6, best_frame=BEST, mask=scene.frame(BEST).candidate), TrackingParams(place_window_s=1.0))
    assert iou[END + 1 : END + 7].min() >= 0.9  # measured 1.00; 0.00 when the candidate was taken


class _RestingNeighbourScene(_Scene):
    """A slab of the object's colour, 8 cm wide, rests on the initial scene beside the object's path through the
    air: its left edge on the object's right edge, at the object's depth, level with it at the best frame."""

    level = -_object_offset(BEST)

    def neighbour(self, t: int) -> np.ndarray:
        x, y = self.plane_xy(t)
        return (x > SQUARE) & (x <= SQUARE + 0.08) & (np.abs(y - self.level) <= SQUARE)

    def scene_distance(self, points: np.ndarray) -> np.ndarray:
        x, y, z = points.T
        to_neighbour = np.linalg.norm(np.stack([np.maximum(np.abs(x - SQUARE - 0.04) - 0.04, 0), np.maximum(np.abs(y - self.level) - SQUARE, 0), z - OBJECT_Z]), axis=0)
        return np.minimum(super().scene_distance(points), to_neighbour)

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        beside = self.neighbour(t) & ~self.truth(t)
        f.depth[beside] = OBJECT_Z
        f.rgb[beside] = OBJECT_RGB
        return f


def test_a_held_objects_colour_growth_leaves_a_resting_neighbour_of_its_colour():
    scene = _RestingNeighbourScene()
    seed = TrackSeed(id=0, start=START, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate)
    beside = list(range(BEST - 2, BEST + 3))  # carried past the neighbour
    rows = int(scene.truth(BEST).any(axis=1).sum())
    masks, iou = _track(scene, seed, TrackingParams())
    # the held object's mask is off the initial scene: the growth takes only the bleed of its outline (3 px),
    # beside the column the model's surface tolerance reaches (measured 4 columns, IoU 0.75)
    assert max((masks[t] & scene.neighbour(t)).sum() for t in beside) <= 4 * rows and iou[beside].min() >= 0.7
    masks, iou = _track(scene, seed, TrackingParams(moved_fraction=2.0))
    # never taken for moved, the growth takes the whole neighbour, 10 columns (measured IoU 0.55)
    assert min((masks[t] & scene.neighbour(t)).sum() for t in beside) > 8 * rows and iou[beside].max() < 0.6



class _PutDownNeighbourScene(_Scene):
    """A slab of the object's colour (put down by an earlier interaction: off the initial scene) rests 4 cm
    right of the object's first place all along, level with it; during the interaction the hand holds the
    object from below (5 rows, 10 cm in front), reaching on under the slab."""

    def neighbour(self, t: int) -> np.ndarray:
        x, y = self.plane_xy(t)
        return (x > SQUARE + 0.04) & (x <= SQUARE + 0.12) & (np.abs(y) <= SQUARE)

    def hand(self, t: int) -> np.ndarray:
        obj = self.truth(t)
        hand = np.zeros_like(obj)
        if START <= t <= END and obj.any():
            bottom = np.flatnonzero(obj.any(axis=1)).max()
            cols = np.flatnonzero(obj.any(axis=0) | self.neighbour(t).any(axis=0))
            hand[bottom + 1 : bottom + 6, cols.min() : cols.max() + 1] = True
        return hand

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        slab = self.neighbour(t)
        f.depth[slab], f.distance[slab], f.rgb[slab] = OBJECT_Z, 0.5, OBJECT_RGB
        return _paint_hand(f, self.hand(t))


def test_the_held_pieces_leave_what_was_put_down_beside_the_object(monkeypatch):
    scene = _PutDownNeighbourScene()
    seed = TrackSeed(id=0, start=START, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate)
    params = TrackingParams(place_window_s=2.0)
    masks, iou = _track(scene, seed, params)
    assert not any((masks[t] & scene.neighbour(t)).any() for t in range(T)) and iou.min() >= 0.9  # measured 1.00
    # knowing nothing of what rests beside the object, its held pieces take the slab while the fingertips are
    # near it (measured frames 24-31, IoU 0.57-0.84)
    place_before = GeometricTracker._place_before
    monkeypatch.setattr(GeometricTracker, "_place_before", lambda self, *a: (place_before(self, *a)[0], None))
    masks, iou = _track(scene, seed, params)
    taken = [t for t in range(T) if (masks[t] & scene.neighbour(t)).any()]
    assert len(taken) >= 5 and iou[taken].max() < 0.9


def test_middle_extent_is_the_second_principal_spread():
    from pickscan_tasks.tracking import middle_extent

    # a 21 x 11 x 3 grid of points 1 cm apart: principal spreads 20, 10 and 2 cm end to end; each of the 11
    # middle-axis values 0..10 cm holds 63 of the 693 points (9 %), so the 5th and 95th percentiles are the
    # end values; 20 stray points (2.8 %) 10 cm beyond the end of that axis fall past the 95th; rotated, moved
    grid = np.stack(np.meshgrid(np.arange(21) * 0.01, np.arange(11) * 0.01, np.arange(3) * 0.01, indexing="ij"), axis=-1).reshape(-1, 3)
    stray = np.tile([0.1, 0.2, 0.01], (20, 1))
    c, s = np.cos(0.7), np.sin(0.7)
    rotated = np.concatenate([grid, stray]) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + [1.0, 2.0, 3.0]
    assert middle_extent(rotated) == pytest.approx(0.10, abs=1e-9)
    assert middle_extent(np.zeros((2, 3))) == 0.0


def test_height_thresholds_are_capped_one_by_one():
    from pickscan_tasks.tracking import HeightThresholds

    capped = HeightThresholds(off_scene_m=0.02, vanish_m=0.02, table_m=0.015).capped(0.018)
    assert (capped.off_scene_m, capped.vanish_m, capped.table_m) == (0.018, 0.018, 0.015)


class _LowObjectScene(_Scene):
    """A small slab, 4 cm square, 0.25 m from the camera and 1.5 cm in front of the wall: lifted, its place is
    seen through by 1.5 cm."""

    half, gap, z = 0.02, 0.015, 0.25

    def truth(self, t: int) -> np.ndarray:
        x, y = self.plane_xy(t, self.z)
        return (np.abs(x) <= self.half) & (np.abs(y + _object_offset(t)) <= self.half)

    def scene_distance(self, points: np.ndarray) -> np.ndarray:
        x, y, z = points.T
        to_face = np.linalg.norm(np.stack([np.maximum(np.abs(x) - self.half, 0), np.maximum(np.abs(y) - self.half, 0), z - self.z]), axis=0)
        return np.minimum(np.abs(z - self.z - self.gap), to_face)

    def frame(self, t: int) -> Frame:
        f = super().frame(t)
        f.depth = np.where(self.truth(t), self.z, self.z + self.gap).astype(np.float32)
        return f


def test_a_small_objects_place_is_seen_through_by_less_than_the_vanish_margin():
    scene = _LowObjectScene()
    seed = TrackSeed(id=0, start=START, end=END, best_frame=BEST, mask=scene.frame(BEST).candidate)
    # the model's middle extent, 3.6 cm (5th-95th percentiles of the 4 cm face), caps the 2 cm margin at 1.1 cm
    _, iou = _track(scene, seed, TrackingParams(place_window_s=1.0))
    assert iou[:START].min() >= 0.9  # measured 1.00
    # uncapped, the place is never seen through: no place before, no mask before the interaction
    masks, _ = _track(scene, seed, TrackingParams(place_window_s=1.0, height_cap_fraction=0.0))
    assert not masks[:START].any()


def test_a_small_resting_place_needs_more_of_its_pixels_on_it():
    from pickscan_tasks.tracking import ObjectModel

    # the place: a 10 cm square of world points at 0.5 m in front of the camera (identity pose); the frame sees
    # a wall 5 cm behind it, except in the square's left 60 %, where something stands in line with it (the
    # neighbours of a brick taken from a grid)
    xs = np.arange(-0.05, 0.05, 0.004)
    grid = np.stack(np.meshgrid(xs, xs), axis=-1).reshape(-1, 2)
    place = ObjectModel(0.004, 1)
    place.add(np.column_stack([grid, np.full(len(grid), 0.5)]), np.tile([0.0, 0.0, -1.0], (len(grid), 1)))
    place.rebuild()
    x = (np.arange(W)[None, :].repeat(H, axis=0) - K[0, 2]) / K[0, 0] * 0.5
    square = (np.abs(x) <= 0.05) & (np.abs((np.arange(H)[:, None] - K[1, 2]) / K[1, 1] * 0.5) <= 0.05)
    depth = np.where(square & (x < 0.01), 0.5, 0.55).astype(np.float32)
    frame = Frame(depth=depth, arm=np.zeros((H, W), bool), candidate=np.zeros((H, W), bool), distance=np.zeros((H, W), np.float16), camera=np.eye(4), rgb=None)
    video = _OneFrameVideo(frame, None)
    video.K, video.h, video.w = K, H, W
    # of the rendered place's pixels 84 are on it, 112 seen through (measured): 0.43, presence when uncapped
    # (presence_fraction 0.3); the mask is the pixels on it
    mask, gone = _tracker()._rest_mask(video, frame, place)
    assert not gone and (mask == (square & (x < 0.01))).all()
    # its heights capped at 1.8 cm (rho 2 cm): 0.3 x 2 / 1.8 = 0.33 is asked, 0.43 is there
    tracker = _tracker()
    tracker.heights = tracker.heights.capped(0.018)
    assert tracker._rest_mask(video, frame, place)[0] is not None
    # capped at 1 cm: 0.6 asked, bounded by small_place_presence_fraction (0.5); the place is empty
    tracker.heights = tracker.heights.capped(0.01)
    mask, gone = tracker._rest_mask(video, frame, place)
    assert mask is None and gone
    tracker = _tracker(small_place_presence_fraction=0.35)
    tracker.heights = tracker.heights.capped(0.01)
    assert tracker._rest_mask(video, frame, place)[0] is not None  # 0.35 asked, 0.43 there


def _frames_store(path, T: int = 40, chunk: int = 8) -> ScanStore:
    """A store of ``T`` 4x6 frames in chunks of ``chunk`` holding the arrays a :class:`VideoSource` reads, each
    frame's depth equal to its index (metres) and its arm mask set at pixel (0, t % 6)."""
    store = ScanStore.create(path, num_frames=T, height=4, width=6, chunk_frames=chunk, has_confidence=False, has_masks=False, num_imu=None)
    store.input["depth"][...] = np.broadcast_to(np.arange(T, dtype=np.float32)[:, None, None], (T, 4, 6))
    store.input["K"][...] = np.array([[5.0, 0, 3], [0, 5.0, 2], [0, 0, 1]])
    store.input.attrs.update(fps=30.0)
    store.mark_complete("input")
    store.begin_step("poses", params={}, input_fingerprint="").create_array("refined", data=np.tile(np.eye(4), (T, 1, 1)))
    store.begin_step("initial_cloud", params={}, input_fingerprint="")
    arm = np.zeros((T, 4, 6), bool)
    arm[np.arange(T), 0, np.arange(T) % 6] = True
    store.create_frame_array(store.begin_step("arm", params={}, input_fingerprint=""), "mask", "bool", (4, 6))[...] = arm
    store.create_frame_array(store.begin_step("candidates", params={}, input_fingerprint=""), "mask", "bool", (4, 6))
    store.create_frame_array(store.begin_step("moving", params={}, input_fingerprint=""), "distance", "float16", (4, 6))
    return ScanStore.open(path, mode="r")


def test_kept_frames_come_from_memory_within_the_block_and_from_the_store_outside_it(tmp_path):
    video = VideoSource(_frames_store(tmp_path / "scan.zarr"))
    with video.kept([3, 30, 3, 17]):
        assert {t: float(video.image("depth", t)[0, 0]) for t in (3, 17, 30, 31)} == {3: 3.0, 17: 17.0, 30: 30.0, 31: 31.0}
        assert np.flatnonzero(video.image("arm", 17)[0]).tolist() == [17 % 6]
        assert sorted(video._kept["depth"]) == [3, 17, 30]  # once each, and only those
        assert "rgb" not in video._kept  # depth and arm by default
        video._arrays["depth"] = None  # the store is not read again for a kept frame (its chunk is not the cached one)
        assert float(video.image("depth", 3)[0, 0]) == 3.0
    assert video._kept == {}
