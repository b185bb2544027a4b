"""Folder capture layouts.

* **BundleSDF folder**: ``rgb/<stem>.png|jpg``, ``depth/<stem>.png`` (uint16 millimetres, 0 = none),
  ``cam_K.txt`` (3x3, whitespace separated), optional ``masks/<stem>.png`` (non-zero = object). No camera
  poses: the capture is flagged as pose-less.
* **Posed folder** (the layout of ``shared/data/real/kinect5``): ``color/<stem>.png``, ``depth/<stem>.pgm|png``
  (16-bit, ``depth_scale`` units per metre, 0 = none), ``pose.txt`` with one line ``tx ty tz qx qy qz qw``
  (camera-to-world, OpenCV axes) per frame in stem order, intrinsics from ``intrinsics.yaml`` (keys ``fx fy cx
  cy`` and optionally ``depth_scale``, ``fps``) or from the caller. Without ``pose.txt`` it is pose-less.

Frames pair by file stem, ordered numerically when stems are integers. RGB and depth must have the same
size (these layouts hold registered images); the depth resolution is the working resolution.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import yaml

from storage.capture import CaptureInfo, FrameChunk, default_workers, parallel_map, sanitize_depth
from storage.errors import ScanInputError
from storage.geometry import RIGIDITY_TOLERANCE, poses_from_quaternions, quaternion_norm_errors

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".tif", ".tiff")
DEFAULT_FPS = 30.0


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.stem)]


def _images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)


def _pair_by_stem(root: Path, lists: dict[str, list[Path]]) -> None:
    stems = {k: [p.stem for p in v] for k, v in lists.items()}
    ref_name, ref = next(iter(stems.items()))
    for name, other in stems.items():
        if other != ref:
            counts = ", ".join(f"{len(v)} {k}" for k, v in stems.items())
            first = next((i for i, (a, b) in enumerate(zip(ref, other)) if a != b), min(len(ref), len(other)))
            raise ScanInputError(root, f"frame files disagree between {ref_name}/ and {name}/ ({counts})", first)


def _read_image(path: Path, flags: int, frame: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ScanInputError(path, "unreadable image", frame)
    return img


class FolderCapture:
    """A folder of per-frame images; see the module docstring for the two layouts."""

    def __init__(self, info: CaptureInfo, rgb: Sequence[Path], depth: Sequence[Path], masks: Sequence[Path] | None, depth_scale: float, workers: int | None) -> None:
        self.info = info
        self._rgb, self._depth, self._masks = list(rgb), list(depth), list(masks) if masks else None
        self._depth_scale = depth_scale
        self.workers = workers or default_workers()

    def _decode(self, i: int):
        h, w = self.info.height, self.info.width
        rgb = _read_image(self._rgb[i], cv2.IMREAD_COLOR, i)
        depth_raw = _read_image(self._depth[i], cv2.IMREAD_UNCHANGED, i)
        if depth_raw.dtype != np.uint16 or depth_raw.ndim != 2:
            raise ScanInputError(self._depth[i], f"depth image is {depth_raw.dtype} with shape {depth_raw.shape}, expected single-channel 16-bit", i)
        for path, img in ((self._rgb[i], rgb), (self._depth[i], depth_raw)):
            if img.shape[:2] != (h, w):
                raise ScanInputError(path, f"image is {img.shape[1]}x{img.shape[0]}, expected {w}x{h}", i)
        mask = None
        if self._masks is not None:
            m = _read_image(self._masks[i], cv2.IMREAD_UNCHANGED, i)
            if m.shape[:2] != (h, w):
                raise ScanInputError(self._masks[i], f"mask is {m.shape[1]}x{m.shape[0]}, expected {w}x{h}", i)
            mask = (m.reshape(h, w, -1) != 0).any(axis=2)
        depth = sanitize_depth(depth_raw.astype(np.float32) / np.float32(self._depth_scale))
        return cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB), depth, mask

    def iter_chunks(self, chunk_frames: int) -> Iterator[FrameChunk]:
        n = self.info.num_frames
        with ThreadPoolExecutor(self.workers, thread_name_prefix="folder-decode") as pool:
            for start in range(0, n, chunk_frames):
                frames = parallel_map(self._decode, range(start, min(start + chunk_frames, n)), pool)
                yield FrameChunk(
                    start=start,
                    rgb=np.stack([f[0] for f in frames]),
                    depth=np.stack([f[1] for f in frames]),
                    masks=np.stack([f[2] for f in frames]) if self._masks is not None else None,
                )


def _first_size(path: Path) -> tuple[int, int]:
    img = _read_image(path, cv2.IMREAD_UNCHANGED, 0)
    return img.shape[1], img.shape[0]


def _k_matrix(fx: float, fy: float, cx: float, cy: float, where: Path) -> np.ndarray:
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)
    if not np.isfinite(K).all() or fx <= 0 or fy <= 0:
        raise ScanInputError(where, f"intrinsics fx={fx} fy={fy} cx={cx} cy={cy} are not a valid pinhole camera")
    return K


def open_bundlesdf_folder(root: Path, *, fps: float | None = None, workers: int | None = None) -> FolderCapture:
    """Open a BundleSDF-style folder (``rgb/``, ``depth/``, ``cam_K.txt``, optional ``masks/``)."""
    root = Path(root)
    k_file = root / "cam_K.txt"
    try:
        K = np.loadtxt(k_file, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise ScanInputError(k_file, f"cannot read a 3x3 matrix ({exc})") from None
    if K.shape != (3, 3):
        raise ScanInputError(k_file, f"holds {K.size} numbers, expected a 3x3 matrix")
    K = _k_matrix(K[0, 0], K[1, 1], K[0, 2], K[1, 2], k_file)
    for sub in ("rgb", "depth"):
        if not (root / sub).is_dir():
            raise ScanInputError(root, f"BundleSDF folder has no {sub}/ folder")
    lists = {"rgb": _images(root / "rgb"), "depth": _images(root / "depth")}
    if (root / "masks").is_dir():
        lists["masks"] = _images(root / "masks")
    _pair_by_stem(root, lists)
    n = len(lists["rgb"])
    if n == 0:
        raise ScanInputError(root / "rgb", "no frames")
    w, h = _first_size(lists["depth"][0])
    fps = float(fps or DEFAULT_FPS)
    info = CaptureInfo(
        path=root, layout="bundlesdf", num_frames=n, height=h, width=w, K=K, fps=fps,
        timestamps=np.arange(n, dtype=np.float64) / fps, poses=None, imu=None, has_confidence=False,
        has_masks="masks" in lists, source_resolution=_first_size(lists["rgb"][0]),
        extra={"frame_stems": [p.stem for p in lists["rgb"]][:3], "fps_from": "argument" if fps else "default"},
    )
    return FolderCapture(info, lists["rgb"], lists["depth"], lists.get("masks"), depth_scale=1000.0, workers=workers)


def read_pose_txt(path: Path, num_frames: int) -> np.ndarray:
    """Read ``tx ty tz qx qy qz qw`` lines (camera-to-world) into (T,4,4) poses, validating each line."""
    rows = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            if line.strip() and not line.lstrip().startswith("#"):
                rows.append(line.split())
    for i, r in enumerate(rows):
        if len(r) != 7:
            raise ScanInputError(path, f"pose line has {len(r)} values, expected 7 (tx ty tz qx qy qz qw)", i)
    try:
        arr = np.array(rows, dtype=np.float64).reshape(-1, 7)
    except ValueError:
        bad = next(i for i, r in enumerate(rows) if not all(_is_float(x) for x in r))
        raise ScanInputError(path, "pose line holds a non-number", bad) from None
    if len(arr) != num_frames:
        raise ScanInputError(path, f"frame counts disagree ({num_frames} images, {len(arr)} poses)", min(len(arr), num_frames))
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        raise ScanInputError(path, "pose has a NaN or infinite value", int(bad[0]))
    bad = np.flatnonzero(quaternion_norm_errors(arr[:, 3:]) > RIGIDITY_TOLERANCE)
    if bad.size:
        i = int(bad[0])
        raise ScanInputError(path, f"pose is not rigid: quaternion norm {np.linalg.norm(arr[i, 3:]):.6f} is not 1", i)
    return poses_from_quaternions(arr[:, 3:], arr[:, :3])


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def open_posed_folder(root: Path, *, intrinsics: Sequence[float] | None = None, depth_scale: float | None = None, fps: float | None = None, workers: int | None = None) -> FolderCapture:
    """Open a posed folder (``color/``, ``depth/``, ``pose.txt``, ``intrinsics.yaml`` or ``intrinsics``).

    Args:
        intrinsics: ``(fx, fy, cx, cy)`` at the depth resolution; overrides ``intrinsics.yaml``.
        depth_scale: depth units per metre (default 1000, i.e. millimetres).
        fps: frame rate (default from the YAML, else 30).
    """
    root = Path(root)
    cfg: dict = {}
    yaml_file = root / "intrinsics.yaml"
    if yaml_file.is_file():
        try:
            cfg = yaml.safe_load(yaml_file.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ScanInputError(yaml_file, f"not valid YAML ({exc})") from None
    if intrinsics is None:
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in cfg]
        if missing:
            raise ScanInputError(root, f"no intrinsics: give --intrinsics fx,fy,cx,cy or write intrinsics.yaml (missing {missing[0]!r})")
        intrinsics = [float(cfg[k]) for k in ("fx", "fy", "cx", "cy")]
    if len(intrinsics) != 4:
        raise ScanInputError(root, f"intrinsics must be 4 numbers fx,fy,cx,cy, got {len(intrinsics)}")
    K = _k_matrix(*map(float, intrinsics), where=yaml_file if yaml_file.is_file() else root)
    depth_scale = float(depth_scale or cfg.get("depth_scale", 1000.0))
    fps = float(fps or cfg.get("fps", DEFAULT_FPS))
    for sub in ("color", "depth"):
        if not (root / sub).is_dir():
            raise ScanInputError(root, f"posed folder has no {sub}/ folder")
    lists = {"color": _images(root / "color"), "depth": _images(root / "depth")}
    _pair_by_stem(root, lists)
    n = len(lists["color"])
    if n == 0:
        raise ScanInputError(root / "color", "no frames")
    pose_file = root / "pose.txt"
    poses = read_pose_txt(pose_file, n) if pose_file.is_file() else None
    w, h = _first_size(lists["depth"][0])
    info = CaptureInfo(
        path=root, layout="posed-folder", num_frames=n, height=h, width=w, K=K, fps=fps,
        timestamps=np.arange(n, dtype=np.float64) / fps, poses=poses, imu=None, has_confidence=False,
        has_masks=False, source_resolution=_first_size(lists["color"][0]),
        extra={"depth_scale": depth_scale},
    )
    return FolderCapture(info, lists["color"], lists["depth"], None, depth_scale=depth_scale, workers=workers)
