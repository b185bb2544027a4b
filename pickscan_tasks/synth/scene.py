"""The static world of a synthetic capture: room, table, objects in stable resting poses.

Frames: the *room* frame is gravity-aligned with y up (metres); the floor is ``y = 0``, the table top is
``y = TABLE_TOP`` centred on the y axis; the person stands on the ``+z`` side and looks towards ``-z``.
(The generator later re-expresses everything in an ARKit-like world with its origin at the first camera
position; that is also gravity-aligned with y up.)

Objects: each mesh is re-centred so that its frame's origin is the centre of its axis-aligned bounding box
(axes unchanged from the source file); that is the frame ``meshes/<name>.glb`` is written in and that the
ground-truth object poses map from. The default meshes are YCB scans (Calli et al. 2015, CC BY 4.0).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from pickscan_tasks.synth.config import BRICK_COLOURS, BRICK_NAME, SceneConfig
from storage.errors import ScanInputError
from storage.mesh_io import TexturedMesh, load_mesh

TABLE_TOP = 0.75
#: Size of textures used for rendering (the full-size texture is kept for the exported mesh).
RENDER_TEXTURE_SIZE = 512


@dataclass
class SceneObject:
    """One object on the table.

    Attributes:
        name: object name (file stem).
        mesh: the re-centred mesh (object frame, metres).
        normals: (V,3) unit vertex normals in the object frame.
        albedo_texture: (S,S,3) uint8 texture for rendering, or ``None`` with ``vertex_albedo`` set.
        vertex_albedo: (V,3) uint8 per-vertex colours when there is no texture (procedural or from the file).
        shiny: specular surface (LiDAR dropouts, highlights).
        rest_pose: (4,4) object-to-room pose at rest on the table at the start.
        procedural_texture: whether the look was made up because the file had none.
        up_axis: (3,) unit vector of the object frame that points up when it stands as in use.
    """

    name: str
    mesh: TexturedMesh
    normals: np.ndarray
    albedo_texture: np.ndarray | None
    vertex_albedo: np.ndarray | None
    shiny: bool
    rest_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    procedural_texture: bool = False
    up_axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))


def _name_rng(name: str, seed: int) -> np.random.Generator:
    digest = hashlib.sha256(f"{seed}:{name}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,3) area-weighted unit vertex normals of a triangle mesh."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for j in range(3):
        np.add.at(vn, faces[:, j], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(norm > 0, norm, 1.0)


def value_noise_3d(points: np.ndarray, rng: np.random.Generator, cell: float, octaves: int = 3) -> np.ndarray:
    """Smooth noise in [0, 1] at (N,3) points (lattice value noise with trilinear smoothstep interpolation)."""
    out = np.zeros(len(points))
    total = 0.0
    lattice = rng.random((17, 17, 17))
    for o in range(octaves):
        p = points / (cell / 2**o) + 7.3 * o
        i0 = np.floor(p).astype(np.int64)
        f = p - i0
        f = f * f * (3 - 2 * f)
        acc = np.zeros(len(points))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                    acc += w * lattice[(i0[:, 0] + dx) % 17, (i0[:, 1] + dy) % 17, (i0[:, 2] + dz) % 17]
        out += acc / 2**o
        total += 1 / 2**o
    return out / total


def make_toy_brick(nx: int, nz: int, rgb: tuple[int, int, int]) -> TexturedMesh:
    """A Duplo-sized toy brick (16 mm stud pitch, 19.2 mm tall body, studs on top), y up, metres."""
    import trimesh

    pitch, height = 0.016, 0.0192
    body = trimesh.creation.box(extents=(nx * pitch - 0.0002, height, nz * pitch - 0.0002))
    parts = [body]
    for i in range(nx):
        for k in range(nz):
            stud = trimesh.creation.cylinder(radius=0.0048, height=0.0036, sections=16)
            stud.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
            stud.apply_translation([(i - (nx - 1) / 2) * pitch, height / 2 + 0.0018, (k - (nz - 1) / 2) * pitch])
            parts.append(stud)
    mesh = trimesh.util.concatenate(parts)
    colors = np.tile(np.asarray(rgb, dtype=np.uint8), (len(mesh.vertices), 1))
    return TexturedMesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), vertex_colors=colors)


def procedural_vertex_colours(vertices: np.ndarray, name: str, seed: int) -> np.ndarray:
    """A made-up painted look for an untextured mesh: a hue from the name, mottled by 3D noise. (V,3) uint8."""
    rng = _name_rng(name, seed)
    hue = rng.uniform(0, 180)
    base = cv2.cvtColor(np.uint8([[[hue, rng.uniform(120, 220), rng.uniform(120, 210)]]]), cv2.COLOR_HSV2RGB)[0, 0].astype(float)
    second = cv2.cvtColor(np.uint8([[[(hue + 90) % 180, 200, 230]]]), cv2.COLOR_HSV2RGB)[0, 0].astype(float)
    n = value_noise_3d(vertices, rng, cell=0.03)
    stripes = (np.sin(vertices[:, 1] * 2 * np.pi / 0.03 + n * 4) > 0.6)[:, None]
    col = base[None] * (0.75 + 0.5 * n[:, None])
    col = np.where(stripes, second[None] * (0.8 + 0.3 * n[:, None]), col)
    return np.clip(col, 0, 255).astype(np.uint8)


def load_objects(cfg: SceneConfig) -> list[SceneObject]:
    """Load and re-centre every table object; untextured meshes get a procedural look."""
    objs = []
    for name in cfg.table_objects:
        src = cfg.mesh_source(name)
        if src is not None:
            mesh = load_mesh(src)
            m = BRICK_NAME.match(name)
        else:
            m = BRICK_NAME.match(name)
            mesh = make_toy_brick(int(m.group(1)), int(m.group(2)), BRICK_COLOURS[m.group(3)])
        extent = np.ptp(mesh.vertices, axis=0)
        if extent.max() > 5.0:
            raise ScanInputError(src or name, f"mesh is {extent.max():.1f} units across; meshes must be in metres")
        if extent.max() > 0.45:
            raise ScanInputError(src or name, f"object is {extent.max():.2f} m across; table objects must be at most 0.45 m")
        centre = (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2
        mesh = TexturedMesh(mesh.vertices - centre, mesh.faces, mesh.uv, mesh.texture, mesh.vertex_colors)
        tex = None
        vcol = mesh.vertex_colors
        procedural = False
        if mesh.texture is not None and mesh.uv is not None:
            tex = cv2.resize(mesh.texture, (RENDER_TEXTURE_SIZE, RENDER_TEXTURE_SIZE), interpolation=cv2.INTER_AREA)
        elif vcol is None:
            vcol = procedural_vertex_colours(mesh.vertices, name, cfg.seed)
            procedural = True
        if m is not None and vcol is not None:  # toy bricks: slightly mottled plastic
            rng = _name_rng(name, cfg.seed)
            vcol = np.clip(vcol * (0.95 + 0.1 * value_noise_3d(mesh.vertices, rng, 0.01))[:, None], 0, 255).astype(np.uint8)
        mesh.vertex_colors = vcol if tex is None else None
        objs.append(
            SceneObject(
                name=name, mesh=mesh, normals=vertex_normals(mesh.vertices, mesh.faces), albedo_texture=tex,
                vertex_albedo=vcol if tex is None else None, shiny=cfg.is_shiny(name), procedural_texture=procedural,
                up_axis=np.array([0.0, 1.0, 0.0]) if src is None else cfg.mesh_up_vector(),
            )
        )
    return objs


# ---------------------------------------------------------------------------------------------- rest poses
_Z_UP_TO_Y_UP = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float64)  # maps +z to +y


#: Stable poses less probable than this (trimesh's estimate for a randomly dropped object) are not used.
MIN_REST_PROBABILITY = 0.025


def choose_rest_pose(transforms: np.ndarray, probs: np.ndarray, up_axis: np.ndarray) -> int:
    """Index of the resting pose to use among trimesh's stable poses (``transforms`` map onto a z-up plane).

    Objects stand the way people put them down: among the poses at least :data:`MIN_REST_PROBABILITY`
    probable (all, if none is), the one that brings the mesh's own up axis ``up_axis`` closest to vertical
    (a mug or bowl opening up, a can or bottle standing, a box on its base); ties go to the more probable.
    """
    probs = np.asarray(probs, float)
    up = np.asarray(transforms)[:, :3, :3] @ np.asarray(up_axis, float)
    cand = np.flatnonzero(probs >= MIN_REST_PROBABILITY)
    if not len(cand):
        cand = np.arange(len(probs))
    order = np.lexsort((-probs[cand], -np.round(up[cand, 2], 6)))
    return int(cand[order[0]])


def stable_rotation(obj: SceneObject, rng: np.random.Generator, upright_only: bool = False) -> np.ndarray:
    """(3,3) object-to-room rotation of a stable resting pose on a horizontal plane.

    Uses trimesh's stable poses of the convex hull (works for non-watertight scans) and picks the one
    :func:`choose_rest_pose` prefers (toy bricks: their modelled pose, studs up), then a random yaw about
    the vertical.
    """
    import trimesh

    if upright_only:
        rot = np.eye(3)
    else:
        tm = trimesh.Trimesh(obj.mesh.vertices, obj.mesh.faces, process=False)
        transforms, probs = tm.convex_hull.compute_stable_poses(n_samples=1, threshold=0.0)
        best = transforms[choose_rest_pose(transforms, probs, obj.up_axis)] if len(transforms) else np.eye(4)
        rot = _Z_UP_TO_Y_UP @ best[:3, :3]
    yaw = Rotation.from_rotvec([0.0, rng.uniform(0, 2 * np.pi), 0.0]).as_matrix()
    return yaw @ rot


def rest_pose(vertices: np.ndarray, rot: np.ndarray, xz: np.ndarray) -> np.ndarray:
    """(4,4) pose with rotation ``rot`` whose lowest vertex touches the table top, centred at ``xz``."""
    pts = vertices @ rot.T
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = [xz[0], TABLE_TOP - pts[:, 1].min(), xz[1]]
    return pose


def footprint(vertices: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(P,2) convex polygon (x, z), counter-clockwise, of the object's projection onto the table."""
    pts = (vertices @ pose[:3, :3].T + pose[:3, 3])[:, [0, 2]]
    hull = ConvexHull(pts)
    return pts[hull.vertices]


def _seg_point_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-18)[None], 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - closest, axis=-1)


def polygon_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between two convex polygons (P,2), (Q,2); 0 when they overlap or touch."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(0) < pb.min(0)) | (pb.max(0) < pa.min(0))):
            break
    else:
        return 0.0
    d1 = _seg_point_dist(a, b, np.roll(b, -1, axis=0)).min()
    d2 = _seg_point_dist(b, a, np.roll(a, -1, axis=0)).min()
    return float(min(d1, d2))


def _region(cfg: SceneConfig) -> tuple[float, float]:
    w, d = cfg.table_size
    return 0.5 * w - 0.2, 0.5 * d - 0.15


def find_free_spot(vertices: np.ndarray, rot: np.ndarray, others: list[np.ndarray], rng: np.random.Generator, half: tuple[float, float], *, min_gap: float, avoid: np.ndarray | None = None, min_dist: float = 0.0, prefer: np.ndarray | None = None, tries: int = 400) -> np.ndarray | None:
    """A resting pose (4,4) with rotation ``rot`` whose footprint keeps ``min_gap`` to every polygon in ``others``.

    Candidates are uniform in the table region ``|x| <= half[0]``, ``|z| <= half[1]``; at least ``min_dist``
    from ``avoid`` (x, z) if given; the one nearest ``prefer`` (x, z) wins if given, else the first found.
    """
    cands = np.stack([rng.uniform(-half[0], half[0], tries), rng.uniform(-half[1], half[1], tries)], axis=1)
    if avoid is not None:
        cands = cands[np.linalg.norm(cands - avoid[None], axis=1) >= min_dist]
    if prefer is not None:
        cands = cands[np.argsort(np.linalg.norm(cands - prefer[None], axis=1), kind="stable")]
    for xz in cands:
        pose = rest_pose(vertices, rot, xz)
        fp = footprint(vertices, pose)
        if np.abs(fp[:, 0]).max() > half[0] + 0.12 or np.abs(fp[:, 1]).max() > half[1] + 0.1:
            continue
        if all(polygon_gap(fp, o) >= min_gap for o in others):
            return pose
    return None


def place_objects(cfg: SceneConfig, objs: list[SceneObject], rng: np.random.Generator) -> None:
    """Set every object's ``rest_pose``: stable, on the table, footprints disjoint (no interpenetration)."""
    half = _region(cfg)
    placed: list[np.ndarray] = []
    if cfg.layout == "grid":
        cols = int(np.ceil(np.sqrt(len(objs))))
        gap = 0.0005
        rots = [stable_rotation(o, rng, upright_only=BRICK_NAME.match(o.name) is not None) for o in objs]
        # axis-align each footprint (yaw by 0 or 90 deg so the long side is along x), then pack rows
        aligned = []
        for o, r in zip(objs, rots):
            base = r
            pts = o.mesh.vertices @ base.T
            hull = pts[ConvexHull(pts[:, [0, 2]]).vertices][:, [0, 2]]
            # minimum-area rectangle orientation among hull edge directions
            best, best_area = 0.0, np.inf
            for e in np.roll(hull, -1, 0) - hull:
                ang = np.arctan2(e[1], e[0])
                c, s = np.cos(ang), np.sin(ang)
                q = hull @ np.array([[c, -s], [s, c]])
                area = np.ptp(q[:, 0]) * np.ptp(q[:, 1])
                if area < best_area:
                    best, best_area = ang, area
            yaw = Rotation.from_rotvec([0, best, 0]).as_matrix()  # rotating by +ang about y aligns that edge with x
            r2 = yaw @ base
            p2 = o.mesh.vertices @ r2.T
            if np.ptp(p2[:, 2]) > np.ptp(p2[:, 0]):
                r2 = Rotation.from_rotvec([0, np.pi / 2, 0]).as_matrix() @ r2
                p2 = o.mesh.vertices @ r2.T
            aligned.append((r2, p2[:, [0, 2]].min(0), p2[:, [0, 2]].max(0)))
        rows = [aligned[i : i + cols] for i in range(0, len(aligned), cols)]
        row_depth = [max(a[2][1] - a[1][1] for a in row) for row in rows]
        z = -0.5 * (sum(row_depth) + gap * (len(rows) - 1))
        poses = []
        for row, depth in zip(rows, row_depth):
            width = sum(a[2][0] - a[1][0] for a in row) + gap * (len(row) - 1)
            x = -0.5 * width
            for r2, lo, hi in row:
                cx, cz = x - lo[0], z + 0.5 * depth - 0.5 * (lo[1] + hi[1])
                poses.append((r2, np.array([cx, cz])))
                x += hi[0] - lo[0] + gap
            z += depth + gap
        for o, (r2, xz) in zip(objs, poses):
            o.rest_pose = rest_pose(o.mesh.vertices, r2, xz)
        return
    min_gap = 0.03 if cfg.layout == "random" else 0.002
    order = sorted(range(len(objs)), key=lambda i: -np.ptp(objs[i].mesh.vertices, axis=0).max()) if cfg.layout == "cluster" else range(len(objs))
    for i in order:
        o = objs[i]
        for attempt in range(20):
            rot = stable_rotation(o, rng) if attempt == 0 else Rotation.from_rotvec([0, rng.uniform(0, 2 * np.pi), 0]).as_matrix() @ rot
            prefer = np.zeros(2) if cfg.layout == "cluster" else None
            pose = find_free_spot(o.mesh.vertices, rot, placed, rng, half, min_gap=min_gap, prefer=prefer, tries=600 if prefer is not None else 400)
            if pose is not None:
                break
        else:
            raise ScanInputError(o.name, f"no free place on the {cfg.table_size[0]} x {cfg.table_size[1]} m table for this object; use fewer or smaller objects")
        o.rest_pose = pose
        placed.append(footprint(o.mesh.vertices, pose))


# ---------------------------------------------------------------------------------------------- room
@dataclass
class Surface:
    """A static room part: a triangle mesh with a planar-mapped procedural texture.

    Attributes:
        name: part name.
        vertices: (V,3) room-frame metres.
        faces: (F,3) int.
        texture: (S,S,3) uint8 sRGB, tiled with period ``period`` metres along the two axes orthogonal to
            the dominant axis of each hit's normal.
        period: texture period in metres.
        dark: whether LiDAR returns are weak (dark material).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    texture: np.ndarray
    period: float
    dark: bool = False


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    b = trimesh.creation.box(extents=hi - lo)
    b.apply_translation((lo + hi) / 2)
    return np.asarray(b.vertices), np.asarray(b.faces)


def _quad(corners) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(corners, float), np.array([[0, 1, 2], [0, 2, 3]])


def _smooth_noise(rng: np.random.Generator, size: int, sigma: float) -> np.ndarray:
    from scipy.ndimage import gaussian_filter

    n = gaussian_filter(rng.standard_normal((size, size)).astype(np.float32), sigma, mode="wrap")
    return (n - n.mean()) / (n.std() + 1e-9)


def wood_texture(rng: np.random.Generator, size: int = 512, base=(156, 110, 70)) -> np.ndarray:
    """Tileable wood-grain texture (planks along the first axis), uint8 RGB."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    warp = _smooth_noise(rng, size, 24) * 0.04 + _smooth_noise(rng, size, 6) * 0.006
    grain = np.sin((y + warp) * 2 * np.pi * 38) * 0.5 + 0.5
    grain = grain**3
    fine = _smooth_noise(rng, size, 1.2) * 0.04
    planks = np.floor(y * 4) / 4
    tone = 1.0 + 0.08 * np.sin(planks * 17.0 + 1.3)
    seam = (np.abs(((y * 4) % 1.0) - 0.5) > 0.492).astype(np.float32)
    shade = (0.86 + 0.14 * (1 - grain) + fine) * tone * (1 - 0.45 * seam)
    tex = np.clip(np.asarray(base, np.float32)[None, None] * shade[..., None], 0, 255)
    return tex.astype(np.uint8)


def tile_texture(rng: np.random.Generator, size: int = 512, base=(190, 186, 176), grout=(120, 118, 112), tiles: int = 2) -> np.ndarray:
    """Tileable floor-tile texture with grout lines and a stone-like mottling, uint8 RGB."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    mott = _smooth_noise(rng, size, 10) * 0.05 + _smooth_noise(rng, size, 2) * 0.03
    tile_id = (np.floor(x * tiles) + 3 * np.floor(y * tiles)).astype(int)
    tone = 1.0 + 0.05 * np.sin(tile_id * 2.1)
    line = ((np.abs((x * tiles) % 1.0 - 0.5) > 0.49) | (np.abs((y * tiles) % 1.0 - 0.5) > 0.49))[..., None]
    tex = np.asarray(base, np.float32)[None, None] * ((1 + mott) * tone)[..., None]
    tex = np.where(line, np.asarray(grout, np.float32)[None, None], tex)
    return np.clip(tex, 0, 255).astype(np.uint8)


def paint_texture(rng: np.random.Generator, size: int = 256, base=(222, 218, 205)) -> np.ndarray:
    """Tileable painted-wall texture: low-contrast roller mottling, uint8 RGB."""
    n = _smooth_noise(rng, size, 14) * 0.025 + _smooth_noise(rng, size, 1.5) * 0.015
    return np.clip(np.asarray(base, np.float32)[None, None] * (1 + n)[..., None], 0, 255).astype(np.uint8)


def picture_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """An abstract framed picture (blobs of colour), so the walls are not featureless. uint8 RGB."""
    img = np.zeros((size, size, 3), np.float32) + rng.uniform(120, 220, 3)
    for _ in range(14):
        c = rng.uniform(0, size, 2)
        r = rng.uniform(10, 60)
        col = rng.uniform(20, 240, 3)
        cv2.circle(img, (int(c[0]), int(c[1])), int(r), col.tolist(), -1, lineType=cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    img[:10], img[-10:], img[:, :10], img[:, -10:] = 40, 40, 40, 40
    return np.clip(img, 0, 255).astype(np.uint8)


def build_room(cfg: SceneConfig, rng: np.random.Generator) -> list[Surface]:
    """The static room: floor, two walls with a picture, a wooden table with legs. Room frame (y up)."""
    w, d = cfg.table_size
    top_t = 0.03
    wood = wood_texture(rng)
    surfaces = [
        Surface("floor", *_quad([[-4, 0, -4], [-4, 0, 4], [4, 0, 4], [4, 0, -4]]), tile_texture(rng), period=0.9),
        Surface("wall_back", *_quad([[-4, 0, -1.5], [4, 0, -1.5], [4, 2.8, -1.5], [-4, 2.8, -1.5]]), paint_texture(rng), period=1.3),
        Surface("wall_left", *_quad([[-1.9, 0, 4], [-1.9, 0, -4], [-1.9, 2.8, -4], [-1.9, 2.8, 4]]), paint_texture(rng, base=(205, 214, 222)), period=1.3),
        Surface("picture", *_quad([[-0.6, 1.15, -1.49], [0.3, 1.15, -1.49], [0.3, 1.75, -1.49], [-0.6, 1.75, -1.49]]), picture_texture(rng), period=0.9),
        Surface("baseboard", *_box([-4, 0, -1.5], [4, 0.08, -1.485]), paint_texture(rng, base=(245, 245, 240)), period=1.0),
        Surface("table_top", *_box([-w / 2, TABLE_TOP - top_t, -d / 2], [w / 2, TABLE_TOP, d / 2]), wood, period=0.8),
    ]
    leg = 0.05
    for sx in (-1, 1):
        for sz in (-1, 1):
            x0 = sx * (w / 2 - 0.06)
            z0 = sz * (d / 2 - 0.06)
            surfaces.append(Surface(f"leg{sx}{sz}", *_box([x0 - leg / 2, 0, z0 - leg / 2], [x0 + leg / 2, TABLE_TOP - top_t, z0 + leg / 2]), wood_texture(rng, 128, base=(70, 50, 35)), period=0.3, dark=True))
    return surfaces
