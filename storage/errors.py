"""Errors raised for bad input data.

Every problem with a capture or a store is reported as a :class:`ScanInputError`, whose string form is the
one line the command line prints: the file, the frame and what is wrong.
"""

from __future__ import annotations

import errno
from pathlib import Path


class ScanInputError(ValueError):
    """A capture or store that cannot be used as it is.

    Args:
        file: the file (or archive member, as ``archive.r3d:rgbd/3.jpg``) that is wrong.
        problem: what is wrong, in words a user can act on.
        frame: the frame index concerned, or ``None`` when the problem is not about one frame.
    """

    def __init__(self, file: str | Path, problem: str, frame: int | None = None) -> None:
        self.file = str(file)
        self.problem = problem
        self.frame = frame
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.file if self.frame is None else f"{self.file}: frame {self.frame}"
        return f"{where}: {self.problem}"

    def __reduce__(self):  # keep the fields when the error crosses a process or Prefect boundary
        return (type(self), (self.file, self.problem, self.frame))


def disk_full(exc: BaseException | None) -> OSError | None:
    """The "no space left on device" error in ``exc``'s chain (zarr and Prefect may wrap it), if any."""
    while exc is not None:
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def require_free_space(path: Path, needed_bytes: int, what: str) -> None:
    """Refuse, with a one-line :class:`ScanInputError` naming ``path``, to start ``what`` when it is estimated to
    write more than the free space of the file system that holds ``path`` (or its nearest existing parent)."""
    import shutil

    place = Path(path).resolve()
    while not place.exists():
        place = place.parent
    free = shutil.disk_usage(place).free
    if needed_bytes > free:
        raise ScanInputError(path, f"{what} needs about {needed_bytes / 1e9:.1f} GB of disk and {free / 1e9:.1f} GB are free: free some, or make it smaller (fewer scans or methods)")
