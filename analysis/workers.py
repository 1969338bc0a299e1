"""Spawned worker processes that a Ctrl-C or a failure ends at once, with no traceback of theirs.

The evaluation deals episodes to workers, and the learning check (``python -m bench.learning``,
``tests/test_learning.py``) trains seeds in them. Both want the same three things: a Ctrl-C at
the terminal answered by the parent alone (it reaches the whole process group), workers that do
not outlive the parent (even a ``kill -9`` of it), and on a Ctrl-C or a worker's failure the
other workers ended now rather than after their whole share.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_EXCEPTION, Future, ProcessPoolExecutor, wait
from typing import Any

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


@contextlib.contextmanager
def spawned(
    workers: int,
    jobs: Sequence[tuple[Callable[..., Any], tuple[Any, ...]]],
    initializer: Callable[..., None] | None = None,
    initargs: tuple[Any, ...] = (),
) -> Iterator[list[Future[Any]]]:
    """Each ``(fn, args)`` of ``jobs`` submitted to ``workers`` spawned processes (never fork a
    process that has started torch's threads); yields their futures. Leaving the block normally
    waits for the workers; leaving it by an exception (a Ctrl-C, a failed job) ends them first."""
    ctx = mp.get_context("spawn")
    pool: ProcessPoolExecutor | None = None
    try:
        with _ctrl_c_held():  # the workers start with it held: their first second is deaf to it
            pool = ProcessPoolExecutor(
                workers, mp_context=ctx, initializer=_start, initargs=(os.getpid(), initializer, initargs)
            )
            futures = [pool.submit(fn, *args) for fn, args in jobs]
        yield futures
    except BaseException:  # a Ctrl-C, a failed worker: the others' work would be thrown away
        if pool is not None:
            _end_workers(pool)
        raise
    pool.shutdown()


def results(futures: Sequence[Future[Any]]) -> list[Any]:
    """The jobs' results in order; the first failure raised as it happens, not once the jobs
    submitted before it have ended (the block then ends the others)."""
    wait(futures, return_when=FIRST_EXCEPTION)
    raise_if_failed(futures)
    return [f.result() for f in futures]


def gather(
    futures: Sequence[Future[Any]], items: Any, expected: int, on_item: Callable[[Any], None] | None = None
) -> list[Any]:
    """The ``expected`` items the jobs put on the queue ``items``, as they arrive (``on_item``
    for each), then each job's result checked. A failure is raised as soon as it is seen, even
    while other workers keep the queue busy."""
    got: list[Any] = []
    while len(got) < expected:
        raise_if_failed(futures)
        try:
            item = items.get(timeout=0.5)
        except queue.Empty:
            continue
        got.append(item)
        if on_item is not None:
            on_item(item)
    results(futures)
    return got


def raise_if_failed(futures: Sequence[Future[Any]]) -> None:
    """A finished job's exception, raised here (a worker's death is one too)."""
    for f in futures:
        if f.done() and f.exception() is not None:
            raise f.exception()  # type: ignore[misc]


def _start(parent_pid: int, initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
    _end_with_parent(parent_pid)
    # a Ctrl-C at the terminal reaches the whole process group: the parent alone answers it
    # (and ends its workers), so no worker prints a traceback of its own
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)


def _end_with_parent(parent_pid: int) -> None:
    """A worker ends when the process that spawned it does, even by ``kill -9`` (else it lives
    on, ~250 MB, blocked on a queue nobody reads): the kernel sends it SIGKILL when its parent
    dies (PR_SET_PDEATHSIG; Linux), and a thread watches the parent where prctl is not there.
    The parent may have died before prctl: then it ends now."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        armed = libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    except (OSError, AttributeError):
        armed = False
    if os.getppid() != parent_pid:
        os._exit(1)
    if not armed:
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(1.0)
    os._exit(1)


@contextlib.contextmanager
def _ctrl_c_held() -> Iterator[None]:
    """A Ctrl-C held off while the workers are spawned, then raised here. SIGINT is blocked in
    this thread, and a blocked mask is inherited through fork and exec: a Ctrl-C in a worker's
    start (importing torch, before its initializer ignores SIGINT) waits instead of ending it
    with a traceback of its own, and the initializer's SIG_IGN discards it. This process may
    still take it on another thread (tqdm's monitor): a handler records it, so the workers are
    all spawned and registered (for :func:`_end_workers`) before KeyboardInterrupt is raised."""
    caught: list[int] = []
    main = threading.current_thread() is threading.main_thread()  # only it may set a handler
    handler = signal.getsignal(signal.SIGINT) if main else None
    record = handler is not None and handler is not signal.SIG_IGN  # an ignored one stays ignored
    if record:
        signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    masked = hasattr(signal, "pthread_sigmask")
    before = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if masked else set()
    try:
        yield
    finally:
        if masked:  # one held in the mask arrives here, and is recorded
            signal.pthread_sigmask(signal.SIG_SETMASK, before)
        if record:
            signal.signal(signal.SIGINT, handler)
    if caught:
        raise KeyboardInterrupt


def _end_workers(pool: ProcessPoolExecutor) -> None:
    """End the workers now: ``shutdown`` alone waits until each has done its whole share, which
    after a Ctrl-C is most of the work. The executor has no public way to end its processes
    before Python 3.14 (``terminate_workers``), hence its ``_processes``."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()
    pool.shutdown(wait=True, cancel_futures=True)
