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

import errno
import shutil
from pathlib import Path

import cv2
import numpy as np
from prefect import task

from pickscan_tasks.common import STEP_CACHE_POLICY, StoreRef, writing_step
from storage.geometry import invert_rigid
from storage.store import ScanStore

#: The step group of an object's BundleSDF export, ``reconstruction/bundlesdf/<id>`` (no arrays: its attributes
#: record the inputs it was made from and the frame count).
BUNDLESDF_GROUP = "reconstruction/bundlesdf"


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


#: Free bytes below which a failed PNG write is taken for a full disk (OpenCV gives no error code).
FULL_DISK_BYTES = 64 * 2**20


def write_png(path: Path, image: np.ndarray) -> None:
    """``cv2.imwrite`` that raises ``OSError`` when the file could not be written (ENOSPC when the disk is all but
    full, so that :func:`storage.errors.disk_full` recognises it; EIO otherwise). OpenCV itself only returns
    False and prints a libpng message, which would leave a half-written folder counted as done."""
    if not cv2.imwrite(str(path), image):
        full = shutil.disk_usage(Path(path).parent).free < FULL_DISK_BYTES
        raise OSError(errno.ENOSPC if full else errno.EIO, "No space left on device" if full else "OpenCV could not write the image", str(path))


def write_bundlesdf(directory: Path, store: ScanStore, object_id: str, span: tuple[int, int]) -> int:
    """BundleSDF's input folder for frames ``span[0]..span[1]`` of object ``object_id``; returns the frame count.

    Read chunk by chunk from ``input/rgb``, ``input/depth``, ``objects/<id>/mask`` and ``arm/mask``. A folder
    left by an earlier export is replaced, so no frame outside ``span`` stays behind.
    """
    if directory.exists():
        shutil.rmtree(directory)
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
            write_png(directory / "rgb" / name, cv2.cvtColor(rgb[i], cv2.COLOR_RGB2BGR))
            write_png(directory / "depth" / name, millimetres[i])
            write_png(directory / "masks" / name, mask[i].astype(np.uint8) * 255)
    return max(0, last - first + 1)


def export_reconstruction(result, T_wc: np.ndarray, directory: Path) -> None:
    """The exports of one object's reconstruction (``result``: a
    :class:`pickscan_tasks.reconstruction.ObjectReconstruction`) into ``directory``: ``poses.txt``, and the mesh
    files when the mesh has triangles."""
    directory.mkdir(parents=True, exist_ok=True)
    if len(result.faces):
        write_mesh_files(directory, result.vertices, result.faces, result.vertex_colors)
    write_poses_txt(directory / "poses.txt", object_in_camera(T_wc, result.T_wo))


@task(name="export-bundlesdf", task_run_name="export object {object_id} for BundleSDF", cache_policy=STEP_CACHE_POLICY, persist_result=True, result_serializer="json")
def export_bundlesdf_task(objects_ref: StoreRef, object_id: str, run_dir: str, fingerprint: str) -> StoreRef:
    """Step group ``reconstruction/bundlesdf/<id>`` (attribute ``frames``) and ``run_dir/objects/<id>/bundlesdf/``.

    A task of its own, beside the object's reconstruction: it needs the tracker's masks only, and its PNG
    encoding was 40 % of the reconstruction stage's work (8.9-10.1 s an object on paper-1 s0), so the two can
    run on different workers.
    """
    group_name = f"{BUNDLESDF_GROUP}/{object_id}"
    with writing_step(objects_ref.store, group_name, {}, fingerprint) as (store, _, attrs):
        record = next(r for r in store.root["objects"].attrs["objects"] if str(r["id"]) == object_id)
        attrs["frames"] = write_bundlesdf(Path(run_dir) / "objects" / object_id / "bundlesdf", store, object_id, (int(record["start"]), int(record["end"])))
    return StoreRef(store=objects_ref.store, group=group_name, fingerprint=fingerprint)
