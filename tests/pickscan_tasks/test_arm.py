"""Arm segmentation: the colour model, region rules and the appearance mask, on hand-made frames."""

from __future__ import annotations

import numpy as np
import pytest

from pickscan_tasks.arm import (
    ColourModel,
    GroundTruthSegmenter,
    appearance_arm_mask,
    arm_learning_mask,
    border_components,
    colour_bins,
    later_arm_colours,
    near_points,
)
from pickscan_tasks.config import ArmParams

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
