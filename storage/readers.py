"""Choosing the reader for a capture path."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from storage.capture import Capture
from storage.errors import ScanInputError
from storage.folders import open_bundlesdf_folder, open_posed_folder
from storage.record3d import Record3DCapture


def detect_layout(path: Path) -> str:
    """``"record3d"``, ``"bundlesdf"``, ``"posed-folder"`` or ``"store"``; raises for anything else."""
    path = Path(path)
    if not path.exists():
        raise ScanInputError(path, "no such file or folder")
    if path.is_file():
        return "record3d"  # the reader itself rejects files that are not .r3d archives
    if (path / "zarr.json").is_file():
        return "store"
    if (path / "cam_K.txt").is_file() and (path / "rgb").is_dir():
        return "bundlesdf"
    if (path / "color").is_dir() and (path / "depth").is_dir():
        return "posed-folder"
    raise ScanInputError(path, "not a capture: expected a .r3d file, a BundleSDF folder (rgb/, depth/, cam_K.txt) or a posed folder (color/, depth/, pose.txt)")


def open_capture(path: Path, *, fps: float | None = None, intrinsics: Sequence[float] | None = None, depth_scale: float | None = None, imu_path: Path | None = None, workers: int | None = None) -> Capture:
    """Open a capture of any supported layout for streaming. Options apply where the layout lacks them."""
    layout = detect_layout(path)
    if layout == "record3d":
        return Record3DCapture(path, imu_path=imu_path, workers=workers)
    if layout == "bundlesdf":
        return open_bundlesdf_folder(path, fps=fps, workers=workers)
    if layout == "posed-folder":
        return open_posed_folder(path, intrinsics=intrinsics, depth_scale=depth_scale, fps=fps, workers=workers)
    raise ScanInputError(path, "is already a scan store; there is nothing to ingest")
