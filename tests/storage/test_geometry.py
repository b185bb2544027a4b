"""Convention pins for storage.geometry, with hand-computed numbers."""

import numpy as np
import pytest

from storage.geometry import (
    OPENGL_TO_OPENCV_CAMERA,
    backproject_depth,
    invert_rigid,
    mean_rigid,
    nearest_rotation,
    poses_from_quaternions,
    project_points,
    quaternions_from_poses,
    rigidity_errors,
    scale_intrinsics,
)
from tests.poses import turn_z


def test_scale_intrinsics_maps_image_centre_to_image_centre():
    # 720x960 RGB whose principal point is the exact image centre (359.5, 479.5) with integer pixel centres.
    K = np.array([[1000.0, 0.0, 359.5], [0.0, 1010.0, 479.5], [0.0, 0.0, 1.0]])
    Kd = scale_intrinsics(K, 192 / 720, 256 / 960)
    assert Kd[0, 0] == pytest.approx(1000.0 * 192 / 720)  # 266.666...
    assert Kd[1, 1] == pytest.approx(1010.0 * 256 / 960)  # 269.333..., fy kept separate from fx
    assert Kd[0, 2] == pytest.approx(95.5)  # centre of a 192-wide image
    assert Kd[1, 2] == pytest.approx(127.5)  # centre of a 256-high image


def test_scale_intrinsics_uses_each_axis_ratio():
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    Kd = scale_intrinsics(K, 0.5, 0.25)
    np.testing.assert_allclose(Kd, [[250.0, 0.0, 159.75], [0.0, 125.0, 59.625], [0.0, 0.0, 1.0]])


def test_scale_intrinsics_agrees_with_cv2_resize_of_a_dot():
    import cv2

    # A bright dot at source pixel (u, v) = (300, 200) of a 640x480 image, resized by 1/4 with INTER_AREA:
    # its centroid must land where the scaled K says pixel 300,200 goes.
    img = np.zeros((480, 640), np.float32)
    img[200:204, 300:304] = 1.0  # a 4x4 block centred at (301.5, 201.5)
    small = cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA)
    vv, uu = np.nonzero(small)
    centroid = (np.average(uu, weights=small[vv, uu]), np.average(vv, weights=small[vv, uu]))
    K = np.array([[1.0, 0.0, 301.5], [0.0, 1.0, 201.5], [0.0, 0.0, 1.0]])
    Kd = scale_intrinsics(K, 0.25, 0.25)
    assert centroid == pytest.approx((Kd[0, 2], Kd[1, 2]))


def test_opengl_to_opencv_flips_y_and_z_of_the_camera_only():
    # ARKit camera at (1,2,3) with identity rotation looks along world -z with y up.
    T_gl = np.eye(4)
    T_gl[:3, 3] = [1, 2, 3]
    T_cv = T_gl @ OPENGL_TO_OPENCV_CAMERA
    np.testing.assert_allclose(T_cv[:3, 3], [1, 2, 3])  # the world is left as recorded
    np.testing.assert_allclose(T_cv[:3, 2], [0, 0, -1])  # OpenCV +z (forward) is world -z
    np.testing.assert_allclose(T_cv[:3, 1], [0, -1, 0])  # OpenCV +y (down) is world -y


def test_known_pose_maps_known_point_to_known_pixel():
    K = np.array([[200.0, 0.0, 95.5], [0.0, 200.0, 127.5], [0.0, 0.0, 1.0]])
    T_gl = np.eye(4)
    T_gl[:3, 3] = [1, 2, 3]
    T_cv = T_gl @ OPENGL_TO_OPENCV_CAMERA
    # 1 m in front of the camera and 0.5 m above its axis: up is -y in OpenCV, so 100 px above the centre.
    uv = project_points(K, invert_rigid(T_cv), np.array([[1.0, 2.5, 2.0]]))
    np.testing.assert_allclose(uv, [[95.5, 27.5]])


def test_quaternion_round_trip_and_convention():
    # +90 degrees about y, scalar-last: rotates +x to -z.
    q = np.array([[0.0, np.sqrt(0.5), 0.0, np.sqrt(0.5)]])
    T = poses_from_quaternions(q, np.array([[0.1, 0.2, 0.3]]))
    np.testing.assert_allclose(T[0, :3, :3] @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    q2, t2 = quaternions_from_poses(T)
    np.testing.assert_allclose(q2, q, atol=1e-12)
    np.testing.assert_allclose(t2, [[0.1, 0.2, 0.3]])


def test_rigidity_errors_flag_scaled_and_nan_poses():
    good = np.eye(4)
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    nan = np.full((4, 4), np.nan)
    err = rigidity_errors(np.stack([good, scaled, nan]))
    assert err[0] == 0.0 and err[1] == pytest.approx(3.0) and np.isnan(err[2])


def test_backproject_then_project_is_identity():
    K = np.array([[200.0, 0.0, 95.5], [0.0, 210.0, 127.5], [0.0, 0.0, 1.0]])
    depth = np.full((256, 192), 2.0, np.float32)
    depth[0, 0] = np.nan
    pts = backproject_depth(depth, K)
    assert np.isnan(pts[0, 0]).all()
    np.testing.assert_allclose(pts[127, 95], [-0.5 * 2.0 / 200.0, -0.5 * 2.0 / 210.0, 2.0], rtol=1e-6)
    uv = project_points(K, np.eye(4), pts[10, 20][None])
    np.testing.assert_allclose(uv, [[20.0, 10.0]], atol=1e-4)


def test_nearest_rotation_of_a_scaled_rotation_is_the_rotation():
    R = turn_z(30.0)[:3, :3]
    np.testing.assert_allclose(nearest_rotation(2.5 * R), R, atol=1e-12)


def test_mean_rigid_of_opposite_turns_is_no_turn_and_averages_the_translations():
    mean = mean_rigid(np.stack([turn_z(10.0, (0.01, 0.0, 0.0)), turn_z(-10.0, (0.03, 0.02, 0.0))]))
    np.testing.assert_allclose(mean[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(mean[:3, 3], [0.02, 0.01, 0.0], atol=1e-12)
    np.testing.assert_allclose(mean[3], [0, 0, 0, 1])


def test_mean_rigid_of_one_pose_is_that_pose():
    T = turn_z(37.0, (0.1, -0.2, 0.3))
    np.testing.assert_allclose(mean_rigid(T[None]), T, atol=1e-12)
