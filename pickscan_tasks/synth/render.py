"""CPU ray casting of the scene with Open3D's ``RaycastingScene`` (Embree): depth, instance ids, albedo, normals.

No display and no GPU. One ray grid serves both outputs: rays go through depth-pixel coordinates
``(i / s, j / s)`` for ``s = render_scale``, so every ``s``-th ray passes exactly through a depth pixel centre
(integer pixel centres, intrinsics ``K`` at the depth resolution) and its ``t_hit`` is that pixel's z-depth
(ray directions have z = 1 in the camera frame). The full grid is shaded and resampled to the RGB size.

Scenes: one BVH holds the room and every resting object (rebuilt only when an object is picked up or put
down); a small per-frame BVH holds the held object and the arm, and is cast only over the image rectangle
they project into. The nearest hit of the two wins.

Frames: room frame (gravity-aligned, y up, metres); camera poses camera-to-room, OpenCV axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from pickscan_tasks.synth.arm import SKIN, ArmPose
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


class _ObjectData:
    def __init__(self, obj: SceneObject) -> None:
        m = obj.mesh
        self.faces = m.faces.astype(np.int64)
        self.vertices = m.vertices.astype(np.float32)
        self.faces_u32 = m.faces.astype(np.uint32)
        self.face_normals_v = obj.normals[m.faces].astype(np.float32)  # (F,3,3)
        if obj.albedo_texture is not None:
            self.texture = obj.albedo_texture
            self.face_uv = m.uv[m.faces].astype(np.float32)  # (F,3,2)
            self.face_col = None
        else:
            self.texture = None
            self.face_col = SRGB_TO_LINEAR[obj.vertex_albedo][m.faces]  # (F,3,3,3) linear
        self.shiny = obj.shiny
        self.tex_lin = None if self.texture is None else SRGB_TO_LINEAR[self.texture]

    def albedo(self, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
        w = np.stack([1 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1).astype(np.float32)
        if self.tex_lin is not None:
            uv = np.einsum("nk,nkc->nc", w, self.face_uv[prim])
            S = self.tex_lin.shape[0]
            col = np.clip((uv[:, 0] * (S - 1) + 0.5).astype(np.int32), 0, S - 1)
            row = np.clip(((1 - uv[:, 1]) * (S - 1) + 0.5).astype(np.int32), 0, S - 1)
            return self.tex_lin[row, col]
        return np.einsum("nk,nkc->nc", w, self.face_col[prim])

    def normal(self, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
        w = np.stack([1 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1).astype(np.float32)
        n = np.einsum("nk,nkc->nc", w, self.face_normals_v[prim])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)


class Renderer:
    """Renders frames of one scene.

    Args:
        cfg: the scene configuration (sizes, render scale, arm colours).
        K: (3,3) intrinsics at the depth resolution.
        surfaces: the room.
        objects: the table objects.
    """

    def __init__(self, cfg: SceneConfig, K: np.ndarray, surfaces: list[Surface], objects: list[SceneObject]) -> None:
        self.s = cfg.render_scale
        dw, dh = cfg.depth_size
        self.Wr, self.Hr = dw * self.s, dh * self.s
        self.K = np.asarray(K, float)
        u = np.arange(self.Wr, dtype=np.float64) / self.s
        v = np.arange(self.Hr, dtype=np.float64) / self.s
        uu, vv = np.meshgrid(u, v)
        self.dirs_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1).reshape(-1, 3).astype(np.float32)
        self.dunit_cam = self.dirs_cam / np.linalg.norm(self.dirs_cam, axis=1, keepdims=True)
        self.light_mat = np.stack([KEY_LIGHT, FILL_LIGHT, np.array([0.0, 1.0, 0.0])], axis=1).astype(np.float32)
        self.surfaces = surfaces
        # per face of each room part: the two world axes its texture is mapped along
        self.surf_axes = []
        for srf in surfaces:
            tri = srf.vertices[srf.faces]
            fn = np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
            dom = fn.argmax(axis=1)
            a0 = np.where(dom == 0, 2, 0)
            a1 = np.where(dom == 1, 2, 1)
            self.surf_axes.append((a0.astype(np.int64), a1.astype(np.int64)))
        self.surf_tex = [SRGB_TO_LINEAR[s.texture] for s in surfaces]
        self.objects = [_ObjectData(o) for o in objects]
        self.skin = SRGB_TO_LINEAR[np.asarray(cfg.arm.skin_rgb, np.uint8)]
        self.sleeve = SRGB_TO_LINEAR[np.asarray(cfg.arm.sleeve_rgb, np.uint8)]
        self._static_key = None
        self._static = None
        self._static_entities: list[tuple[str, int, np.ndarray]] = []

    # ------------------------------------------------------------------ scenes
    def _set_static(self, resting: dict[int, np.ndarray]) -> None:
        key = tuple(sorted((k, p.tobytes()) for k, p in resting.items()))
        if key == self._static_key:
            return
        scene = o3d.t.geometry.RaycastingScene()
        ents = []
        for i, s in enumerate(self.surfaces):
            scene.add_triangles(o3d.core.Tensor(s.vertices.astype(np.float32)), o3d.core.Tensor(s.faces.astype(np.uint32)))
            ents.append(("surface", i, np.eye(3)))
        for k, pose in sorted(resting.items()):
            od = self.objects[k]
            v = od.vertices @ pose[:3, :3].T.astype(np.float32) + pose[:3, 3].astype(np.float32)
            scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v)), o3d.core.Tensor(od.faces_u32))
            ents.append(("object", k, pose[:3, :3].astype(np.float32)))
        self._static, self._static_entities, self._static_key = scene, ents, key

    @staticmethod
    def _cast(scene, origin: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        res = scene.cast_rays(o3d.core.Tensor(rays))
        return {k: v.numpy() for k, v in res.items()}

    # ------------------------------------------------------------------ frame
    def render(self, cam_pose: np.ndarray, object_poses: np.ndarray, held: int | None, arm: ArmPose | None) -> Frame:
        """Render one frame.

        Args:
            cam_pose: (4,4) camera-to-room, OpenCV axes.
            object_poses: (K,4,4) object-to-room at this instant.
            held: index of the held object (rendered with the arm) or ``None``.
            arm: the arm, or ``None`` when it is not in play.
        """
        resting = {k: object_poses[k] for k in range(len(self.objects)) if k != held}
        self._set_static(resting)
        R = cam_pose[:3, :3].astype(np.float32)
        origin = cam_pose[:3, 3].astype(np.float32)
        dirs = self.dirs_cam @ R.T
        n = len(dirs)
        hit = self._cast(self._static, origin, dirs)
        t = hit["t_hit"]
        gid = hit["geometry_ids"].astype(np.int64)
        prim = hit["primitive_ids"].astype(np.int64)
        bary = hit["primitive_uvs"]
        fnorm = hit["primitive_normals"]
        source = np.zeros(n, np.int8)  # 0 static, 1 dynamic
        dyn_ents: list[tuple[str, int, np.ndarray]] = []
        arm_part = None
        if held is not None or arm is not None:
            scene = o3d.t.geometry.RaycastingScene()
            verts = []
            if held is not None:
                od = self.objects[held]
                pose = object_poses[held]
                v = od.vertices @ pose[:3, :3].T.astype(np.float32) + pose[:3, 3].astype(np.float32)
                scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v)), o3d.core.Tensor(od.faces_u32))
                dyn_ents.append(("object", held, pose[:3, :3].astype(np.float32)))
                verts.append(v)
            if arm is not None:
                av, af, arm_part = arm.mesh()
                av = av.astype(np.float32)
                scene.add_triangles(o3d.core.Tensor(av), o3d.core.Tensor(af.astype(np.uint32)))
                dyn_ents.append(("arm", 0, np.eye(3, dtype=np.float32)))
                verts.append(av)
            sel = self._dynamic_rays(np.concatenate(verts), cam_pose)
            if sel is not None and len(sel):
                h2 = self._cast(scene, origin, dirs[sel])
                closer = h2["t_hit"] < t[sel]
                idx = sel[closer]
                t[idx] = h2["t_hit"][closer]
                gid[idx] = h2["geometry_ids"][closer]
                prim[idx] = h2["primitive_ids"][closer]
                bary[idx] = h2["primitive_uvs"][closer]
                fnorm[idx] = h2["primitive_normals"][closer]
                source[idx] = 1
        return self._shade(t, gid, prim, bary, fnorm, source, dyn_ents, arm_part, dirs, origin, self.dunit_cam @ R.T)

    def _dynamic_rays(self, verts: np.ndarray, cam_pose: np.ndarray) -> np.ndarray | None:
        """Indices of the render-grid rays inside the image rectangle the dynamic geometry projects into."""
        R, c = cam_pose[:3, :3], cam_pose[:3, 3]
        pc = (verts - c) @ R
        front = pc[:, 2] > 1e-3
        if not front.any():
            return None
        if (~front).any():
            # geometry crosses the camera plane: the rectangle is unbounded; cast everything below its top row
            u0, u1 = 0, self.Wr - 1
            v_top = 0
            pf = pc[front]
            vv = (self.K[1, 1] * pf[:, 1] / pf[:, 2] + self.K[1, 2]) * self.s
            v_top = int(np.clip(np.floor(vv.min()) - 2, 0, self.Hr - 1))
            v0, v1 = v_top, self.Hr - 1
        else:
            uu = (self.K[0, 0] * pc[:, 0] / pc[:, 2] + self.K[0, 2]) * self.s
            vv = (self.K[1, 1] * pc[:, 1] / pc[:, 2] + self.K[1, 2]) * self.s
            u0, u1 = int(np.clip(np.floor(uu.min()) - 2, 0, self.Wr)), int(np.clip(np.ceil(uu.max()) + 2, -1, self.Wr - 1))
            v0, v1 = int(np.clip(np.floor(vv.min()) - 2, 0, self.Hr)), int(np.clip(np.ceil(vv.max()) + 2, -1, self.Hr - 1))
            if u0 > u1 or v0 > v1:
                return None
        rows = np.arange(v0, v1 + 1)
        cols = np.arange(u0, u1 + 1)
        return (rows[:, None] * self.Wr + cols[None, :]).ravel()

    def _shade(self, t, gid, prim, bary, fnorm, source, dyn_ents, arm_part, dirs, origin, d_unit) -> Frame:
        n = len(t)
        inst = np.zeros(n, np.uint8)
        albedo = np.zeros((n, 3), np.float32)
        normal = fnorm
        shiny = np.zeros(n, bool)
        valid = np.isfinite(t)
        key = source.astype(np.int64) * 1000 + np.where(valid, gid, 999)
        order = np.argsort(key, kind="stable")
        sorted_key = key[order]
        groups = [(0, g, e) for g, e in enumerate(self._static_entities)] + [(1, g, e) for g, e in enumerate(dyn_ents)]
        for src, g, (kind, idx, rot) in groups:
            lo, hi = np.searchsorted(sorted_key, [src * 1000 + g, src * 1000 + g + 1])
            if lo == hi:
                continue
            m = order[lo:hi]
            if kind == "surface":
                p = origin[None] + t[m, None] * dirs[m]
                surf = self.surfaces[idx]
                ax0, ax1 = self.surf_axes[idx]
                fp = prim[m]
                c0 = np.take_along_axis(p, ax0[fp][:, None], axis=1)[:, 0]
                c1 = np.take_along_axis(p, ax1[fp][:, None], axis=1)[:, 0]
                tex = self.surf_tex[idx]
                S = tex.shape[0]
                k = np.float32(S / surf.period)
                col = (c0 * k).astype(np.int32) % S
                row = (c1 * k).astype(np.int32) % S
                albedo[m] = tex[row, col]
            elif kind == "object":
                od = self.objects[idx]
                albedo[m] = od.albedo(prim[m], bary[m])
                normal[m] = od.normal(prim[m], bary[m]) @ rot.T
                inst[m] = idx + 1
                if od.shiny:
                    shiny[m] = True
            else:
                part = arm_part[prim[m]]
                albedo[m] = np.where((part == SKIN)[:, None], self.skin[None], self.sleeve[None])
                inst[m] = ARM_ID
        # normals face the camera
        facing = np.einsum("ij,ij->i", normal, d_unit)
        normal[facing > 0] *= -1
        cos_inc = np.abs(facing)
        dots = normal @ self.light_mat  # (n,3): key, fill, up
        np.clip(dots[:, :2], 0, None, out=dots[:, :2])
        irr = dots @ np.array([0.78, 0.18, 0.08], np.float32) + np.float32(0.22)
        rad = albedo * irr[:, None]
        sh = np.flatnonzero(shiny & (dots[:, 0] > 0))
        if len(sh):
            half = KEY_LIGHT.astype(np.float32)[None] - d_unit[sh]
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            sp = np.clip(np.einsum("ij,ij->i", normal[sh], half), 0, 1)
            sp = sp * sp
            sp = sp * sp
            sp = sp * sp
            sp = sp * sp * sp * sp  # ^32: Blinn-Phong highlight
            rad[sh] += (0.45 * sp)[:, None]
        rad[~valid] = np.array([0.6, 0.62, 0.65], np.float32)
        t = np.where(valid, t, np.inf).astype(np.float32)
        H, W = self.Hr, self.Wr
        return Frame(
            t=t.reshape(H, W), instance=inst.reshape(H, W), albedo=albedo.reshape(H, W, 3), normal=normal.reshape(H, W, 3),
            cos_incidence=cos_inc.reshape(H, W), shiny=shiny.reshape(H, W), radiance=rad.reshape(H, W, 3),
        )
