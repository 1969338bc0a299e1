"""``python -m jobs.local_controller <folder>``: submitit's local job controller, started in
place of ``python -m submitit.local._local`` (:class:`jobs.executors.LocalExecutor`).

submitit's own entry point restarts a requeued job (exit 144: a timeout's checkpoint and
requeue) at most 6 times (``Controller.run(max_retry=6)``), and then ends without a word: a
local run that needs a 7th attempt (image-50k-buffer at 7 steps/s under a 24 h limit needs
about 22) stopped training for good, its ledger ending on ``timeout``. The job caps its own
timeouts (``resources.max_timeouts``) and crashes (``resources.max_failures``); this cap only
ends a job that keeps asking for a requeue past both.

An attempt killed by a signal (``kill -9``, the OOM killer) can record nothing itself, and
submitit's controller keeps the exit status to itself: this one, the attempt's parent, writes
the death into the job's log (the task's stderr), where ``WAIT=1`` and ``make logs`` read it.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

MAX_STARTS = 100_000
KILLED_LINE = re.compile(r"KILLED: the job's task \(pid (\d+)\) was killed by (SIG[A-Z0-9]+.*)$", re.M)
REAP_WAIT_S = 5.0  # for a task this controller killed to be reaped, so its signal is known


def killed_line(pid: int, returncode: int, by_controller: bool = False) -> str:
    """The line that :data:`KILLED_LINE` reads, for a task that ended with ``returncode`` < 0
    (an attempt, or a task still waiting for its slot)."""
    try:
        name = signal.Signals(-returncode).name
    except ValueError:  # a real-time signal has no name
        name = f"SIG{-returncode}"
    why = " (its controller's kill: a time limit or a cancel)" if by_controller else ""
    return f"KILLED: the job's task (pid {pid}) was killed by {name}{why}"


def main(argv: list[str]) -> None:
    from submitit.local.local import Controller

    class KillRecording(Controller):
        def wait(self, freq: int = 24) -> Sequence[int | None]:
            codes = super().wait(freq)
            for task, err, code in zip(self.tasks, self.stderrs, codes, strict=False):
                if code is not None and code < 0:  # reaped here: no watcher can race the reap
                    print(killed_line(task.pid, code), file=err, flush=True)
            return codes

        def kill_tasks(self) -> None:
            """submitit's own kill (SIGINT, then SIGKILL) at a time limit or an interrupted
            wait (a cancel's SIGINT) reaps nothing: the signal that ended each task is
            recorded here, in its log, once it is reaped."""
            tasks = zip(self.tasks, self.stderrs, strict=False)
            live = [(task, err.name) for task, err in tasks if task.poll() is None]
            super().kill_tasks()
            for task, path in live:
                try:
                    code = task.wait(REAP_WAIT_S)
                except subprocess.TimeoutExpired:  # not ended in time: nothing known to record
                    continue
                if code < 0:
                    with open(path, "a") as err:
                        print(killed_line(task.pid, code, by_controller=True), file=err, flush=True)

    if len(argv) != 1:
        raise SystemExit("usage: python -m jobs.local_controller <submitit folder>")
    KillRecording(Path(argv[0])).run(max_retry=MAX_STARTS)


if __name__ == "__main__":
    main(sys.argv[1:])
