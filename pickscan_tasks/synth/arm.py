"""The handling script (reach, grasp, lift, turn, put down, leave) and the rendered right arm.

Frames: room frame, gravity-aligned, y up, metres. Object poses are object-to-room 4x4 matrices (object
frame = the re-centred mesh frame, origin at its bounding-box centre, so the pose's translation is the
object's centre).

The arm is built from capsules (upper arm and forearm in a sleeve, bare wrist, four two-segment fingers
and a two-segment thumb) and one flattened ellipsoid (the palm). The shoulder hangs below and to the right
of the camera (never less than 0.20 m above the table top), so the forearm always enters the image from its
bottom edge. The elbow comes from two-link inverse kinematics (upper arm 0.30 m, forearm 0.27 m, elbow
dropped down and outwards, but kept 0.08 m above the table top).

Grasp: a top grasp. The palm rests 3 mm above the object's top, the four fingers reach over the far side
and the thumb holds the near side (the side facing the camera), so fingers occlude part of the object.
From first contact to release the hand and object move rigidly together; before and after, the object
does not move. Every motion segment is minimum-jerk with a duration chosen so that the peak linear speed
stays at or below ``cfg.max_speed`` and the peak angular speed at or below ``cfg.max_angular_speed``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from pickscan_tasks.synth.camera import UP, CameraPath, horizontal, viewpoint
from pickscan_tasks.synth.config import SceneConfig
from pickscan_tasks.synth.motion import RotationTrack, VectorTrack, look_at, min_jerk_duration, poses
from pickscan_tasks.synth.scene import TABLE_TOP, SceneObject, find_free_spot, footprint, _region
from storage.errors import ScanInputError

UPPER_ARM, FOREARM = 0.30, 0.27

#: The shoulder and the elbow stay at least this far above the table top (metres): with the camera held low
#: over the table, the shoulder hanging below it and the elbow dropped further put the upper arm under the
#: table top, and the rendered arm ended mid-image at the table instead of reaching the image border.
SHOULDER_CLEARANCE, ELBOW_CLEARANCE = 0.20, 0.08
SKIN, SLEEVE = 0, 1


# ---------------------------------------------------------------------------------------------- geometry
def _capsule_template(n_lat: int = 4, n_lon: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit-radius capsule template along +z: vertices, faces and a 0/1 flag of the top-hemisphere vertices."""
    lats = np.concatenate([np.linspace(-np.pi / 2, 0, n_lat + 1), np.linspace(0, np.pi / 2, n_lat + 1)])
    top = np.concatenate([np.zeros(n_lat + 1), np.ones(n_lat + 1)])
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lats, lon, indexing="ij")
    verts = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], axis=-1).reshape(-1, 3)
    flag = np.repeat(top, n_lon)
    faces = []
    rows = len(lats)
    for r in range(rows - 1):
        for c in range(n_lon):
            a, b = r * n_lon + c, r * n_lon + (c + 1) % n_lon
            a2, b2 = a + n_lon, b + n_lon
            faces += [[a, a2, b], [b, a2, b2]]
    return verts, np.array(faces, dtype=np.int64), flag


_CAP_V, _CAP_F, _CAP_TOP = _capsule_template()


def capsules_mesh(p0: np.ndarray, p1: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangle meshes of N capsules from ``p0`` (N,3) to ``p1`` (N,3) with radii (N,): vertices, faces."""
    axis = p1 - p0
    length = np.linalg.norm(axis, axis=1)
    z = axis / np.maximum(length, 1e-9)[:, None]
    ref = np.where(np.abs(z[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    x = np.cross(ref, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    rot = np.stack([x, y, z], axis=2)  # (N,3,3) local->world
    local = radius[:, None, None] * _CAP_V[None] + (_CAP_TOP[None, :, None] * length[:, None, None]) * np.array([0, 0, 1.0])
    verts = np.einsum("nij,nvj->nvi", rot, local) + p0[:, None]
    nv = len(_CAP_V)
    faces = _CAP_F[None] + (np.arange(len(p0)) * nv)[:, None, None]
    return verts.reshape(-1, 3), faces.reshape(-1, 3)


def ellipsoid_mesh(centre: np.ndarray, rot: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An ellipsoid (centre (3,), axes = columns of rot (3,3), radii (3,)) as a triangle mesh."""
    v = _CAP_V * radii[None]
    return v @ rot.T + centre, _CAP_F.copy()


@dataclass
class ArmPose:
    """The arm at one instant (room frame): capsules, palm ellipsoid, and part colours.

    Attributes:
        p0, p1: (N,3) capsule end points; radius: (N,); part: (N,) SKIN or SLEEVE.
        palm_centre: (3,); palm_rot: (3,3) columns = palm axes (forward, up, right); palm_radii: (3,).
    """

    p0: np.ndarray
    p1: np.ndarray
    radius: np.ndarray
    part: np.ndarray
    palm_centre: np.ndarray
    palm_rot: np.ndarray
    palm_radii: np.ndarray

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(V,3) vertices, (F,3) faces, (F,) part id per face."""
        v, f = capsules_mesh(self.p0, self.p1, self.radius)
        fpart = np.repeat(self.part, len(_CAP_F))
        pv, pf = ellipsoid_mesh(self.palm_centre, self.palm_rot, self.palm_radii)
        return np.concatenate([v, pv]), np.concatenate([f, pf + len(v)]), np.concatenate([fpart, np.full(len(pf), SKIN)])


# ---------------------------------------------------------------------------------------------- hand model
@dataclass
class HandShape:
    """A grasp in the hand frame H (origin at the wrist; axes forward d, up, right), closed and open.

    Attributes:
        finger_pts: (5,3,3) chains (knuckle/base, middle, tip) for index..little, thumb, closed.
        finger_r: (5,) radii.
        palm_centre: (3,), palm_radii: (3,).
    """

    finger_pts: np.ndarray
    finger_r: np.ndarray
    palm_centre: np.ndarray
    palm_radii: np.ndarray

    def fingers(self, closure: float) -> np.ndarray:
        """(5,3,3) finger chains at ``closure`` (0 open, 1 closed on the object)."""
        pts = self.finger_pts.copy()
        open_amount = 1.0 - float(np.clip(closure, 0, 1))
        for i in range(5):
            base = pts[i, 0]
            if i < 4:
                rot = Rotation.from_rotvec(np.radians(50) * open_amount * np.array([0, 0, 1.0]))
            else:
                rot = Rotation.from_rotvec(np.radians(40) * open_amount * np.array([1.0, 0, 0]))
            pts[i, 1:] = rot.apply(pts[i, 1:] - base) + base
        return pts


def grasp_for(obj: SceneObject, pose: np.ndarray, shoulder: np.ndarray) -> tuple[np.ndarray, HandShape]:
    """The wrist pose (4,4, hand frame -> room) and hand shape that grasp ``obj`` at rest at ``pose``."""
    centre = pose[:3, 3]
    world_v = obj.mesh.vertices @ pose[:3, :3].T + centre
    to_obj = centre - shoulder
    d = np.array([to_obj[0], 0.0, to_obj[2]])
    d /= np.linalg.norm(d)
    fp = footprint(obj.mesh.vertices, pose) - centre[[0, 2]]
    # the footprint's short axis when the long one is too long for a hand to span
    _, _, vt = np.linalg.svd(fp - fp.mean(0), full_matrices=False)
    short = np.array([vt[1, 0], 0.0, vt[1, 1]])
    span = lambda axis: np.ptp(world_v @ axis)  # noqa: E731
    if span(d) > 0.10 and span(short) < span(d):
        d = short if short @ d >= 0 else -short
    right = np.cross(d, UP)
    rot = np.stack([d, UP, right], axis=1)  # H axes in room
    local = (world_v - centre) @ rot  # object points in the grasp frame centred on the object
    ax0, ax1 = local[:, 0].min(), local[:, 0].max()
    y0, y1 = local[:, 1].min(), local[:, 1].max()
    zc = 0.5 * (local[:, 2].min() + local[:, 2].max())
    xc = 0.5 * (ax0 + ax1)
    palm_radii = np.array([0.047, 0.013, 0.041])
    palm = np.array([xc, y1 + palm_radii[1] + 0.003, zc])
    wrist = palm + np.array([-0.058, 0.006, 0.0])
    drop = float(np.clip(0.5 * (y1 - y0), 0.012, 0.055))
    rf, rt = 0.0085, 0.0100
    chains, radii = [], []
    for zoff, scale in ((-0.027, 0.95), (-0.009, 1.0), (0.009, 0.95), (0.026, 0.8)):
        k = palm + np.array([0.040, -0.002, zoff])
        f1 = np.array([max(ax1 + rf + 0.002, k[0] + 0.015), y1 + rf * 0.9, zc + zoff])
        tip = np.array([ax1 + rf + 0.002, y1 - drop * scale, zc + zoff * 0.9])
        chains.append([k, f1, tip])
        radii.append(rf if scale > 0.85 else rf * 0.9)
    t0 = palm + np.array([-0.025, -0.004, -0.036])
    t1 = np.array([ax0 - rt - 0.002, y1 + 0.002, zc - 0.022])
    t2 = np.array([ax0 - rt - 0.002, y1 - 0.8 * drop, zc - 0.012])
    chains.append([t0, t1, t2])
    radii.append(rt)
    chains = np.asarray(chains) - wrist
    shape = HandShape(finger_pts=chains, finger_r=np.asarray(radii), palm_centre=palm - wrist, palm_radii=palm_radii)
    wrist_pose = np.eye(4)
    wrist_pose[:3, :3] = rot
    wrist_pose[:3, 3] = centre + rot @ wrist
    return wrist_pose, shape


def elbow_position(shoulder: np.ndarray, wrist: np.ndarray, prefer: np.ndarray) -> np.ndarray:
    """Two-link IK: the elbow (3,) with |E-S| = UPPER_ARM, |W-E| = FOREARM, bent towards ``prefer``.

    When the wrist is out of reach the arm is straight (the upper arm stretches, it is out of view).
    """
    v = wrist - shoulder
    dist = np.linalg.norm(v)
    u = v / max(dist, 1e-9)
    if dist >= UPPER_ARM + FOREARM - 1e-4:
        return wrist - u * FOREARM
    dist = max(dist, abs(UPPER_ARM - FOREARM) + 1e-4)
    a = (UPPER_ARM**2 - FOREARM**2 + dist**2) / (2 * dist)
    h = np.sqrt(max(UPPER_ARM**2 - a**2, 0.0))
    p = prefer - (prefer @ u) * u
    p /= max(np.linalg.norm(p), 1e-9)
    return shoulder + a * u + h * p


def shoulder_from_camera(cam_pose: np.ndarray) -> np.ndarray:
    """Right shoulder (3,) of the person holding the camera (4,4 camera-to-room, OpenCV axes)."""
    right = cam_pose[:3, 0].copy()
    right[1] = 0
    right /= np.linalg.norm(right)
    fwd = cam_pose[:3, 2].copy()
    fwd[1] = 0
    fwd /= np.linalg.norm(fwd)
    return cam_pose[:3, 3] + 0.17 * right - 0.30 * UP - 0.07 * fwd


def arm_pose(wrist_pose: np.ndarray, shape: HandShape, closure: float, shoulder: np.ndarray, cam_pose: np.ndarray) -> ArmPose:
    """The full arm for a wrist pose (4,4 hand frame -> room), closure and shoulder position."""
    R, W = wrist_pose[:3, :3], wrist_pose[:3, 3]
    fingers = shape.fingers(closure) @ R.T + W
    right = cam_pose[:3, 0] * np.array([1, 0, 1.0])
    right = right / max(np.linalg.norm(right), 1e-9)
    shoulder = shoulder.copy()
    shoulder[1] = max(shoulder[1], TABLE_TOP + SHOULDER_CLEARANCE)
    E = elbow_position(shoulder, W, -UP + 0.7 * right)
    for prefer in (right, UP):  # an elbow under the table swings out sideways, or up if that is not enough
        if E[1] >= TABLE_TOP + ELBOW_CLEARANCE:
            break
        E = elbow_position(shoulder, W, prefer)
    cuff = E + 0.6 * (W - E)
    p0 = [shoulder, E, cuff - 0.01 * (W - E), W]
    p1 = [E, cuff, W + 0.012 * R[:, 0], R @ shape.palm_centre + W - 0.02 * R[:, 0]]
    rad = [0.048, 0.043, 0.027, 0.025]
    part = [SLEEVE, SLEEVE, SKIN, SKIN]
    for i in range(5):
        p0 += [fingers[i, 0], fingers[i, 1]]
        p1 += [fingers[i, 1], fingers[i, 2]]
        rad += [shape.finger_r[i]] * 2
        part += [SKIN, SKIN]
    return ArmPose(np.array(p0), np.array(p1), np.array(rad), np.array(part), R @ shape.palm_centre + W, R, shape.palm_radii)


# ---------------------------------------------------------------------------------------------- the script
@dataclass
class Interaction:
    """One handling: object index, times (s) and the rigid grasp.

    Attributes:
        k: table-object index.
        t_start: the hand starts to reach (it is off-screen then).
        t_contact: first contact (the object is attached from here).
        t_release: release (the object rests again from here).
        t_end: the hand is off-screen again.
        shape: the hand shape of this grasp.
        obj_to_wrist: (4,4) wrist pose in the object frame while held.
        wrist_pos, wrist_rot, closure: tracks of the free hand before contact and after release.
        obj_pos, obj_rot: tracks of the object centre and rotation while held.
    """

    k: int
    t_start: float
    t_contact: float
    t_release: float
    t_end: float
    shape: HandShape
    obj_to_wrist: np.ndarray
    wrist_pos: VectorTrack
    wrist_rot: RotationTrack
    closure: VectorTrack
    obj_pos: VectorTrack
    obj_rot: RotationTrack


@dataclass
class Script:
    """Everything that moves, as functions of time (room frame)."""

    camera: CameraPath
    rest_poses: list[list[tuple[float, np.ndarray]]]
    interactions: list[Interaction] = field(default_factory=list)
    duration: float = 0.0

    def object_poses(self, k: int, t: np.ndarray) -> np.ndarray:
        """(N,4,4) object-to-room poses of object k at times t."""
        t = np.atleast_1d(np.asarray(t, float))
        out = np.empty((len(t), 4, 4))
        for start, pose in self.rest_poses[k]:
            out[t >= start] = pose
        first = self.rest_poses[k][0][1]
        out[t < self.rest_poses[k][0][0]] = first
        for it in self.interactions:
            if it.k != k:
                continue
            held = (t >= it.t_contact) & (t < it.t_release)
            if held.any():
                out[held] = poses(it.obj_rot(t[held]), it.obj_pos(t[held]))
        return out

    def held(self, t: float) -> Interaction | None:
        """The interaction whose object is held at time ``t``, if any."""
        for it in self.interactions:
            if it.t_contact <= t < it.t_release:
                return it
        return None

    def arm(self, t: float, cam_pose: np.ndarray) -> ArmPose | None:
        """The arm at time ``t`` (None when no hand is in play)."""
        for it in self.interactions:
            if it.t_start <= t < it.t_end:
                if it.t_contact <= t < it.t_release:
                    obj = self.object_poses(it.k, np.array([t]))[0]
                    wrist, c = obj @ it.obj_to_wrist, 1.0
                else:
                    wrist = poses(it.wrist_rot(np.array([t])), it.wrist_pos(np.array([t])))[0]
                    c = float(it.closure(np.array([t]))[0, 0])
                return arm_pose(wrist, it.shape, c, shoulder_from_camera(cam_pose), cam_pose)
        return None


def _pose(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    p = np.eye(4)
    p[:3, :3], p[:3, 3] = rot, pos
    return p


def plan_script(cfg: SceneConfig, objs: list[SceneObject], rng: np.random.Generator) -> Script:
    """Plan the whole capture: camera sweep, then each handling in ``cfg.handled`` order."""
    centres = np.array([o.rest_pose[:3, 3] for o in objs])
    centre = np.array([centres[:, 0].mean(), centres[:, 1].min() + 0.03, centres[:, 2].mean()])
    az_start = np.radians(rng.uniform(-20, 20)) - np.radians(cfg.sweep_deg) / 2
    az_end = az_start + np.radians(cfg.sweep_deg)
    camera = CameraPath(centre, cfg.static_s, (az_start, az_end), rng)
    script = Script(camera=camera, rest_poses=[[(0.0, o.rest_pose.copy())] for o in objs])
    person = horizontal(az_end)
    vmax, wmax = cfg.max_speed * 0.95, cfg.max_angular_speed * 0.95
    t = cfg.static_s
    names = [o.name for o in objs]
    for name in cfg.handled:
        k = names.index(name)
        obj = objs[k]
        rest = script.rest_poses[k][-1][1]
        p_rest = rest[:3, 3]
        # camera: watch the object at rest while the hand reaches
        eye_watch = viewpoint(p_rest, az_end + np.radians(rng.uniform(-8, 8)), 0.45, 40)
        cam_at_contact = _pose(look_at(eye_watch[None], p_rest[None])[0], eye_watch)
        shoulder = shoulder_from_camera(cam_at_contact)
        wrist_c, shape = grasp_for(obj, rest, shoulder)
        wrist_pre = wrist_c.copy()
        wrist_pre[:3, 3] += 0.07 * UP - 0.04 * wrist_c[:3, 0]
        # start below the bottom edge of the view, near the body
        cam_now = camera(np.array([t]))[0]
        fwd = cam_now[:3, 2] * np.array([1, 0, 1.0])
        fwd /= np.linalg.norm(fwd)
        start = shoulder_from_camera(cam_now) + 0.16 * fwd + 0.02 * UP
        r_c = Rotation.from_matrix(wrist_c[:3, :3])
        r_start = r_c * Rotation.from_rotvec([0, 0, np.radians(-35)])
        it_wp, it_wr, it_cl = VectorTrack(3), RotationTrack(), VectorTrack(1)
        t0 = t
        it_wp.add(t, start)
        it_wr.add(t, r_start)
        it_cl.add(t, [0.0])
        dt = min_jerk_duration(np.linalg.norm(wrist_pre[:3, 3] - start), vmax, 1.2)
        dt = max(dt, 1.875 * 35 / wmax)
        t += dt
        it_wp.add(t, wrist_pre[:3, 3])
        it_wr.add(t, r_c)
        it_cl.add(t, [0.0])
        t += min_jerk_duration(np.linalg.norm(wrist_pre[:3, 3] - wrist_c[:3, 3]), vmax, 0.7)
        it_wp.add(t, wrist_c[:3, 3])
        it_wr.add(t, r_c)
        it_cl.add(t, [1.0])
        camera.add_keyframe(t, eye_watch, p_rest)
        t_contact = t
        obj_to_wrist = np.linalg.inv(rest) @ wrist_c
        # held: lift towards the camera, turn, put down
        op, orot = VectorTrack(3), RotationTrack()
        r = Rotation.from_matrix(rest[:3, :3])
        op.add(t, p_rest)
        orot.add(t, r)
        t += 0.25
        op.add(t, p_rest)
        orot.add(t, r)
        q = p_rest + cfg.lift_m * UP + 0.06 * person
        t += min_jerk_duration(np.linalg.norm(q - p_rest), vmax, 1.0)
        op.add(t, q)
        orot.add(t, r)
        camera.add_keyframe(t, viewpoint(q, az_end, 0.40, 22), q)
        tilt_axis = np.cross(UP, person)  # horizontal, perpendicular to the view
        tilt_axis /= np.linalg.norm(tilt_axis)
        for axis, deg in cfg.turns:
            vec = UP if axis == "yaw" else tilt_axis
            r = Rotation.from_rotvec(np.radians(deg) * vec) * r
            t += min_jerk_duration(abs(deg), wmax, 0.5)
            op.add(t, q)
            orot.add(t, r)
        others = [footprint(objs[j].mesh.vertices, script.rest_poses[j][-1][1]) for j in range(len(objs)) if j != k]
        rot_final = r.as_matrix()
        if cfg.put_down == "same":
            if not np.allclose(rot_final, rest[:3, :3], atol=1e-6):
                # turn back to the old orientation so it fits its old place
                net = (Rotation.from_matrix(rest[:3, :3]) * r.inv()).as_rotvec()
                steps = int(np.ceil(np.degrees(np.linalg.norm(net)) / 90.0))
                for s in range(1, steps + 1):
                    r = Rotation.from_rotvec(net * s / steps) * Rotation.from_matrix(rot_final)
                    t += min_jerk_duration(np.degrees(np.linalg.norm(net)) / steps, wmax, 0.5)
                    op.add(t, q)
                    orot.add(t, r)
                rot_final = rest[:3, :3]
                r = Rotation.from_matrix(rot_final)
            put = _pose(rot_final, p_rest)
        else:
            half = _region(cfg)
            put = find_free_spot(obj.mesh.vertices, rot_final, others, rng, half, min_gap=0.02, avoid=p_rest[[0, 2]], min_dist=cfg.min_move_m, prefer=p_rest[[0, 2]] + 0.15 * rng.standard_normal(2))
            if put is None:
                put = find_free_spot(obj.mesh.vertices, rot_final, others, rng, (half[0] + 0.1, half[1] + 0.05), min_gap=0.005, avoid=p_rest[[0, 2]], min_dist=cfg.min_move_m, tries=2000)
            if put is None:
                raise ScanInputError(name, "no free place on the table to put this object down elsewhere")
        p_put = put[:3, 3]
        above = p_put + 0.05 * UP + (q - p_rest) * 0.3
        t += min_jerk_duration(np.linalg.norm(above - q), vmax, 1.0)
        op.add(t, above)
        orot.add(t, r)
        t += min_jerk_duration(np.linalg.norm(p_put - above), vmax, 0.8)
        op.add(t, p_put)
        orot.add(t, r)
        camera.add_keyframe(t, viewpoint(p_put, az_end, 0.47, 40), p_put)
        t += 0.2
        op.add(t, p_put)
        orot.add(t, r)
        t_release = t
        put = _pose(rot_final, p_put)
        script.rest_poses[k].append((t_release, put))
        wrist_r = put @ obj_to_wrist
        # release: open, lift the hand off, leave below the view
        it_wp.add(t, wrist_r[:3, 3])
        it_wr.add(t, Rotation.from_matrix(wrist_r[:3, :3]))
        it_cl.add(t, [1.0])
        off = wrist_r[:3, 3] + 0.06 * UP - 0.04 * wrist_r[:3, 0]
        t += min_jerk_duration(0.072, vmax, 0.6)
        it_wp.add(t, off)
        it_wr.add(t, Rotation.from_matrix(wrist_r[:3, :3]))
        it_cl.add(t, [0.0])
        cam_late = _pose(look_at(viewpoint(p_put, az_end, 0.47, 40)[None], p_put[None])[0], viewpoint(p_put, az_end, 0.47, 40))
        away = shoulder_from_camera(cam_late) + 0.12 * fwd - 0.05 * UP
        t += max(min_jerk_duration(np.linalg.norm(away - off), vmax, 1.2), 1.875 * 35 / wmax)
        it_wp.add(t, away)
        it_wr.add(t, Rotation.from_matrix(wrist_r[:3, :3]) * Rotation.from_rotvec([0, 0, np.radians(-35)]))
        it_cl.add(t, [0.0])
        script.interactions.append(Interaction(k, t0, t_contact, t_release, t, shape, obj_to_wrist, it_wp, it_wr, it_cl, op, orot))
        t += 0.8
    script.duration = t + 0.5
    return script
