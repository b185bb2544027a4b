"""Record3D ``.r3d`` captures: a defensive streaming reader and a writer for the same format.

Format (see ``method_reference.md`` §1): a ZIP archive holding ``metadata`` (JSON) and, per frame i,
``rgbd/i.jpg`` (RGB, w x h), ``rgbd/i.depth`` (LZFSE-compressed float32 metres, dh rows x dw columns) and
``rgbd/i.conf`` (LZFSE-compressed uint8 0/1/2, same size). Metadata ``K`` is 9 floats in column-major order
for the RGB resolution; ``poses`` are ``[qx,qy,qz,qw,tx,ty,tz]`` camera-to-world in ARKit's convention
(OpenGL camera axes: x right, y up, looking along -z).

What the reader returns: frames at the depth resolution (RGB resized), K scaled by ``dw/w`` and ``dh/h``
separately, poses camera-to-world with OpenCV camera axes in the world frame as recorded, missing depth
(NaN, inf, <= 0) as NaN.
"""

from __future__ import annotations

import json
import math
import re
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import cv2
import liblzfse
import numpy as np

from storage.capture import CaptureInfo, FrameChunk, default_workers, sanitize_depth
from storage.errors import ScanInputError
from storage.geometry import (
    OPENGL_TO_OPENCV_CAMERA,
    RIGIDITY_TOLERANCE,
    poses_from_quaternions,
    quaternion_norm_errors,
    quaternions_from_poses,
    scale_intrinsics,
)
from storage.imu import read_imu_csv
from storage.resample import shrink_area

REQUIRED_METADATA_KEYS = ("w", "h", "K", "dw", "dh", "fps", "poses")

#: Largest archive member we agree to read, per kind (bytes, uncompressed). Guards against zip bombs.
MAX_METADATA_BYTES = 512 * 2**20
MAX_FRAME_ENTRY_BYTES = 64 * 2**20

_FRAME_ENTRY = re.compile(r"^rgbd/(\d+)\.(jpg|depth|conf)$")


@dataclass(frozen=True)
class _Entries:
    """Archive member names per frame, in frame order."""

    jpg: list[str]
    depth: list[str]
    conf: list[str] | None


def _check_entry_names(path: Path, names: Sequence[str]) -> None:
    for name in names:
        pure = PurePosixPath(name.replace("\\", "/"))
        if pure.is_absolute() or ".." in pure.parts or re.match(r"^[A-Za-z]:", name):
            raise ScanInputError(path, f"archive entry {name!r} would escape the extraction folder")


def _frame_entries(path: Path, zf: zipfile.ZipFile, num_poses: int) -> _Entries:
    by_kind: dict[str, dict[int, str]] = {"jpg": {}, "depth": {}, "conf": {}}
    for info in zf.infolist():
        m = _FRAME_ENTRY.match(info.filename)
        if not m:
            continue
        limit = MAX_FRAME_ENTRY_BYTES
        if info.file_size > limit:
            raise ScanInputError(f"{path}:{info.filename}", f"entry is {info.file_size} bytes, over the {limit}-byte limit", int(m.group(1)))
        by_kind[m.group(2)][int(m.group(1))] = info.filename
    counts = {k: len(v) for k, v in by_kind.items()}
    n_rgb, n_depth = counts["jpg"], counts["depth"]
    if n_rgb == 0:
        raise ScanInputError(path, "archive holds no rgbd/<i>.jpg frames")
    has_conf = counts["conf"] > 0
    wanted = {"RGB": n_rgb, "depth": n_depth, "poses": num_poses}
    if has_conf:
        wanted["confidence"] = counts["conf"]
    if len(set(wanted.values())) != 1:
        # The first frame that lacks one of its parts is where the capture stops being usable.
        stems = [set(by_kind["jpg"]), set(by_kind["depth"])] + ([set(by_kind["conf"])] if has_conf else [])
        everything = sorted(set().union(*stems))
        incomplete = [i for i in everything if not all(i in s for s in stems)]
        first = min([min(wanted.values())] + incomplete)
        listing = ", ".join(f"{v} {k}" for k, v in wanted.items())
        raise ScanInputError(path, f"frame counts disagree ({listing})", first)
    # Frames pair by sorted index; the indices must be exactly 0..T-1 so that frame i takes pose i.
    order = sorted(by_kind["jpg"])
    if order != list(range(n_rgb)):
        gap = next(i for i, s in enumerate(order) if i != s)
        raise ScanInputError(path, f"frame files are not numbered 0..{n_rgb - 1} (first gap at {gap})", gap)
    for kind in ("depth", "conf") if has_conf else ("depth",):
        missing = [i for i in order if i not in by_kind[kind]]
        if missing:
            raise ScanInputError(path, f"rgbd/{missing[0]}.{kind} is missing", missing[0])
    return _Entries(
        jpg=[by_kind["jpg"][i] for i in order],
        depth=[by_kind["depth"][i] for i in order],
        conf=[by_kind["conf"][i] for i in order] if has_conf else None,
    )


def _positive_int(meta: dict, key: str, path: Path) -> int:
    value = meta[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or int(value) <= 0:
        raise ScanInputError(f"{path}:metadata", f"key {key!r} must be a positive integer, got {value!r}")
    return int(value)


def _parse_poses(meta: dict, path: Path) -> np.ndarray:
    raw = meta["poses"]
    where = f"{path}:metadata"
    if not isinstance(raw, list):
        raise ScanInputError(where, "key 'poses' must be a list of [qx,qy,qz,qw,tx,ty,tz]")
    for i, p in enumerate(raw):
        if not isinstance(p, list) or len(p) != 7:
            raise ScanInputError(where, "pose must be 7 numbers [qx,qy,qz,qw,tx,ty,tz]", i)
    try:
        arr = np.array(raw, dtype=np.float64).reshape(-1, 7)
    except (TypeError, ValueError):
        bad = next(i for i, p in enumerate(raw) if not all(isinstance(x, (int, float)) for x in p))
        raise ScanInputError(where, "pose holds a non-number", bad) from None
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        raise ScanInputError(where, "pose has a NaN or infinite value", int(bad[0]))
    norm_err = quaternion_norm_errors(arr[:, :4])
    bad = np.flatnonzero(norm_err > RIGIDITY_TOLERANCE)
    if bad.size:
        i = int(bad[0])
        raise ScanInputError(where, f"pose is not rigid: quaternion norm {np.linalg.norm(arr[i, :4]):.6f} is not 1", i)
    poses_gl = poses_from_quaternions(arr[:, :4], arr[:, 4:])
    return poses_gl @ OPENGL_TO_OPENCV_CAMERA


def _find_imu_sidecar(path: Path) -> Path | None:
    own = path.with_suffix(".imu.csv")
    if own.is_file():
        return own
    shared = path.parent / "imu.csv"
    if shared.is_file() and len(list(path.parent.glob("*.r3d"))) == 1:
        return shared
    return None


class Record3DCapture:
    """A ``.r3d`` file opened for streaming.

    Opening reads and validates the metadata and the archive's table of contents; frames are decoded
    chunk by chunk in :meth:`iter_chunks`, in a thread pool.

    Args:
        path: the ``.r3d`` file.
        imu_path: IMU sidecar CSV; by default ``<stem>.imu.csv`` beside the file, or ``imu.csv`` when it is
            the only capture in its folder.
        workers: decoder threads (default: one per usable core).
    """

    def __init__(self, path: Path, imu_path: Path | None = None, workers: int | None = None) -> None:
        self.path = Path(path)
        self.workers = workers or default_workers()
        try:
            self._zip = zipfile.ZipFile(self.path)
        except FileNotFoundError:
            raise ScanInputError(self.path, "file not found") from None
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise ScanInputError(self.path, f"not a readable zip archive (truncated or not a .r3d): {exc}") from None
        try:
            self.info = self._read_info(imu_path)
        except BaseException:
            self._zip.close()
            raise

    def close(self) -> None:
        self._zip.close()

    def __enter__(self) -> Record3DCapture:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _read(self, name: str, frame: int | None = None) -> bytes:
        try:
            return self._zip.read(name)
        except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as exc:
            raise ScanInputError(f"{self.path}:{name}", f"archive entry is corrupt ({exc})", frame) from None

    def _read_info(self, imu_path: Path | None) -> CaptureInfo:
        path = self.path
        names = self._zip.namelist()
        _check_entry_names(path, names)
        if "metadata" not in names:
            raise ScanInputError(path, "archive has no 'metadata' entry")
        if self._zip.getinfo("metadata").file_size > MAX_METADATA_BYTES:
            raise ScanInputError(f"{path}:metadata", "metadata is larger than the size limit")
        try:
            meta = json.loads(self._read("metadata").decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ScanInputError(f"{path}:metadata", f"metadata is not valid JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise ScanInputError(f"{path}:metadata", "metadata is not a JSON object")
        missing = [k for k in REQUIRED_METADATA_KEYS if k not in meta]
        if missing:
            raise ScanInputError(f"{path}:metadata", f"missing key {missing[0]!r}")
        w, h = _positive_int(meta, "w", path), _positive_int(meta, "h", path)
        dw, dh = _positive_int(meta, "dw", path), _positive_int(meta, "dh", path)
        fps = meta["fps"]
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
            raise ScanInputError(f"{path}:metadata", f"key 'fps' must be a positive number, got {fps!r}")
        k_flat = meta["K"]
        if not isinstance(k_flat, list) or len(k_flat) != 9 or not all(isinstance(x, (int, float)) for x in k_flat):
            raise ScanInputError(f"{path}:metadata", "key 'K' must be 9 numbers (column-major 3x3)")
        K_rgb = np.array(k_flat, dtype=np.float64).reshape(3, 3).T
        if not np.isfinite(K_rgb).all() or K_rgb[0, 0] <= 0 or K_rgb[1, 1] <= 0:
            raise ScanInputError(f"{path}:metadata", f"key 'K' is not a valid pinhole matrix: {k_flat}")
        poses = _parse_poses(meta, path)
        self._entries = _frame_entries(path, self._zip, len(poses))
        n = len(self._entries.jpg)
        stamps = meta.get("frameTimestamps")
        if isinstance(stamps, list) and len(stamps) == n:
            timestamps = np.asarray(stamps, dtype=np.float64)
            if not np.isfinite(timestamps).all() or (np.diff(timestamps) < 0).any():
                bad = int(np.flatnonzero(~np.isfinite(timestamps) | np.r_[False, np.diff(timestamps) < 0])[0])
                raise ScanInputError(f"{path}:metadata", "frame timestamp is not finite or goes back in time", bad)
        else:
            timestamps = np.arange(n, dtype=np.float64) / float(fps)
        imu_file = Path(imu_path) if imu_path is not None else _find_imu_sidecar(path)
        imu = read_imu_csv(imu_file) if imu_file is not None else None
        self._rgb_size = (w, h)
        return CaptureInfo(
            path=path,
            layout="record3d",
            num_frames=n,
            height=dh,
            width=dw,
            K=scale_intrinsics(K_rgb, dw / w, dh / h),
            fps=float(fps),
            timestamps=timestamps,
            poses=poses,
            imu=imu,
            has_confidence=self._entries.conf is not None,
            has_masks=False,
            source_resolution=(w, h),
            extra={
                "camera_type": meta.get("cameraType"),
                "imu_file": str(imu_file) if imu_file else None,
                "timestamps_from": "metadata" if isinstance(stamps, list) and len(stamps) == n else "fps",
            },
        )

    def _decode(self, i: int, jpg: bytes, depth: bytes, conf: bytes | None):
        info = self.info
        rgb = decode_jpeg_to_size(jpg, self._rgb_size, (info.width, info.height), f"{self.path}:{self._entries.jpg[i]}", i)
        depth_arr = _decode_lzfse_image(depth, np.float32, info, f"{self.path}:{self._entries.depth[i]}", i)
        conf_arr = None
        if conf is not None:
            conf_arr = _decode_lzfse_image(conf, np.uint8, info, f"{self.path}:{self._entries.conf[i]}", i)
            if conf_arr.max(initial=0) > 2:
                raise ScanInputError(f"{self.path}:{self._entries.conf[i]}", f"confidence value {conf_arr.max()} is not 0, 1 or 2", i)
        return rgb, sanitize_depth(depth_arr), conf_arr

    def _read_chunk_bytes(self, start: int, stop: int):
        e = self._entries
        return [
            (i, self._read(e.jpg[i], i), self._read(e.depth[i], i), self._read(e.conf[i], i) if e.conf else None)
            for i in range(start, stop)
        ]

    def iter_chunks(self, chunk_frames: int) -> Iterator[FrameChunk]:
        """Decode frames in chunks of ``chunk_frames``; the next chunk decodes while this one is consumed."""
        n = self.info.num_frames
        bounds = [(s, min(s + chunk_frames, n)) for s in range(0, n, chunk_frames)]
        with ThreadPoolExecutor(self.workers, thread_name_prefix="r3d-decode") as pool:

            def submit(start: int, stop: int):
                return [pool.submit(self._decode, *item) for item in self._read_chunk_bytes(start, stop)]

            pending = submit(*bounds[0]) if bounds else []
            for k, (start, _stop) in enumerate(bounds):
                current = pending
                pending = submit(*bounds[k + 1]) if k + 1 < len(bounds) else []
                try:
                    frames = [f.result() for f in current]
                except BaseException:
                    for f in pending:
                        f.cancel()
                    raise
                yield FrameChunk(
                    start=start,
                    rgb=np.stack([f[0] for f in frames]),
                    depth=np.stack([f[1] for f in frames]),
                    confidence=np.stack([f[2] for f in frames]) if self.info.has_confidence else None,
                )


def decode_jpeg_to_size(data: bytes, full_size: tuple[int, int], out_size: tuple[int, int], where: str, frame: int) -> np.ndarray:
    """Decode a JPEG of ``full_size`` (w, h) and resize it to ``out_size`` (w, h), RGB uint8.

    libjpeg can decode at 1/2, 1/4 or 1/8 scale almost for free; we decode at the smallest such scale that is
    still at least ``out_size`` and finish with an area resize (:func:`storage.resample.shrink_area`), which is
    both faster and less aliased than a bilinear resize of the full image.
    """
    w, h = full_size
    ow, oh = out_size
    flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
    factor = max((f for f in flags if w // f >= ow and h // f >= oh), default=1)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags[factor])
    if img is None:
        raise ScanInputError(where, "unreadable JPEG", frame)
    expect = (math.ceil(h / factor), math.ceil(w / factor))
    if img.shape[:2] != expect:
        raise ScanInputError(where, f"JPEG is {img.shape[1] * factor}x{img.shape[0] * factor}, metadata says {w}x{h}", frame)
    if (img.shape[1], img.shape[0]) != (ow, oh):
        shrinks = img.shape[1] >= ow and img.shape[0] >= oh  # a colour image smaller than the depth is enlarged
        img = shrink_area(img, (ow, oh)) if shrinks else cv2.resize(img, (ow, oh), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _decode_lzfse_image(data: bytes, dtype, info: CaptureInfo, where: str, frame: int) -> np.ndarray:
    try:
        raw = liblzfse.decompress(data)
    except Exception as exc:  # liblzfse raises its own error type for corrupt streams
        raise ScanInputError(where, f"buffer is not valid LZFSE ({exc})", frame) from None
    expected = info.width * info.height * np.dtype(dtype).itemsize
    if len(raw) != expected:
        raise ScanInputError(
            where,
            f"buffer has {len(raw)} bytes, expected {expected} ({info.width}x{info.height} {np.dtype(dtype).name})",
            frame,
        )
    return np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<")).reshape(info.height, info.width).astype(dtype)


@dataclass(frozen=True)
class EncodedFrame:
    """One frame's archive entries: ``rgbd/i.jpg``, ``rgbd/i.depth`` and (optional) ``rgbd/i.conf`` bytes."""

    jpg: bytes
    depth: bytes
    conf: bytes | None
    rgb_shape: tuple[int, ...]
    depth_shape: tuple[int, ...]


def encode_frame(rgb: np.ndarray, depth: np.ndarray, confidence: np.ndarray | None, jpeg_quality: int) -> EncodedFrame:
    """Encode a frame's payloads: (h,w,3) uint8 RGB -> JPEG, float32 depth and uint8 confidence -> LZFSE.

    Sending these bytes from a worker process costs about a twentieth of sending the raw images.
    """
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    conf = None if confidence is None else liblzfse.compress(np.ascontiguousarray(confidence, dtype=np.uint8).tobytes())
    return EncodedFrame(jpg.tobytes(), liblzfse.compress(np.ascontiguousarray(depth, dtype="<f4").tobytes()), conf, tuple(rgb.shape), tuple(depth.shape))


class Record3DWriter:
    """Writes a ``.r3d`` archive frame by frame; the metadata is written on :meth:`close`.

    Args:
        path: output file.
        K_rgb: (3,3) intrinsics at the RGB resolution.
        rgb_size: (w, h) of the RGB images.
        depth_size: (dw, dh) of the depth images.
        fps: frame rate written to the metadata.
        jpeg_quality: 0-100.
    """

    def __init__(self, path: Path, K_rgb: np.ndarray, rgb_size: tuple[int, int], depth_size: tuple[int, int], fps: float, jpeg_quality: int = 90) -> None:
        self.path = Path(path)
        self.K_rgb = np.asarray(K_rgb, dtype=np.float64)
        self.rgb_size = rgb_size
        self.depth_size = depth_size
        self.fps = fps
        self.jpeg_quality = jpeg_quality
        self._poses: list[list[float]] = []
        self._stamps: list[float] = []
        self._zip = zipfile.ZipFile(self.path, "w", compression=zipfile.ZIP_STORED)

    def add_frame(self, rgb: np.ndarray, depth: np.ndarray, pose_cv: np.ndarray, timestamp: float, confidence: np.ndarray | None = None) -> None:
        """Append one frame.

        Args:
            rgb: (h,w,3) uint8 RGB at ``rgb_size``.
            depth: (dh,dw) float32 metres (NaN or 0 where missing), written bit-exactly.
            pose_cv: (4,4) camera-to-world with OpenCV camera axes.
            timestamp: seconds.
            confidence: (dh,dw) uint8 0/1/2, or None for a capture without confidence.
        """
        self.add_encoded_frame(encode_frame(rgb, depth, confidence, self.jpeg_quality), pose_cv, timestamp)

    def add_encoded_frame(self, frame: EncodedFrame, pose_cv: np.ndarray, timestamp: float) -> None:
        """Append a frame already encoded by :func:`encode_frame` (for example in a worker process)."""
        i = len(self._poses)
        w, h = self.rgb_size
        dw, dh = self.depth_size
        if frame.rgb_shape != (h, w, 3) or frame.depth_shape != (dh, dw):
            raise ValueError(f"frame {i}: rgb {frame.rgb_shape} / depth {frame.depth_shape} do not match {(h, w, 3)} / {(dh, dw)}")
        self._write(f"rgbd/{i}.jpg", frame.jpg)
        self._write(f"rgbd/{i}.depth", frame.depth)
        if frame.conf is not None:
            self._write(f"rgbd/{i}.conf", frame.conf)
        quat, trans = quaternions_from_poses(np.asarray(pose_cv) @ OPENGL_TO_OPENCV_CAMERA)
        self._poses.append([*quat[0].tolist(), *trans[0].tolist()])
        self._stamps.append(float(timestamp))

    def _write(self, name: str, data: bytes) -> None:
        # A fixed timestamp makes the archive a pure function of its frames (same input, same bytes).
        self._zip.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), data)

    def close(self) -> None:
        if self._zip.fp is None:
            return
        w, h = self.rgb_size
        dw, dh = self.depth_size
        meta = {
            "w": w,
            "h": h,
            "dw": dw,
            "dh": dh,
            "fps": self.fps,
            "K": self.K_rgb.T.reshape(-1).tolist(),
            "poses": self._poses,
            "initPose": self._poses[0] if self._poses else [0, 0, 0, 1, 0, 0, 0],
            "frameTimestamps": self._stamps,
            "cameraType": 1,
        }
        self._write("metadata", json.dumps(meta).encode())
        self._zip.close()

    def __enter__(self) -> Record3DWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
