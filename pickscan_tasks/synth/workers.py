"""Worker processes for the generator: an ordered, bounded parallel map over a list of tasks.

Each worker is a ``spawn``-ed process (safe beside threads in the parent, unlike ``fork``) that builds its
state once with ``init(init_arg)`` and then answers tasks with ``work(state, task)``. The results come
back in task order. At most ``ahead`` tasks per worker are in flight, so memory stays bounded by a few
results however long the task list is. A thread in the parent drains the result pipes, so a worker never
waits for the consumer to finish writing a result before it can send the next one.

Failures never hang: a worker that raises sends its traceback and the map raises :class:`WorkerError`; a
worker that dies (killed, out of memory, or the parent's main module not import-safe under ``spawn``)
is noticed through its process sentinel. Leaving the map early (an exception in the consumer, or closing
the iterator) stops and reaps every worker.

``init`` and ``work`` must be module-level functions and ``init_arg``, the tasks and the results picklable.
As with every ``spawn``-based pool, a script that starts the map must guard its entry point with
``if __name__ == "__main__":``.
"""

from __future__ import annotations

import multiprocessing
import threading
import traceback
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import Connection, wait
from typing import Any


class WorkerError(RuntimeError):
    """A worker process failed or died."""


def _worker_main(tasks: Connection, results: Connection, init: Callable[[Any], Any], init_arg: Any, work: Callable[[Any, Any], Any]) -> None:
    try:
        state = init(init_arg)
    except BaseException:
        results.send(("error", -1, traceback.format_exc()))
        return
    while True:
        try:
            msg = tasks.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        idx, task = msg
        try:
            out = work(state, task)
        except BaseException:
            results.send(("error", idx, traceback.format_exc()))
            return
        results.send(("ok", idx, out))


class _Worker:
    def __init__(self, ctx, i: int, init, init_arg, work) -> None:
        task_r, self.tasks = ctx.Pipe(duplex=False)
        self.results, result_w = ctx.Pipe(duplex=False)
        self.name = f"pickscan-synth-{i}"
        self.proc = ctx.Process(target=_worker_main, args=(task_r, result_w, init, init_arg, work), name=self.name, daemon=True)
        self.proc.start()
        task_r.close()
        result_w.close()
        self.in_flight = 0
        self.alive = True


def ordered_map(init: Callable[[Any], Any], init_arg: Any, work: Callable[[Any, Any], Any], tasks: Sequence[Any], workers: int, ahead: int = 2) -> Iterator[Any]:
    """Yield ``work(state, task)`` for every task, in order, computed by ``workers`` processes.

    Raises:
        WorkerError: a worker raised (its traceback is in the message) or died.
    """
    ctx = multiprocessing.get_context("spawn")
    pool = [_Worker(ctx, i, init, init_arg, work) for i in range(max(1, int(workers)))]
    lock = threading.Condition()
    done: dict[int, Any] = {}
    failure: list[str] = []
    stop = threading.Event()
    next_task = 0

    def receive() -> None:
        by_conn = {w.results: w for w in pool}
        by_sentinel = {w.proc.sentinel: w for w in pool}
        while not stop.is_set():
            live = [w for w in pool if w.alive]
            if not live:
                return
            ready = wait([w.results for w in live] + [w.proc.sentinel for w in live], timeout=0.5)
            for obj in ready:
                w = by_conn.get(obj)
                if w is None:  # a sentinel: the process ended; read what it sent before, if anything
                    w = by_sentinel[obj]
                    if not w.alive:
                        continue
                    try:
                        pending = w.results.poll()
                    except OSError:
                        pending = False
                    if pending:
                        continue  # its last message is handled through its pipe
                    w.alive = False
                    with lock:
                        if w.in_flight or not stop.is_set():
                            failure.append(f"worker process {w.name} exited unexpectedly (exit code {w.proc.exitcode}); a script that calls the generator must guard its entry point with `if __name__ == '__main__':`, or use one worker")
                        lock.notify_all()
                    continue
                try:
                    kind, idx, payload = w.results.recv()
                except (EOFError, OSError):
                    w.alive = False
                    with lock:
                        failure.append(f"worker process {w.name} closed its pipe unexpectedly (exit code {w.proc.exitcode})")
                        lock.notify_all()
                    continue
                with lock:
                    if kind == "ok":
                        done[idx] = payload
                        w.in_flight -= 1
                    else:
                        w.alive = False
                        what = "failed while starting" if idx < 0 else f"failed on task {idx}"
                        failure.append(f"worker process {w.name} {what}:\n{payload}")
                    lock.notify_all()

    def feed() -> None:
        nonlocal next_task
        while next_task < len(tasks) and next_task - consumed < len(pool) * ahead:
            w = min((w for w in pool if w.alive), key=lambda w: w.in_flight, default=None)
            if w is None or w.in_flight >= ahead:
                return
            w.in_flight += 1
            w.tasks.send((next_task, tasks[next_task]))
            next_task += 1

    consumed = 0
    receiver = threading.Thread(target=receive, name="pickscan-synth-results", daemon=True)
    receiver.start()
    try:
        while consumed < len(tasks):
            with lock:
                feed()
                while consumed not in done and not failure:
                    lock.wait(timeout=1.0)
                if failure:
                    raise WorkerError(failure[0])
                out = done.pop(consumed)
                consumed += 1
                feed()
            yield out
    finally:
        stop.set()
        for w in pool:
            try:
                w.tasks.send(None)
            except (OSError, ValueError):
                pass
        for w in pool:
            w.proc.join(timeout=10 if not failure and consumed == len(tasks) else 0.5)
            if w.proc.is_alive():
                w.proc.terminate()
                w.proc.join(timeout=5)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
        receiver.join(timeout=5)
        for w in pool:
            for c in (w.tasks, w.results):
                c.close()
