"""CPU ray casting of the scene with Open3D's ``RaycastingScene`` (Embree): depth, instance ids, albedo, normals.

No display and no GPU. One ray grid serves both outputs: rays go through depth-pixel coordinates
``(i / s, j / s)`` for ``s = render_scale``, so every ``s``-th ray passes exactly through a depth pixel centre
(integer pixel centres, intrinsics ``K`` at the depth resolution) and its ``t_hit`` is that pixel's z-depth
(ray directions have z = 1 in the camera frame). The full grid is shaded and resampled to the RGB size.

Scenes: room parts that are axis-aligned boxes or rectangles (all of :func:`~pickscan_tasks.synth.scene.build_room`'s)
are intersected analytically, each face that faces the camera over the rays of its image rectangle; any
other room part goes into the BVH of the resting objects (rebuilt only when an object is picked up or put down). The held object has a BVH of its
own in its own frame (built once; the rays are moved into the object frame, which keeps their ``t``), and
the arm a small per-frame BVH. Each BVH is cast only over the rays inside the silhouettes of what it holds
(the projected convex hull of each convex part, clipped at a near plane, dilated by 2 render pixels),
which gives exactly the hits of casting every ray, at a fraction of the cost (Open3D spends about 0.1 us
per ray even on an empty scene). The nearest hit wins.

Shading is vectorised over the whole render grid (gathers in pixel order, so texture reads stay cache-
friendly); no BLAS call is made per frame (it spins up threads that fight the worker processes).

Frames: room frame (gravity-aligned, y up, metres); camera poses camera-to-room, OpenCV axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from pickscan_tasks.synth.arm import _CAP_F, _CAP_V, SKIN, ArmPose
from pickscan_tasks.synth.config import SceneConfig
from pickscan_tasks.synth.scene import SceneObject, Surface

ARM_ID = 255

#: sRGB uint8 -> linear float lookup table.
SRGB_TO_LINEAR = np.where(np.arange(256) / 255 <= 0.04045, np.arange(256) / 255 / 12.92, ((np.arange(256) / 255 + 0.055) / 1.055) ** 2.4).astype(np.float32)
_LIN_LUT_N = 4096
#: linear [0,1] quantised to 4096 steps -> sRGB float 0..255.
LINEAR_TO_SRGB = (255 * np.where(np.linspace(0, 1, _LIN_LUT_N) <= 0.0031308, 12.92 * np.linspace(0, 1, _LIN_LUT_N), 1.055 * np.linspace(0, 1, _LIN_LUT_N) ** (1 / 2.4) - 0.055)).astype(np.float32)

#: Key light (towards the light), fill light, ambient. Room frame.
KEY_LIGHT = np.array([0.35, 1.0, 0.45]) / np.linalg.norm([0.35, 1.0, 0.45])
FILL_LIGHT = np.array([-0.6, 0.5, -0.4]) / np.linalg.norm([-0.6, 0.5, -0.4])


@dataclass
class Frame:
    """One rendered frame on the render grid (Hr = s*h rows, Wr = s*w columns).

    Attributes:
        t: (Hr,Wr) float32 z-depth in metres (inf where nothing is hit).
        instance: (Hr,Wr) uint8: 0 room, k+1 object k, 255 arm.
        albedo: (Hr,Wr,3) float32 linear reflectance 0..1.
        normal: (Hr,Wr,3) float32 unit normals (room frame), facing the camera.
        cos_incidence: (Hr,Wr) float32 |cos| of the angle between ray and normal.
        shiny: (Hr,Wr) bool specular material.
        radiance: (Hr,Wr,3) float32 linear shaded colour.
    """

    t: np.ndarray
    instance: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    cos_incidence: np.ndarray
    shiny: np.ndarray
    radiance: np.ndarray


#: Geometry nearer than this to the camera plane (m) is clipped away when finding silhouettes.
SILHOUETTE_NEAR = 0.02
#: Margin (render pixels) around silhouettes.
SILHOUETTE_MARGIN = 2


def _rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for (N,3) float32 ``v`` and a (3,3) ``R``, without BLAS."""
    R = np.asarray(R, np.float32)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    out = np.empty((len(v), 3), np.float32)
    for i in range(3):
        out[:, i] = x * R[i, 0] + y * R[i, 1] + z * R[i, 2]
    return out


def _edges(faces: np.ndarray) -> np.ndarray:
    """(E,2) unique undirected edges of a triangle list."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


_ARM_PART_EDGES = _edges(_CAP_F)
_ARM_PART_NV = len(_CAP_V)
_QUAD_EDGES = np.array([[0, 2], [2, 1], [1, 3], [3, 0]])


class _ObjectData:
    """Per-face shading data of one object (object frame), and its ray-casting scene in that frame."""

    def __init__(self, obj: SceneObject) -> None:
        m = obj.mesh
        self.vertices = m.vertices.astype(np.float32)
        self.faces_u32 = m.faces.astype(np.uint32)
        # per face, the three corners' normals (and uvs / colours) side by side: one gather per hit
        self.face_normals = np.ascontiguousarray(obj.normals[m.faces].astype(np.float32).reshape(-1, 9))
        if obj.albedo_texture is not None:
            tex_lin = SRGB_TO_LINEAR[obj.albedo_texture]
            self.S = tex_lin.shape[0]
            self.tex_flat = np.ascontiguousarray(tex_lin.reshape(-1, 3))
            self.face_uv = np.ascontiguousarray(m.uv[m.faces].astype(np.float32).reshape(-1, 6))
            self.face_col = None
        else:
            self.tex_flat = None
            self.face_col = np.ascontiguousarray(SRGB_TO_LINEAR[obj.vertex_albedo][m.faces].reshape(-1, 9))
        self.shiny = obj.shiny
        self._local_scene = None
        self._hull = None

    @property
    def local_scene(self):
        """A ray-casting scene of the mesh in its own frame (built once; rays are moved into the object frame)."""
        if self._local_scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.faces_u32))
            self._local_scene = scene
        return self._local_scene

    @property
    def hull(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (H,3) float64 and edges (E,2) of the convex hull of the mesh (object frame)."""
        if self._hull is None:
            from scipy.spatial import ConvexHull

            h = ConvexHull(self.vertices.astype(np.float64))
            used = np.unique(h.simplices)
            remap = np.full(len(self.vertices), -1, np.int64)
            remap[used] = np.arange(len(used))
            self._hull = (self.vertices[used].astype(np.float64), _edges(remap[h.simplices]))
        return self._hull

    def shade(self, prim: np.ndarray, bary: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,3) linear albedo and (n,3) unit normals (room frame, rotation ``rot``) at hits on faces ``prim``."""
        w1 = bary[:, 0:1]
        w2 = bary[:, 1:2]
        w0 = 1 - w1 - w2
        if self.tex_flat is not None:
            fuv = np.take(self.face_uv, prim, axis=0)
            uv = w0 * fuv[:, 0:2] + w1 * fuv[:, 2:4] + w2 * fuv[:, 4:6]
            S = self.S
            col = np.clip((uv[:, 0] * (S - 1) + 0.5).astype(np.int32), 0, S - 1)
            row = np.clip(((1 - uv[:, 1]) * (S - 1) + 0.5).astype(np.int32), 0, S - 1)
            albedo = np.take(self.tex_flat, row * S + col, axis=0)
        else:
            fc = np.take(self.face_col, prim, axis=0)
            albedo = w0 * fc[:, 0:3] + w1 * fc[:, 3:6] + w2 * fc[:, 6:9]
        fn = np.take(self.face_normals, prim, axis=0)
        n = w0 * fn[:, 0:3] + w1 * fn[:, 3:6] + w2 * fn[:, 6:9]
        length = np.sqrt(n[:, 0] * n[:, 0] + n[:, 1] * n[:, 1] + n[:, 2] * n[:, 2])
        n /= np.maximum(length, np.float32(1e-9))[:, None]
        return albedo, _rotate(n, rot)


class _Hits:
    """The nearest hit of every ray of the render grid (n rays), filled by the analytic room and the BVHs."""

    def __init__(self, n: int) -> None:
        self.t = np.full(n, np.inf, np.float32)
        self.ent = np.full(n, -1, np.int32)
        self.prim = np.zeros(n, np.int64)
        self.bary = np.zeros((n, 2), np.float32)
        self.normal = [np.zeros(n, np.float32) for _ in range(3)]
        self.axis = np.full(n, -1, np.int8)  # room parts: axis of the face normal (texture axes follow); else -1


class _AnalyticPart:
    """An axis-aligned box (``flat = None``) or rectangle (``flat`` = the axis it is perpendicular to)."""

    def __init__(self, index: int, lo: np.ndarray, hi: np.ndarray, flat: int | None) -> None:
        self.index, self.lo, self.hi, self.flat = index, lo.astype(np.float32), hi.astype(np.float32), flat

    @staticmethod
    def detect(index: int, srf: Surface) -> _AnalyticPart | None:
        """The analytic form of room part ``srf`` if it is exactly an axis-aligned box or rectangle."""
        v = np.asarray(srf.vertices, np.float32).astype(np.float64)
        tri = v[srf.faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
        lo, hi = v.min(axis=0), v.max(axis=0)
        ext = hi - lo
        corners = {tuple(c) for c in v}
        if len(v) == 8 and len(srf.faces) == 12 and (ext > 0).all():
            want = {(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])}
            if corners == want and np.isclose(area, 2 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2]), rtol=1e-6):
                return _AnalyticPart(index, lo, hi, None)
        if len(v) == 4 and len(srf.faces) == 2 and (ext == 0).sum() == 1:
            a = int(np.flatnonzero(ext == 0)[0])
            b, c = [i for i in range(3) if i != a]
            want = {(x, y) for x in (lo[b], hi[b]) for y in (lo[c], hi[c])}
            if {(q[b], q[c]) for q in v} == want and np.isclose(area, ext[b] * ext[c], rtol=1e-6):
                return _AnalyticPart(index, lo, hi, a)
        return None

    def faces(self) -> list[tuple[int, float, int, np.ndarray, np.ndarray]]:
        """Its faces as axis-aligned rectangles: (normal axis, plane value, outward side +1/-1 or 0 for both, lo, hi)."""
        if self.flat is not None:
            return [(self.flat, float(self.lo[self.flat]), 0, self.lo, self.hi)]
        out = []
        for a in range(3):
            for side, v in ((-1, self.lo[a]), (1, self.hi[a])):
                lo, hi = self.lo.copy(), self.hi.copy()
                lo[a] = hi[a] = v
                out.append((a, float(v), side, lo, hi))
        return out


class Renderer:
    """Renders frames of one scene.

    Args:
        cfg: the scene configuration (sizes, render scale, arm colours).
        K: (3,3) intrinsics at the depth resolution.
        surfaces: the room.
        objects: the table objects.
        threads: ray-casting threads (0 = all cores; 1 inside a worker process).
    """

    def __init__(self, cfg: SceneConfig, K: np.ndarray, surfaces: list[Surface], objects: list[SceneObject], threads: int = 0) -> None:
        self.s = cfg.render_scale
        self.threads = int(threads)
        dw, dh = cfg.depth_size
        self.Wr, self.Hr = dw * self.s, dh * self.s
        self.K = np.asarray(K, float)
        u = np.arange(self.Wr, dtype=np.float64) / self.s
        v = np.arange(self.Hr, dtype=np.float64) / self.s
        uu, vv = np.meshgrid(u, v)
        # camera-frame ray directions (z = 1), one array per axis
        self.dx = ((uu - K[0, 2]) / K[0, 0]).ravel().astype(np.float32)
        self.dy = ((vv - K[1, 2]) / K[1, 1]).ravel().astype(np.float32)
        self.inv_len = (1.0 / np.sqrt(self.dx.astype(np.float64) ** 2 + self.dy.astype(np.float64) ** 2 + 1.0)).astype(np.float32)
        self.surfaces = surfaces
        self.n_surf = len(surfaces)
        # every room part's texture in one flat atlas; per face: the axis of its normal (texture axes follow)
        doms, tex_parts = [], []
        self.surf_face_off = np.zeros(len(surfaces), np.int64)
        self.surf_tex_off = np.zeros(len(surfaces), np.int64)
        self.surf_S = np.zeros(len(surfaces), np.int32)
        self.surf_k = np.zeros(len(surfaces), np.float32)
        nf = nt = 0
        for i, srf in enumerate(surfaces):
            tri = srf.vertices[srf.faces]
            fn = np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
            doms.append(fn.argmax(axis=1))
            tex = SRGB_TO_LINEAR[srf.texture]
            S = tex.shape[0]
            tex_parts.append(tex.reshape(-1, 3))
            self.surf_face_off[i], self.surf_tex_off[i], self.surf_S[i] = nf, nt, S
            self.surf_k[i] = np.float32(S / srf.period)
            nf += len(srf.faces)
            nt += S * S
        self.surf_dom = np.concatenate(doms).astype(np.int8)
        self.surf_atlas = np.ascontiguousarray(np.concatenate(tex_parts))
        self.analytic = [a for a in (_AnalyticPart.detect(i, s) for i, s in enumerate(surfaces)) if a is not None]
        self.room_faces = []
        for part in self.analytic:
            for a, v, side, lo, hi in part.faces():
                b, c = [i for i in range(3) if i != a]
                corners = np.array([lo, hi, lo, lo], np.float64)
                corners[2, b], corners[3, c] = hi[b], hi[c]
                self.room_faces.append((part.index, a, v, side, lo, hi, corners))
        done = {a.index for a in self.analytic}
        self.meshed_surfaces = [i for i in range(len(surfaces)) if i not in done]
        self.objects = [_ObjectData(o) for o in objects]
        self.skin = SRGB_TO_LINEAR[np.asarray(cfg.arm.skin_rgb, np.uint8)]
        self.sleeve = SRGB_TO_LINEAR[np.asarray(cfg.arm.sleeve_rgb, np.uint8)]
        self._static_key = None
        self._static = None
        self._static_entity = np.zeros(0, np.int32)  # geometry id in the static BVH -> entity
        self._static_objects: list[tuple[int, np.ndarray]] = []  # (object index, rotation) per resting object, in entity order
        self._static_hulls: list[tuple[np.ndarray, np.ndarray]] = []
        self._mask = np.zeros((self.Hr, self.Wr), np.uint8)
        # tangents of the half field of view, with margin: the near part of the view frustum lies in |x|,|y| < tan * z
        self._tan_x = 1.1 * max(K[0, 2] + 1, dw - K[0, 2]) / K[0, 0]
        self._tan_y = 1.1 * max(K[1, 2] + 1, dh - K[1, 2]) / K[1, 1]

    # ------------------------------------------------------------------ scenes
    def _set_static(self, resting: dict[int, np.ndarray]) -> None:
        key = tuple(sorted((k, p.tobytes()) for k, p in resting.items()))
        if key == self._static_key:
            return
        scene = o3d.t.geometry.RaycastingScene()
        entity, objs, hulls = [], [], []
        for i in self.meshed_surfaces:
            s = self.surfaces[i]
            scene.add_triangles(o3d.core.Tensor(s.vertices.astype(np.float32)), o3d.core.Tensor(s.faces.astype(np.uint32)))
            entity.append(i)
        for j, (k, pose) in enumerate(sorted(resting.items())):
            od = self.objects[k]
            v = od.vertices @ pose[:3, :3].T.astype(np.float32) + pose[:3, 3].astype(np.float32)
            scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v)), o3d.core.Tensor(od.faces_u32))
            entity.append(self.n_surf + j)
            objs.append((k, pose[:3, :3].astype(np.float32)))
            hv, he = od.hull
            hulls.append((hv @ pose[:3, :3].T + pose[:3, 3], he))
        self._static, self._static_objects, self._static_key = scene, objs, key
        self._static_entity = np.asarray(entity, np.int32)
        self._static_hulls = hulls

    def _cast(self, scene, rays: np.ndarray) -> dict[str, np.ndarray]:
        res = scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.threads)
        return {k: v.numpy() for k, v in res.items()}

    # ------------------------------------------------------------------ frame
    def render(self, cam_pose: np.ndarray, object_poses: np.ndarray, held: int | None, arm: ArmPose | None, all_rays: bool = False) -> Frame:
        """Render one frame.

        Args:
            cam_pose: (4,4) camera-to-room, OpenCV axes.
            object_poses: (K,4,4) object-to-room at this instant.
            held: index of the held object (rendered with the arm) or ``None``.
            arm: the arm, or ``None`` when it is not in play.
            all_rays: cast every BVH over the whole image, not just the silhouettes (a check of those).
        """
        resting = {k: object_poses[k] for k in range(len(self.objects)) if k != held}
        self._set_static(resting)
        R = cam_pose[:3, :3].astype(np.float32)
        origin = cam_pose[:3, 3].astype(np.float32)
        cam64 = np.asarray(cam_pose, np.float64)
        n = self.Hr * self.Wr
        wd = [self.dx * R[i, 0] + self.dy * R[i, 1] + R[i, 2] for i in range(3)]  # world ray directions per axis
        # the hit of every ray: t, entity (0..n_surf-1 room parts, then resting objects, the held object, the arm),
        # primitive, barycentrics, normal (per axis) and, for room parts, the axis of the face normal
        h = _Hits(n)
        self._room(origin, cam64, wd, h)
        for i in range(3):
            h.normal[i] = (h.axis == i).astype(np.float32)
        ents: list[tuple[str, int, np.ndarray | None]] = [("object", k, rot) for k, rot in self._static_objects]
        # resting objects (and any room part that is not analytic)
        if len(self._static_entity):
            if self.meshed_surfaces or all_rays:
                sel = self._all_rays()
            else:
                sel = self._silhouette_rays([v for v, _ in self._static_hulls], [e for _, e in self._static_hulls], cam64)
            if sel is not None and len(sel):
                hit = self._cast(self._static, self._rays(origin, wd, sel))
                self._merge(hit, sel, self._static_entity, h)
        if held is not None:
            od = self.objects[held]
            pose = object_poses[held]
            hv, he = od.hull
            sel = self._all_rays() if all_rays else self._silhouette_rays([hv @ pose[:3, :3].T + pose[:3, 3]], [he], cam64)
            if sel is not None and len(sel):
                # cast in the object frame: origin R^T (o - p), directions R^T d (lengths kept, so t is the same)
                Ro = pose[:3, :3].astype(np.float32)
                local = np.empty((len(sel), 6), np.float32)
                local[:, :3] = (origin - pose[:3, 3].astype(np.float32)) @ Ro
                d0, d1, d2 = wd[0][sel], wd[1][sel], wd[2][sel]
                for i in range(3):
                    local[:, 3 + i] = d0 * Ro[0, i] + d1 * Ro[1, i] + d2 * Ro[2, i]
                self._merge(self._cast(od.local_scene, local), sel, np.array([self.n_surf + len(ents)], np.int32), h)
            ents.append(("object", held, pose[:3, :3].astype(np.float32)))
        arm_part = None
        if arm is not None:
            av, af, arm_part = arm.mesh()
            parts = av.reshape(-1, _ARM_PART_NV, 3)
            sel = self._all_rays() if all_rays else self._silhouette_rays(list(parts), [_ARM_PART_EDGES] * len(parts), cam64)
            if sel is not None and len(sel):
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(o3d.core.Tensor(av.astype(np.float32)), o3d.core.Tensor(af.astype(np.uint32)))
                self._merge(self._cast(scene, self._rays(origin, wd, sel)), sel, np.array([self.n_surf + len(ents)], np.int32), h)
            ents.append(("arm", 0, None))
        return self._shade(h, ents, arm_part, wd, origin)

    def _room(self, origin: np.ndarray, cam_pose: np.ndarray, wd: list[np.ndarray], h: _Hits) -> None:
        """Nearest hits on the analytic room parts: each face that faces the camera, over its image rectangle."""
        H, W = self.Hr, self.Wr
        d2 = [d.reshape(H, W) for d in wd]
        t2, e2, a2 = h.t.reshape(H, W), h.ent.reshape(H, W), h.axis.reshape(H, W)
        for index, a, v, side, lo, hi, corners in self.room_faces:
            if (side > 0 and origin[a] <= v) or (side < 0 and origin[a] >= v) or (side == 0 and origin[a] == v):
                continue  # seen from behind (a box face) or edge-on
            b, c = [i for i in range(3) if i != a]
            rect = self._rect(corners, _QUAD_EDGES, cam_pose)
            if rect is None:
                continue
            v0, v1, u0, u1 = rect
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (np.float32(v) - origin[a]) / d2[a][v0:v1, u0:u1]
            ok = t > 0
            for i in (b, c):
                q = origin[i] + t * d2[i][v0:v1, u0:u1]
                ok &= (q >= lo[i]) & (q <= hi[i])
            tv = t2[v0:v1, u0:u1]
            ok &= t < tv
            np.copyto(tv, t, where=ok)
            e2[v0:v1, u0:u1][ok] = index
            a2[v0:v1, u0:u1][ok] = a

    def _rect(self, verts: np.ndarray, edges: np.ndarray, cam_pose: np.ndarray) -> tuple[int, int, int, int] | None:
        """Row and column range ``(v0, v1, u0, u1)`` (ends exclusive) of the rays that can hit a convex part, or None."""
        uv = self._project_clipped(verts, edges, cam_pose)
        if uv is None:
            return None
        if isinstance(uv, str):
            return 0, self.Hr, 0, self.Wr
        m = SILHOUETTE_MARGIN
        u0, v0 = np.floor(uv.min(axis=0)).astype(int) - m
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + m + 1
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, self.Wr), min(v1, self.Hr)
        if u0 >= u1 or v0 >= v1:
            return None
        return v0, v1, u0, u1

    def _project_clipped(self, verts: np.ndarray, edges: np.ndarray, cam_pose: np.ndarray):
        """Render-grid pixel coordinates (n,2) of a convex part's vertices clipped at ``z = SILHOUETTE_NEAR``.

        None when nothing of it is in front of the camera; ``"all"`` when it reaches into the view frustum
        closer than that plane (or projects absurdly far), so every ray must be tested.
        """
        R, c = cam_pose[:3, :3], cam_pose[:3, 3]
        zc = SILHOUETTE_NEAR
        d = np.asarray(verts, np.float64) - c
        pc = np.stack([d @ R[:, 0], d @ R[:, 1], d @ R[:, 2]], axis=1)
        lo, hi = pc.min(axis=0), pc.max(axis=0)
        if hi[2] <= 0:
            return None
        if lo[2] < zc:
            # the frustum closer than zc lies in |x| < tan_x zc, |y| < tan_y zc, 0 < z < zc
            if lo[0] < self._tan_x * zc and hi[0] > -self._tan_x * zc and lo[1] < self._tan_y * zc and hi[1] > -self._tan_y * zc:
                return "all"
            if hi[2] <= zc:
                return None
            z = pc[:, 2]
            za, zb = z[edges[:, 0]], z[edges[:, 1]]
            cross = (za - zc) * (zb - zc) < 0
            a, b = pc[edges[cross, 0]], pc[edges[cross, 1]]
            w = ((zc - za[cross]) / (zb[cross] - za[cross]))[:, None]
            pc = np.concatenate([pc[z >= zc], a + w * (b - a)])
        fx, fy, cx, cy, s = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2], self.s
        uv = np.stack([(fx * pc[:, 0] / pc[:, 2] + cx) * s, (fy * pc[:, 1] / pc[:, 2] + cy) * s], axis=1)
        if np.abs(uv).max() > 2.0**20:
            return "all"
        return uv

    @staticmethod
    def _rays(origin: np.ndarray, wd: list[np.ndarray], sel: np.ndarray) -> np.ndarray:
        rays = np.empty((len(sel), 6), np.float32)
        rays[:, :3] = origin
        for i in range(3):
            rays[:, 3 + i] = wd[i][sel]
        return rays

    @staticmethod
    def _merge(hit: dict[str, np.ndarray], sel: np.ndarray, entity_of: np.ndarray, h: _Hits) -> None:
        """Take the hits of rays ``sel`` from one BVH (geometry id g -> entity ``entity_of[g]``) where nearer."""
        closer = np.flatnonzero(hit["t_hit"] < h.t[sel])
        idx = sel[closer]
        h.t[idx] = hit["t_hit"][closer]
        gid = hit["geometry_ids"][closer]
        h.ent[idx] = entity_of[0] if len(entity_of) == 1 else entity_of[gid]
        h.prim[idx] = hit["primitive_ids"][closer]
        h.bary[idx] = np.take(hit["primitive_uvs"], closer, axis=0)
        nrm = np.take(hit["primitive_normals"], closer, axis=0)
        for i in range(3):
            h.normal[i][idx] = nrm[:, i]
        h.axis[idx] = -1

    def _all_rays(self) -> np.ndarray:
        return np.arange(self.Hr * self.Wr)

    def _silhouette_rays(self, parts: list[np.ndarray], edges: list[np.ndarray], cam_pose: np.ndarray) -> np.ndarray | None:
        """Sorted indices of the render-grid rays that can hit any of the convex ``parts`` ((V,3) vertices, room frame).

        Each part's silhouette is the convex hull of its projected vertices in front of the plane
        ``z = SILHOUETTE_NEAR`` (camera frame) and of the points where its ``edges`` (E,2 vertex pairs; every
        edge of its hull) cross that plane; it is filled into a mask, dilated by ``SILHOUETTE_MARGIN`` pixels.
        A part that reaches into the view frustum closer than that plane makes every ray a candidate.
        """
        mask = self._mask
        mask[:] = 0
        drawn = False
        m = SILHOUETTE_MARGIN
        for verts, edg in zip(parts, edges):
            uv = self._project_clipped(verts, edg, cam_pose)
            if uv is None:
                continue
            if isinstance(uv, str):
                return self._all_rays()
            umin, vmin = uv.min(axis=0)
            umax, vmax = uv.max(axis=0)
            if umax < -m or vmax < -m or umin > self.Wr + m or vmin > self.Hr + m:
                continue
            hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
            drawn = True
        if not drawn:
            return None
        k = 2 * m + 1
        return np.flatnonzero(cv2.dilate(mask, np.ones((k, k), np.uint8)))

    def _shade(self, h: _Hits, ents, arm_part, wd, origin) -> Frame:
        t, ent, prim = h.t, h.ent, h.prim
        n = len(t)
        valid = np.isfinite(t)
        n_ent = self.n_surf + len(ents)
        ent[~valid] = n_ent
        # room parts, in pixel order over the whole grid (other pixels are overwritten below):
        # planar texture mapping along the two axes orthogonal to each face's normal axis
        is_surf = ent < self.n_surf
        es = np.where(is_surf, ent, 0)
        axis = h.axis
        if self.meshed_surfaces:
            meshed = is_surf & (axis < 0)
            fp = np.take(self.surf_face_off, es) + np.where(meshed, prim, 0)
            axis = np.where(meshed, np.take(self.surf_dom, fp), axis)
        tt = np.where(valid, t, np.float32(0))
        px = origin[0] + tt * wd[0]
        py = origin[1] + tt * wd[1]
        pz = origin[2] + tt * wd[2]
        c0 = np.where(axis == 0, pz, px)
        c1 = np.where(axis == 1, pz, py)
        S = np.take(self.surf_S, es)
        k = np.take(self.surf_k, es)
        col = (c0 * k).astype(np.int32) % S
        row = (c1 * k).astype(np.int32) % S
        albedo = np.take(self.surf_atlas, np.take(self.surf_tex_off, es) + row.astype(np.int64) * S + col, axis=0)
        nx, ny, nz = h.normal
        inst = np.zeros(n, np.uint8)
        shiny = np.zeros(n, bool)
        other = np.flatnonzero(valid & ~is_surf)
        if len(other):
            eo = ent[other]
            order = np.argsort(eo.astype(np.int16), kind="stable")
            bounds = np.concatenate([[0], np.cumsum(np.bincount(eo - self.n_surf, minlength=len(ents)))])
            for j, (kind, idx, rot) in enumerate(ents):
                lo, hi = bounds[j], bounds[j + 1]
                if lo == hi:
                    continue
                m = other[order[lo:hi]]
                if kind == "object":
                    od = self.objects[idx]
                    albedo[m], nrm = od.shade(prim[m], np.take(h.bary, m, axis=0), rot)
                    nx[m], ny[m], nz[m] = nrm[:, 0], nrm[:, 1], nrm[:, 2]
                    inst[m] = idx + 1
                    if od.shiny:
                        shiny[m] = True
                else:
                    part = arm_part[prim[m]]
                    albedo[m] = np.where((part == SKIN)[:, None], self.skin[None], self.sleeve[None])
                    inst[m] = ARM_ID
        # normals face the camera
        il = self.inv_len
        facing = (nx * wd[0] + ny * wd[1] + nz * wd[2]) * il
        sign = np.where(facing > 0, np.float32(-1), np.float32(1))
        nx *= sign
        ny *= sign
        nz *= sign
        cos_inc = np.abs(facing)
        kl, fl = KEY_LIGHT.astype(np.float32), FILL_LIGHT.astype(np.float32)
        key = nx * kl[0] + ny * kl[1] + nz * kl[2]
        fill = nx * fl[0] + ny * fl[1] + nz * fl[2]
        irr = np.maximum(key, 0) * np.float32(0.78) + np.maximum(fill, 0) * np.float32(0.18) + ny * np.float32(0.08) + np.float32(0.22)
        np.copyto(albedo, np.float32(0), where=~valid[:, None])
        rad = albedo * irr[:, None]
        sh = np.flatnonzero(shiny & (key > 0))
        if len(sh):
            ils = il[sh]
            hx = kl[0] - wd[0][sh] * ils
            hy = kl[1] - wd[1][sh] * ils
            hz = kl[2] - wd[2][sh] * ils
            hl = np.sqrt(hx * hx + hy * hy + hz * hz)
            sp = np.clip((nx[sh] * hx + ny[sh] * hy + nz[sh] * hz) / hl, 0, 1)
            sp = sp * sp
            sp = sp * sp
            sp = sp * sp
            sp = sp * sp * sp * sp  # ^32: Blinn-Phong highlight
            rad[sh] += (0.45 * sp)[:, None]
        np.copyto(rad, np.array([0.6, 0.62, 0.65], np.float32), where=~valid[:, None])
        H, W = self.Hr, self.Wr
        normal = np.stack([nx, ny, nz], axis=-1)
        return Frame(
            t=t.reshape(H, W), instance=inst.reshape(H, W), albedo=albedo.reshape(H, W, 3), normal=normal.reshape(H, W, 3),
            cos_incidence=cos_inc.reshape(H, W), shiny=shiny.reshape(H, W), radiance=rad.reshape(H, W, 3),
        )
