"""The evaluation of a search trial's run, then the search's decision (issue 29: no controller).

``python -m jobs.trial_evaluation --search-folder F --runs R --exp E --seed S [--lowest] -- CMD``

``jobs.follow.start`` starts this instead of the bare evaluation command for a run that
belongs to a search (its ``variant.json`` names one). It runs ``CMD`` (the evaluation) and, when
that ends well, makes the search's decision (:func:`jobs.search.decide`, under the search's
lock): the trial whose rung is now evaluated is promoted or pruned, new trials are sampled into
freed slots. So a search goes on by itself once ``make search`` has queued its first trials.

Locally (``--lowest``) the evaluation runs in a session of its own at the lowest CPU priority
(``jobs.lowest_cpu``), and this process stays in its own session at normal priority, waiting:
what the decision submits must not inherit nice 19 and SCHED_IDLE (an unprivileged process
cannot undo them). The child is added to the run's ``evaluation-jobs.jsonl``, so ``make cancel``
stops it too; a SIGTERM here is passed on to it, and no decision follows a stopped evaluation.
On SLURM this runs inside the evaluation's job. A decision is made only after an evaluation
that ended well at or past the trial's rung; a failed one is tried again, logged, never raised
(``make status SEARCH=`` says ``stalled`` when nothing is left to decide a search, and
``make search`` again resumes it).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from dqn_core.run_folder import RunFolder
from jobs import follow

CANCELLED = 143  # the exit status of an evaluation stopped by SIGTERM (128 + 15)
DECIDE_TRIES = 3  # a decision that fails (a refused sbatch, a full disk) is tried again, later
DECIDE_RETRY_S = 10.0
# the job variables of the attempt this was started from (its allocation, its submitit job);
# the cluster's own settings (SLURM_CONF) and the user's SBATCH_* defaults are kept
JOB_VARIABLES = ("SLURM_", "SUBMITIT_")
KEPT = ("SLURM_CONF",)


def _clean_environment() -> None:
    """Drop the training attempt's job variables (inherited through the evaluation's start):
    the trials the decision submits are jobs of their own, not steps of this one."""
    for key in list(os.environ):
        if key.startswith(JOB_VARIABLES) and key not in KEPT:
            del os.environ[key]


def exit_status(rc: int) -> int:
    """A child's return code as a shell gives it: a signal ``-n`` is ``128 + n``."""
    return 128 - rc if rc < 0 else rc


def at_rung(search_folder: Path, run: RunFolder) -> bool:
    """Whether this evaluation may have scored its trial's rung (the run has a checkpoint at or
    past it), or the trial is not waiting on a rung at all: only then is a decision worth its
    cost (importing Optuna and reading the study: about a second of a core)."""
    from dqn_core import checkpoint as ckpt_io

    try:
        variant = json.loads(run.variant_path.read_text())
        trial = json.loads((search_folder / "trials" / f"{int(variant['trial'])}.json").read_text())
        rungs = json.loads((search_folder / "search.json").read_text())["rungs"]
        rung = int(rungs[min(int(trial["rung"]), len(rungs) - 1)])
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        return True  # unreadable here: the decision reads it and says what is wrong
    if trial.get("state") not in ("training", "evaluating"):
        return True
    latest = ckpt_io.latest_verified(run.checkpoints, need_replay=False, deep=False)
    return latest is not None and latest.step >= rung


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m jobs.trial_evaluation")
    p.add_argument("--search-folder", required=True)
    p.add_argument("--runs", required=True)
    p.add_argument("--exp", required=True)
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--lowest", action="store_true", help="the evaluation at the lowest CPU priority")
    p.add_argument("cmd", nargs=argparse.REMAINDER)
    args = p.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        p.error("no evaluation command after --")
    run = RunFolder.of(Path(args.runs), args.exp, args.seed)
    folder = Path(args.search_folder)
    stopped: list[int] = []
    passed: list[int] = []  # the signals passed on to the child
    child: subprocess.Popen | None = None

    def stop(signum: int, _frame: object) -> None:
        stopped.append(signum)
        if child is not None:
            child.send_signal(signum)
            passed.append(signum)

    # before the child starts: a cancel at any moment reaches it, or it never starts
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    if stopped:
        return CANCELLED
    child = subprocess.Popen(
        follow.lowest_cpu(cmd) if args.lowest else cmd,
        stdin=subprocess.DEVNULL,
        start_new_session=args.lowest,  # its own autogroup, lowered; ours keeps normal priority
    )
    if stopped and not passed:  # came before child was assigned: stop() could not pass it on
        child.send_signal(stopped[0])
    if args.lowest:
        try:
            follow.remember(run, {"cluster": "local", "pid": child.pid})  # make cancel stops it too
        except OSError as e:
            print(f"trial evaluation: the evaluation (pid {child.pid}) not recorded: {e}", flush=True)
    rc = exit_status(child.wait())
    # the evaluation is over: a cancel from here on ends this process, decision and all
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if rc != 0 or stopped:
        print(
            f"trial evaluation: the evaluation ended with {rc}" + (" (stopped)" if stopped else "")
            + ": no decision (the next evaluation, or make search again, decides)",
            flush=True,
        )  # fmt: skip
        return rc or CANCELLED
    if not (folder / "search.json").exists():
        print(f"trial evaluation: {folder} is no search (any more): no decision", flush=True)
        return 0
    if not at_rung(folder, run):
        return 0  # a checkpoint before the trial's rung: nothing to decide yet
    _clean_environment()
    from jobs import search  # the decision's module: imported only once there is one to make

    t0 = time.monotonic()
    for attempt in range(DECIDE_TRIES):
        backend = search.Runs(Path(args.runs), automatic=True)
        try:
            search.decide(folder, backend, say=_say)
        except Exception as e:  # else the next decision (or make search again) makes it
            print(f"trial evaluation: the decision failed ({attempt + 1}/{DECIDE_TRIES}): {e!r}", flush=True)
            time.sleep(DECIDE_RETRY_S * (attempt + 1))
            continue
        print(f"trial evaluation: decided in {time.monotonic() - t0:.1f} s", flush=True)
        if backend.waited:  # a promotion left for runs still ending: decided once they have
            names = ", ".join(f"{r.experiment} seed {r.seed}" for r in backend.waited.values())
            print(f"trial evaluation: {names} still ending; deciding again once ended", flush=True)
            try:
                again = search.decide_once_ended(folder, backend, say=_say)
            except Exception as e:
                print(f"trial evaluation: the decision after they ended failed: {e!r}", flush=True)
                return 0
            print(f"trial evaluation: {'decided again' if again else 'they did not end in time'}", flush=True)
        return 0
    print("trial evaluation: no decision made; make status SEARCH=... says what waits", flush=True)
    return 0


def _say(line: str) -> None:
    print(f"search: {line}", flush=True)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
