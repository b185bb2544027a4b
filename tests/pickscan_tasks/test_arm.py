"""Arm segmentation: the colour model, region rules and the appearance mask, on hand-made frames."""

from __future__ import annotations

import numpy as np
import pytest

from pickscan_tasks.arm import (
    ColourModel,
    GroundTruthSegmenter,
    TablePlane,
    appearance_arm_mask,
    arm_learning_mask,
    border_components,
    colour_bins,
    arm_part_colours,
    later_arm_colours,
    near_points,
    scene_and_arm_samples,
    touching,
)
from pickscan_tasks.candidates import on_plane
from pickscan_tasks.config import ArmParams
from pickscan_tasks.initial_cloud import world_points

SKIN = (224, 172, 140)
WOOD = (150, 100, 60)
RED = (200, 30, 30)
BLUE = (40, 60, 160)
GREEN = (40, 170, 60)


def test_colour_bins_pin():
    # black -> Y 0, Cr 128, Cb 128 -> bins (0, 16, 16) at 32 levels: index (0*32 + 16)*32 + 16
    assert colour_bins(np.zeros((1, 3), np.uint8), 32)[0] == 16 * 32 + 16


def test_colour_model_log_odds_and_unseen_colours():
    arm = np.tile(np.array(SKIN, np.uint8), (1000, 1))
    scene = np.tile(np.array(WOOD, np.uint8), (3000, 1))
    model = ColourModel.learn(arm, scene, 32)
    s = model.score(np.array([SKIN, WOOD, RED], np.uint8))
    assert s[0] == pytest.approx(np.log(1 + 1e-5) - np.log(1e-5), rel=1e-4)  # all arm samples in that bin
    assert s[1] < -10
    assert s[2] == pytest.approx(0.0)  # seen in neither class: neutral, so "not arm" at a positive threshold


def test_border_components_keep_near_border_regions_of_enough_area():
    m = np.zeros((50, 50), bool)
    m[40:50, 10:20] = True  # at the bottom edge, 100 px
    m[20:24, 20:24] = True  # inside, 16 px
    m[46:48, 40:42] = True  # near the edge but tiny
    out = border_components(m, min_area=20)
    assert out[40:50, 10:20].all() and not out[20:24, 20:24].any() and not out[46:48, 40:42].any()


def _frame():
    rgb = np.empty((60, 40, 3), np.uint8)
    rgb[:] = WOOD
    distance = np.full((60, 40), 0.001, np.float32)  # static table
    rgb[30:60, 15:25] = SKIN  # an arm from the bottom edge
    distance[30:60, 15:25] = 0.1  # off the scene
    rgb[5:10, 5:10] = SKIN  # skin-coloured but static (a picture on the table): not arm
    return rgb, distance


def test_appearance_mask_takes_moving_arm_coloured_regions_from_the_border():
    rgb, distance = _frame()
    model = ColourModel.learn(np.tile(np.array(SKIN, np.uint8), (100, 1)), np.tile(np.array(WOOD, np.uint8), (100, 1)), 32)
    arm = appearance_arm_mask(rgb, distance, model, rho=0.02, params=ArmParams())
    assert arm[30:60, 15:25].all()
    assert not arm[5:10, 5:10].any() and arm.sum() == 300
    distance[45:60, 15:25] = np.nan  # the sleeve loses its depth: still arm (colour + no depth)
    assert appearance_arm_mask(rgb, distance, model, rho=0.02, params=ArmParams())[45:60, 15:25].all()


def test_appearance_mask_takes_a_hand_cut_off_from_its_sleeve_by_the_held_object():
    rgb = np.empty((120, 100, 3), np.uint8)
    rgb[:] = WOOD
    distance = np.full((120, 100), 0.001, np.float32)  # static table
    rgb[90:120, 40:60] = BLUE  # the sleeve, from the bottom edge
    rgb[70:90, 35:65] = WOOD  # the held object (not arm-coloured), between sleeve and hand
    rgb[55:70, 40:60] = SKIN  # the hand, 20 px from the sleeve, nowhere near the border
    rgb[20:30, 75:85] = SKIN  # skin-coloured, off the scene, 54 px from the sleeve's group, off the border
    distance[5:120, 35:90] = 0.1
    arm_px = np.concatenate([np.tile(np.array(c, np.uint8), (100, 1)) for c in (SKIN, BLUE)])
    model = ColourModel.learn(arm_px, np.tile(np.array(WOOD, np.uint8), (100, 1)), 32)
    arm = appearance_arm_mask(rgb, distance, model, rho=0.02, params=ArmParams())
    assert arm[90:120, 40:60].all() and arm[55:70, 40:60].all()
    assert not arm[70:90].any() and not arm[20:30, 75:85].any()


def test_table_pixels_pin():
    # camera at the origin with the world's axes, the table the plane y = 0.5 (a*x + b*y + c*z + d = 0 with
    # (0, 1, 0, -0.5)); pixel row v at depth z has y = z (v - cy) / fy: at z = 25 row 4 lies on it, row 3 at
    # y = 0.25; row 3 at z = 50.4 has y = 0.504, 4 mm off
    K = np.array([[100.0, 0, 2], [0, 100.0, 2], [0, 0, 1]])
    depth = np.full((5, 5), 25.0, np.float32)
    depth[4, 4] = np.nan
    depth[3, 0] = 50.4
    table = TablePlane(np.array([0.0, 1.0, 0.0, -0.5]), tolerance_m=0.01)
    on = table.pixels(depth, K, np.eye(4))
    assert on[4, :4].all() and not on[4, 4]  # on the plane; no depth is never table
    assert on[3, 0] and not on[3, 1:].any() and not on[:3].any()


def test_table_pixels_agree_with_the_candidates_plane_test_on_world_points():
    rng = np.random.default_rng(3)
    K = np.array([[180.0, 0, 95.5], [0, 180.0, 127.5], [0, 0, 1]])
    pose = np.eye(4)
    angle = 0.7
    pose[:3, :3] = [[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]]
    pose[:3, 3] = (0.1, 0.4, 0.2)  # looking down at the plane y = -0.05 from 0.45 m above it
    plane = np.array([0.0, -1.0, 0.0, -0.05])
    # depth that puts every pixel on the plane, then noise of up to 3 cm along the ray
    rays = np.stack(np.meshgrid(np.arange(192), np.arange(256)), axis=-1).astype(np.float64)
    dirs = np.concatenate([(rays - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones((256, 192, 1))], axis=-1) @ pose[:3, :3].T
    z = -(plane[:3] @ pose[:3, 3] + plane[3]) / (dirs @ plane[:3])
    depth = np.where(z > 0, z + rng.uniform(-0.03, 0.03, z.shape), np.nan).astype(np.float32)
    table = TablePlane(plane, 0.01)
    expected = on_plane(world_points(depth, K, pose, 100.0), plane, 0.01)
    assert 0.1 < expected.mean() < 0.9
    assert (table.pixels(depth, K, pose) == expected).mean() > 0.999  # float32 rounding at the tolerance only


def test_appearance_mask_never_takes_the_table():
    rgb, distance = _frame()
    model = ColourModel.learn(np.tile(np.array(SKIN, np.uint8), (100, 1)), np.tile(np.array(WOOD, np.uint8), (100, 1)), 32)
    rgb[40:60, 25:35] = SKIN  # beside the arm, table the static phase never saw: off the scene, the hand's colour
    distance[40:60, 25:35] = 0.1
    table = np.zeros(distance.shape, bool)
    table[40:60, 25:35] = True
    assert appearance_arm_mask(rgb, distance, model, rho=0.02, params=ArmParams())[40:60, 25:35].all()  # without the test
    arm = appearance_arm_mask(rgb, distance, model, rho=0.02, params=ArmParams(), table=table)
    assert arm[30:60, 15:25].all() and arm.sum() == 300


def test_scene_samples_leave_the_table_out():
    learn = np.empty((1, 4, 4, 3), np.uint8)
    learn[:] = WOOD
    learn[0, :2] = SKIN
    arm = np.zeros((1, 4, 4), bool)
    arm[0, :2] = True
    scene = np.empty((1, 4, 4, 3), np.uint8)
    scene[:] = WOOD
    scene[0, 0] = GREEN  # a row of an object on the table
    table = np.ones((1, 4, 4), bool)
    table[0, 0] = False
    arm_px, scene_px = scene_and_arm_samples(learn, arm, scene, table_learn=table, table_scene=table)
    assert (arm_px == SKIN).all() and len(arm_px) == 8
    assert (scene_px == GREEN).all() and len(scene_px) == 4  # the learning frame's non-arm rows are all table
    _, with_table = scene_and_arm_samples(learn, arm, scene)
    assert len(with_table) == 16 + 8


def test_touching_takes_the_groups_that_hold_a_seed():
    mask = np.zeros((30, 30), bool)
    mask[0:10, 0:10] = True  # a group with a seed
    mask[12:14, 0:10] = True  # 2 px away: grouped with it (the arm's fragments are grouped by a 7 px dilation)
    mask[25:30, 25:30] = True  # far away: a group of its own
    seeds = np.zeros_like(mask)
    seeds[0, 0] = True
    out = touching(mask, seeds)
    assert out[0:10, 0:10].all() and out[12:14, 0:10].all() and not out[25:, 25:].any()
    assert not out[~mask].any()  # only the mask's own pixels
    assert not touching(mask, np.zeros_like(mask)).any()


def test_learning_mask_bridges_depth_holes_but_never_returns_them():
    occluder = np.zeros((60, 40), bool)
    occluder[30:45, 15:25] = True  # the hand, in front of the known table
    distance = np.zeros((60, 40), np.float32)
    distance[45:60, 15:25] = np.nan  # the sleeve below it has no depth, connecting the hand to the border
    mask = arm_learning_mask(occluder, distance, min_area=50)
    assert mask[30:45, 15:25].all() and not mask[45:60].any()
    assert not arm_learning_mask(occluder, distance, min_area=151).any()  # 150 in-front pixels are too few


def test_near_points():
    pts = np.full((2, 2, 3), np.nan, np.float32)
    pts[0, 0] = (0, 0, 1)
    pts[1, 1] = (1, 0, 1)
    out = near_points(pts, np.ones(pts.shape[:2], bool), np.array([[0.01, 0, 1.0]], np.float32), 0.02)
    assert out.tolist() == [[True, False], [False, False]]


def test_ground_truth_backend_reads_the_arm_id():
    instance = np.zeros((3, 4, 4), np.uint8)
    instance[1, 0, 0] = 255
    instance[1, 1, 1] = 2
    masks = GroundTruthSegmenter(instance).segment(np.zeros((2, 4, 4, 3), np.uint8), np.zeros((2, 4, 4)), start=1)
    assert masks.shape == (2, 4, 4) and masks[0, 0, 0] and masks.sum() == 1


def test_later_arm_colours_keep_arm_like_novel_and_recurring_colours_not_a_held_objects():
    def px(colour, n):
        return np.tile(np.array(colour, np.uint8), (n, 1))

    # the scene: wood, a red object and a blue can; the first seconds showed only the skin
    scene = np.concatenate([px(WOOD, 9000), px(RED, 500), px(BLUE, 500)])
    first = ColourModel.learn(px(SKIN, 1000), scene, 32)
    # four later frames: skin and a blue sleeve in each, the red object held in one, a green glove in one
    regions = [np.concatenate([px(SKIN, 300), px(BLUE, 600)]) for _ in range(4)]
    regions[1] = np.concatenate([regions[1], px(RED, 400)])
    regions[2] = np.concatenate([regions[2], px(GREEN, 50)])
    kept = later_arm_colours(regions + [np.zeros((0, 3), np.uint8)], first, scene)
    colours = {tuple(c): n for c, n in zip(*np.unique(kept, axis=0, return_counts=True))}
    assert colours == {SKIN: 1200, BLUE: 2400, GREEN: 50}  # arm-like, recurring (4 of 4 frames), novel; red: 1 of 4
    # the sleeve in only one frame of four is neither novel nor recurring
    once = [regions[0]] + [px(SKIN, 300) for _ in range(3)]
    assert BLUE not in {tuple(c) for c in later_arm_colours(once, first, scene)}
    assert later_arm_colours([], first, scene).shape == (0, 3)


def test_arm_part_colours_recur_in_four_of_ten_later_frames_and_are_rare_in_the_scene():
    def px(colour, n):
        return np.tile(np.array(colour, np.uint8), (n, 1))

    # the scene: wood, a red object, a few blue pixels (5e-4 of it: rare, not new)
    scene = np.concatenate([px(WOOD, 9495), px(RED, 500), px(BLUE, 5)])
    first = ColourModel.learn(px(SKIN, 1000), scene, 32)
    # ten later frames of skin; a blue sleeve in four of them (0.4), the red object held in three (0.3)
    regions = [px(SKIN, 300) for _ in range(10)]
    for f in range(4):
        regions[f] = np.concatenate([regions[f], px(BLUE, 100)])
    for f in range(4, 7):
        regions[f] = np.concatenate([regions[f], px(RED, 100)])
    part = arm_part_colours(regions, first, scene)
    assert part.shape == (400, 3) and (part == np.array(BLUE, np.uint8)).all()
    assert BLUE not in {tuple(c) for c in later_arm_colours(regions, first, scene)}  # 0.4 < RECURRING_FRAME_SHARE
    # in five of ten the sleeve recurs for later_arm_colours and is no separate part; in three of ten it is neither
    regions[4] = np.concatenate([px(SKIN, 300), px(BLUE, 100)])
    assert arm_part_colours(regions, first, scene).shape == (0, 3)
    assert BLUE in {tuple(c) for c in later_arm_colours(regions, first, scene)}
    assert arm_part_colours(regions[3:], first, scene).shape == (0, 3)
    assert arm_part_colours([], first, scene).shape == (0, 3)
    # a colour filling 5 % of the scene is the scene's, however often the arm regions show it
    common = np.concatenate([px(WOOD, 9000), px(RED, 500), px(BLUE, 500)])
    regions[4] = px(SKIN, 300)
    assert len(arm_part_colours(regions, first, scene)) == 400
    assert arm_part_colours(regions, ColourModel.learn(px(SKIN, 1000), common, 32), common).shape == (0, 3)


def test_a_part_learned_alone_raises_only_its_colours():
    def px(colour, n):
        return np.tile(np.array(colour, np.uint8), (n, 1))

    scene = np.concatenate([px(WOOD, 9000), px(BLUE, 100)])
    hand = ColourModel.learn(px(SKIN, 1000), scene, 32)
    pooled = ColourModel.learn(np.concatenate([px(SKIN, 1000), px(BLUE, 9000)]), scene, 32)
    both = hand.with_part(ColourModel.learn(px(BLUE, 9000), scene, 32))
    skin, blue, wood = (np.array([c], np.uint8) for c in (SKIN, BLUE, WOOD))
    # pooling dilutes the skin by the sleeve's samples (log 10), the part does not
    assert hand.score(skin)[0] - pooled.score(skin)[0] == pytest.approx(np.log(10), abs=1e-3)
    assert both.score(skin)[0] == hand.score(skin)[0] and both.score(wood)[0] == hand.score(wood)[0]
    assert both.score(blue)[0] == pytest.approx(np.log(1 / (100 / 9100)), abs=1e-3) and hand.score(blue)[0] < 0
