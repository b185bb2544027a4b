"""Hand-computed cases for the shared accuracy measures (pickscan_tasks/metrics.py), including the convention
pins of the reconstruction metrics: chamfer distance, F-score, alignment, pose errors, sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from pickscan_tasks.metrics import (
    align_trajectory,
    canonical_triangles,
    chamfer_distance,
    f_score,
    fit_object_alignment,
    match_intervals,
    match_one_to_one,
    mesh_accuracy,
    object_pose_errors,
    sample_surface,
    temporal_iou,
    trajectory_errors,
)
from storage.geometry import invert_rigid


def test_temporal_iou_of_inclusive_intervals():
    assert temporal_iou((0, 9), (5, 14)) == pytest.approx(5 / 15)  # frames 5..9 shared, 0..14 in all
    assert temporal_iou((3, 3), (3, 3)) == 1.0 and temporal_iou((0, 4), (5, 9)) == 0.0


def test_hungarian_beats_greedy():
    # greedy takes (0,0)=0.9 and leaves detection 1 with 0.1; the assignment takes 0.8 + 0.85, two matches
    score = np.array([[0.9, 0.8], [0.85, 0.1]])
    assert match_one_to_one(score, 0.5) == [(0, 1), (1, 0)]


def test_sub_threshold_pairs_never_steal_a_detection():
    # on raw scores (0,1)+(1,0) = 1.05 beats (0,0)+(1,1) = 1.0, keeping only the 0.6 match; with the
    # sub-threshold 0.45 and 0.3 counted as zero, 0.7 beats 0.6 and the better match (0,0) is kept
    score = np.array([[0.7, 0.45], [0.6, 0.3]])
    assert match_one_to_one(score, 0.5) == [(0, 0)]


def test_ties_give_one_match_and_leave_the_other_detection_spare():
    pairs = match_one_to_one(np.array([[0.6], [0.6]]), 0.5)
    assert len(pairs) == 1 and pairs[0][1] == 0


def test_nan_and_missing_sides():
    assert match_one_to_one(np.array([[math.nan, 0.7]]), 0.5) == [(0, 1)]
    assert match_one_to_one(np.array([[math.nan]]), 0.5) == []
    assert match_one_to_one(np.zeros((0, 3)), 0.5) == [] and match_one_to_one(np.zeros((2, 0)), 0.5) == []
    assert match_one_to_one(np.array([[0.5]]), 0.5) == [(0, 0)]  # the threshold itself matches
    with pytest.raises(ValueError):
        match_one_to_one(np.zeros(3), 0.5)


def test_match_intervals_misses_and_spurious():
    per_truth, spurious = match_intervals([(0, 9), (100, 109), (50, 52)], [(0, 9), (200, 210)])
    assert per_truth == [1.0, 0.0] and spurious == 2
    assert match_intervals([], [(0, 9)]) == ([0.0], 0)
    assert match_intervals([(0, 9)], []) == ([], 1)


def sphere(radius: float):
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def test_chamfer_is_the_mean_of_the_two_one_way_means_unsquared():
    a = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    b = np.array([[0.0, 0, 0.5]])
    # a -> b: 0.5 and sqrt(1.25); b -> a: 0.5
    expected = 0.5 * ((0.5 + np.sqrt(1.25)) / 2 + 0.5)
    assert np.isclose(chamfer_distance(a, b), expected)
    assert np.isclose(chamfer_distance(b, a), expected)


def test_concentric_spheres_are_their_radius_difference_apart():
    inner = sample_surface(*sphere(0.10), 10_000, seed=0)
    outer = sample_surface(*sphere(0.12), 10_000, seed=1)
    assert abs(chamfer_distance(inner, outer) - 0.02) < 5e-4  # nearest samples are a little farther than 2 cm
    assert f_score(inner, sample_surface(*sphere(0.102), 10_000, seed=1), 0.005) > 0.99
    assert f_score(inner, outer, 0.005) == 0.0


def test_f_score_is_the_harmonic_mean_of_precision_and_recall():
    truth = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    predicted = np.array([[0.0, 0, 0.001], [5.0, 0, 0], [6.0, 0, 0], [7.0, 0, 0]])
    # precision 1/4 (one predicted point near the truth), recall 1/2 (one true point covered)
    assert np.isclose(f_score(predicted, truth, 0.005), 2 * 0.25 * 0.5 / 0.75)


def test_a_shifted_unit_cube_aligned_by_its_pose_has_no_error():
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    shifted = np.asarray(cube.vertices) + [0.3, -0.2, 0.1]
    init = np.eye(4)
    init[:3, 3] = [-0.3, 0.2, -0.1]  # the estimated pose: reconstruction frame -> truth frame
    exact = mesh_accuracy(shifted, np.asarray(cube.faces), np.asarray(cube.vertices), np.asarray(cube.faces), init, icp_schedule_m=(0.05,), f_threshold_m=0.05)
    # what is left is the sampling floor: two sample sets of the same cube (about 2.4 cm apart at 10 000 samples)
    floor = chamfer_distance(sample_surface(np.asarray(cube.vertices), np.asarray(cube.faces), 10_000, 0), sample_surface(np.asarray(cube.vertices), np.asarray(cube.faces), 10_000, 1))
    assert abs(exact["chamfer_m"] - floor) < 1e-3 and exact["f_score"] > 0.99
    np.testing.assert_allclose(exact["alignment"], init, atol=5e-3)  # 5 mm on a 1 m cube sampled 2.4 cm apart
    # a start 2 cm off is refined by ICP to the same alignment
    off = init.copy()
    off[0, 3] += 0.02
    refined = mesh_accuracy(shifted, np.asarray(cube.faces), np.asarray(cube.vertices), np.asarray(cube.faces), off, icp_schedule_m=(0.05,), f_threshold_m=0.05)
    np.testing.assert_allclose(refined["alignment"][:3, 3], init[:3, 3], atol=5e-3)


def test_coarse_to_fine_icp_aligns_a_start_that_icp_within_1_cm_leaves_short():
    rod = trimesh.creation.box(extents=(0.2, 0.04, 0.04))
    vertices, faces = np.asarray(rod.vertices), np.asarray(rod.faces)
    init = np.eye(4)
    init[0, 3] = 0.03  # 3 cm along the rod's axis: its end faces are beyond a 1 cm correspondence distance
    fine_only = mesh_accuracy(vertices, faces, vertices, faces, init, icp_schedule_m=(0.01,))
    scheduled = mesh_accuracy(vertices, faces, vertices, faces, init)
    assert fine_only["alignment"][0, 3] > 0.01  # measured 1.7 cm left over after 50 iterations
    assert abs(scheduled["alignment"][0, 3]) < 1e-3
    assert scheduled["chamfer_m"] < 0.5 * fine_only["chamfer_m"]


def test_pose_errors_after_the_fixed_alignment():
    alignment = np.eye(4)
    alignment[:3, 3] = [0.0, 0.0, 0.05]  # object frame origin 5 cm above the mesh origin
    truth = np.tile(np.eye(4), (3, 1, 1))
    truth[:, :3, 3] = [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]
    est = truth @ alignment
    est[1] = est[1] @ np.block([[Rotation.from_euler("z", 2, degrees=True).as_matrix(), np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
    est[1, :3, 3] += [0.01, 0, 0]
    est[2] = np.nan
    dt, dr = object_pose_errors(est, truth, alignment)
    np.testing.assert_allclose(dt[:2], [0.0, 0.01], atol=1e-12)
    np.testing.assert_allclose(dr[:2], [0.0, 2.0], atol=1e-9)
    assert np.isnan(dt[2]) and np.isnan(dr[2])


def _random_poses(rng: np.random.Generator, n: int, turn_rad: float, spread_m: float) -> np.ndarray:
    """(n,4,4) rigid poses: rotation vectors with per-axis spread ``turn_rad``, positions with ``spread_m``."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, turn_rad, (n, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(0, spread_m, (n, 3))
    return poses


def test_the_fitted_alignment_recovers_a_constant_offset_and_averages_frame_errors():
    truth = _random_poses(np.random.default_rng(1), 6, turn_rad=1.0, spread_m=0.3)
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("xz", [40, -25], degrees=True).as_matrix()
    offset[:3, 3] = [0.02, -0.01, 0.05]
    est = truth @ offset
    est[5] = np.nan  # ignored
    np.testing.assert_allclose(fit_object_alignment(est, truth), offset, atol=1e-12)
    # one frame turned 3 degrees about the object's z: an alignment taken at that frame carries the 3 degrees into
    # the other four; the fit over five frames moves 0.6 degrees towards it, so the turned frame errs by 2.4 and
    # the others by 0.6 (chordal mean of one-axis turns: atan of the mean sine over the mean cosine, hand-computed)
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 3, degrees=True).as_matrix()
    est[0] = est[0] @ turn
    _, dr = object_pose_errors(est, truth, fit_object_alignment(est, truth))
    mean_turn = np.degrees(np.arctan2(np.sin(np.radians(3)) / 5, (4 + np.cos(np.radians(3))) / 5))
    np.testing.assert_allclose(dr[:5], [3 - mean_turn] + [mean_turn] * 4, atol=1e-9)
    _, dr_at_frame_0 = object_pose_errors(est, truth, invert_rigid(truth[0]) @ est[0])
    np.testing.assert_allclose(dr_at_frame_0[1:5], 3.0, atol=1e-9)
    np.testing.assert_array_equal(fit_object_alignment(np.full((2, 4, 4), np.nan), truth[:2]), np.eye(4))


def test_surface_samples_follow_area_and_lie_on_the_mesh():
    # two triangles in z = 0: area 0.5 (x <= 1) and area 1.5 (x >= 1), so 3 in 4 samples have x > 1
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [4, 0, 0], [1, 1, 0]], float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    points = sample_surface(vertices, faces, 20_000, seed=0)
    assert np.all(points[:, 2] == 0)
    assert abs((points[:, 0] > 1).mean() - 0.75) < 0.02
    np.testing.assert_array_equal(points, sample_surface(vertices, faces, 20_000, seed=0))  # seeded


def test_canonical_triangles_start_at_the_smallest_corner_and_sort_by_coordinates():
    vertices = np.array([[1, 0, 0], [0, 0, 0], [0, 1, 0], [2, 2, 0], [0, 1, 1]], float)
    faces = np.array([[3, 4, 2], [0, 2, 1]])
    # face [0,2,1] = (1,0,0),(0,1,0),(0,0,0) turns to start at (0,0,0): (0,0,0),(1,0,0),(0,1,0), same winding;
    # face [3,4,2] = (2,2,0),(0,1,1),(0,1,0) turns to (0,1,0),(2,2,0),(0,1,1); (0,0,0) sorts before (0,1,0)
    expected = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 0], [2, 2, 0], [0, 1, 1]]], float)
    np.testing.assert_array_equal(canonical_triangles(vertices, faces), expected)
    assert canonical_triangles(vertices, np.zeros((0, 3), int)).shape == (0, 3, 3)


def test_surface_samples_do_not_depend_on_how_the_mesh_numbers_its_vertices_and_faces():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    rng = np.random.default_rng(3)
    renumber = rng.permutation(len(vertices))  # new index of each old vertex
    shuffled_vertices = np.empty_like(vertices)
    shuffled_vertices[renumber] = vertices
    shuffled_faces = np.roll(renumber[faces], 1, axis=1)[rng.permutation(len(faces))]  # another start corner, order
    np.testing.assert_array_equal(sample_surface(vertices, faces, 5_000, seed=4), sample_surface(shuffled_vertices, shuffled_faces, 5_000, seed=4))
    assert not np.array_equal(sample_surface(vertices, faces, 5_000, seed=4), sample_surface(vertices, faces, 5_000, seed=5))


def test_a_trajectory_in_another_world_is_aligned_back():
    truth = _random_poses(np.random.default_rng(0), 20, turn_rad=0.3, spread_m=0.5)
    other_world = np.eye(4)
    other_world[:3, :3] = Rotation.from_euler("yx", [70, -20], degrees=True).as_matrix()
    other_world[:3, 3] = [1.0, -2.0, 0.5]
    estimate = other_world @ truth  # the same cameras, described in another world frame
    dt, dr = trajectory_errors(align_trajectory(estimate, truth), truth)
    assert dt.max() < 1e-9 and dr.max() < 1e-6


def test_a_standing_camera_is_aligned_by_its_rotations():
    """Camera centres all at one point say nothing about the world's rotation; the frames' rotations do."""
    truth = np.tile(np.eye(4), (5, 1, 1))
    truth[:, :3, :3] = Rotation.from_euler("y", np.arange(5)[:, None] * 10.0, degrees=True).as_matrix()
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    dt, dr = trajectory_errors(align_trajectory(turn @ truth, truth), truth)
    assert dt.max() < 1e-12 and dr.max() < 1e-6
