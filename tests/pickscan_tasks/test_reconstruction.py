"""Reconstruction of a rendered object seen from all sides, the pose graph, and the frame choice."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pickscan_tasks.config import ReconstructionParams
from pickscan_tasks.metrics import chamfer_distance, sample_surface
from pickscan_tasks.reconstruction import (
    FrameData,
    PoseEdge,
    fusable_mask,
    hold_resting_poses,
    loop_candidates,
    optimise_pose_graph,
    propagate_keyframe_corrections,
    reconstruct_object,
    refined_object_poses,
    reference_frame,
    register,
    select_frames,
    Track,
)
from storage.geometry import invert_rigid, unit_rays
from tests.poses import turn_z

H, W = 120, 160
K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])


def object_mesh():
    """An asymmetric object: a 9x6x4 cm box with a 2 cm cylinder standing off-centre on it (object frame)."""
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(0.09, 0.06, 0.04).translate((-0.045, -0.03, -0.02))
    post = o3d.geometry.TriangleMesh.create_cylinder(0.01, 0.04, resolution=24).translate((0.025, 0.01, 0.035))
    return box + post


def finger_mesh():
    """A 'finger' gripping the box's side: a cylinder along z at x = -0.055 (arm pixels)."""
    import open3d as o3d

    return o3d.geometry.TriangleMesh.create_cylinder(0.008, 0.05, resolution=16).translate((-0.055, 0.0, 0.0))


def look_at(eye: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at ``eye`` looking at the origin."""
    z = -eye / np.linalg.norm(eye)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def render_views(num: int, seed: int = 0, pose_noise: tuple[float, float] = (0.0, 0.0), turns: float = 2.0, finger: bool = True) -> tuple[dict[int, FrameData], np.ndarray]:
    """``num`` views on a sphere of 0.4 m around the object (a spiral from pole to pole turning ``turns`` times, as a
    hand turns an object: every side is seen, neighbouring frames overlap), with
    1 mm depth noise, the finger marked as arm *and* included in the object mask (a sloppy tracker), and
    tracker poses ``T_wo`` = identity perturbed by (rotation deg, translation m) noise.

    Returns:
        (frames, true (num,4,4) object-to-world = identity).
    """
    import open3d as o3d

    rng = np.random.default_rng(seed)
    scene = o3d.t.geometry.RaycastingScene()
    obj = object_mesh()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(obj))
    if finger:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(finger_mesh()))
    tri_centres = np.asarray(obj.vertices)[np.asarray(obj.triangles)].mean(axis=1)
    face_rgb = (np.clip(0.5 + 6 * tri_centres, 0, 1) * 255).astype(np.uint8)
    s = (np.arange(num) + 0.5) / num
    polar, azimuth = np.arccos(1 - 2 * s), 2 * np.pi * turns * s
    eyes = 0.4 * np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1)
    frames = {}
    for f, eye in enumerate(eyes):
        T_wc = look_at(eye)
        # rays through integer pixel centres with camera z = 1, so that t_hit is the z-depth (our convention)
        directions = unit_rays(K, H, W).astype(np.float64) @ T_wc[:3, :3].T
        rays = np.concatenate([np.broadcast_to(T_wc[:3, 3], directions.shape), directions], axis=1).reshape(H, W, 6)
        hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        t = hit["t_hit"].numpy()
        geom = hit["geometry_ids"].numpy()
        prim = hit["primitive_ids"].numpy()
        seen = np.isfinite(t)
        depth = np.where(seen, t + rng.normal(0, 0.001, t.shape), np.nan).astype(np.float32)
        rgb = np.zeros((H, W, 3), np.uint8)
        on_object = seen & (geom == 0)
        rgb[on_object] = face_rgb[prim[on_object]]
        arm = seen & (geom == 1)
        rgb[arm] = (200, 150, 120)
        noise = np.eye(4)
        noise[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) / np.sqrt(3) * np.radians(pose_noise[0])).as_matrix()
        noise[:3, 3] = rng.normal(size=3) / np.sqrt(3) * pose_noise[1]
        frames[f] = FrameData(rgb=rgb, depth=depth, object_mask=on_object | arm, arm_mask=arm, T_wc=T_wc, T_wo=noise if f else np.eye(4))
    return frames, np.tile(np.eye(4), (num, 1, 1))


def reconstruct(frames: dict[int, FrameData], params: ReconstructionParams):
    n = len(frames)
    return reconstruct_object(frames.__getitem__, K, (0, n - 1), 0, np.ones(n, bool), np.stack([frames[i].T_wc for i in range(n)]), np.stack([frames[i].T_wo for i in range(n)]), params)


# the bounds on the correction are three times the simulated tracker noise below
PARAMS = ReconstructionParams(interaction_stride=1, keyframe_interval=3, weight_threshold=2.0, max_correction_deg=6.0, max_correction_m=0.018)


@pytest.fixture(scope="module")
def views():
    """96 views, two turns (about 8 degrees apart), tracker poses off by 2 degrees and 6 mm rms per frame."""
    return render_views(96, pose_noise=(2.0, 0.006))


@pytest.fixture(scope="module")
def result(views):
    return reconstruct(views[0], PARAMS)


def test_reconstruction_of_an_object_seen_from_all_sides_is_accurate_and_closed():
    import trimesh

    result = reconstruct(render_views(96, seed=1, finger=False)[0], PARAMS)
    truth = object_mesh()
    true_points = sample_surface(np.asarray(truth.vertices), np.asarray(truth.triangles), 10_000, seed=1)
    assert len(result.faces) > 1000
    points = sample_surface(result.vertices, result.faces, 10_000, seed=0)
    assert chamfer_distance(points, true_points) < 0.002  # in the object frame: no alignment needed (measured 1.2 mm)
    mesh = trimesh.Trimesh(result.vertices, result.faces, process=True)
    assert mesh.is_watertight
    assert result.vertex_colors.shape == (len(result.vertices), 3) and result.vertex_colors.std() > 10


def test_arm_pixels_are_never_fused(result):
    # the finger (radius 8 mm at x = -0.055) was in every object mask; no surface may lie inside its volume
    truth = object_mesh()
    true_points = sample_surface(np.asarray(truth.vertices), np.asarray(truth.triangles), 10_000, seed=1)
    assert chamfer_distance(sample_surface(result.vertices, result.faces, 10_000, seed=0), true_points) < 0.0025  # measured 1.6 mm
    v = result.vertices
    inside = (np.hypot(v[:, 0] + 0.055, v[:, 1]) < 0.006) & (np.abs(v[:, 2]) < 0.02)
    assert not inside.any()
    assert v[:, 0].min() > -0.05  # the box ends at -0.045; the finger would reach -0.063


def test_tracking_corrects_the_trackers_pose_noise(views, result):
    frames, truth = views
    noisy = np.stack([frames[i].T_wo for i in range(len(frames))])

    def errors(poses):
        rel = invert_rigid(truth) @ poses
        return np.degrees(np.linalg.norm(Rotation.from_matrix(rel[:, :3, :3]).as_rotvec(), axis=1)), np.linalg.norm(rel[:, :3, 3], axis=1)

    noisy_deg, noisy_m = errors(noisy)
    deg, metres = errors(result.T_wo)
    assert np.median(deg) < np.median(noisy_deg) and np.median(metres) < 0.5 * np.median(noisy_m)
    assert np.median(metres) < 0.003  # measured 1.6 mm (the tracker's: 5 mm)
    assert result.stats["loop_closures"] > 0 and result.stats["frames_lost"] == 0


def test_pose_graph_spreads_a_loop_closure_over_the_chain():
    # four nodes on a line 10 cm apart; the odometry says every step is 11 cm, a loop closure from the last
    # to the first says 30 cm (the truth). The loop edge is certain here, so the optimum is near the truth.
    truth = np.tile(np.eye(4), (4, 1, 1))
    truth[:, 0, 3] = [0.0, 0.1, 0.2, 0.3]
    drifted = truth.copy()
    drifted[:, 0, 3] = [0.0, 0.11, 0.22, 0.33]
    info = np.eye(6) * 1000
    edges = [PoseEdge(i + 1, i, invert_rigid(drifted[i]) @ drifted[i + 1], info, loop=False) for i in range(3)]
    edges.append(PoseEdge(3, 0, invert_rigid(truth[0]) @ truth[3], info * 100, loop=False))
    optimised = optimise_pose_graph(drifted, edges, reference=0, max_correspondence_m=0.01)
    np.testing.assert_allclose(optimised[0], truth[0], atol=1e-9)  # the reference node does not move
    assert abs(optimised[3, 0, 3] - 0.3) < 0.005
    steps = np.diff(optimised[:, 0, 3])
    np.testing.assert_allclose(steps, steps.mean(), atol=1e-3)  # the error is spread evenly


def test_pose_graph_with_consistent_edges_keeps_the_poses():
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[1, :3, :3] = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    poses[2, :3, 3] = [0.05, 0.02, 0.0]
    edges = [PoseEdge(s, t, invert_rigid(poses[t]) @ poses[s], np.eye(6), loop=(s, t) == (2, 0)) for s, t in ((1, 0), (2, 1), (2, 0))]
    np.testing.assert_allclose(optimise_pose_graph(poses, edges, 0, 0.01), poses, atol=1e-6)


def test_loop_candidates_pair_keyframes_looking_alike_but_not_neighbours():
    poses = np.tile(np.eye(4), (4, 1, 1))  # all look along +z except node 2
    poses[2, :3, :3] = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    assert loop_candidates(poses, 30.0, 3) == [(0, 3), (1, 3)]  # (2, 3) are neighbours, 2 looks elsewhere
    assert loop_candidates(poses, 30.0, 1) == [(0, 3)]
    assert loop_candidates(poses, 30.0, 0) == []


def test_keyframe_corrections_propagate_to_the_frames_tracked_after_them():
    T = np.tile(np.eye(4), (4, 1, 1))
    track = Track(frames=np.arange(4), T_oc=T, ok=np.ones(4, bool), registered=np.ones(4, bool), keyframes=[0, 2], keyframe_clouds=[])
    moved = np.tile(np.eye(4), (2, 1, 1))
    moved[1, 0, 3] = 0.01
    out = propagate_keyframe_corrections(track, moved)
    np.testing.assert_allclose(out[:, 0, 3], [0, 0, 0.01, 0.01])


def test_untracked_frames_take_the_correction_of_the_nearest_tracked_frame():
    tracker = np.tile(np.eye(4), (5, 1, 1))
    tracker[4] = np.nan
    T_wc = np.tile(np.eye(4), (5, 1, 1))
    refined_oc = np.tile(np.eye(4), (1, 1, 1))
    refined_oc[0, 1, 3] = -0.02  # camera 2 cm below the object frame -> object 2 cm up
    out = refined_object_poses(np.array([1]), refined_oc, T_wc, tracker)
    np.testing.assert_allclose(out[:4, 1, 3], 0.02)
    assert np.isnan(out[4]).all()


def test_frame_choice_strides_the_span_and_spreads_resting_frames():
    usable = np.ones(100, bool)
    usable[40] = False
    params = ReconstructionParams(interaction_stride=5, rest_stride=10, max_rest_frames=4)
    inside, resting = select_frames((30, 60), usable, params)
    assert inside.tolist() == [30, 35, 45, 50, 55, 60]
    assert resting.tolist() == [0, 20, 70, 90]  # 0, 10, 20, 70, 80, 90 thinned to 4


def test_reference_frame_is_the_best_frame_or_the_nearest_usable_one_in_the_span():
    usable = np.zeros(20, bool)
    usable[[2, 9, 13, 17]] = True
    assert reference_frame(usable, 9, (5, 15)) == 9
    assert reference_frame(usable, 11, (5, 15)) == 9  # 9 and 13 tie: the lower
    assert reference_frame(usable, 12, (5, 15)) == 13
    assert reference_frame(usable, 16, (10, 16)) == 13  # 17 is nearer but outside the span
    assert reference_frame(usable, 7, (5, 8)) == 9  # nothing usable inside: the nearest anywhere
    assert reference_frame(np.zeros(20, bool), 7, (5, 8)) is None


def test_fusable_mask_removes_the_dilated_arm_the_rim_and_depthless_pixels():
    obj = np.zeros((9, 9), bool)
    obj[1:8, 1:8] = True
    arm = np.zeros((9, 9), bool)
    arm[4, 8] = True
    depth = np.full((9, 9), 0.5, np.float32)
    depth[4, 2] = np.nan
    m = fusable_mask(obj, arm, depth, ReconstructionParams(mask_erosion_px=1, arm_dilation_px=2))
    expected = np.zeros((9, 9), bool)
    expected[2:7, 2:7] = True
    expected[2:7, 6] = False  # columns 6..8 of rows 2..6 are within 2 px of the arm pixel
    expected[4, 2] = False
    np.testing.assert_array_equal(m, expected)


@pytest.mark.parametrize("method", ["point_to_plane", "colored"])
def test_registration_with_nothing_within_reach_fails_without_raising(method):
    import open3d as o3d

    rng = np.random.default_rng(0)
    clouds = []
    for offset in (0.0, 1.0):  # a metre apart, far beyond the correspondence distance
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.uniform(-0.05, 0.05, (200, 3)) + offset))
        cloud.colors = o3d.utility.Vector3dVector(rng.uniform(0, 1, (200, 3)))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.02, max_nn=30))
        clouds.append(cloud)
    T, fitness, rmse = register(clouds[0], clouds[1], np.eye(4), ReconstructionParams(icp_method=method))
    assert fitness == 0.0 and rmse == 0.0
    np.testing.assert_allclose(T, np.eye(4))  # the start is kept


def test_a_stretch_at_rest_takes_the_mean_of_its_registrations():
    # Frames 10, 11, 12 (tracked in the order 12, 10, 11) rest: the tracker holds one pose. Their registrations
    # put the object turned +2, -2 and (unregistered) +5 degrees about z; all three get the mean, 0 degrees.
    # Frames 20 and 21 move (the tracker's pose changes): they keep their own poses.
    T_wc = np.stack([np.eye(4)] * 30)
    T_wc[:, 2, 3] = -0.5  # the camera 0.5 m behind the world origin
    T_wo = np.full((30, 4, 4), np.nan)
    T_wo[10:13] = np.eye(4)
    T_wo[20], T_wo[21] = turn_z(1.0), turn_z(3.0)
    frames = np.array([12, 10, 11, 20, 21])
    object_turns = [2.0, -2.0, 5.0, 1.5, 2.5]
    T_oc = np.stack([invert_rigid(turn_z(a)) @ T_wc[f] for a, f in zip(object_turns, frames)])
    registered = np.array([True, True, False, True, True])
    held = hold_resting_poses(frames, T_oc, registered, T_wc, T_wo)
    for n in range(3):
        np.testing.assert_allclose(T_wc[frames[n]] @ invert_rigid(held[n]), np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(held[3:], T_oc[3:])


def test_a_stretch_at_rest_without_a_registration_keeps_its_poses():
    T_wc = np.stack([np.eye(4)] * 5)
    T_wo = np.stack([np.eye(4)] * 5)
    frames = np.array([1, 2, 3])
    T_oc = np.stack([invert_rigid(turn_z(a)) for a in (1.0, 2.0, 3.0)])
    T_oc[1] = np.nan  # a lost frame is no member
    held = hold_resting_poses(frames, T_oc, np.zeros(3, bool), T_wc, T_wo)
    np.testing.assert_array_equal(held, T_oc)
