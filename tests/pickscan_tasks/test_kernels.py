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


def test_blob_labels_match_scipy_on_random_masks():
    from scipy import ndimage

    from pickscan_tasks.kernels import label_blobs_into

    rng = np.random.default_rng(3)
    for trial in range(40):
        mask = rng.random((23, 31)) < rng.uniform(0.2, 0.7)  # dense enough for U shapes that merge late
        for eight in (False, True):
            structure = np.ones((3, 3), bool) if eight else ndimage.generate_binary_structure(2, 1)
            expected, n = ndimage.label(mask, structure=structure)
            labels = np.empty(mask.shape, np.int32)
            assert label_blobs_into(mask, eight, 1, labels) == n
            np.testing.assert_array_equal(labels, expected)
            # a minimum area drops the small components and renumbers the rest in the same order
            areas = np.bincount(expected.ravel(), minlength=n + 1)
            keep = np.flatnonzero(areas[1:] >= 4) + 1
            lut = np.zeros(n + 1, np.int32)
            lut[keep] = np.arange(1, len(keep) + 1)
            assert label_blobs_into(mask, eight, 4, labels) == len(keep)
            np.testing.assert_array_equal(labels, lut[expected])


def test_plane_and_edge_pixels_match_their_numpy_definitions():
    from pickscan_tasks.kernels import plane_and_edges_into

    rng = np.random.default_rng(5)
    points = rng.normal(0.0, 0.02, (17, 13, 3)).astype(np.float32)
    points[rng.random((17, 13)) < 0.1] = np.nan
    plane = np.array([0.0, 1.0, 0.0, -0.001])
    table, edges = np.empty((17, 13), bool), np.empty((17, 13), bool)
    plane_and_edges_into(points, plane, 0.01, 0.03, table, edges)
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(table, np.abs(points[..., 1] - np.float32(0.001)) < np.float32(0.01))
        gap2 = lambda a, b: ((a - b) ** 2).sum(axis=-1)  # noqa: E731
        limit = np.float32(0.03 * 0.03)
        expected = np.zeros((17, 13), bool)
        gx, gy = gap2(points[:, 1:], points[:, :-1]) > limit, gap2(points[1:], points[:-1]) > limit
    expected[:, 1:] |= gx
    expected[:, :-1] |= gx
    expected[1:] |= gy
    expected[:-1] |= gy
    np.testing.assert_array_equal(edges, expected)
    plane_and_edges_into(points, plane, 0.0, 0.03, table, edges)
    assert not table.any()  # no tolerance, no table


def test_grow_kernel_matches_a_synchronous_dilation_reference():
    from pickscan_tasks.kernels import grow_blob_inplace

    rng = np.random.default_rng(11)
    h, w = 15, 19
    for trial in range(20):
        z = np.where(rng.random((h, w)) < 0.15, np.nan, 1.0 + 0.004 * rng.integers(0, 3, (h, w))).astype(np.float32)
        points = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=-1)
        allowed = rng.random((h, w)) < 0.8
        blob = np.zeros((h, w), bool)
        blob[rng.integers(0, h), rng.integers(0, w)] = True
        # reference: each step adds allowed 8-neighbours of the previous mask that are depth-less, or whose
        # neighbour in the mask has a point within 5 mm
        expected = blob.copy()
        for _ in range(3):
            add = np.zeros_like(expected)
            for v, u in zip(*np.nonzero(allowed & ~expected)):
                for dv in (-1, 0, 1):
                    for du in (-1, 0, 1):
                        qv, qu = v + dv, u + du
                        if (dv or du) and 0 <= qv < h and 0 <= qu < w and expected[qv, qu]:
                            if np.isnan(z[v, u]) or (not np.isnan(z[qv, qu]) and abs(z[v, u] - z[qv, qu]) <= 0.005):
                                add[v, u] = True
            expected |= add
        grown = blob.copy()
        grow_blob_inplace(grown, allowed, points, 3, 0.005)
        np.testing.assert_array_equal(grown, expected)


def test_arm_seed_is_arm_colour_off_scene_and_off_table():
    from pickscan_tasks.kernels import arm_seed_into, colour_bins_into

    rng = np.random.default_rng(2)
    h, w, L, C = 9, 7, 8, 16
    ycc = rng.integers(0, 256, (h * w, 3), dtype=np.uint8)
    log_odds = rng.normal(0.0, 2.0, L * C * C).astype(np.float32)
    distance = rng.uniform(0.0, 0.05, (h, w)).astype(np.float32)
    distance[0, :3] = np.nan  # no depth: off the scene
    table = rng.random((h, w)) < 0.3
    bins = np.empty(h * w, np.int32)
    colour_bins_into(ycc, L, C, bins)
    coloured = (log_odds[bins] > np.float32(1.0)).reshape(h, w)
    off_scene = ~(distance < np.float32(0.02))
    out = np.empty((h, w), bool)
    arm_seed_into(ycc, log_odds, L, C, np.float32(1.0), distance, np.float32(0.02), table, out)
    np.testing.assert_array_equal(out, coloured & off_scene & ~table)
    arm_seed_into(ycc, log_odds, L, C, np.float32(1.0), distance, np.float32(0.02), np.zeros((0, 0), bool), out)
    np.testing.assert_array_equal(out, coloured & off_scene)
    assert out[0, :3].tolist() == coloured[0, :3].tolist()  # depth-less pixels go by colour alone


def test_label_counts_and_kept_labels_match_their_numpy_definitions():
    from pickscan_tasks.kernels import kept_labels_into, masked_label_counts_into

    labels = np.array([[0, 1, 1], [2, 2, 0], [2, 3, 3]], np.int32)
    mask = np.array([[True, True, False], [True, True, True], [False, True, False]])
    counts = np.zeros(4, np.int64)
    masked_label_counts_into(labels, mask, counts)
    assert counts.tolist() == [2, 1, 2, 1]  # by hand: label 0 at (0,0) and (1,2); 2 at (1,0), (1,1)
    np.testing.assert_array_equal(counts, np.bincount(labels[mask], minlength=4))

    keep = np.array([False, False, True, True])
    distance = np.full((3, 3), 0.001, np.float32)
    out = np.empty((3, 3), bool)
    assert not kept_labels_into(labels, mask, keep, distance, np.float32(0.02), out)  # kept pixels all on the scene
    np.testing.assert_array_equal(out, mask & keep[labels])
    distance[2, 1] = np.nan  # no depth is not off the scene
    assert not kept_labels_into(labels, mask, keep, distance, np.float32(0.02), out)
    distance[1, 1] = 0.02  # at rho: off the scene
    assert kept_labels_into(labels, mask, keep, distance, np.float32(0.02), out)
    distance[1, 1], distance[0, 1] = 0.0, 0.5  # off the scene, but label 1 is not kept
    assert not kept_labels_into(labels, mask, keep, distance, np.float32(0.02), out)

    rng = np.random.default_rng(5)
    labels = rng.integers(0, 7, (40, 30)).astype(np.int32)
    mask = rng.random((40, 30)) < 0.5
    counts = np.zeros(7, np.int64)
    masked_label_counts_into(labels, mask, counts)
    np.testing.assert_array_equal(counts, np.bincount(labels[mask], minlength=7))


def test_paired_icp_system_pins_one_pair_and_matches_stacked_rows():
    from pickscan_tasks.kernels import paired_icp_system_into

    A, b = np.empty((6, 6)), np.empty(6)
    # x = (1,2,3) paired with y = x + (0,0,0.002) on normal z: r = -0.002 (inside the Huber band, w = 1),
    # J = [x x n, n] = (2,-1,0, 0,0,1); e = (0,0,-0.002), x x e = (-0.004, 0.002, 0);
    # b = -J r - 0.5 [x x e, e] = 0.002 J + 0.5 (0.004, -0.002, 0, 0, 0, 0.002); the second row has no target
    x = np.array([[1.0, 2.0, 3.0], [5.0, 5.0, 5.0]])
    target = np.array([[1.0, 2.0, 3.002]])
    pairs = paired_icp_system_into(x, np.array([0, 1]), target, np.array([[0.0, 0.0, 1.0]]), 0.005, 0.5, A, b)
    assert pairs == 1
    np.testing.assert_allclose(b, [0.006, -0.003, 0, 0, 0, 0.003], atol=1e-7)

    rng = np.random.default_rng(3)
    x = rng.normal(0, 0.1, (50, 3)) + [0, 0, 0.6]
    target = x[::-1] + rng.normal(0, 0.004, (50, 3))
    normals = rng.normal(size=(50, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    index = rng.integers(0, 60, 50)  # 50..59: no target
    pairs = paired_icp_system_into(x, index, target, normals, 0.005, 0.3, A, b)
    ok = index < 50
    p, y, n = x[ok], target[index[ok]], normals[index[ok]]
    r = ((p - y) * n).sum(axis=1)
    w = np.minimum(1.0, 0.005 / np.abs(r))
    J = np.hstack([np.cross(p, n), n])
    skew = np.zeros((len(p), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
    skew -= skew.transpose(0, 2, 1)
    G = np.concatenate([-skew, np.broadcast_to(np.eye(3), skew.shape)], axis=2).reshape(-1, 6)  # 3 rows a pair
    e = (p - y).reshape(-1)
    assert pairs == ok.sum()
    np.testing.assert_allclose(A, (J * w[:, None]).T @ J + 0.3 * G.T @ G, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b, -(J * w[:, None]).T @ r - 0.3 * G.T @ e, rtol=1e-12, atol=1e-12)


def test_zbuffer_keeps_the_nearest_point_per_pixel_and_marks_the_points_outside():
    from pickscan_tasks.kernels import zbuffer_into

    K = np.array([[100.0, 0.0, 1.0], [0.0, 100.0, 1.0], [0.0, 0.0, 1.0]])  # a 3x2 (w x h) image
    points = np.array(
        [
            [0.0, 0.0, 2.0],  # u = 1, v = 1 -> pixel 4
            [0.0, 0.0, 1.0],  # same pixel, nearer: it wins
            [-0.005, -0.01, 1.0],  # u = rint(0.5) = 0 (half to even), v = 0 -> pixel 0
            [0.015, 0.0, 1.0],  # u = rint(2.5) = 2, v = 1 -> pixel 5
            [0.02, 0.0, 1.0],  # u = 3: outside
            [0.0, 0.0, 0.005],  # nearer than 1 cm
            [np.nan, 0.0, 1.0],
        ]
    )
    zbuf = np.full(6, np.inf, np.float32)
    pixel = np.empty(len(points), np.int64)
    zbuffer_into(points, K, 3, zbuf, pixel)
    np.testing.assert_array_equal(pixel, [4, 4, 0, 5, -1, -1, -1])
    np.testing.assert_array_equal(zbuf, [1.0, np.inf, np.inf, np.inf, 1.0, 1.0])


def test_photometric_system_pins_one_point_and_skips_unpaired_outside_and_far_residuals():
    from pickscan_tasks.kernels import photometric_system_add

    K = np.array([[100.0, 0.0, 2.0], [0.0, 100.0, 2.0], [0.0, 0.0, 1.0]])
    u = np.arange(5.0)
    image = np.tile(0.1 * u, (5, 1))  # I = 0.1 u: gradient 0.1 per pixel along columns, 0 along rows
    grad_u, grad_v = np.full((5, 5), 0.1), np.zeros((5, 5))
    A, b = np.zeros((6, 6)), np.zeros(6)
    # x = (0,0,1) projects to (u, v) = (2, 2): I = 0.2 against c = 0.15, r = 0.05 (inside Huber 1);
    # g = (0.1 * 100 / 1, 0, -(0.1 * 100 * 0) / 1) = (10, 0, 0); J = [x x g, g] = (0, 10, 0, 10, 0, 0)
    x = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.05, 0.0, 1.0]])  # the second has no pair, the third projects to u = 7
    rows = photometric_system_add(x, np.array([0, 1, 0]), 1, np.array([0.15, 0.15, 0.15]), image, grad_u, grad_v, K, 1.0, 2.0, A, b)
    assert rows == 1
    expected = np.zeros((6, 6))
    expected[np.ix_([1, 3], [1, 3])] = 2.0 * 100.0
    np.testing.assert_allclose(A, expected, atol=1e-12)
    np.testing.assert_allclose(b, [0, -1.0, 0, -1.0, 0, 0], atol=1e-12)  # -2 J r

    # x = (0.01, 0, 1) -> u = 3, I = 0.3 against c = 0.0: r = 0.3 beyond Huber 0.1, weight 0.1 / 0.3;
    # g = (10, 0, -0.1 * 100 * 0.01) = (10, 0, -0.1); J = (0, 10 + 0.01 * 0.1, 0, 10, 0, -0.1)
    A, b = np.zeros((6, 6)), np.zeros(6)
    photometric_system_add(np.array([[0.01, 0.0, 1.0]]), np.array([0]), 1, np.array([0.0]), image, grad_u, grad_v, K, 0.1, 1.0, A, b)
    J = np.array([0.0, 10.001, 0.0, 10.0, 0.0, -0.1])
    np.testing.assert_allclose(A, np.outer(J, J) / 3.0, rtol=1e-12)
    np.testing.assert_allclose(b, -J * 0.1, rtol=1e-12)  # -(0.1 / 0.3) J 0.3
