"""Reading and writing textured triangle meshes (glTF binary ``.glb``, plus anything trimesh reads).

Why not just trimesh: without Pillow (not a dependency) trimesh loads a ``.glb``'s geometry and UVs but
drops its base-colour texture, and cannot export a textured ``.glb``. Here the geometry comes from trimesh
and the texture image is decoded (and encoded) with OpenCV.

Conventions: vertices in metres in the mesh's own frame; ``uv`` in trimesh's convention (``v = 0`` at the
bottom row of the texture image, as in OBJ), so the texel row of ``(u, v)`` is ``(1 - v) * (H - 1)``.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from storage.errors import ScanInputError

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")

_GLB_MAGIC = 0x46546C67
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942


@dataclass
class TexturedMesh:
    """A triangle mesh with an optional texture or vertex colours.

    Attributes:
        vertices: (V,3) float64 metres.
        faces: (F,3) int64 vertex indices, counter-clockwise seen from outside.
        uv: (V,2) float32 texture coordinates (trimesh/OBJ convention, v up) or ``None``.
        texture: (H,W,3) uint8 RGB base-colour image or ``None``.
        vertex_colors: (V,3) uint8 RGB or ``None``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None


def _glb_chunks(data: bytes, path: Path) -> tuple[dict, bytes]:
    if len(data) < 20:
        raise ScanInputError(path, "file is too short to be a glTF binary")
    magic, _version, _length = struct.unpack_from("<III", data, 0)
    if magic != _GLB_MAGIC:
        raise ScanInputError(path, "not a glTF binary (bad magic number)")
    offset, doc, binary = 12, None, b""
    while offset + 8 <= len(data):
        size, kind = struct.unpack_from("<II", data, offset)
        body = data[offset + 8 : offset + 8 + size]
        if kind == _CHUNK_JSON:
            doc = json.loads(body.decode("utf-8"))
        elif kind == _CHUNK_BIN:
            binary = body
        offset += 8 + size
    if doc is None:
        raise ScanInputError(path, "glTF binary has no JSON chunk")
    return doc, binary


def read_glb_base_color_texture(path: Path) -> np.ndarray | None:
    """The base-colour texture of the first material that has one, as (H,W,3) uint8 RGB, or ``None``."""
    path = Path(path)
    doc, binary = _glb_chunks(path.read_bytes(), path)
    for material in doc.get("materials", []):
        ref = material.get("pbrMetallicRoughness", {}).get("baseColorTexture")
        if ref is None:
            continue
        image = doc["images"][doc["textures"][ref["index"]]["source"]]
        if "bufferView" not in image:
            return None  # external image files are not supported; the caller falls back to a procedural texture
        view = doc["bufferViews"][image["bufferView"]]
        start = view.get("byteOffset", 0)
        raw = np.frombuffer(binary[start : start + view["byteLength"]], dtype=np.uint8)
        img = cv2.imdecode(raw, cv2.IMREAD_COLOR)
        if img is None:
            raise ScanInputError(path, "the embedded base-colour texture is not a readable image")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return None


def load_mesh(path: Path) -> TexturedMesh:
    """Load a mesh file (``.glb``/``.gltf``/``.obj``/``.ply``/...) as one :class:`TexturedMesh`.

    Multi-part files are concatenated (trimesh ``force="mesh"``). A texture is kept only for ``.glb`` files
    with one embedded base-colour image; vertex colours are kept when present.
    """
    import trimesh

    path = Path(path)
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ScanInputError(path, f"cannot read mesh ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ScanInputError(path, "file holds no triangles")
    uv = texture = colors = None
    visual = mesh.visual
    if getattr(visual, "uv", None) is not None and len(visual.uv) == len(mesh.vertices):
        uv = np.asarray(visual.uv, dtype=np.float32)
        if path.suffix.lower() == ".glb":
            texture = read_glb_base_color_texture(path)
    if visual.kind == "vertex":
        colors = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
    if texture is None:
        uv = None
    return TexturedMesh(
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.faces, dtype=np.int64),
        uv=uv,
        texture=texture,
        vertex_colors=colors,
    )


def _pad4(b: bytes, fill: bytes = b"\x00") -> bytes:
    return b + fill * ((4 - len(b) % 4) % 4)


def write_glb(path: Path, mesh: TexturedMesh) -> None:
    """Write ``mesh`` as a glTF 2.0 binary: positions, indices, UVs + PNG texture or vertex colours.

    The file reads back with :func:`load_mesh` (and any glTF viewer) with the same vertices, faces, UVs and
    texture; an untextured mesh without vertex colours gets a plain grey material.
    """
    v = np.ascontiguousarray(mesh.vertices, dtype="<f4")
    f = np.ascontiguousarray(mesh.faces, dtype="<u4")
    blobs: list[bytes] = []
    views: list[dict] = []
    accessors: list[dict] = []

    def add_view(data: bytes, target: int | None = None) -> int:
        offset = sum(len(b) for b in blobs)
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target:
            view["target"] = target
        views.append(view)
        blobs.append(_pad4(data))
        return len(views) - 1

    def add_accessor(arr: np.ndarray, kind: str, component: int, target: int, minmax: bool = False, normalized: bool = False) -> int:
        acc = {"bufferView": add_view(arr.tobytes(), target), "componentType": component, "count": int(arr.shape[0]), "type": kind}
        if minmax:
            acc["min"] = arr.min(axis=0).astype(float).tolist()
            acc["max"] = arr.max(axis=0).astype(float).tolist()
        if normalized:
            acc["normalized"] = True
        accessors.append(acc)
        return len(accessors) - 1

    attributes = {"POSITION": add_accessor(v, "VEC3", 5126, 34962, minmax=True)}
    indices = add_accessor(f.reshape(-1, 1).ravel(), "SCALAR", 5125, 34963)
    accessors[indices]["count"] = int(f.size)
    doc: dict = {"asset": {"version": "2.0", "generator": "pickscan"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}]}
    material: dict = {"pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.9}, "doubleSided": True}
    if mesh.texture is not None and mesh.uv is not None:
        uv = np.ascontiguousarray(mesh.uv, dtype="<f4").copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # glTF has v pointing down the image
        attributes["TEXCOORD_0"] = add_accessor(uv, "VEC2", 5126, 34962)
        ok, png = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(mesh.texture), cv2.COLOR_RGB2BGR))
        assert ok
        doc["images"] = [{"bufferView": add_view(png.tobytes()), "mimeType": "image/png"}]
        doc["textures"] = [{"source": 0}]
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0}
    elif mesh.vertex_colors is not None:
        rgba = np.concatenate([np.asarray(mesh.vertex_colors, np.uint8), np.full((len(v), 1), 255, np.uint8)], axis=1)
        attributes["COLOR_0"] = add_accessor(np.ascontiguousarray(rgba), "VEC4", 5121, 34962, normalized=True)
    else:
        material["pbrMetallicRoughness"]["baseColorFactor"] = [0.6, 0.6, 0.6, 1.0]
    doc["meshes"] = [{"primitives": [{"attributes": attributes, "indices": indices, "material": 0, "mode": 4}]}]
    doc["materials"] = [material]
    doc["accessors"] = accessors
    doc["bufferViews"] = views
    binary = b"".join(blobs)
    doc["buffers"] = [{"byteLength": len(binary)}]
    js = _pad4(json.dumps(doc, separators=(",", ":")).encode("utf-8"), b" ")
    total = 12 + 8 + len(js) + 8 + len(binary)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<III", _GLB_MAGIC, 2, total))
        fh.write(struct.pack("<II", len(js), _CHUNK_JSON) + js)
        fh.write(struct.pack("<II", len(binary), _CHUNK_BIN) + binary)
