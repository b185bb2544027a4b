"""The ground-truth store ``gt.zarr`` written beside a synthetic capture (a public interface).

Layout (zarr v3 group):

- ``camera_poses`` (T,4,4) float64: true camera-to-world, OpenCV camera axes (x right, y down, z forward),
  metres, in the same world frame as the ``.r3d`` poses (gravity-aligned, y up, like ARKit's).
- ``depth`` (T,h,w) float32: noiseless z-depth in metres at the depth resolution, NaN where no surface.
- ``instance`` (T,h,w) uint8: 0 scene (table, floor, walls), ``k+1`` for ``object_names[k]``, 255 arm.
- ``object_poses`` (K,T,4,4) float64: mesh frame of ``meshes/<object_names[k]>.glb`` to world.
- ``interactions`` (M,3) int64: ``(object index k, first contact frame, release frame)``; the object is
  rigidly held from the contact frame to the release frame inclusive and static outside those spans.

Attributes: ``fps``, ``K`` (3x3 intrinsics of ``depth``/``instance``, i.e. at the depth resolution, integer
pixel centres), ``object_names``, ``static_end_frame`` (first frame in which the arm is visible), plus
``format``, ``chunk_frames``, ``world`` and ``complete`` (true only once everything is written).

Frame arrays are chunked by ``chunk_frames`` frames; each chunk has exactly one writer
(:meth:`GroundTruthWriter.write_frames` must be called with chunk-aligned ranges).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from storage.errors import ScanInputError

GT_FORMAT = "pickscan-gt/1"
WORLD_FRAME = "gravity-aligned, y up (ARKit-like); metres"


class GroundTruthWriter:
    """Creates ``gt.zarr`` and fills it chunk by chunk.

    Args:
        path: the store folder to create (must not exist).
        num_frames: T.
        height, width: depth resolution (h rows, w columns).
        object_names: K names, index k <-> instance id k+1.
        chunk_frames: frames per chunk of the frame arrays.
        fps: frame rate.
        K: (3,3) intrinsics at the depth resolution.
        attrs: further attributes to record (JSON-serialisable).
    """

    def __init__(self, path: Path, *, num_frames: int, height: int, width: int, object_names: list[str], chunk_frames: int, fps: float, K: np.ndarray, attrs: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(self.path)
        T, Kn = int(num_frames), len(object_names)
        self.num_frames, self.chunk_frames = T, int(chunk_frames)
        self.root = zarr.open_group(str(self.path), mode="w-", zarr_format=3)
        self.root.attrs.update(
            {
                "format": GT_FORMAT,
                "complete": False,
                "fps": float(fps),
                "K": np.asarray(K, dtype=np.float64).tolist(),
                "object_names": list(object_names),
                "chunk_frames": self.chunk_frames,
                "world": WORLD_FRAME,
                **(attrs or {}),
            }
        )
        c = min(self.chunk_frames, max(T, 1))
        self.depth = self.root.create_array("depth", shape=(T, height, width), chunks=(c, height, width), dtype="float32", fill_value=np.nan)
        self.instance = self.root.create_array("instance", shape=(T, height, width), chunks=(c, height, width), dtype="uint8", fill_value=0)
        self.camera_poses = self.root.create_array("camera_poses", shape=(T, 4, 4), chunks=(c, 4, 4), dtype="float64", fill_value=np.nan)
        self.object_poses = self.root.create_array("object_poses", shape=(Kn, T, 4, 4), chunks=(max(Kn, 1), c, 4, 4), dtype="float64", fill_value=np.nan)

    def write_frames(self, start: int, *, depth: np.ndarray, instance: np.ndarray, camera_poses: np.ndarray, object_poses: np.ndarray) -> None:
        """Write frames ``start .. start+n-1`` (n = len(depth)); ``start`` must be a chunk boundary.

        Args:
            depth: (n,h,w) float32 metres, NaN where none.
            instance: (n,h,w) uint8.
            camera_poses: (n,4,4) camera-to-world.
            object_poses: (K,n,4,4) mesh-to-world.
        """
        n = len(depth)
        stop = start + n
        if start % self.chunk_frames or (stop % self.chunk_frames and stop != self.num_frames):
            raise ValueError(f"frames {start}..{stop - 1} are not chunk-aligned (chunk_frames={self.chunk_frames})")
        self.depth[start:stop] = np.asarray(depth, dtype=np.float32)
        self.instance[start:stop] = np.asarray(instance, dtype=np.uint8)
        self.camera_poses[start:stop] = camera_poses
        if self.object_poses.shape[0]:
            self.object_poses[:, start:stop] = object_poses

    def finish(self, *, interactions: np.ndarray, static_end_frame: int, attrs: dict[str, Any] | None = None) -> None:
        """Write the interactions and the closing attributes, ``complete: true`` last."""
        inter = np.asarray(interactions, dtype=np.int64).reshape(-1, 3)
        arr = self.root.create_array("interactions", shape=inter.shape, chunks=(max(len(inter), 1), 3), dtype="int64", fill_value=-1)
        if len(inter):
            arr[...] = inter
        self.root.attrs.update({"static_end_frame": int(static_end_frame), **(attrs or {})})
        self.root.attrs["complete"] = True


@dataclass
class GroundTruth:
    """A ``gt.zarr`` opened for reading; frame arrays are read lazily (zarr arrays), small ones eagerly.

    Attributes:
        path: the store.
        fps: frame rate.
        K: (3,3) intrinsics at the depth resolution.
        object_names: K names.
        static_end_frame: first frame with the arm visible.
        camera_poses: (T,4,4) camera-to-world (OpenCV camera axes).
        object_poses: (K,T,4,4) mesh-to-world.
        interactions: (M,3) ``(k, first contact frame, release frame)``.
        depth: lazy (T,h,w) float32 array.
        instance: lazy (T,h,w) uint8 array.
        attrs: all attributes.
    """

    path: Path
    fps: float
    K: np.ndarray
    object_names: list[str]
    static_end_frame: int
    camera_poses: np.ndarray
    object_poses: np.ndarray
    interactions: np.ndarray
    depth: Any
    instance: Any
    attrs: dict

    ARM_ID = 255

    @classmethod
    def open(cls, path: Path) -> GroundTruth:
        """Open a complete ground-truth store; raises :class:`ScanInputError` for anything else."""
        path = Path(path)
        if not (path / "zarr.json").is_file():
            raise ScanInputError(path, "not a ground-truth store (no zarr.json)")
        root = zarr.open_group(str(path), mode="r", zarr_format=3)
        attrs = dict(root.attrs)
        if attrs.get("format") != GT_FORMAT:
            raise ScanInputError(path, f"format is {attrs.get('format')!r}, expected {GT_FORMAT!r}")
        if not attrs.get("complete"):
            raise ScanInputError(path, "ground truth is incomplete (the generator was interrupted)")
        return cls(
            path=path,
            fps=float(attrs["fps"]),
            K=np.asarray(attrs["K"], dtype=np.float64),
            object_names=list(attrs["object_names"]),
            static_end_frame=int(attrs["static_end_frame"]),
            camera_poses=root["camera_poses"][...],
            object_poses=root["object_poses"][...],
            interactions=root["interactions"][...],
            depth=root["depth"],
            instance=root["instance"],
            attrs=attrs,
        )

    @property
    def num_frames(self) -> int:
        return int(self.camera_poses.shape[0])

    def mesh_path(self, k: int) -> Path:
        """Path of object k's mesh, ``meshes/<name>.glb`` beside the store."""
        return self.path.parent / "meshes" / f"{self.object_names[k]}.glb"

    def object_mask(self, k: int, start: int = 0, stop: int | None = None) -> np.ndarray:
        """(n,h,w) bool mask of object k in frames ``start..stop-1``."""
        return self.instance[start:stop] == (k + 1)
