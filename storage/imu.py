"""IMU sidecar files: CSV with header ``t,ax,ay,az,gx,gy,gz`` (seconds, m/s^2 with gravity, rad/s).

Record3D's ``.r3d`` carries no raw IMU samples; captures that have them keep them in a sidecar CSV
beside the capture, on the same clock as the frame timestamps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from storage.errors import ScanInputError

IMU_COLUMNS = ("t", "ax", "ay", "az", "gx", "gy", "gz")


def read_imu_csv(path: Path) -> np.ndarray:
    """Read an IMU sidecar into an (N,7) float64 array, checking header, finiteness and time order."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as fh:
            header = fh.readline().strip().replace(" ", "").split(",")
            if tuple(header) != IMU_COLUMNS:
                raise ScanInputError(path, f"IMU header is {','.join(header)!r}, expected {','.join(IMU_COLUMNS)!r}")
            data = np.loadtxt(fh, delimiter=",", dtype=np.float64, ndmin=2)
    except (OSError, UnicodeDecodeError) as exc:
        raise ScanInputError(path, f"cannot read IMU file ({exc.__class__.__name__}: {exc})") from None
    except ValueError as exc:
        raise ScanInputError(path, f"IMU file is not numeric CSV ({exc})") from None
    if data.size == 0:
        return np.zeros((0, 7))
    if data.shape[1] != 7:
        raise ScanInputError(path, f"IMU rows have {data.shape[1]} columns, expected 7")
    bad = np.flatnonzero(~np.isfinite(data).all(axis=1))
    if bad.size:
        raise ScanInputError(path, f"IMU sample {bad[0]} has a non-finite value")
    back = np.flatnonzero(np.diff(data[:, 0]) < 0)
    if back.size:
        raise ScanInputError(path, f"IMU sample {back[0] + 1} goes back in time")
    return data


def write_imu_csv(path: Path, samples: np.ndarray) -> None:
    """Write (N,7) samples with the standard header."""
    samples = np.asarray(samples, dtype=np.float64).reshape(-1, 7)
    np.savetxt(path, samples, delimiter=",", header=",".join(IMU_COLUMNS), comments="", fmt="%.9g")
