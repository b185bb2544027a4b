"""The scan store: one zarr v3 group per scan, created by ingest and extended by every step.

Layout (a public interface, DESIGN §3)::

    input/rgb          (T,h,w,3) uint8    RGB at the working (depth) resolution
    input/depth        (T,h,w)   float32  metres, NaN where there is no depth
    input/confidence   (T,h,w)   uint8    0/1/2, only where the source has it
    input/K            (3,3)     float64  intrinsics at the working resolution
    input/poses        (T,4,4)   float64  camera-to-world, OpenCV camera axes (NaN when the capture has none)
    input/timestamps   (T,)      float64  seconds
    input/imu          (N,7)     float64  t, ax, ay, az, gx, gy, gz, only where present
    <step>/...         one group per step output

Every step group (``input`` included) carries the attributes ``step``, ``params``, ``input_fingerprint``,
``code_version`` and ``complete``; ``complete: true`` is written after the group's last array write, so a
killed run never leaves a complete-looking half-group. Frame arrays are chunked along frames only, with the
same ``chunk_frames`` everywhere, and each chunk has exactly one writer.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from storage.errors import ScanInputError

STORE_FORMAT = "pickscan-scan-store/1"
INPUT_GROUP = "input"

#: LZ4 inside Blosc with byte shuffling: about twice as fast as zarr's default zstd on frames for the same size
#: on disk (measured on 192x256 RGB + float32 depth: 1.2 vs 2.4 ms per frame), and ingest is write-bound.
FRAME_COMPRESSORS = (zarr.codecs.BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"),)

try:
    CODE_VERSION = version("pickscan")
except PackageNotFoundError:  # running from a source tree that was never installed
    CODE_VERSION = "0+unknown"


@dataclass(frozen=True)
class ArraySpec:
    """Expected dtype and shape of a store array; shape entries are ints or the symbols T, h, w, N."""

    dtype: str
    shape: tuple[int | str, ...]
    required: bool = True


INPUT_SCHEMA: dict[str, ArraySpec] = {
    "rgb": ArraySpec("uint8", ("T", "h", "w", 3)),
    "depth": ArraySpec("float32", ("T", "h", "w")),
    "confidence": ArraySpec("uint8", ("T", "h", "w"), required=False),
    "K": ArraySpec("float64", (3, 3)),
    "poses": ArraySpec("float64", ("T", 4, 4)),
    "timestamps": ArraySpec("float64", ("T",)),
    "imu": ArraySpec("float64", ("N", 7), required=False),
    # Per-frame object masks that some layouts carry (BundleSDF's masks/), kept for evaluation.
    "object_masks": ArraySpec("bool", ("T", "h", "w"), required=False),
}


class StoreError(ScanInputError):
    """A store that is missing, incomplete or does not follow the schema."""


class ScanStore:
    """A scan store opened for reading and for adding step groups. Use :meth:`open` or :meth:`create`."""

    def __init__(self, path: Path, root: zarr.Group) -> None:
        self.path = Path(path)
        self.root = root

    # ------------------------------------------------------------------ creation and opening
    @classmethod
    def create(cls, path: Path, *, num_frames: int, height: int, width: int, chunk_frames: int, has_confidence: bool, has_masks: bool, num_imu: int | None) -> ScanStore:
        """Create a new store with an empty, incomplete ``input`` group (fails if ``path`` exists)."""
        path = Path(path)
        if path.exists():
            raise FileExistsError(path)
        root = zarr.open_group(str(path), mode="w-", zarr_format=3)
        root.attrs.update({"format": STORE_FORMAT, "chunk_frames": int(chunk_frames)})
        store = cls(path, root)
        g = root.create_group(INPUT_GROUP)
        g.attrs.update({"step": INPUT_GROUP, "complete": False})
        T, h, w = num_frames, height, width
        store.create_frame_array(g, "rgb", "uint8", (h, w, 3), T=T)
        store.create_frame_array(g, "depth", "float32", (h, w), T=T, fill_value=np.nan)
        if has_confidence:
            store.create_frame_array(g, "confidence", "uint8", (h, w), T=T)
        if has_masks:
            store.create_frame_array(g, "object_masks", "bool", (h, w), T=T, fill_value=False)
        g.create_array("K", shape=(3, 3), dtype="float64")
        g.create_array("poses", shape=(T, 4, 4), chunks=(max(T, 1), 4, 4), dtype="float64", fill_value=np.nan)
        g.create_array("timestamps", shape=(T,), chunks=(max(T, 1),), dtype="float64")
        if num_imu is not None:
            g.create_array("imu", shape=(num_imu, 7), chunks=(max(num_imu, 1), 7), dtype="float64")
        return store

    @classmethod
    def open(cls, path: Path, mode: str = "r+") -> ScanStore:
        """Open an existing store and check it against the schema; the ``input`` group must be complete."""
        path = Path(path)
        if not (path / "zarr.json").is_file():
            raise StoreError(path, "not a scan store (no zarr.json); create one with `pickscan ingest`")
        try:
            root = zarr.open_group(str(path), mode=mode, zarr_format=3)
        except Exception as exc:  # zarr raises several unrelated types for unreadable metadata
            raise StoreError(path, f"unreadable zarr metadata ({exc})") from None
        if root.attrs.get("format") != STORE_FORMAT:
            raise StoreError(path, f"store format is {root.attrs.get('format')!r}, expected {STORE_FORMAT!r}")
        store = cls(path, root)
        if not store.step_is_complete(INPUT_GROUP):
            raise StoreError(path, "the input group is incomplete (an ingest was interrupted); ingest again")
        store.check_schema()
        return store

    def check_schema(self) -> None:
        """Raise :class:`StoreError` naming the first array that is missing or has the wrong dtype/shape."""
        g = self.root[INPUT_GROUP]
        arrays = dict(g.arrays())
        dims: dict[str, int] = {}
        if "depth" in arrays:
            dims.update(zip(("T", "h", "w"), arrays["depth"].shape))
        if "imu" in arrays:
            dims["N"] = arrays["imu"].shape[0]
        for name, spec in INPUT_SCHEMA.items():
            if name not in arrays:
                if spec.required:
                    raise StoreError(self.path, f"array input/{name} is missing")
                continue
            arr = arrays[name]
            want = tuple(dims.get(s, s) if isinstance(s, str) else s for s in spec.shape)
            if str(arr.dtype) != spec.dtype or tuple(arr.shape) != want:
                raise StoreError(self.path, f"array input/{name} is {arr.dtype}{list(arr.shape)}, expected {spec.dtype}{list(want)}")

    # ------------------------------------------------------------------ geometry of the store
    @property
    def input(self) -> zarr.Group:
        return self.root[INPUT_GROUP]

    # The input's geometry is fixed once the store exists and read in per-frame loops (reading K from zarr
    # took 2 ms, as long as back-projecting the frame), so it is read once per ScanStore object.
    @cached_property
    def chunk_frames(self) -> int:
        return int(self.root.attrs["chunk_frames"])

    @cached_property
    def num_frames(self) -> int:
        return int(self.input["depth"].shape[0])

    @cached_property
    def frame_size(self) -> tuple[int, int]:
        """(h, w) of the working resolution."""
        _, h, w = self.input["depth"].shape
        return int(h), int(w)

    @property
    def K(self) -> np.ndarray:
        """(3,3) float64 intrinsics of the working resolution (a copy: callers may change it)."""
        return self._intrinsics.copy()

    @cached_property
    def _intrinsics(self) -> np.ndarray:
        return np.asarray(self.input["K"][...])

    @property
    def poses(self) -> np.ndarray:
        return np.asarray(self.input["poses"][...])

    @property
    def timestamps(self) -> np.ndarray:
        return np.asarray(self.input["timestamps"][...])

    @cached_property
    def fps(self) -> float:
        return float(self.input.attrs["fps"])

    def frame_ranges(self) -> Iterator[tuple[int, int]]:
        """Chunk-aligned ``(start, stop)`` frame ranges covering the capture: one writer per range."""
        c, n = self.chunk_frames, self.num_frames
        for start in range(0, n, c):
            yield start, min(start + c, n)

    def create_frame_array(self, group: zarr.Group, name: str, dtype: str, frame_shape: tuple[int, ...], *, T: int | None = None, fill_value: Any = 0) -> zarr.Array:
        """A (T, *frame_shape) array chunked by ``chunk_frames`` frames, like every frame array of the store."""
        T = self.num_frames if T is None else T
        return group.create_array(
            name,
            shape=(T, *frame_shape),
            chunks=(min(self.chunk_frames, max(T, 1)), *frame_shape),
            dtype=dtype,
            fill_value=fill_value,
            compressors=FRAME_COMPRESSORS,
            overwrite=True,
        )

    # ------------------------------------------------------------------ step groups
    def begin_step(self, name: str, *, params: dict, input_fingerprint: str) -> zarr.Group:
        """Create (or replace) the group of step ``name``, marked incomplete until :meth:`mark_complete`."""
        if name in self.root:
            del self.root[name]
        g = self.root.create_group(name)
        g.attrs.update({"step": name, "params": params, "input_fingerprint": input_fingerprint, "code_version": CODE_VERSION, "complete": False})
        return g

    def mark_complete(self, name: str, **attrs: Any) -> None:
        """Record extra attributes, then ``complete: true`` last (after every array write of the step)."""
        g = self.root[name]
        if attrs:
            g.attrs.update(attrs)
        g.attrs["complete"] = True

    def step_is_complete(self, name: str, input_fingerprint: str | None = None) -> bool:
        """Whether step ``name`` finished, and (if given) from inputs with that fingerprint."""
        if name not in self.root:
            return False
        attrs = self.root[name].attrs
        if attrs.get("complete") is not True:
            return False
        return input_fingerprint is None or attrs.get("input_fingerprint") == input_fingerprint

    def steps(self) -> dict[str, bool]:
        """Every step group and whether it is complete."""
        return {name: self.root[name].attrs.get("complete") is True for name, _ in sorted(self.root.groups())}

    # ------------------------------------------------------------------ description
    def summary(self) -> dict[str, Any]:
        """What ``pickscan info`` shows: size, timing, intrinsics, trajectory and depth validity."""
        attrs = dict(self.input.attrs)
        poses = self.poses
        centres = poses[:, :3, 3]
        finite = np.isfinite(centres).all(axis=1)
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        both = finite[1:] & finite[:-1]
        stamps = self.timestamps
        n = self.num_frames
        h, w = self.frame_size
        duration = float(stamps[-1] - stamps[0]) + 1.0 / self.fps if n else 0.0
        return {
            "store": str(self.path),
            "source": attrs.get("source"),
            "layout": attrs.get("layout"),
            "frames": n,
            "width": w,
            "height": h,
            "source_resolution": attrs.get("source_resolution"),
            "fps": self.fps,
            "duration_s": round(duration, 4),
            "K": self.K.round(6).tolist(),
            "has_poses": bool(attrs.get("has_poses")),
            "trajectory_length_m": round(float(steps[both].sum()), 6) if attrs.get("has_poses") else None,
            "depth_valid_fraction": attrs.get("depth_valid_fraction"),
            "depth_valid_fraction_min_frame": attrs.get("depth_valid_fraction_min_frame"),
            "has_confidence": "confidence" in self.input,
            "imu_samples": int(self.input["imu"].shape[0]) if "imu" in self.input else 0,
            "steps": self.steps(),
        }


def replace_directory(src: Path, dst: Path) -> None:
    """Move the finished directory ``src`` to ``dst``, replacing what is there, never leaving ``dst`` half-written.

    ``src`` and ``dst`` must be on one file system (create ``src`` beside ``dst``). The old ``dst`` is
    renamed aside first and deleted only after the new one is in place.
    """
    src, dst = Path(src), Path(dst)
    aside = None
    if dst.exists():
        aside = dst.with_name(f".{dst.name}.old-{src.name.rsplit('-', 1)[-1]}")
        dst.rename(aside)
    src.rename(dst)
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)


def share_input(source: Path, target: Path) -> None:
    """Make ``target`` a new store holding only the complete ``input`` group of the store ``source``, its chunk
    files hard-linked (copied where the two stores are on different file systems), every ``zarr.json``
    copied; what was at ``target`` is replaced, never left half-written.

    This is how the methods of one evaluation share one ingest of a capture (1.5 GB for 5400 frames): a
    store's input chunks are written once, by ingest into a fresh directory, and never rewritten, so the
    stores cannot change each other's frames. Metadata is copied because attributes are rewritten in place.

    Raises:
        StoreError: ``source`` is not a store with a complete input group.
    """
    source, target = Path(source), Path(target)
    ScanStore.open(source, mode="r")  # a store, its input complete
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.partial-{uuid.uuid4().hex[:12]}"
    def link_chunk(src: str, dst: str) -> None:
        if Path(src).name == "zarr.json":
            shutil.copy2(src, dst)
            return
        try:
            os.link(src, dst)
        except OSError:  # another file system (or one without hard links)
            shutil.copy2(src, dst)

    try:
        tmp.mkdir()
        shutil.copy2(source / "zarr.json", tmp / "zarr.json")
        shutil.copytree(source / INPUT_GROUP, tmp / INPUT_GROUP, copy_function=link_chunk)
        replace_directory(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
