"""The per-object exports of a run (a public interface), in ``RUN/objects/<id>/``:

- ``mesh.ply``, ``mesh.glb``: the reconstructed mesh with vertex colours, object frame, metres.
- ``poses.txt``: for every frame of the scan, a line ``# frame <i>`` then the 4x4 object-in-camera matrix
  (BundleSDF's ``ob_in_cam``: object frame -> OpenCV camera frame) as 4 rows; a frame without a pose has
  ``# frame <i> no pose`` and 4 rows of ``nan``. ``np.loadtxt(path).reshape(-1, 4, 4)`` reads it back.
- ``bundlesdf/``: BundleSDF's input for the frames of the object's span: ``rgb/<i>.png``, ``depth/<i>.png``
  (uint16 millimetres, 0 = none), ``masks/<i>.png`` (255 object, arm pixels removed), ``cam_K.txt``, with
  ``<i>`` the scan's frame index zero-padded to 6 digits, so its files line up with ``poses.txt``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from storage.geometry import invert_rigid
from storage.store import ScanStore


def write_mesh_files(directory: Path, vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray) -> None:
    """``mesh.ply`` (Open3D, binary) and ``mesh.glb`` (trimesh's glTF binary with vertex colours) in ``directory``.

    The ``.glb`` is written by trimesh rather than :func:`storage.mesh_io.write_glb` (made for textures): trimesh
    reads its own file's COLOR_0 back as vertex colours, and reads the other's as a plain material.

    Args:
        vertices: (V,3) metres; faces: (F,3) int; vertex_colors: (V,3) uint8 RGB.
    """
    import open3d as o3d
    import trimesh

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)), o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(vertex_colors, np.float64) / 255.0)
    mesh.compute_vertex_normals()
    if not o3d.io.write_triangle_mesh(str(directory / "mesh.ply"), mesh):
        raise OSError(f"{directory / 'mesh.ply'}: Open3D could not write the mesh")
    rgba = np.concatenate([np.asarray(vertex_colors, np.uint8), np.full((len(vertices), 1), 255, np.uint8)], axis=1)
    trimesh.Trimesh(vertices, faces, vertex_colors=rgba, process=False).export(directory / "mesh.glb")


def object_in_camera(T_wc: np.ndarray, T_wo: np.ndarray) -> np.ndarray:
    """(T,4,4) ``ob_in_cam = T_wc^-1 @ T_wo`` from camera-to-world and object-to-world poses (NaN stays NaN)."""
    return invert_rigid(T_wc) @ T_wo


def write_poses_txt(path: Path, ob_in_cam: np.ndarray) -> None:
    """Write (T,4,4) object-in-camera poses in the ``poses.txt`` format above (NaN frames marked)."""
    lines = []
    for i, pose in enumerate(ob_in_cam):
        known = bool(np.isfinite(pose).all())
        lines.append(f"# frame {i}" + ("" if known else " no pose"))
        lines += [" ".join(f"{v:.9g}" for v in row) for row in (pose if known else np.full((4, 4), np.nan))]
    Path(path).write_text("\n".join(lines) + "\n")


def read_poses_txt(path: Path) -> np.ndarray:
    """(T,4,4) poses of a ``poses.txt`` (NaN for frames without a pose)."""
    return np.loadtxt(path, comments="#").reshape(-1, 4, 4)


def write_bundlesdf(directory: Path, store: ScanStore, object_id: str, span: tuple[int, int]) -> int:
    """BundleSDF's input folder for frames ``span[0]..span[1]`` of object ``object_id``; returns the frame count.

    Read chunk by chunk from ``input/rgb``, ``input/depth``, ``objects/<id>/mask`` and ``arm/mask``.
    """
    for sub in ("rgb", "depth", "masks"):
        (directory / sub).mkdir(parents=True, exist_ok=True)
    np.savetxt(directory / "cam_K.txt", store.K, fmt="%.9g")
    obj, inp = store.root["objects"][object_id], store.input
    first, last = span
    for a, b in store.frame_ranges():
        a, b = max(a, first), min(b, last + 1)
        if a >= b:
            continue
        rgb, depth, mask = np.asarray(inp["rgb"][a:b]), np.asarray(inp["depth"][a:b]), np.asarray(obj["mask"][a:b])
        if "arm" in store.root:
            mask &= ~np.asarray(store.root["arm"]["mask"][a:b])
        millimetres = np.where(np.isfinite(depth), np.clip(np.nan_to_num(depth) * 1000.0 + 0.5, 0, 65535), 0).astype(np.uint16)
        for i in range(b - a):
            name = f"{a + i:06d}.png"
            cv2.imwrite(str(directory / "rgb" / name), cv2.cvtColor(rgb[i], cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(directory / "depth" / name), millimetres[i])
            cv2.imwrite(str(directory / "masks" / name), mask[i].astype(np.uint8) * 255)
    return max(0, last - first + 1)


def export_object(store: ScanStore, object_id: str, result, T_wc: np.ndarray, directory: Path, record: dict) -> None:
    """Every export of one object (``result``: a :class:`pickscan_tasks.reconstruction.ObjectReconstruction`) into
    ``directory``; the mesh files only when the mesh has triangles."""
    directory.mkdir(parents=True, exist_ok=True)
    if len(result.faces):
        write_mesh_files(directory, result.vertices, result.faces, result.vertex_colors)
    write_poses_txt(directory / "poses.txt", object_in_camera(T_wc, result.T_wo))
    write_bundlesdf(directory / "bundlesdf", store, object_id, (int(record["start"]), int(record["end"])))
