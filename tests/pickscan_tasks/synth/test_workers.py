"""pickscan_tasks.synth.workers: the ordered, bounded process pool of the generator."""

from __future__ import annotations

import os
import time

import pytest

from pickscan_tasks.synth.workers import OrderedMap, WorkerError


def _init(offset):
    if offset == "boom":
        raise ValueError("cannot start")
    return offset


def _work(offset, task):
    if task == "raise":
        raise KeyError("bad task")
    if task == "die":
        os._exit(3)
    time.sleep(0.01 * (task % 3))  # finish out of order
    return offset + task * task


def test_results_come_back_in_order_and_the_workers_are_reaped():
    with OrderedMap(_init, _work, workers=2, ahead=2) as pool:
        out = list(pool.start(100, list(range(12))))
        assert out == [100 + i * i for i in range(12)]
    assert all(not w.proc.is_alive() for w in pool.pool)


@pytest.mark.parametrize("init_arg, task, message", [(0, "raise", "KeyError: 'bad task'"), (0, "die", "exited unexpectedly"), ("boom", 1, "failed while starting")])
def test_a_failing_or_dying_worker_raises_instead_of_hanging(init_arg, task, message):
    pool = OrderedMap(_init, _work, workers=2)
    t0 = time.perf_counter()
    with pytest.raises(WorkerError, match=message):
        list(pool.start(init_arg, [1, 2, task, 4, 5]))
    assert time.perf_counter() - t0 < 30
    assert all(not w.proc.is_alive() for w in pool.pool)
