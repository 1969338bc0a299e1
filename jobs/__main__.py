"""``python -m jobs submit|status|logs|cancel`` (the Makefile calls this).

The entry point: the only place that reads argv. User mistakes end in one message and exit
status 2, with nothing written or submitted.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import subprocess
import sys
from pathlib import Path

from jobs.catalogue import SpecError, load_experiment, parse_overrides

EXIT_USAGE = 2
MAX_SEEDS = 10_000  # one job array
CANCEL_WAIT_S = 120.0  # for a local attempt to write its checkpoint after SIGTERM


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0..4]; ``"1,3,7"`` -> [1, 3, 7]; ranges and lists may mix."""
    seeds: list[int] = []
    try:
        for part in text.replace(" ", ",").split(","):
            if not part:
                continue
            lo, sep, hi = part.partition("-")
            if sep and not 0 <= int(hi) - int(lo) < MAX_SEEDS:
                raise SpecError(f"SEEDS={text!r}: a range of 1 to {MAX_SEEDS} seeds, low-high")
            seeds.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    except ValueError:
        raise SpecError(f"SEEDS={text!r}: expected a range like 0-4 or a list like 0,2,5") from None
    from jobs.spec import SEED_MAX

    if len(seeds) > MAX_SEEDS:
        raise SpecError(f"SEEDS={text!r}: {len(seeds)} seeds, more than one job array's {MAX_SEEDS}")
    if not seeds or any(not 0 <= s <= SEED_MAX for s in seeds) or len(set(seeds)) != len(seeds):
        raise SpecError(f"SEEDS={text!r}: expected distinct non-negative seeds, e.g. 0-4 or 0,2,5")
    return seeds


def parse_seed(text: str) -> int:
    """``SEED``: plain ASCII digits, below 2^31 (``"²".isdigit()`` is true in Python)."""
    from jobs.spec import SEED_MAX

    if not (text.isascii() and text.isdigit()) or int(text) > SEED_MAX:
        raise SpecError(f"SEED={text!r}: expected an integer from 0 to {SEED_MAX}")
    return int(text)


def runs_root_of(text: str, writable: bool = False) -> Path:
    """``RUNS``: a folder, or (``writable``, for submit) a path where one can be made; nothing
    is created here."""
    if not text.strip():
        raise SpecError("RUNS is empty: name the run root, e.g. RUNS=runs")
    root = Path(text)
    if root.exists() and not root.is_dir():
        raise SpecError(f"RUNS={text!r} is a file, not a folder")
    if not writable:
        return root
    parent = root
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise SpecError(f"RUNS={text!r}: {parent} is not a folder this user can write in")
    return root


def cmd_submit(args: argparse.Namespace) -> int:
    from jobs import submit as sub

    cluster = sub.resolve_cluster(args.cluster)
    overrides = parse_overrides(args.overrides)
    seeds: list[int | None]
    if args.seeds:
        seeds = list(parse_seeds(args.seeds))
    elif args.seed in (None, ""):
        seeds = [None]  # the spec's own seed
    else:
        seeds = [parse_seed(str(args.seed))]
    runs_root = runs_root_of(args.runs, writable=True)
    specs = [load_experiment(args.exp, seed, overrides) for seed in seeds]
    for spec in specs:
        sub.check_cluster_fit(spec, cluster, runs_root)
    pending, pending_runs = [], []
    for spec in specs:
        run, finished = sub.check_run_folder(spec, runs_root)
        if finished:
            print(f"{spec.name} seed {spec.seed}: already finished ({run.root}); nothing to do")
        else:
            pending.append(spec)
            pending_runs.append(run)
    if not pending:
        return 0
    _refuse_if_running(pending, runs_root)
    submitted = sub.submit(pending, pending_runs, runs_root, cluster)
    for s in submitted:
        print(f"submitted {s.spec.name} seed {s.spec.seed} as {cluster} job {s.job.job_id}")
        print(f"  run folder: {s.run.root}")
        runs_arg = "" if str(runs_root) == "runs" else f" RUNS={shlex.quote(str(runs_root))}"
        print(
            f"  follow:     make logs EXP={s.spec.name} SEED={s.spec.seed}{runs_arg}   "
            f"(tail -f {s.job.paths.stdout})"
        )
    if cluster == "debug" or args.wait:
        return _wait(submitted)
    return 0


def _refuse_if_running(specs: list, runs_root: Path) -> None:
    from dqn_core.run_folder import RunBusy, RunFolder
    from jobs.status import job_info, live_state

    for spec in specs:
        run = RunFolder.of(runs_root, spec.name, spec.seed)
        info = job_info(run)
        state = live_state(info)
        if state is not None and info is not None:
            raise SpecError(
                f"{spec.name} seed {spec.seed} is already {state.lower()} as job {info['job_id']}; "
                f"see `make status`, or `make cancel EXP={spec.name} SEED={spec.seed}`"
            )
        if run.lock_path.exists():  # an attempt the scheduler no longer lists may still run
            try:
                with run.exclusive():
                    pass
            except RunBusy as e:
                raise SpecError(f"{spec.name} seed {spec.seed}: {e}") from None


def _wait(submitted: list) -> int:
    """Block until every job ends; 0 when all finished, 1 otherwise (the cause is printed)."""
    import logging

    # without an accounting database submitit warns on every poll; the run folder is our truth
    logging.getLogger("submitit").setLevel(logging.ERROR)
    status = 0
    for s in submitted:
        try:
            if s.job.__class__.__name__ == "SlurmJob" and not _slurm_result_comes(s):
                status = 1
                continue
            result = s.job.result()
            print(f"{s.spec.name} seed {s.spec.seed}: {result}")
            if result not in ("finished", "already_finished"):
                why = {
                    "stopped": "pre-empted or terminated; a checkpoint was written (make status)",
                    "busy": "another attempt holds the run folder",
                }.get(str(result), "")
                print(f"{s.spec.name} seed {s.spec.seed}: not finished: {result} ({why})", file=sys.stderr)
                status = 1
        except Exception as e:  # the job's own error, already in its log
            lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
            cause = next(
                (ln for ln in reversed(lines) if "RunFailed:" in ln), lines[-1] if lines else repr(e)
            )
            print(f"{s.spec.name} seed {s.spec.seed}: job failed: {cause}", file=sys.stderr)
            print(f"  log: {s.job.paths.stderr}", file=sys.stderr)
            status = 1
    return status


# A job squeue no longer lists is gone once its result file has had GONE_GRACE_S to appear,
# or UNANSWERED_GRACE_S where the ledger says the attempt finished (a shared filesystem may
# show the compute node's file late) or squeue gives no answer (a controller restarting).
GONE_GRACE_S = 15
UNANSWERED_GRACE_S = 90


def _slurm_result_comes(s) -> bool:
    """Wait for a SLURM job's result without an accounting database: True once its result
    file exists; False (with the run folder's own account) once the job has left the queue
    without one (killed for memory, scancel, a failed requeue), instead of waiting forever."""
    import time

    from jobs import ledger
    from jobs.status import slurm_state

    missing: tuple[bool, float] | None = None  # (squeue answered, since when)
    result = s.job.paths.result_pickle
    while not result.exists():
        answered, state = slurm_state(str(s.job.job_id))
        if state is not None:
            missing = None
        else:
            if missing is None or missing[0] != answered:  # a new kind of answer: time it anew
                missing = (answered, time.monotonic())
            waited_s = time.monotonic() - missing[1]
            last = ledger.summarize(ledger.read(s.run.ledger)).last or {}
            finished = last.get("event") == "end" and last.get("cause") == "finished"
            grace_s = GONE_GRACE_S if answered and not finished else UNANSWERED_GRACE_S
            if waited_s > grace_s:
                with contextlib.suppress(OSError):
                    os.listdir(result.parent)  # on NFS: revalidate the folder before the last look
                if result.exists():
                    break
                seen = f"last ledger record: {last.get('event')} {last.get('cause') or ''}".strip()
                what = "left the queue" if answered else f"has had no answer from squeue for {waited_s:.0f} s"
                print(
                    f"{s.spec.name} seed {s.spec.seed}: job {s.job.job_id} {what} without a "
                    f"result ({seen}); see make status and {s.job.paths.stderr}",
                    file=sys.stderr,
                )
                return False
        time.sleep(2)
    return True


def cmd_status(args: argparse.Namespace) -> int:
    from jobs.status import all_runs, format_table, run_status

    runs = all_runs(runs_root_of(args.runs))
    statuses = [s for s in (run_status(r) for r in runs) if s is not None]
    if not statuses:
        print(f"no runs under {args.runs}")
        return 0
    print(format_table(statuses))
    return 0


def _selected_runs(args: argparse.Namespace) -> list:
    from dqn_core.run_folder import RunFolder
    from jobs.status import all_runs

    if not args.exp:
        raise SpecError("EXP is required, e.g. make logs EXP=image-50k-buffer SEED=0")
    runs = [r for r in all_runs(Path(args.runs)) if r.root.parent.name == args.exp]
    if args.seed not in (None, ""):
        seed = parse_seed(str(args.seed))
        runs = [r for r in runs if r.root == RunFolder.of(args.runs, args.exp, seed).root]
    if not runs:
        raise SpecError(
            f"no run of {args.exp}{' seed ' + str(args.seed) if args.seed else ''} under {args.runs}"
        )
    return runs


def cmd_logs(args: argparse.Namespace) -> int:
    from jobs.status import job_info

    runs = _selected_runs(args)
    info = job_info(runs[0])
    if not info:
        raise SpecError(f"{runs[0].root} was never submitted")
    path = info["logs"]
    if args.no_follow:
        print(Path(path).read_text() if Path(path).exists() else f"(no log yet at {path})")
        return 0
    print(f"==> {path}", flush=True)
    os.execvp("tail", ["tail", "-n", "50", "-F", path])
    return 0  # unreachable


def cmd_cancel(args: argparse.Namespace) -> int:

    from jobs.status import job_info, live_state

    for run in _selected_runs(args):
        info = job_info(run)
        if not info or live_state(info) is None:
            print(f"{run.root}: no live job")
            continue
        if info["cluster"] == "slurm":
            subprocess.run(["scancel", str(info["job_id"])], check=False)
        else:  # live_state checked the PID's start time: it is still our job's process
            _cancel_local(run, info)
        print(f"{run.root}: cancelled job {info['job_id']}")
    return 0


def _cancel_local(run, info: dict) -> None:
    """SIGTERM to the attempt's own process, which then writes a checkpoint and ends (its
    controller then ends too); SIGINT to the controller where that process cannot be found."""
    import signal as _signal
    import time

    from jobs import ledger
    from jobs.status import process_start_ticks

    controller = int(info.get("pid", info["job_id"]))
    starts = [r for r in ledger.read(run.ledger) if r.get("event") == "start"]
    pid = starts[-1].get("pid") if starts else None
    if isinstance(pid, int) and pid != os.getpid() and process_start_ticks(pid) is not None:
        try:
            status = Path(f"/proc/{pid}/status").read_text()
            parent = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("PPid:")))
        except (OSError, StopIteration, ValueError):
            parent = -1
        if parent == controller:
            os.kill(pid, _signal.SIGTERM)
            print(f"{run.root}: asked attempt {pid} to checkpoint and stop (SIGTERM); waiting for it")
            deadline = time.monotonic() + CANCEL_WAIT_S
            while time.monotonic() < deadline and process_start_ticks(pid) is not None:
                time.sleep(0.5)
            if process_start_ticks(pid) is None:
                return
            print(f"{run.root}: attempt {pid} still running after {CANCEL_WAIT_S:.0f} s: stopping its job")
    os.kill(controller, _signal.SIGINT)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jobs", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("submit", help="submit an experiment (SLURM when sbatch exists, else local)")
    p.add_argument("--exp", required=True)
    p.add_argument("--seed", default=None)
    p.add_argument("--seeds", default=None, help="a range (0-4) or a list (0,2,5): one job array")
    p.add_argument("--overrides", default="", help='dotted overrides, e.g. "replay.capacity=100000"')
    p.add_argument("--cluster", default="auto")
    p.add_argument("--wait", action="store_true")
    p.add_argument("--runs", default="runs")
    p.set_defaults(fn=cmd_submit)
    for name, fn, help_ in (
        ("status", cmd_status, "one line per run"),
        ("logs", cmd_logs, "follow a run's log"),
        ("cancel", cmd_cancel, "cancel a run's job"),
    ):
        q = sub.add_parser(name, help=help_)
        q.add_argument("--runs", default="runs")
        q.add_argument("--exp", default=None)
        q.add_argument("--seed", default=None)
        if name == "logs":
            q.add_argument("--no-follow", action="store_true")
        q.set_defaults(fn=fn)
    args = parser.parse_args(argv)
    try:
        return args.fn(args)
    except SpecError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
