"""Spawned workers (analysis.workers): a failure is raised as it happens and ends the others."""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

import pytest

from analysis import workers


def _sleep(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def _fail_after(seconds: float) -> None:
    time.sleep(seconds)
    raise RuntimeError("this job failed")


_items: Any = None  # a worker's end of the test's queue (a queue is passed at a worker's start)


def _keep(items: Any) -> None:
    global _items
    _items = items


def _put_every(every_s: float, n: int) -> int:
    for i in range(n):
        _items.put(i)
        time.sleep(every_s)
    return n


def _gone(pids: list[int], within_s: float = 10.0) -> bool:
    deadline = time.monotonic() + within_s
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return not any(_alive(p) for p in pids)


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.unit
def test_a_failed_job_is_raised_at_once_and_ends_the_job_submitted_before_it():
    """Audit: the learning check read its seeds' results in order, so a seed that failed after
    1 s was raised only once the seed before it had trained to its end."""
    t = time.monotonic()
    jobs = [(_sleep, (60.0,)), (_fail_after, (1.0,))]
    with pytest.raises(RuntimeError, match="this job failed"), workers.spawned(2, jobs) as futures:
        pids = _worker_pids(2)
        workers.results(futures)
    assert time.monotonic() - t < 30, "it waited for the 60 s job"
    assert _gone(pids), "the other job's worker outlived the failure"


@pytest.mark.unit
def test_gather_raises_a_failure_while_another_worker_keeps_the_queue_busy():
    """Audit: the evaluation looked for a failed worker only when no episode came for 0.5 s, so
    a worker sending one every 0.1 s hid another's failure until it had sent them all."""
    items = mp.get_context("spawn").Queue()
    seen: list[int] = []
    t = time.monotonic()
    jobs = [(_put_every, (0.1, 600)), (_fail_after, (1.0,))]
    failed = pytest.raises(RuntimeError, match="this job failed")
    with failed, workers.spawned(2, jobs, _keep, (items,)) as futures:
        workers.gather(futures, items, 601, seen.append)
    assert time.monotonic() - t < 30, "the failure waited for the busy worker's 60 s of items"
    assert seen  # the busy worker's items did arrive meanwhile


@pytest.mark.unit
def test_gather_returns_every_item_and_the_results_in_order():
    items = mp.get_context("spawn").Queue()
    with workers.spawned(2, [(_put_every, (0.0, 5)), (_put_every, (0.0, 3))], _keep, (items,)) as futures:
        got = workers.gather(futures, items, 8)
        assert workers.results(futures) == [5, 3]
    assert sorted(got) == [0, 0, 1, 1, 2, 2, 3, 4]


def _worker_pids(n: int) -> list[int]:
    """The PIDs of this process's ``n`` workers, once started."""
    deadline = time.monotonic() + 60
    while len(mp.active_children()) < n and time.monotonic() < deadline:
        time.sleep(0.1)
    pids = [c.pid for c in mp.active_children()]
    assert len(pids) == n, pids
    return pids
