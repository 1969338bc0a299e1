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
from jobs.inputs import _shown, parse_max_running, parse_seed, parse_seeds, runs_root_of, seeds_text

EXIT_USAGE = 2
CANCEL_WAIT_S = 120.0  # for a local attempt to write its checkpoint after SIGTERM


def cmd_submit(args: argparse.Namespace) -> int:
    from jobs import submit as sub
    from jobs import sweep as sw

    cluster = sub.resolve_cluster(args.cluster)
    overrides = parse_overrides(args.overrides)
    seeds: list[int | None]
    if args.seeds:
        seeds = list(parse_seeds(args.seeds))
    elif args.seed in (None, ""):
        seeds = [None]  # the spec's own seed
    else:
        seeds = [parse_seed(str(args.seed))]
    max_running = parse_max_running(args.max_running)
    runs_root = runs_root_of(args.runs, writable=True)
    results_root = runs_root_of(args.results, writable=True, name="RESULTS", example="results")
    sweep = sw.expand(args.exp, args.sweep, overrides, runs_root) if args.sweep else None
    variant = None if sweep is not None else sw.variant_of(runs_root, args.exp)
    records = None
    if sweep is not None:
        specs = sw.specs(sweep, overrides, seeds)
    elif variant is not None:  # a sweep's cell: its experiment, its cell and its recorded OVERRIDES
        specs, records = sw.variant_specs(variant, overrides, seeds)
    else:
        specs = [load_experiment(args.exp, seed, overrides) for seed in seeds]
    if max_running is None and cluster == "local" and (sweep is not None or len(specs) > 1):
        max_running = sub.local_slots(specs[0])  # a sweep or a seed array: what the cores allow
    parse_follow(args.follow, specs[0])  # every input checked before any "nothing to do"
    if sweep is None and variant is None:
        return _submit_checked(args, sub, cluster, runs_root, results_root, specs, seeds, None, max_running)
    # one submit of a sweep at a time: two at once would both find its runs idle and both submit
    locked = sweep.name if sweep is not None else variant.get("sweep")
    if sweep is None and not (isinstance(locked, str) and sw.sweep_exists(runs_root, locked)):
        return _submit_checked(
            args, sub, cluster, runs_root, results_root, specs, seeds, None, max_running, records
        )
    with _sweep_lock(runs_root, locked):
        return _submit_checked(
            args, sub, cluster, runs_root, results_root, specs, seeds, sweep, max_running, records
        )


@contextlib.contextmanager
def _sweep_lock(runs_root: Path, name: str):
    """``RUNS/<sweep>/.submit.lock`` (flock) for the whole check-then-submit of a sweep."""
    import fcntl

    from dqn_core.run_folder import sweep_record_path

    folder = sweep_record_path(runs_root, name).parent
    created = None if folder.exists() else folder
    while created is not None and not created.parent.exists():
        created = created.parent  # the topmost folder the mkdir below makes
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / ".submit.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # another submit of this sweep: wait for it, then see its jobs
        yield
    except BaseException:
        # refused before anything was submitted: leave nothing behind (never a run folder)
        if created is not None and not (folder / "sweep.json").exists() and not _holds_runs(created):
            os.close(fd)
            fd = -1
            import shutil

            shutil.rmtree(created, ignore_errors=True)
        raise
    finally:
        if fd >= 0:
            os.close(fd)


def _holds_runs(folder: Path) -> bool:
    return any(folder.rglob("spec.json"))


def _submit_checked(
    args, sub, cluster, runs_root, results_root, specs, seeds, sweep, max_running, records=None
) -> int:
    """The one submit path of single runs, seed arrays, sweeps and a sweep's variant: check
    every run, then submit what is left as one array. ``records``: each spec's ``variant.json``
    (a variant submitted by its name)."""
    overrides = parse_overrides(args.overrides)
    variant_records = {(s.name, s.seed): r for s, r in zip(specs, records or [], strict=False)}
    sub.check_cluster_fits(specs, cluster, runs_root)
    pending, pending_runs, finished_n, other_results = [], [], 0, 0
    for spec in specs:
        run, finished = sub.check_run_folder(spec, runs_root)
        budget = spec.resources.budget_steps
        at_budget = not finished and budget is not None and sub.newest_step(run) >= budget
        evaluating = ""
        if finished or at_budget:  # nothing to train; what its own protocol lacks is started
            from jobs import follow as fl

            note = sub.results_note(run, results_root)  # its evaluation stays where it was recorded
            other_results += note is not None
            if note is not None and (sweep is None or len(specs) <= 20):
                print(note, file=sys.stderr)
            record = fl.record_of(run)
            todo = fl.waiting(run, record["results"], spec.evaluation) if record else []
            if todo:
                started = fl.start(spec, run, str(runs_root), cluster)
                evaluating = f"; {len(todo)} checkpoints not evaluated under its protocol: " + (
                    f"evaluation started ({started})" if started else "the evaluation did not start"
                )
        if at_budget:
            finished_n += 1
            print(
                f"{spec.name} seed {spec.seed}: at its budget of {budget} steps ({run.root}); "
                f"raise resources.budget_steps to train on{evaluating}"
            )
            continue
        if finished:
            finished_n += 1
            if sweep is None or len(specs) <= 20:
                done = f"nothing to train{evaluating}" if evaluating else "nothing to do"
                print(f"{spec.name} seed {spec.seed}: already finished ({run.root}); {done}")
        else:
            pending.append(spec)
            pending_runs.append(run)
    if sweep is not None:  # a resubmitted sweep: what still trains is left as it is
        live = _live_runs(pending, runs_root)
        for spec in [p for p in pending if (p.name, p.seed) in live]:
            print(f"{spec.name} seed {spec.seed}: already {live[(spec.name, spec.seed)]}; left as it is")
        keep = [i for i, p in enumerate(pending) if (p.name, p.seed) not in live]
        pending, pending_runs = [pending[i] for i in keep], [pending_runs[i] for i in keep]
    if other_results and sweep is not None and len(specs) > 20:
        print(
            f"note: {other_results} finished runs evaluate into the RESULTS first recorded in their run "
            f"folders (evaluation.json), not RESULTS={results_root}",
            file=sys.stderr,
        )
    if not pending:
        if sweep is not None:
            _write_sweep_records(runs_root, sweep, specs, overrides, set())
            print(f"sweep {sweep.name}: nothing to submit ({finished_n} finished or at their budget)")
        return 0
    _refuse_if_running(pending, runs_root)
    if cluster == "slurm" and len(pending) > 1:
        sub.check_array_size(len(pending))
    follow = parse_follow(args.follow, pending[0])
    records = [variant_records[(s.name, s.seed)] for s in pending] if variant_records else None
    if sweep is not None:
        by_name = {c.name: c for c in sweep.cells}
        records = [sweep.record(by_name[s.name], overrides) for s in pending]
    submitted = sub.submit(
        pending,
        pending_runs,
        runs_root,
        cluster,
        max_running=max_running,
        array_name=None if sweep is None else sweep.name,
        records=records,
        results_root=results_root,
        follow=follow,
    )
    runs_arg = "" if str(runs_root) == "runs" else f" RUNS={shlex.quote(str(runs_root))}"
    if sweep is not None:
        _write_sweep_records(runs_root, sweep, specs, overrides, {(s.name, s.seed) for s in pending})
        cells = len({s.spec.name for s in submitted})
        ids = sorted({str(s.job.job_id).split("_")[0] for s in submitted})
        runs_text = "1 run" if len(submitted) == 1 else f"{len(submitted)} runs"
        print(
            f"submitted sweep {sweep.name}: {runs_text} ({cells} of {len(sweep.cells)} cells x "
            f"{seeds_text(len(seeds))}; {finished_n} finished or at their budget) as {cluster} job "
            f"{ids[0] if len(ids) == 1 else ', '.join(ids)}"
            + (f", at most {max_running} at once" if max_running else "")
        )
        print(
            f"  run folders: {runs_root}/<variant>/seed-<n>/  ({', '.join(c.name for c in sweep.cells[:4])}"
            f"{', ...' if len(sweep.cells) > 4 else ''})"
        )
        print(f"  status:      make status SWEEP={sweep.name}{runs_arg}")
    else:
        for s in submitted:
            print(f"submitted {s.spec.name} seed {s.spec.seed} as {cluster} job {s.job.job_id}")
            record = variant_records.get((s.spec.name, s.spec.seed))
            if record is not None:
                print(f"  variant:    {record['experiment']} with {' '.join(record['cell'])}")
            print(f"  run folder: {s.run.root}")
            print(
                f"  follow:     make logs EXP={s.spec.name} SEED={s.spec.seed}{runs_arg}   "
                f"(tail -f {s.job.paths.stdout})"
            )
        if len(submitted) > 1 and max_running:
            print(f"  at most {max_running} at once (MAX_RUNNING; locally: what the cores allow)")
    if follow:
        print(f"  evaluation: each checkpoint, as it is written, into {results_root} (EVAL_FOLLOW=0: off)")
    if cluster == "debug" or args.wait:
        return _wait(submitted)
    return 0


def _write_sweep_records(runs_root: Path, sweep, specs: list, overrides: list[str], submitted: set) -> None:
    """The sweep's grid (``sweep.json``), and the ``variant.json`` of each of its run folders
    not ``submitted`` now (the submit wrote theirs) where that is missing or torn: a resubmit
    repairs the records every ``SWEEP=`` command reads."""
    from dqn_core.run_folder import RunFolder
    from jobs import sweep as sw

    by_name = {c.name: c for c in sweep.cells}
    for spec in specs:
        run = RunFolder.of(runs_root, spec.name, spec.seed)
        if (spec.name, spec.seed) in submitted or not run.spec_path.exists() or sw.read_record(run):
            continue
        sw.write_record(run, sweep.record(by_name[spec.name], overrides))
        print(f"{spec.name} seed {spec.seed}: {run.variant_path} was missing or torn; written anew")
    sw.write_grid(runs_root, sweep)


def parse_follow(text: str | None, spec) -> bool:
    """``EVAL_FOLLOW``: 1/0 (default: the spec's ``evaluation.follow``)."""
    if text in (None, ""):
        return bool(spec.evaluation.follow)
    if str(text).lower() in ("1", "yes", "true", "on"):
        return True
    if str(text).lower() in ("0", "no", "false", "off"):
        return False
    raise SpecError(f"EVAL_FOLLOW={_shown(str(text))}: expected 1 or 0")


def _live_runs(specs: list, runs_root: Path) -> dict[tuple[str, int], str]:
    """(name, seed) -> 'running as job N' for the runs of ``specs`` that a job still holds."""
    from dqn_core.run_folder import RunFolder
    from jobs.status import job_info, run_live_state, run_status

    out = {}
    for spec in specs:
        run = RunFolder.of(runs_root, spec.name, spec.seed)
        info = job_info(run)
        state = run_live_state(run, info)
        if state is not None and info is not None:
            status = run_status(run)  # "queued" for a local task waiting for its slot
            shown = status.state if status is not None and status.state != "unreadable" else state.lower()
            out[(spec.name, spec.seed)] = f"{shown} as job {info['job_id']}"
    return out


def _refuse_if_running(specs: list, runs_root: Path) -> None:
    from dqn_core.run_folder import RunBusy, RunFolder
    from jobs.status import job_info, run_live_state

    for spec in specs:
        run = RunFolder.of(runs_root, spec.name, spec.seed)
        info = job_info(run)
        state = run_live_state(run, info)  # a local attempt whose controller died counts too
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
            result = _debug_result(s.job) if s.job.__class__.__name__ == "DebugJob" else s.job.result()
            print(f"{s.spec.name} seed {s.spec.seed}: {result}")
            if result not in ("finished", "already_finished", "budget"):
                why = {
                    "stopped": "pre-empted or terminated; a checkpoint was written (make status)",
                    "busy": "another attempt holds the run folder",
                    "cancelled": "cancelled (make cancel); submit again to go on",
                }.get(str(result), "")
                print(f"{s.spec.name} seed {s.spec.seed}: not finished: {result} ({why})", file=sys.stderr)
                status = 1
        except Exception as e:  # the job's own error, already in its log
            killed = _killed_attempt(s) if s.job.__class__.__name__ == "LocalJob" else None
            lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
            cause = killed or next(
                (ln for ln in reversed(lines) if "RunFailed:" in ln), lines[-1] if lines else repr(e)
            )
            print(f"{s.spec.name} seed {s.spec.seed}: job failed: {cause}", file=sys.stderr)
            print(f"  log: {s.job.paths.stderr}", file=sys.stderr)
            status = 1
    return status


def _debug_result(job):
    """Run a CLUSTER=debug job here, as submitit's DebugJob.results() does (the job's
    environment, its log files) but without its ``pdb.post_mortem()`` on a crash, which waits
    at a ``(Pdb)`` prompt and blocks a terminal or a script: the crash is reported as a local
    job's is."""
    import logging

    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(job.environ)
    job.paths.stdout.parent.mkdir(parents=True, exist_ok=True)
    handlers = [logging.FileHandler(job.paths.stdout), logging.FileHandler(job.paths.stderr)]
    handlers[1].setLevel(logging.WARNING)
    root = logging.getLogger()
    for h in handlers:
        root.addHandler(h)
    try:
        return job.submission().result()
    finally:
        os.environ.clear()
        os.environ.update(saved)
        for h in handlers:
            root.removeHandler(h)
            h.close()


def _killed_attempt(s) -> str | None:
    """How a local job's last attempt ended when it started and never recorded its end: killed,
    by the signal its controller wrote into the log (jobs.local_controller), e.g. "attempt 1
    (pid 42) was killed by SIGKILL"; None when the ledger shows no such attempt."""
    from jobs import ledger
    from jobs.local_controller import KILLED_LINE

    records = ledger.read(s.run.ledger)
    starts = [r for r in records if r.get("event") == "start" and r.get("job_id") == str(s.job.job_id)]
    if not starts:
        return None
    last = starts[-1]
    if any(r.get("event") == "end" and r.get("attempt") == last.get("attempt") for r in records):
        return None
    pid, how = last.get("pid"), "killed by a signal it could not catch (kill -9, the OOM killer)"
    try:  # written by the controller as it reaped the attempt, before it ended
        text = Path(s.job.paths.stderr).read_text(errors="replace")
    except OSError:
        text = ""
    found = [m.group(2) for m in KILLED_LINE.finditer(text) if m.group(1) == str(pid)]
    if found:
        how = f"killed by {found[-1]}"
    return (
        f"attempt {last.get('attempt')} (pid {pid}) was {how}; its newest checkpoint is kept: "
        "submit again to resume (make status)"
    )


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
    """Every run, one line each, then one line per cell of each sweep; ``--sweep``: that
    sweep's cells, then its runs. Exit status 1 when a sweep's grid names a cell that cannot
    be read, or its grid cannot be read (each named, after the tables)."""
    from dqn_core.run_folder import read_sweeps
    from jobs.status import (
        all_runs,
        format_agents_by_games,
        format_sweep_progress,
        format_sweep_table,
        format_table,
        run_status,
        squeue_snapshot,
    )

    if getattr(args, "search", ""):  # make status SEARCH=<name>: the search's trials
        from jobs.search import cmd_status as search_status

        return search_status(args)
    runs = all_runs(runs_root_of(args.runs))
    sweeps = read_sweeps(args.runs)
    if args.sweep:
        if args.sweep not in sweeps:
            known = ", ".join(sorted(sweeps)) or "none"
            where = f"no sweep of that name under {args.runs} (sweeps: {known})"
            raise SpecError(f"SWEEP={_shown(args.sweep)}: {where}")
        sweeps = {args.sweep: sweeps[args.sweep]}
        runs = [r for r in runs if r.experiment in sweeps[args.sweep].cells]
    with squeue_snapshot():
        statuses = [s for s in (run_status(r) for r in runs) if s is not None]
    if not statuses:
        print(f"no runs under {args.runs}")
        return sweep_problems(sweeps.values())
    print(format_table(statuses))
    from jobs.sweep import cell_items, cell_values

    for name, found in sorted(sweeps.items()):
        if (Path(args.runs) / name / "search.json").exists():  # a search: its trials are its cells
            print(  # its cells are the trials that trained: no duplicate, none refused before training
                f"\nsearch {name}: {len(found.cells)} trials with runs (every trial and its decision: "
                f"make status SEARCH={name})"
            )
        else:
            print(f"\nsweep {name}: {len(found.cells)} cells")
        values = {cell: cell_values(Path(args.runs), cell) for cell in found.cells}
        print(format_sweep_table(statuses, list(found.cells), values))
        print(format_sweep_progress(statuses, list(found.cells)))
        items = {cell: cell_items(Path(args.runs), cell) for cell in found.cells}
        grid = format_agents_by_games(statuses, items)
        if grid is not None:
            print(f"\nagents x games (seeds done of all, eval mean):\n{grid}")
    return sweep_problems(sweeps.values())


def sweep_problems(sweeps) -> int:
    """Name on stderr what of each sweep could not be read (``read_sweeps``): 1 if anything."""
    lines = [f"error: sweep {s.name}: {problem}" for s in sweeps for problem in s.problems]
    for line in lines:
        print(line, file=sys.stderr)
    return 1 if lines else 0


def _selected_runs(args: argparse.Namespace, sweeps: list | None = None) -> list:
    """The runs of ``EXP`` (and ``SEED``), or of every cell of ``SWEEP`` (the sweep then goes
    into ``sweeps``, for the caller to name what of it could not be read)."""
    from dqn_core.run_folder import RunFolder, read_sweeps
    from jobs.status import all_runs

    if getattr(args, "sweep", "") and not args.exp:  # make cancel SWEEP=<name>: all its runs
        found = read_sweeps(args.runs).get(args.sweep)
        if found is None:
            raise SpecError(f"SWEEP={_shown(args.sweep)}: no sweep of that name under {args.runs}")
        if sweeps is not None:
            sweeps.append(found)
        runs = [r for r in all_runs(Path(args.runs)) if r.experiment in found.cells]
        if getattr(args, "seed", None) not in (None, ""):  # that seed of every cell
            seed = parse_seed(str(args.seed))
            runs = [r for r in runs if r.seed == seed]
        return runs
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
    path = info.get("logs")
    if not isinstance(path, str) or not path:
        raise SpecError(
            f"{runs[0].job_path} has no 'logs' entry (the path of the job's log, written by make "
            f"submit); the job's logs are under {runs[0].logs}/{info['job_id']}/"
        )
    if args.no_follow:
        print(Path(path).read_text() if Path(path).exists() else f"(no log yet at {path})")
        return 0
    print(f"==> {path}", flush=True)
    os.execvp("tail", ["tail", "-n", "50", "-F", path])
    return 0  # unreachable


def cmd_cancel(args: argparse.Namespace) -> int:
    """Cancel the selected runs' live jobs; with ``SWEEP``, exit status 1 when its grid names
    a cell that cannot be read, or cannot be read itself (named, after every cancel)."""
    from jobs.status import job_info, run_live_state, squeue_snapshot

    sweeps: list = []
    selected = []  # (run, its job.json while a job of it lives, else None)
    if args.sweep and args.exp:  # else EXP alone would count, and a search be marked whole
        raise SpecError(
            f"give SWEEP or EXP, not both: SWEEP={_shown(args.sweep)} cancels every run of the sweep "
            f"(SEED: that seed of each cell), EXP={_shown(args.exp)} that experiment's runs"
        )
    searched = Path(args.runs) / str(args.sweep or "") / "search.json"
    whole = args.seed in (None, "")  # a search is stopped as a whole only by a cancel of all of it
    if args.sweep and searched.exists() and whole:
        # before any signal: no decision an ending evaluation makes submits more of the search
        from jobs.search import CANCELLED_MARK, wait_for_decision

        (searched.parent / CANCELLED_MARK).write_text("make cancel SWEEP: make search again resumes it\n")
        wait_for_decision(searched.parent)  # a pass past its check of the mark: what it submits, too
    for run in _selected_runs(args, sweeps):
        info = job_info(run)
        selected.append((run, info))
    with squeue_snapshot():  # one squeue for a whole sweep
        # a local job's own processes count even when its controller is gone (kill -9, OOM)
        selected = [
            (run, info if info and run_live_state(run, info) is not None else None) for run, info in selected
        ]
    _cancel_runs(selected)
    return sweep_problems(sweeps)


def _cancel_runs(selected: list) -> None:
    """Cancel each run's live job (``info``; None where none lives) and stop its evaluations,
    saying for each run what was stopped.

    The cancel goes into the run's ledger before any signal: the attempt the signal stops ends
    ``cancelled`` (never ``preempted``), a task not started yet never trains, and no checkpoint
    written on the way out starts an evaluation. Local tasks still waiting for a slot stop
    first, so a slot that a stopping attempt frees finds no taker; each attempt is asked to
    checkpoint and stop (SIGTERM), found by its PID and start time even when its controller is
    gone; SLURM jobs are scancelled. Once they have ended (at most ``CANCEL_WAIT_S``), the
    run's evaluation jobs are stopped."""
    import signal as _signal
    import time

    from jobs import follow, ledger
    from jobs.status import local_processes, process_start_ticks, same_process, slurm_state, squeue_snapshot

    notes: dict[Path, list[str]] = {run.root: [] for run, _ in selected}
    local: dict[Path, dict[int, tuple[int, str]]] = {}  # run -> its processes to end
    controllers: dict[Path, tuple[int, int]] = {}  # run -> its live controller (pid, ticks)
    slurm: dict[Path, str] = {}  # run -> its SLURM job
    for run, info in selected:
        if info is None:
            continue
        job_id = str(info["job_id"])
        ledger.record_cancel(run.ledger, job_id)  # before any signal: see the docstring
        if info["cluster"] == "slurm":
            slurm[run.root] = job_id
            continue
        local[run.root] = {p: v for p, v in local_processes(run, info).items() if p != os.getpid()}
        if info["cluster"] == "local" and job_id.isdigit():
            ticks = info.get("start_ticks") if "start_ticks" in info else process_start_ticks(int(job_id))
            if same_process(int(job_id), ticks):
                controllers[run.root] = (int(job_id), ticks)
        if run.root not in controllers:
            notes[run.root].append(f"its controller (job {job_id}) was gone")
    ids = sorted(set(slurm.values()))
    for i in range(0, len(ids), 500):  # one scancel for many jobs
        subprocess.run(["scancel", *ids[i : i + 500]], check=False)
    for attempts in (False, True):  # waiting tasks first, then attempts
        for root, procs in local.items():
            for pid, (ticks, what) in procs.items():
                if what.startswith("attempt") != attempts:
                    continue
                if follow.signal_process(pid, ticks, _signal.SIGTERM):
                    if attempts:
                        print(f"{root}: asked {what} (pid {pid}) to checkpoint and stop (SIGTERM); waiting")
                    notes[root].append(f"stopped {what} (pid {pid})")
            if not attempts and not procs and root in controllers:  # nothing of it started yet
                follow.signal_process(*controllers[root], _signal.SIGINT)
                notes[root].append(f"stopped its controller (pid {controllers[root][0]})")
    deadline = time.monotonic() + CANCEL_WAIT_S

    def alive(root: Path) -> list[tuple[int, int, str]]:
        procs = [(pid, ticks, what) for pid, (ticks, what) in local.get(root, {}).items()]
        if root in controllers:
            procs.append((*controllers[root], "its controller"))
        return [p for p in procs if same_process(p[0], p[1])]

    def ended(root: Path) -> bool:
        if root in slurm:
            answered, state = slurm_state(slurm[root])
            return answered and state is None
        return not alive(root)

    while time.monotonic() < deadline:
        with squeue_snapshot():  # one squeue a poll
            if all(ended(root) for root in [*local, *slurm]):
                break
        time.sleep(0.5)
    killed = [root for root in local if alive(root)]
    for root in killed:
        if root in controllers and same_process(*controllers[root]):  # its controller kills its tasks
            follow.signal_process(*controllers[root], _signal.SIGINT)
        else:
            for pid, ticks, _ in alive(root):
                follow.signal_process(pid, ticks, _signal.SIGKILL)
        notes[root].append(f"still running after {CANCEL_WAIT_S:.0f} s: killed")
    deadline = time.monotonic() + follow.KILL_WAIT_S  # a controller sends SIGKILL 1 s after its SIGINT
    while any(alive(root) for root in killed) and time.monotonic() < deadline:
        time.sleep(0.2)
    for root in killed:
        for pid, _, what in alive(root):
            notes[root].append(f"{what} (pid {pid}) still alive {follow.KILL_WAIT_S:.0f} s after the kill")
    for root in slurm:
        if not ended(root):
            notes[root].append(f"still in the queue after {CANCEL_WAIT_S:.0f} s (squeue)")
    with squeue_snapshot():  # after the attempts ended: none starts another evaluation now
        stopped_by_run = follow.stop([run for run, _ in selected])
    for run, info in selected:
        stopped = stopped_by_run[run.root]
        if stopped:
            notes[run.root].append("stopped " + ", ".join(stopped))
        if info is None:
            print(f"{run.root}: no live job" + "".join(f"; {n}" for n in notes[run.root]))
            continue
        records = ledger.read(run.ledger)
        since = max(i for i, r in enumerate(records) if r.get("event") == "cancel")
        for r in records[since:]:
            if r.get("event") == "end" and r.get("cause") == "cancelled":
                notes[run.root].append(f"attempt {r.get('attempt')} checkpointed at step {r.get('step')}")
        said = "".join(f"; {n}" for n in notes[run.root])
        print(f"{run.root}: cancelled job {info['job_id']}{said}")


def cmd_search(args: argparse.Namespace) -> int:
    from jobs import search

    return search.cmd_search(args)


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
    p.add_argument("--sweep", default="", help='a grid: "agent.learning_rate=1e-3,2.5e-4 replay.n_step=1,3"')
    p.add_argument("--max-running", default=None, help="at most this many runs at once (an array's %%N)")
    p.add_argument("--results", default="results", help="where the evaluation that follows training writes")
    p.add_argument("--follow", default=None, help="1/0: evaluate each checkpoint as it is written")
    p.set_defaults(fn=cmd_submit)
    q = sub.add_parser("search", help="an early-stopped hyperparameter search (jobs/search.py)")
    flags = ("exp", "space", "trials", "seeds", "max-running", "overrides", "pruner", "sampler")
    for flag in (*flags, "rungs", "name"):
        q.add_argument(f"--{flag}", default="")
    q.add_argument("--cluster", default="auto")
    q.add_argument("--runs", default="runs")
    q.add_argument("--results", default="results")
    q.add_argument("--wait", action="store_true")
    q.set_defaults(fn=cmd_search)
    for name, fn, help_ in (
        ("status", cmd_status, "one line per run"),
        ("logs", cmd_logs, "follow a run's log"),
        ("cancel", cmd_cancel, "cancel a run's job"),
    ):
        q = sub.add_parser(name, help=help_)
        q.add_argument("--runs", default="runs")
        q.add_argument("--exp", default=None)
        q.add_argument("--seed", default=None)
        if name in ("status", "cancel"):
            q.add_argument("--sweep", default="", help="a sweep's name (make status lists them)")
        if name == "status":
            q.add_argument("--search", default="", help="a search's name: its trials (make search)")
        if name == "logs":
            q.add_argument("--no-follow", action="store_true")
        q.set_defaults(fn=fn)
    args = parser.parse_args(argv)
    try:
        return args.fn(args)
    except SpecError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # `make status | head`: the reader left; nothing to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as e:  # a full disk, a vanished folder: one line, status 1 (a bug keeps its traceback)
        where = f": {e.filename}" if e.filename else ""
        print(f"error: {e.strerror or e}{where}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
