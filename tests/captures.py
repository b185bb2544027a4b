"""Small hand-made captures for tests, written with our own Record3D writer or by editing its archives."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import liblzfse
import numpy as np

from storage.record3d import Record3DWriter

RGB_SIZE = (96, 128)  # (w, h), portrait like an iPhone
DEPTH_SIZE = (24, 32)
K_RGB = np.array([[110.0, 0.0, 47.5], [0.0, 112.0, 63.5], [0.0, 0.0, 1.0]])


def capture_poses(num_frames: int) -> np.ndarray:
    """(T,4,4) OpenCV camera-to-world poses: a slow arc with some rotation about two axes."""
    from scipy.spatial.transform import Rotation

    t = np.arange(num_frames, dtype=np.float64)
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("yx", np.stack([0.05 * t, 0.02 * t], axis=1)).as_matrix()
    poses[:, :3, 3] = np.stack([0.1 * np.sin(0.1 * t), 0.01 * t, -0.5 + 0.02 * t], axis=1)
    return poses


def capture_frames(num_frames: int, seed: int = 0):
    """Deterministic RGB (smooth gradients, JPEG-friendly), depth with holes (NaN) and confidence."""
    rng = np.random.default_rng(seed)
    w, h = RGB_SIZE
    dw, dh = DEPTH_SIZE
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(num_frames):
        rgb = np.stack([(xx * 2 + i * 5) % 256, (yy * 2) % 256, np.full_like(xx, 40 + i)], axis=-1).astype(np.uint8)
        depth = (0.5 + 0.01 * i + 0.3 * rng.random((dh, dw))).astype(np.float32)
        depth[rng.random((dh, dw)) < 0.1] = np.nan
        conf = rng.integers(0, 3, size=(dh, dw), dtype=np.uint8)
        yield rgb, depth, conf


def write_test_r3d(path: Path, num_frames: int = 6, fps: float = 30.0, seed: int = 0, confidence: bool = True) -> Path:
    poses = capture_poses(num_frames)
    with Record3DWriter(path, K_RGB, RGB_SIZE, DEPTH_SIZE, fps=fps) as writer:
        for i, (rgb, depth, conf) in enumerate(capture_frames(num_frames, seed)):
            writer.add_frame(rgb, depth, poses[i], timestamp=100.0 + i / fps, confidence=conf if confidence else None)
    return Path(path)


def rewrite_r3d(src: Path, dst: Path, *, replace: dict[str, bytes | None] | None = None, metadata: dict | None = None, drop_keys: tuple[str, ...] = (), add: dict[str, bytes] | None = None) -> Path:
    """Copy an archive, replacing (or, with None, dropping) members, editing metadata keys, adding members."""
    replace = dict(replace or {})
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == "metadata":
                meta = json.loads(data)
                meta.update(metadata or {})
                for key in drop_keys:
                    meta.pop(key, None)
                data = json.dumps(meta).encode()
            if info.filename in replace:
                data = replace.pop(info.filename)
                if data is None:
                    continue
            zout.writestr(info.filename, data)
        for name, data in (add or {}).items():
            zout.writestr(name, data)
    return Path(dst)


def make_bad_r3d(tmp_path: Path, kind: str) -> tuple[Path, int | None, str]:
    """Build one bad capture; returns (path, the frame the error must name or None, a phrase of the message)."""
    src = write_test_r3d(tmp_path / "good.r3d", num_frames=6)
    dst = tmp_path / f"{kind}.r3d"
    if kind == "not-zip":
        dst.write_bytes(b"this is not a zip archive\n" * 10)
        return dst, None, "not a readable zip"
    if kind == "truncated":
        data = src.read_bytes()
        dst.write_bytes(data[: len(data) // 2])
        return dst, None, "not a readable zip"
    if kind == "missing-key":
        return rewrite_r3d(src, dst, drop_keys=("K",)), None, "missing key 'K'"
    if kind == "no-metadata":
        return rewrite_r3d(src, dst, replace={"metadata": None}), None, "no 'metadata'"
    if kind == "count-mismatch":
        return rewrite_r3d(src, dst, replace={"rgbd/4.depth": None, "rgbd/5.depth": None}), 4, "frame counts disagree"
    if kind == "pose-count":
        meta = json.loads(zipfile.ZipFile(src).read("metadata"))
        return rewrite_r3d(src, dst, metadata={"poses": meta["poses"][:5]}), 5, "frame counts disagree"
    if kind == "depth-size":
        wrong = liblzfse.compress(np.zeros((10, 10), "<f4").tobytes())
        return rewrite_r3d(src, dst, replace={"rgbd/3.depth": wrong}), 3, "expected 3072"
    if kind in ("nan-pose", "inf-pose", "nonrigid-pose"):
        meta = json.loads(zipfile.ZipFile(src).read("metadata"))
        poses = meta["poses"]
        if kind == "nan-pose":
            poses[2][4] = float("nan")
        elif kind == "inf-pose":
            poses[2][6] = float("inf")
        else:
            poses[2][:4] = [0.0, 0.0, 0.0, 2.0]
        phrase = "not rigid" if kind == "nonrigid-pose" else "NaN or infinite"
        return rewrite_r3d(src, dst, metadata={"poses": poses}), 2, phrase
    if kind == "zip-slip":
        return rewrite_r3d(src, dst, add={"../../evil.txt": b"x"}), None, "escape the extraction folder"
    if kind == "absolute-entry":
        return rewrite_r3d(src, dst, add={"/etc/evil": b"x"}), None, "escape the extraction folder"
    if kind == "bad-jpeg":
        return rewrite_r3d(src, dst, replace={"rgbd/4.jpg": b"\xff\xd8\xff garbage"}), 4, "unreadable JPEG"
    if kind == "bad-lzfse":
        return rewrite_r3d(src, dst, replace={"rgbd/1.depth": b"nonsense"}), 1, "LZFSE"
    raise AssertionError(kind)


BAD_KINDS = ["not-zip", "truncated", "missing-key", "no-metadata", "count-mismatch", "pose-count", "depth-size", "nan-pose", "inf-pose", "nonrigid-pose", "zip-slip", "absolute-entry", "bad-jpeg", "bad-lzfse"]
