"""Worker processes for the generator: an ordered, bounded parallel map over a list of tasks.

Each worker is a ``spawn``-ed process (safe beside threads in the parent, unlike ``fork``) that builds its
state once with ``init(init_arg)`` (``init_arg`` is sent when the caller has it, so the processes can boot
meanwhile) and then answers tasks with ``work(state, task)``. The results come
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


def _worker_main(tasks: Connection, results: Connection, init: Callable[[Any], Any], work: Callable[[Any, Any], Any]) -> None:
    try:
        msg = tasks.recv()  # the argument of init comes first
        if msg is None:
            return
        state = init(msg)
    except (EOFError, OSError):
        return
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
    def __init__(self, ctx, i: int, init, work) -> None:
        task_r, self.tasks = ctx.Pipe(duplex=False)
        self.results, result_w = ctx.Pipe(duplex=False)
        self.name = f"pickscan-synth-{i}"
        self.proc = ctx.Process(target=_worker_main, args=(task_r, result_w, init, work), name=self.name, daemon=True)
        self.proc.start()
        task_r.close()
        result_w.close()
        self.in_flight = 0
        self.alive = True


class OrderedMap:
    """``work(state, task)`` for every task, in order, computed by ``workers`` processes; iterate once.

    The processes start (and import what they need) at construction, so they boot while the caller
    prepares ``init_arg`` and the tasks; :meth:`start` hands those over. :meth:`close` (or leaving a
    ``with`` block) stops them. Iterating raises :class:`WorkerError` if a worker raised (its traceback
    is in the message) or died.
    """

    def __init__(self, init: Callable[[Any], Any], work: Callable[[Any, Any], Any], workers: int, ahead: int = 2) -> None:
        self.tasks: list[Any] = []
        self.ahead = max(1, int(ahead))
        ctx = multiprocessing.get_context("spawn")
        self.pool: list[_Worker] = []
        self._lock = threading.Condition()
        self._done: dict[int, Any] = {}
        self._failure: list[str] = []
        self._stop = threading.Event()
        self._next_task = 0
        self._consumed = 0
        self._closed = False
        self._started = False  # before the workers start: close() reads it if one fails to
        try:
            for i in range(max(1, int(workers))):
                self.pool.append(_Worker(ctx, i, init, work))
        except BaseException:
            self.close()
            raise
        self._receiver = threading.Thread(target=self._receive, name="pickscan-synth-results", daemon=True)
        self._receiver.start()

    def start(self, init_arg: Any, tasks: Sequence[Any]) -> OrderedMap:
        """Send ``init_arg`` to every worker and queue ``tasks``; returns self, to iterate."""
        if self._started:
            raise RuntimeError("an OrderedMap runs once")
        self._started = True
        self.tasks = list(tasks)
        with self._lock:
            for w in self.pool:
                if w.alive:
                    try:
                        w.tasks.send(init_arg)
                    except OSError:
                        self._died(w)
            self._feed()
        return self

    def __enter__(self) -> OrderedMap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _fail(self, message: str) -> None:
        with self._lock:
            self._failure.append(message)
            self._lock.notify_all()

    def _receive(self) -> None:
        by_conn = {w.results: w for w in self.pool}
        by_sentinel = {w.proc.sentinel: w for w in self.pool}
        while not self._stop.is_set():
            live = [w for w in self.pool if w.alive]
            if not live:
                return
            try:
                ready = wait([w.results for w in live] + [w.proc.sentinel for w in live], timeout=0.5)
            except OSError:
                return  # closed under us
            for obj in ready:
                w = by_conn.get(obj)
                if w is None:  # a sentinel: the process ended
                    w = by_sentinel[obj]
                    if not w.alive:
                        continue
                    try:
                        pending = w.results.poll()
                    except OSError:
                        pending = False
                    if pending:
                        continue  # what it sent last is read through its pipe first
                    self._died(w)
                    continue
                try:
                    kind, idx, payload = w.results.recv()
                except (EOFError, OSError):
                    self._died(w)
                    continue
                if kind == "ok":
                    with self._lock:
                        self._done[idx] = payload
                        w.in_flight -= 1
                        self._lock.notify_all()
                else:
                    w.alive = False
                    what = "failed while starting" if idx < 0 else f"failed on task {idx}"
                    self._fail(f"worker process {w.name} {what}:\n{payload}")

    def _died(self, w: _Worker) -> None:
        if not w.alive:
            return
        w.alive = False
        if self._stop.is_set():
            return
        w.proc.join(timeout=2)
        self._fail(f"worker process {w.name} exited unexpectedly (exit code {w.proc.exitcode}); a script that runs the generator "
                   "must guard its entry point with `if __name__ == '__main__':` (or use one worker)")

    def _feed(self) -> None:
        """Send tasks to the least busy workers (caller holds the lock)."""
        while self._next_task < len(self.tasks) and self._next_task - self._consumed < len(self.pool) * self.ahead:
            w = min((w for w in self.pool if w.alive), key=lambda w: w.in_flight, default=None)
            if w is None or w.in_flight >= self.ahead:
                return
            try:
                w.tasks.send((self._next_task, self.tasks[self._next_task]))
            except OSError:  # it has just died; the failure is reported as such
                self._died(w)
                continue
            w.in_flight += 1
            self._next_task += 1

    def __iter__(self) -> Iterator[Any]:
        if not self._started:
            raise RuntimeError("call start() first")
        try:
            while self._consumed < len(self.tasks):
                with self._lock:
                    while self._consumed not in self._done and not self._failure:
                        self._lock.wait(timeout=1.0)
                    if self._failure:
                        raise WorkerError(self._failure[0])
                    out = self._done.pop(self._consumed)
                    self._consumed += 1
                    self._feed()
                yield out
        finally:
            self.close()

    def close(self) -> None:
        """Stop and reap every worker (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        finished = self._started and not self._failure and self._consumed == len(self.tasks)
        for w in self.pool:
            try:
                w.tasks.send(None)
            except (OSError, ValueError):
                pass
        for w in self.pool:
            w.proc.join(timeout=10 if finished else 0.2)
            if w.proc.is_alive():
                w.proc.terminate()
                w.proc.join(timeout=5)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
        if getattr(self, "_receiver", None) is not None:
            self._receiver.join(timeout=5)
        for w in self.pool:
            for c in (w.tasks, w.results):
                c.close()
