"""Step 11: per-object 3D reconstruction and pose refinement on Open3D (CPU), BundleSDF's job without a GPU.

For one object: choose frames (its handled span with a stride, plus resting frames that add views), mask
its RGB-D (arm pixels never), track the object in the camera frame-to-model (Open3D tensor point-to-plane or
coloured ICP against the registered keyframe points, starting from the tracker's pose), tie the keyframes with
odometry and loop closure edges into a pose graph optimised globally, fuse the frames into a TSDF in the
object frame (tensor ``VoxelBlockGrid``), extract the mesh and keep its largest component.

Conventions: poses are 4x4 float64 in metres. ``T_wc`` camera-to-world (OpenCV camera axes), ``T_wo``
object-to-world (the object frame of the tracking stage: origin at the object's centroid in its best frame,
axes parallel to the world's), ``T_oc`` camera-to-object (a pose-graph node), ``T_co = T_oc^-1``
object-in-camera (BundleSDF's ``ob_in_cam``). Images are (h,w) at the store's working resolution.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from prefect import task

from pickscan_tasks.common import STEP_CACHE_POLICY, StoreRef, writing_step
from pickscan_tasks.config import ReconstructionParams
from pickscan_tasks.masks import dilate_square
from storage.errors import ScanInputError
from storage.geometry import invert_rigid, mean_rigid, unit_rays
from storage.store import ScanStore


@dataclass
class FrameData:
    """One frame's inputs for the reconstruction of one object.

    Attributes:
        rgb: (h,w,3) uint8.
        depth: (h,w) float32 metres, NaN where none.
        object_mask: (h,w) bool, the object's pixels.
        arm_mask: (h,w) bool, arm pixels (never fused).
        T_wc: (4,4) camera-to-world.
        T_wo: (4,4) the tracker's object-to-world, NaN where unknown.
    """

    rgb: np.ndarray
    depth: np.ndarray
    object_mask: np.ndarray
    arm_mask: np.ndarray
    T_wc: np.ndarray
    T_wo: np.ndarray


@dataclass
class PoseEdge:
    """A pose-graph edge: ``transformation`` maps points of node ``source`` into the frame of node ``target``.

    Attributes:
        source, target: node indices.
        transformation: (4,4) ``T_oc[target]^-1 @ T_oc[source]`` as measured.
        information: (6,6) information matrix (Open3D's, rotation first).
        loop: True for loop closures (may be pruned by the optimiser), False for odometry.
    """

    source: int
    target: int
    transformation: np.ndarray
    information: np.ndarray
    loop: bool


@dataclass
class ObjectReconstruction:
    """The result for one object.

    Attributes:
        vertices: (V,3) float64 object frame, metres.
        faces: (F,3) int64, counter-clockwise seen from outside.
        vertex_colors: (V,3) uint8 RGB.
        T_wo: (T,4,4) refined object-to-world for every frame of the scan, NaN where unknown.
        stats: frames used, keyframes, loop closures, lost frames, timings (JSON-serialisable).
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray
    T_wo: np.ndarray
    stats: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------- frame choice
def select_frames(span: tuple[int, int], usable: np.ndarray, params: ReconstructionParams) -> tuple[np.ndarray, np.ndarray]:
    """Frames to reconstruct from: the handled span with a stride, and resting frames outside it.

    Args:
        span: inclusive ``(first, last)`` frame of the object's handling.
        usable: (T,) bool, frames with a pose and a large enough fusable mask.

    Returns:
        (span frames, resting frames), increasing int arrays; at most ``max_rest_frames`` resting frames,
        evenly spread over the usable ones taken every ``rest_stride`` frames.
    """
    first, last = span
    inside = np.arange(first, last + 1, params.interaction_stride)
    inside = inside[usable[inside]]
    outside = np.r_[np.arange(first - params.rest_stride, -1, -params.rest_stride)[::-1], np.arange(last + params.rest_stride, len(usable), params.rest_stride)]
    outside = outside[usable[outside]] if len(outside) else outside.astype(int)
    if len(outside) > params.max_rest_frames:
        outside = outside[np.linspace(0, len(outside) - 1, params.max_rest_frames).round().astype(int)]
    return inside.astype(int), outside.astype(int)


def reference_frame(usable: np.ndarray, best_frame: int, span: tuple[int, int]) -> int | None:
    """The frame that fixes the object frame: the best frame when usable, else the usable frame nearest to it
    inside the inclusive ``span``, else the usable frame nearest to it anywhere (lower index on ties); None
    when no frame is usable. The tracker's object-to-world pose relates any of them to the best frame's
    object frame, so the mesh lands in the same frame whichever is taken."""
    candidates = np.flatnonzero(usable)
    if not len(candidates):
        return None
    first, last = span
    inside = candidates[(candidates >= first) & (candidates <= last)]
    pool = inside if len(inside) else candidates
    return int(pool[np.argmin(np.abs(pool - best_frame))])


def fusable_mask(object_mask: np.ndarray, arm_mask: np.ndarray, depth: np.ndarray, params: ReconstructionParams) -> np.ndarray:
    """(h,w) bool pixels of the object that may be fused: eroded object mask, minus the dilated arm, with depth."""
    mask = object_mask.astype(np.uint8)
    if params.mask_erosion_px:
        mask = cv2.erode(mask, np.ones((2 * params.mask_erosion_px + 1,) * 2, np.uint8))
    arm = dilate_square(np.asarray(arm_mask, dtype=bool), params.arm_dilation_px)
    with np.errstate(invalid="ignore"):
        has_depth = np.isfinite(depth) & (depth > 0) & (depth <= params.depth_trunc_m)
    return (mask > 0) & ~arm & has_depth


def masked_points(depth: np.ndarray, rgb: np.ndarray, mask: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N,3) float32 and their colours (N,3) float32 in [0,1] of the pixels in ``mask``."""
    h, w = depth.shape
    idx = np.flatnonzero(mask.ravel())
    points = unit_rays(K, h, w)[idx] * depth.ravel()[idx, None].astype(np.float32)
    return points, rgb.reshape(-1, 3)[idx].astype(np.float32) / 255.0


# ---------------------------------------------------------------------------------------------- Open3D glue
# Registration uses Open3D's legacy (Eigen) pipeline: on the clouds of one object (hundreds to a few thousand
# points) its ICP ran 4x faster than the tensor one (12 against 36-50 ms for 20 iterations, 700 to 5000
# points, 2 cores) with the same point-to-plane and coloured estimators; TSDF fusion uses the tensor API.
def point_cloud(points: np.ndarray, colors: np.ndarray | None = None, voxel_m: float | None = None, normals_radius: float | None = None):
    """An Open3D point cloud of (N,3) points (and (N,3) colours in [0,1]), optionally voxel-averaged and with
    normals estimated from up to 30 neighbours within ``normals_radius``."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if colors is not None:
        cloud.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64))
    if voxel_m is not None:
        cloud = cloud.voxel_down_sample(voxel_m)
    if normals_radius is not None:
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normals_radius, max_nn=30))
    return cloud


def register(source, target, init: np.ndarray, params: ReconstructionParams) -> tuple[np.ndarray, float, float]:
    """Align cloud ``source`` to ``target`` (which has normals) by ICP from ``init``, coarse to fine: first with
    three times the correspondence distance and robust threshold (the start may be a centimetre off), then at
    ``icp_max_correspondence_m`` and ``icp_robust_m`` (Tukey).

    Returns:
        (4,4) transformation mapping source points into the target frame, fitness (matched fraction of the
        source at the fine stage), inlier RMSE in metres.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.asarray(init, np.float64)
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=params.icp_iterations)
    for scale in (3.0, 1.0):
        kernel = reg.TukeyLoss(scale * params.icp_robust_m)
        distance = scale * params.icp_max_correspondence_m
        if params.icp_method == "colored" and source.has_colors() and target.has_colors():
            try:
                result = reg.registration_colored_icp(source, target, distance, T, reg.TransformationEstimationForColoredICP(lambda_geometric=0.968, kernel=kernel), criteria)
            except RuntimeError as exc:
                # coloured ICP raises where point-to-plane returns fitness 0: nothing of the source within reach
                if "No correspondences" not in str(exc):
                    raise
                return np.asarray(init, np.float64).copy(), 0.0, 0.0
        else:
            result = reg.registration_icp(source, target, distance, T, reg.TransformationEstimationPointToPlane(kernel), criteria)
        T = np.asarray(result.transformation)
    return T.copy(), float(result.fitness), float(result.inlier_rmse)


def information_matrix(source, target, transformation: np.ndarray, max_correspondence_m: float) -> np.ndarray:
    """(6,6) information matrix of a registration (Open3D's: from the correspondences' point positions)."""
    import open3d as o3d

    return np.asarray(o3d.pipelines.registration.get_information_matrix_from_point_clouds(source, target, max_correspondence_m, transformation))


# ---------------------------------------------------------------------------------------------- tracking
@dataclass
class Track:
    """Frame-to-model tracking of one object.

    Attributes:
        frames: (n,) frame indices in the order they were tracked.
        T_oc: (n,4,4) camera-to-object per tracked frame.
        ok: (n,) bool, the frame has a pose and is fused.
        registered: (n,) bool, its pose comes from registration to the model (fitness at least ``min_fitness``);
            the other fused frames keep the tracker's own pose.
        keyframes: positions (into ``frames``) of the keyframes.
        keyframe_clouds: camera-frame tensor clouds (with normals) of the keyframes.
    """

    frames: np.ndarray
    T_oc: np.ndarray
    ok: np.ndarray
    registered: np.ndarray
    keyframes: list[int]
    keyframe_clouds: list


def within_tracker_bounds(T_oc: np.ndarray, frame: FrameData, params: ReconstructionParams) -> bool:
    """Whether camera-to-object ``T_oc`` puts the object within ``max_correction_deg`` and ``max_correction_m``
    of the tracker's pose (true when the tracker has none): ICP that slides along a symmetric or half-hidden
    object must not carry the model away from the tracker, whose poses do not drift."""
    if not np.isfinite(frame.T_wo).all():
        return True
    delta = invert_rigid(frame.T_wo) @ frame.T_wc @ invert_rigid(T_oc)  # refined object frame in the tracker's
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    return bool(angle <= params.max_correction_deg and np.linalg.norm(delta[:3, 3]) <= params.max_correction_m)


def track_frames(order: list[int], read: Callable[[int], FrameData], K: np.ndarray, params: ReconstructionParams) -> Track:
    """Track the object frame by frame against a model: the points of the keyframes registered so far, in the
    object frame, voxel-averaged (``model_voxel_m``), with normals. A new keyframe every ``keyframe_interval``
    tracked frames joins the model.

    Why not the TSDF's surface as the model (KinectFusion): Open3D's extracted TSDF points lie about 1.5 mm off
    the true surface here, and registering to them biased every frame by as much (measured on the rendered
    test object: 1.5 mm against 0.1-0.35 mm for the keyframe points).

    The first frame of ``order`` (the best frame) starts the model at the tracker's pose and fixes the object
    frame. Each frame starts from its tracker pose corrected by the last correction found
    (``T_wo_refined @ T_wo_tracker^-1`` in the world, which carries drift of the tracker over; reset after a
    jump in time); a frame without a tracker pose starts from the last refined object-to-world pose. A frame
    whose registration fails or leaves the tracker's bounds (:func:`within_tracker_bounds`) keeps the tracker's
    pose.

    Args:
        order: frame indices, the first being the reference.
        read: frame index -> :class:`FrameData`.
    """
    import open3d as o3d

    radius = 3 * params.model_voxel_m
    model = None
    model_points = np.zeros((0, 3))
    T_oc = np.full((len(order), 4, 4), np.nan)
    ok = np.zeros(len(order), bool)
    refined = np.zeros(len(order), bool)
    keyframes: list[int] = []
    clouds: list = []
    correction = np.eye(4)
    last_T_wo = None
    previous = None
    for n, f in enumerate(order):
        if previous is not None and abs(f - previous) > params.interaction_stride:
            correction = np.eye(4)  # a jump in time (back to the best frame, a resting frame): start afresh
        previous = f
        fr = read(f)
        mask = fusable_mask(fr.object_mask, fr.arm_mask, fr.depth, params)
        points, colors = masked_points(fr.depth, fr.rgb, mask, K)
        if len(points) < 30:
            continue
        init_T_wo = correction @ fr.T_wo if np.isfinite(fr.T_wo).all() else last_T_wo
        if init_T_wo is None:
            continue
        init = invert_rigid(init_T_wo) @ fr.T_wc
        cloud = point_cloud(points, colors, params.model_voxel_m)
        T, registered = init, model is None
        if model is not None:
            T, fitness, _ = register(cloud, model, init, params)
            registered = fitness >= params.min_fitness and within_tracker_bounds(T, fr, params)
            if not registered:
                # Mostly a side the model has not seen yet, or a registration that ran off: keep the tracker's
                # pose and fuse the frame, so that the model grows over a new side; without a tracker pose the
                # frame is lost.
                if not np.isfinite(fr.T_wo).all():
                    T_oc[n] = init
                    continue
                T = invert_rigid(fr.T_wo) @ fr.T_wc
        T_oc[n], ok[n], refined[n] = T, True, registered
        last_T_wo = fr.T_wc @ invert_rigid(T)
        if registered and np.isfinite(fr.T_wo).all():
            correction = last_T_wo @ invert_rigid(fr.T_wo)
        if (int(ok.sum()) - 1) % params.keyframe_interval == 0:
            keyframes.append(n)
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
            clouds.append(cloud)
            model_points = np.concatenate([model_points, np.asarray(cloud.points) @ T[:3, :3].T + T[:3, 3]])
            model = point_cloud(model_points, None, params.model_voxel_m, radius)
    return Track(np.asarray(order, int), T_oc, ok, refined, keyframes, clouds)


# ---------------------------------------------------------------------------------------------- pose graph
def viewing_directions(T_oc: np.ndarray) -> np.ndarray:
    """(n,4,4) camera-to-object -> (n,3) unit optical axes (camera +z) in the object frame."""
    return T_oc[:, :3, 2] / np.linalg.norm(T_oc[:, :3, 2], axis=1, keepdims=True)


def loop_candidates(T_oc: np.ndarray, max_angle_deg: float, per_node: int) -> list[tuple[int, int]]:
    """Pairs ``(i, j)``, ``j > i + 1``, of keyframes whose viewing directions differ by at most ``max_angle_deg``,
    each keyframe ``j`` keeping its ``per_node`` closest earlier ones."""
    d = viewing_directions(T_oc)
    cos = np.clip(d @ d.T, -1, 1)
    pairs = []
    for j in range(2, len(d)):
        earlier = np.arange(j - 1)
        close = earlier[np.degrees(np.arccos(cos[j, earlier])) <= max_angle_deg]
        close = close[np.argsort(-cos[j, close])][:per_node]
        pairs += [(int(i), j) for i in sorted(close)]
    return pairs


def keyframe_edges(T_oc: np.ndarray, clouds: list, tracker_T_oc: np.ndarray, params: ReconstructionParams) -> list[PoseEdge]:
    """Odometry edges between consecutive keyframes, loop closures between keyframes looking alike, and the
    tracker's poses as priors.

    Odometry is the relative pose of the two keyframes as tracked against the model (re-registering the two
    single frames to each other is less accurate: measured 2 mm against 0.1-0.35 mm on the rendered test object).
    A loop closure is measured by registering the two keyframe clouds from the tracked relative pose and left
    out when less than ``min_fitness`` of the points match. Information matrices come from the correspondences.
    A prior edge ties every keyframe to the first by the tracker's relative pose (where the tracker has one)
    with ``tracker_prior_weight`` times the mean odometry information: frame-to-model tracking drifts over
    hundreds of frames, the tracker does not.

    Args:
        T_oc: (n,4,4) tracked keyframe poses; tracker_T_oc: (n,4,4) the tracker's (NaN where it has none).
    """
    edges = []
    corr = params.icp_max_correspondence_m
    for i in range(len(T_oc) - 1):
        T = invert_rigid(T_oc[i]) @ T_oc[i + 1]  # keyframe i+1's camera frame -> keyframe i's
        edges.append(PoseEdge(source=i + 1, target=i, transformation=T, information=information_matrix(clouds[i + 1], clouds[i], T, corr), loop=False))
    for i, j in loop_candidates(T_oc, params.loop_angle_deg, params.max_loops_per_keyframe):
        T, fitness, _ = register(clouds[j], clouds[i], invert_rigid(T_oc[i]) @ T_oc[j], params)
        if fitness >= params.min_fitness:
            edges.append(PoseEdge(source=j, target=i, transformation=T, information=information_matrix(clouds[j], clouds[i], T, corr), loop=True))
    if params.tracker_prior_weight > 0 and edges and np.isfinite(tracker_T_oc[0]).all():
        prior_information = params.tracker_prior_weight * np.mean([e.information for e in edges if not e.loop], axis=0)
        for i in range(1, len(T_oc)):
            if np.isfinite(tracker_T_oc[i]).all():
                edges.append(PoseEdge(source=i, target=0, transformation=invert_rigid(tracker_T_oc[0]) @ tracker_T_oc[i], information=prior_information, loop=False))
    return edges


def optimise_pose_graph(T_oc: np.ndarray, edges: list[PoseEdge], reference: int, max_correspondence_m: float) -> np.ndarray:
    """Globally optimise node poses (Open3D Levenberg-Marquardt with line process pruning of bad loops).

    Args:
        T_oc: (n,4,4) initial node poses (node frame -> object frame).
        edges: measured relative poses.
        reference: the node kept fixed (it anchors the object frame).
        max_correspondence_m: correspondence distance the information matrices were computed with.

    Returns:
        (n,4,4) optimised node poses.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    graph = reg.PoseGraph()
    for pose in T_oc:
        graph.nodes.append(reg.PoseGraphNode(np.asarray(pose, np.float64)))
    for e in edges:
        graph.edges.append(reg.PoseGraphEdge(e.source, e.target, np.asarray(e.transformation, np.float64), np.asarray(e.information, np.float64), uncertain=e.loop))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=max_correspondence_m, edge_prune_threshold=0.25, preference_loop_closure=1.0, reference_node=reference)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), option)
    return np.stack([np.asarray(node.pose) for node in graph.nodes])


def propagate_keyframe_corrections(track: Track, keyframe_T_oc: np.ndarray) -> np.ndarray:
    """(n,4,4) camera-to-object of every tracked frame after the keyframes moved to ``keyframe_T_oc``.

    Each frame takes the correction of the keyframe it was tracked closest after (in tracking order):
    ``T_oc' = C @ T_oc`` with ``C = T_oc'[k] @ T_oc[k]^-1`` in the object frame.
    """
    out = track.T_oc.copy()
    if not track.keyframes:
        return out
    kf = np.asarray(track.keyframes)
    corrections = keyframe_T_oc @ invert_rigid(track.T_oc[kf])
    which = np.clip(np.searchsorted(kf, np.arange(len(out)), side="right") - 1, 0, len(kf) - 1)
    finite = np.isfinite(out).all(axis=(1, 2))
    out[finite] = corrections[which[finite]] @ out[finite]
    return out


def hold_resting_poses(frames: np.ndarray, T_oc: np.ndarray, registered: np.ndarray, T_wc: np.ndarray, T_wo: np.ndarray) -> np.ndarray:
    """(n,4,4) camera-to-object of the tracked ``frames`` with one object pose for every stretch at rest.

    A stretch at rest is a run of tracked frames, consecutive in frame order, whose tracker poses are the same
    (the tracker holds the pose of an object at rest; so does the ground truth). The object does not move
    there, so it gets one object-to-world pose: the mean (:func:`mean_rigid`) of ``T_wc @ T_oc^-1`` over the
    stretch's registered frames, and every frame of the stretch the camera-to-object pose that puts the object
    there. Why: one frame's ICP against the model turns a small object by 1.5-16 degrees even against its true
    mesh from its true pose (measured on paper-1 s0's mug: the depth's millimetre noise over a few hundred points
    of one side), and the resting frames are most of a video, each taking the correction of its nearest tracked
    frame; averaging a stretch's registrations removes that noise where the object is known to be still.
    Stretches without a registered frame, and frames the tracker moves, are returned unchanged.

    Args:
        frames: (n,) frame index of each tracked position; T_oc: (n,4,4) camera-to-object, NaN where untracked.
        registered: (n,) bool, the pose came from registration to the model.
        T_wc: (T,4,4) camera-to-world; T_wo: (T,4,4) the tracker's object-to-world, NaN where unknown.
    """
    out = T_oc.copy()
    frames = np.asarray(frames, int)
    tracked = np.flatnonzero(np.isfinite(T_oc).all(axis=(1, 2)) & np.isfinite(T_wo[frames]).all(axis=(1, 2)))
    order = tracked[np.argsort(frames[tracked], kind="stable")]
    held = T_wo[frames[order]]
    moved = np.flatnonzero(np.abs(held[1:] - held[:-1]).max(axis=(1, 2)) > 1e-6) + 1
    for stretch in np.split(order, moved):
        measured = stretch[registered[stretch]]
        if len(stretch) < 2 or not len(measured):
            continue
        at_rest = mean_rigid(T_wc[frames[measured]] @ invert_rigid(T_oc[measured]))
        out[stretch] = invert_rigid(at_rest) @ T_wc[frames[stretch]]
    return out


# ---------------------------------------------------------------------------------------------- fusion
def new_volume(params: ReconstructionParams):
    """An empty TSDF (Open3D tensor ``VoxelBlockGrid``: tsdf, weight, colour) with ``voxel_m`` voxels."""
    import open3d as o3d
    import open3d.core as o3c

    return o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=params.voxel_m,
        block_resolution=8,
        block_count=20000,
    )


def integrate_frame(volume, frame: FrameData, mask: np.ndarray, T_oc: np.ndarray, K: np.ndarray, params: ReconstructionParams) -> None:
    """Fuse the pixels of ``mask`` of one frame (camera-to-object ``T_oc``) into ``volume`` (object frame)."""
    import open3d as o3d
    import open3d.core as o3c


    depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(np.where(mask, frame.depth, 0).astype(np.float32))))
    color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.rgb.astype(np.float32) / 255.0)))
    intrinsic = o3c.Tensor(np.asarray(K, np.float64))
    extrinsic = o3c.Tensor(np.ascontiguousarray(invert_rigid(T_oc)))
    try:
        blocks = volume.compute_unique_block_coordinates(depth, intrinsic, extrinsic, 1.0, params.depth_trunc_m, params.trunc_voxels)
    except RuntimeError:  # Open3D aborts on a frame whose (subsampled) pixels touch no block: nothing to fuse
        return
    volume.integrate(blocks, depth, color, intrinsic, extrinsic, 1.0, params.depth_trunc_m, params.trunc_voxels)


def fuse_tsdf(frames: list[int], read: Callable[[int], FrameData], T_oc: np.ndarray, K: np.ndarray, params: ReconstructionParams):
    """Fuse the masked RGB-D of ``frames`` (camera-to-object ``T_oc`` each) into a new TSDF in the object frame."""
    volume = new_volume(params)
    for f, pose in zip(frames, T_oc):
        fr = read(f)
        integrate_frame(volume, fr, fusable_mask(fr.object_mask, fr.arm_mask, fr.depth, params), pose, K, params)
    return volume


def extract_clean_mesh(vbg, params: ReconstructionParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Marching cubes at ``weight_threshold``; then the largest connected component and any other with at least
    ``min_component_fraction`` of the triangles are kept, since fragments of table or hand that slipped
    through the masks are small separate components; then holes smaller than ``hole_size_m`` are closed (sharp
    corners seen by few frames leave pinholes below the weight threshold).

    Returns:
        vertices (V,3) float64, faces (F,3) int64, vertex colours (V,3) uint8; empty arrays if nothing was fused.
    """
    import open3d as o3d
    import trimesh
    from scipy.spatial import cKDTree

    empty = (np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8))
    try:
        mesh = vbg.extract_triangle_mesh(weight_threshold=params.weight_threshold).to_legacy()
    except RuntimeError:  # no block with a surface
        return empty
    if len(mesh.triangles) == 0:
        return empty
    labels, counts, _ = mesh.cluster_connected_triangles()
    labels, counts = np.asarray(labels), np.asarray(counts)
    keep = counts == counts.max()
    if params.min_component_fraction > 0:
        keep |= counts >= params.min_component_fraction * counts.sum()
    mesh.remove_triangles_by_mask(~keep[labels])
    mesh.remove_unreferenced_vertices()
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full((len(vertices), 3), 0.6)
    if params.hole_size_m > 0:
        # the input mesh stays referenced until the result is copied: fill_holes' output shares its memory
        before = o3d.t.geometry.TriangleMesh(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)), o3d.core.Tensor(np.ascontiguousarray(faces, np.int32)))
        filled = before.fill_holes(hole_size=params.hole_size_m)
        new_vertices = np.array(filled.vertex.positions.numpy(), np.float64)
        new_faces = np.array(filled.triangle.indices.numpy(), np.int64)
        colors = colors[cKDTree(vertices).query(new_vertices)[1]]  # new vertices (if any) take their nearest's colour
        vertices, faces = new_vertices, new_faces
        # marching cubes leaves duplicate vertices on block borders, where a hole is not a loop for the filter
        # above: merge them and close what remains of one or two triangles
        merged = trimesh.Trimesh(vertices, faces, vertex_colors=np.clip(colors * 255 + 0.5, 0, 255).astype(np.uint8), process=True)
        trimesh.repair.fill_holes(merged)
        return np.asarray(merged.vertices, np.float64), np.asarray(merged.faces, np.int64), np.asarray(merged.visual.vertex_colors)[:, :3].astype(np.uint8)
    return vertices, faces.astype(np.int64), np.clip(colors * 255 + 0.5, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------- one object
def reconstruct_object(read: Callable[[int], FrameData], K: np.ndarray, span: tuple[int, int], best_frame: int, usable: np.ndarray, T_wc: np.ndarray, T_wo: np.ndarray, params: ReconstructionParams) -> ObjectReconstruction:
    """Reconstruct one object and refine its poses.

    Args:
        read: frame index -> :class:`FrameData`.
        K: (3,3) intrinsics of the working resolution.
        span: inclusive ``(first, last)`` handled frames.
        best_frame: the reference frame (it fixes the object frame; it must be usable; see :func:`reference_frame`).
        usable: (T,) bool frames with a tracker pose and a fusable mask of at least ``min_mask_fraction``.
        T_wc: (T,4,4) camera-to-world.
        T_wo: (T,4,4) the tracker's object-to-world, NaN where unknown.

    Returns:
        The mesh in the object frame and refined object-to-world poses of every frame: tracked frames get
        their optimised pose, other frames with a tracker pose get it corrected like the nearest tracked frame.
    """
    import time

    started = time.perf_counter()
    inside, resting = select_frames(span, usable, params)
    after = [int(f) for f in inside if f > best_frame]
    before = [int(f) for f in inside[::-1] if f < best_frame]
    order = [best_frame, *after, *before, *(int(f) for f in resting)]
    track = track_frames(order, read, K, params)
    tracked_s = time.perf_counter() - started
    kf = np.asarray(track.keyframes, int)
    edges: list[PoseEdge] = []
    T_oc = track.T_oc
    if len(kf) >= 2:
        tracker_T_oc = np.stack([invert_rigid(read(f).T_wo) @ read(f).T_wc for f in track.frames[kf]])
        edges = keyframe_edges(track.T_oc[kf], track.keyframe_clouds, tracker_T_oc, params)
        optimised = optimise_pose_graph(track.T_oc[kf], edges, 0, params.icp_max_correspondence_m)
        T_oc = propagate_keyframe_corrections(track, optimised)
    if params.hold_rest_poses:
        T_oc = hold_resting_poses(track.frames, T_oc, track.ok & track.registered, T_wc, T_wo)
    graph_s = time.perf_counter() - started - tracked_s
    fused = np.flatnonzero(track.ok)
    vbg = fuse_tsdf([int(track.frames[i]) for i in fused], read, T_oc[fused], K, params)
    vertices, faces, colors = extract_clean_mesh(vbg, params)
    refined = refined_object_poses(track.frames[track.ok], T_oc[track.ok], T_wc, T_wo)
    stats = {
        "frames_span": int(len(inside)),
        "frames_resting": int(len(resting)),
        "frames_tracked": int(track.ok.sum()),
        "frames_unregistered": int((track.ok & ~track.registered).sum()),
        "frames_lost": int((~track.ok).sum()),
        "keyframes": int(len(kf)),
        "loop_closures": int(sum(e.loop for e in edges)),
        "median_correction_m": median_correction(T_wo, refined),
        "vertices": int(len(vertices)),
        "triangles": int(len(faces)),
        "track_s": round(tracked_s, 3),
        "graph_s": round(graph_s, 3),
        "fuse_s": round(time.perf_counter() - started - tracked_s - graph_s, 3),
    }
    return ObjectReconstruction(vertices, faces, colors, refined, stats)


def median_correction(tracker: np.ndarray, refined: np.ndarray) -> float | None:
    """Median distance (m) between the tracker's and the refined object origins over frames with both."""
    both = np.isfinite(tracker).all(axis=(1, 2)) & np.isfinite(refined).all(axis=(1, 2))
    return round(float(np.median(np.linalg.norm(tracker[both, :3, 3] - refined[both, :3, 3], axis=1))), 5) if both.any() else None


def refined_object_poses(frames: np.ndarray, T_oc: np.ndarray, T_wc: np.ndarray, T_wo: np.ndarray) -> np.ndarray:
    """(T,4,4) refined object-to-world poses.

    Tracked ``frames`` get ``T_wc @ T_oc^-1``; any other frame with a tracker pose gets it corrected by the
    world-frame correction (``refined @ tracker^-1``) of the nearest tracked frame; the rest stay NaN.
    """
    out = np.full_like(T_wo, np.nan)
    if len(frames) == 0:
        return out
    refined = T_wc[frames] @ invert_rigid(T_oc)
    has_tracker = np.isfinite(T_wo).all(axis=(1, 2))
    with_tracker = has_tracker[frames]
    if with_tracker.any():
        anchors = frames[with_tracker]
        corrections = refined[with_tracker] @ invert_rigid(T_wo[anchors])
        order = np.argsort(anchors)
        anchors, corrections = anchors[order], corrections[order]
        others = np.flatnonzero(has_tracker)
        pos = np.searchsorted(anchors, others)
        left, right = np.clip(pos - 1, 0, len(anchors) - 1), np.clip(pos, 0, len(anchors) - 1)
        nearest = np.where(np.abs(others - anchors[left]) <= np.abs(anchors[right] - others), left, right)
        out[others] = corrections[nearest] @ T_wo[others]
    out[frames] = refined
    return out


# ---------------------------------------------------------------------------------------------- the store
def object_records(store: ScanStore) -> list[dict]:
    """The ``objects`` group's records (``id``, ``start``, ``end``, ``best_frame``, ``suppressed``, ...)."""
    if not store.step_is_complete("objects"):
        raise ScanInputError(store.path, "the store has no complete `objects` group (run tracking first)")
    return list(store.root["objects"].attrs["objects"])


def load_object_frames(store: ScanStore, object_id: str, frames: np.ndarray) -> dict[int, FrameData]:
    """The :class:`FrameData` of ``frames`` (read together: each zarr chunk is decompressed once).

    Reads ``input/rgb``, ``input/depth``, ``objects/<id>/mask``, ``arm/mask`` (all False where the store has
    none), ``poses/refined`` (``input/poses`` without it) and ``objects/<id>/poses``.
    """
    frames = np.asarray(frames, int)
    if len(frames) == 0:
        return {}
    inp, obj = store.input, store.root["objects"][object_id]
    rgb = inp["rgb"].get_orthogonal_selection((frames,))
    depth = inp["depth"].get_orthogonal_selection((frames,))
    mask = obj["mask"].get_orthogonal_selection((frames,))
    arm = store.root["arm"]["mask"].get_orthogonal_selection((frames,)) if "arm" in store.root else np.zeros_like(mask)
    T_wc, T_wo = camera_poses(store)[frames], np.asarray(obj["poses"][...])[frames]
    return {int(f): FrameData(rgb[i], depth[i], mask[i], arm[i], T_wc[i], T_wo[i]) for i, f in enumerate(frames)}


def camera_poses(store: ScanStore) -> np.ndarray:
    """(T,4,4) camera-to-world: discovery's refined poses, the capture's where refinement did not run."""
    return np.asarray(store.root["poses"]["refined"][...]) if store.step_is_complete("poses") else store.poses


def usable_frames(store: ScanStore, object_id: str, params: ReconstructionParams) -> np.ndarray:
    """(T,) bool frames with a tracker pose and an object mask of at least ``min_mask_fraction`` of the image
    (counted chunk by chunk, so the whole mask array is never in memory)."""
    obj = store.root["objects"][object_id]
    h, w = store.frame_size
    area = np.zeros(store.num_frames, int)
    for a, b in store.frame_ranges():
        area[a:b] = np.count_nonzero(np.asarray(obj["mask"][a:b]).reshape(b - a, -1), axis=1)
    posed = np.isfinite(np.asarray(obj["poses"][...])).all(axis=(1, 2))
    return posed & (area >= max(params.min_mask_fraction * h * w, 1))


def reconstruct_stored_object(store: ScanStore, record: dict, params: ReconstructionParams) -> ObjectReconstruction:
    """:func:`reconstruct_object` for object ``record["id"]`` of the store (frames read once, kept in memory)."""
    object_id = str(record["id"])
    usable = usable_frames(store, object_id, params)
    span = (int(record["start"]), int(record["end"]))
    # the tracker can lose the best frame's pose (the depth there seen behind its model); any tracked frame
    # fixes the same object frame
    best = reference_frame(usable, int(record["best_frame"]), span)
    if best is None:
        raise ScanInputError(store.path, f"object {object_id}: no frame has both a tracker pose and a mask", int(record["best_frame"]))
    inside, resting = select_frames(span, usable, params)
    frames = load_object_frames(store, object_id, np.unique(np.r_[inside, resting, best]))
    T_wo = np.asarray(store.root["objects"][object_id]["poses"][...])
    return reconstruct_object(frames.__getitem__, store.K, span, best, usable, camera_poses(store), T_wo, params)


@task(name="reconstruct-object", task_run_name="reconstruct object {object_id}", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def reconstruct_object_task(objects_ref: StoreRef, object_id: str, run_dir: str, params: ReconstructionParams, fingerprint: str) -> StoreRef:
    """Step group ``reconstruction/objects/<id>`` (``poses`` (T,4,4) refined object-to-world, statistics as
    attributes) and the object's mesh and pose exports in ``run_dir/objects/<id>/`` (see
    :mod:`pickscan_tasks.object_exports`; its BundleSDF folder is ``export_bundlesdf_task``'s)."""
    from pickscan_tasks.object_exports import export_reconstruction

    group_name = f"reconstruction/objects/{object_id}"
    with writing_step(objects_ref.store, group_name, params.model_dump(mode="json"), fingerprint) as (store, group, attrs):
        record = next(r for r in object_records(store) if str(r["id"]) == object_id)
        result = reconstruct_stored_object(store, record, params)
        group.create_array("poses", data=result.T_wo)
        export_reconstruction(result, camera_poses(store), Path(run_dir) / "objects" / object_id)
        attrs.update(result.stats)
    return StoreRef(store=objects_ref.store, group=group_name, fingerprint=fingerprint)
