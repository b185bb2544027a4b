"""Progress bars for long steps, shown on an interactive terminal only."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn


def progress_enabled() -> bool:
    """True on a terminal unless ``PICKSCAN_PROGRESS=0``."""
    return os.environ.get("PICKSCAN_PROGRESS", "1") != "0" and sys.stderr.isatty()


@contextmanager
def frame_progress(description: str, total: int) -> Iterator[Callable[[int], None]]:
    """Yield ``advance(n)``; draws a rich bar of frames done out of ``total`` when :func:`progress_enabled`."""
    if not progress_enabled():
        yield lambda n: None
        return
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("frames"), TimeRemainingColumn())
    with Progress(*columns, transient=True) as bar:
        task_id = bar.add_task(description, total=total)
        yield lambda n: bar.advance(task_id, n)
