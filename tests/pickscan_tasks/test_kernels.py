"""Convention pins of the compiled loops, on hand-computed cases."""

from __future__ import annotations

import numpy as np

from pickscan_tasks.kernels import back_project_into, trilinear_distance_into


def test_back_projection_uses_pixel_centres_at_integer_coordinates_and_the_pose():
    K = np.array([[100.0, 0.0, 1.0], [0.0, 50.0, 0.5], [0.0, 0.0, 1.0]])
    depth = np.array([[2.0, np.nan, 1.0], [4.0, 1.0, 9.0]], np.float32)
    pose = np.eye(4)
    pose[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # 90 degrees about z
    pose[:3, 3] = [10.0, 20.0, 30.0]
    out = np.empty((2, 3, 3), np.float32)
    back_project_into(depth, K, pose, 5.0, out)
    # pixel (u=0, v=0), z=2: camera ((0-1)/100*2, (0-0.5)/50*2, 2) = (-0.02, -0.02, 2) -> world (10.02, 19.98, 32)
    np.testing.assert_allclose(out[0, 0], [10.02, 19.98, 32.0], atol=1e-5)
    # pixel (u=2, v=0), z=1: camera (0.01, -0.01, 1) -> world (10.01, 20.01, 31)
    np.testing.assert_allclose(out[0, 2], [10.01, 20.01, 31.0], atol=1e-5)
    # pixel (u=1, v=1), z=1: camera (0, 0.01, 1) -> world (9.99, 20, 31)
    np.testing.assert_allclose(out[1, 1], [9.99, 20.0, 31.0], atol=1e-5)
    # pixel (u=0, v=1), z=4: camera (-0.04, 0.04, 4) -> world (9.96, 19.96, 34)
    np.testing.assert_allclose(out[1, 0], [9.96, 19.96, 34.0], atol=1e-5)
    assert np.isnan(out[0, 1]).all()  # no depth
    assert np.isnan(out[1, 2]).all()  # deeper than 5 m


def test_trilinear_lookup_is_exact_on_a_linear_field_and_bounds_outside_points():
    i, j, k = np.meshgrid(np.arange(4), np.arange(3), np.arange(5), indexing="ij")
    values = (0.1 * i + 0.2 * j + 0.3 * k).astype(np.float32)  # trilinear interpolation reproduces it exactly
    origin = np.array([1.0, 2.0, 3.0])
    cell = 0.5
    points = np.array(
        [
            [1.0 + 0.5 * 1.25, 2.0 + 0.5 * 0.5, 3.0 + 0.5 * 3.75],  # cell coordinates (1.25, 0.5, 3.75)
            [1.0 + 0.5 * 3, 2.0 + 0.5 * 2, 3.0 + 0.5 * 4],  # the last corner
            [1.0 + 0.5 * 3 + 0.3, 2.0 + 0.5 * 1, 3.0 - 0.4],  # 0.3 beyond x's end and 0.4 before z's start
            [np.nan, 2.0, 3.0],
        ],
        np.float32,
    )
    out = np.empty(4, np.float32)
    trilinear_distance_into(points, values, origin, cell, out)
    np.testing.assert_allclose(out[0], 0.1 * 1.25 + 0.2 * 0.5 + 0.3 * 3.75, atol=1e-6)
    np.testing.assert_allclose(out[1], 0.1 * 3 + 0.2 * 2 + 0.3 * 4, atol=1e-6)
    np.testing.assert_allclose(out[2], 0.1 * 3 + 0.2 * 1 + 0.0 + np.hypot(0.3, 0.4), atol=1e-6)
    assert np.isnan(out[3])


def test_trilinear_lookup_on_a_grid_one_cell_thick():
    values = np.array([[[0.0], [1.0]]], np.float32)  # (1, 2, 1): only y has two cells
    out = np.empty(1, np.float32)
    trilinear_distance_into(np.array([[0.0, 0.25, 0.0]], np.float32), values, np.zeros(3), 1.0, out)
    np.testing.assert_allclose(out, [0.25])


def test_colour_bins_pin_luma_and_chroma_levels():
    from pickscan_tasks.kernels import colour_bins_into

    ycc = np.array([[0, 0, 0], [255, 255, 255], [32, 128, 200], [31, 127, 7]], np.uint8)
    out = np.empty(4, np.int32)
    colour_bins_into(ycc, 8, 32, out)
    # bin = (y*8//256 * 32 + cr*32//256) * 32 + cb*32//256
    assert out.tolist() == [0, (7 * 32 + 31) * 32 + 31, (1 * 32 + 16) * 32 + 25, (0 * 32 + 15) * 32 + 0]
    colour_bins_into(ycc, 8, 5, out)  # five chroma levels: 255*5//256 = 4, 128*5//256 = 2, 200*5//256 = 3
    assert out.tolist() == [0, (7 * 5 + 4) * 5 + 4, (1 * 5 + 2) * 5 + 3, (0 * 5 + 2) * 5 + 0]
