"""``python -m analysis follow``: evaluate one run's checkpoints as training commits them.

Started by the job layer after each committed checkpoint (``jobs/follow.py``), in a process or
job of its own. One evaluation per run at a time (``flock`` on the run folder's
``.evaluation.lock``) and at most one waiting behind it: a start finds either nothing
running (it runs), or one running and none waiting (it waits, and then evaluates whatever is
pending), or one waiting (it exits: the waiter will see its checkpoint). Tables appear
whole (``tables.write_once``), so a kill at any instant leaves no partial table; the next start
evaluates what the killed one did not finish.
"""

from __future__ import annotations

import fcntl
import logging
import os
from pathlib import Path

from analysis import tables
from analysis.analyze import AnalyzeReport, analyze
from analysis.protocol import Protocol
from dqn_core import checkpoint as ck
from dqn_core.run_folder import RunFolder

log = logging.getLogger(__name__)


def pending_steps(run: RunFolder, results: Path, protocol: Protocol) -> list[int]:
    """Committed checkpoints of ``run`` with no summary row under ``protocol`` yet."""
    part = tables.partition_dir(results, "summary", run.experiment, run.seed or 0)
    out = []
    for d in ck.committed_dirs(run.checkpoints):
        step = ck.step_of_name(d)
        if step is None or not (d / ck.MANIFEST).exists():
            continue
        if not (part / tables.file_name(step, protocol.protocol_id)).exists():
            out.append(step)
    return sorted(out)


def follow(
    runs_root: Path, results: Path, experiment: str, seed: int, protocol: Protocol
) -> AnalyzeReport | None:
    """Evaluate every pending checkpoint of one run; None when this start was not needed.

    Two locks: one evaluation runs (``.evaluation.lock``) and at most one waits behind it
    (``.evaluation.lock.next``). A start that finds a waiter exits at once: the waiter runs
    after the runner and sees every checkpoint committed meanwhile. A runner killed mid-way
    (kill -9, pre-emption) lets the waiter in, which evaluates what the runner left."""
    run = RunFolder.of(runs_root, experiment, seed)
    wait_fd = os.open(run.evaluation_wait_lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(wait_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info(
                "%s seed %d: an evaluation already waits to follow this run; it takes these", experiment, seed
            )
            return None
        run_fd = os.open(run.evaluation_lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(run_fd, fcntl.LOCK_EX)  # behind the one running, if any
            os.close(wait_fd)  # the next start may wait now
            wait_fd = -1
            return _evaluate_pending(run, runs_root, results, protocol)
        finally:
            os.close(run_fd)  # releases the lock
    finally:
        if wait_fd >= 0:
            os.close(wait_fd)


def _evaluate_pending(run: RunFolder, runs_root: Path, results: Path, protocol: Protocol) -> AnalyzeReport:
    total = AnalyzeReport()
    while pending := pending_steps(run, results, protocol):
        log.info("%s seed %s: evaluating steps %s", run.experiment, run.seed, pending)
        report = analyze(runs_root, results, run.experiment, run.seed, protocol)
        total.evaluated += report.evaluated
        total.episodes += report.episodes
        total.skipped_bad += report.skipped_bad
        if report.evaluated == 0:  # what is left fails verification: the next start tries again
            break
    return total
