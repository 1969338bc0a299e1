"""``python -m analysis follow``: evaluate one run's checkpoints as training commits them.

Started by the job layer after each committed checkpoint (``jobs/follow.py``), in a process or
job of its own. One evaluation per run at a time (``flock`` on the run folder's
``.evaluation.lock``): a start that finds it held exits at once, and the holder, before it
lets go, looks again for checkpoints committed meanwhile, so none is left behind. Tables appear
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
    """Evaluate every pending checkpoint of one run; None when another evaluation holds the
    run (it takes what is pending)."""
    run = RunFolder.of(runs_root, experiment, seed)
    total = AnalyzeReport()
    while True:
        stuck = False
        fd = os.open(run.evaluation_lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                log.info("%s seed %d: another evaluation follows this run; it takes these", experiment, seed)
                return total if total.evaluated else None
            while pending := pending_steps(run, results, protocol):
                log.info("%s seed %d: evaluating steps %s", experiment, seed, pending)
                report = analyze(runs_root, results, experiment, seed, protocol)
                total.evaluated += report.evaluated
                total.episodes += report.episodes
                total.skipped_bad += report.skipped_bad
                if report.evaluated == 0:  # what is left fails verification: the next start tries
                    stuck = True
                    break
        finally:
            os.close(fd)  # releases the lock
        # a checkpoint committed after the last look, whose own start found the lock held
        if stuck or not pending_steps(run, results, protocol):
            return total
