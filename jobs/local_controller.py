"""``python -m jobs.local_controller <folder>``: submitit's local job controller, started in
place of ``python -m submitit.local._local`` (:class:`jobs.executors.LocalExecutor`).

submitit's own entry point restarts a requeued job (exit 144: a timeout's checkpoint and
requeue) at most 6 times (``Controller.run(max_retry=6)``), and then ends without a word: a
local run that needs a 7th attempt (image-50k-buffer at 7 steps/s under a 24 h limit needs
about 22) stopped training for good, its ledger ending on ``timeout``. The job caps its own
timeouts (``resources.max_timeouts``) and crashes (``resources.max_failures``); this cap only
ends a job that keeps asking for a requeue past both.
"""

from __future__ import annotations

import sys
from pathlib import Path

MAX_STARTS = 100_000


def main(argv: list[str]) -> None:
    from submitit.local.local import Controller

    if len(argv) != 1:
        raise SystemExit("usage: python -m jobs.local_controller <submitit folder>")
    Controller(Path(argv[0])).run(max_retry=MAX_STARTS)


if __name__ == "__main__":
    main(sys.argv[1:])
