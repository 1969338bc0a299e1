"""One line per run, from the run folders (the truth) plus squeue for live SLURM state.

No accounting database is needed: ``sacct`` is missing on many small clusters.
"""

from __future__ import annotations

import contextlib
import json
import logging
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dqn_core import checkpoint as ckpt_io
from dqn_core.metrics import atomic_write_text, format_duration
from dqn_core.run_folder import RunFolder, find_runs
from jobs import follow, ledger
from jobs.inputs import seeds_text
from jobs.processes import (  # noqa: F401  (squeue_snapshot and the rest importable from here as before)
    NEVER_RUNS,
    TASK_FILE,
    process_start_ticks,
    same_process,
    slurm_reason,
    slurm_state,
    squeue_snapshot,
)

log = logging.getLogger(__name__)


# a run trained as far as it was asked: to schedule.total_steps, or to resources.budget_steps
# (a search trial stopped there by its pruner: pruned)
COMPLETE_STATES = ("finished", "budget", "pruned")


@dataclass(frozen=True)
class RunStatus:
    experiment: str
    seed: int
    state: str
    step: int
    total_steps: int
    newest_checkpoint: int | None
    attempts: str
    job_id: str
    log_age_s: float | None
    steps_per_s: float | None
    eta_s: float | None
    error: str | None
    eval_waiting: int | None = None  # committed checkpoints not yet in RESULTS (evaluation follows)
    eval_mean: float | None = None  # the newest evaluated checkpoint's mean reward
    eval_step: int | None = None


def read_json(path: Path) -> dict[str, Any] | None:
    """A small JSON file of the run folder, or None (with a warning naming it) when it is
    missing, empty, torn or not an object: one bad file must not break status for every run."""
    try:
        value = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        log.warning("%s is unreadable (%s); ignored", path, " ".join(str(e).split())[:120])
        return None
    if not isinstance(value, dict):
        log.warning("%s does not hold a JSON object; ignored", path)
        return None
    return value


def job_info(run: RunFolder) -> dict[str, Any] | None:
    info = read_json(run.job_path)
    if info is not None and not {"cluster", "job_id"} <= info.keys():
        log.warning("%s lacks cluster or job_id; ignored", run.job_path)
        return None
    return info


def live_state(info: dict[str, Any] | None) -> str | None:
    """PENDING/RUNNING/... from the scheduler, or None when the job is not alive."""
    if not info:
        return None
    job_id = str(info["job_id"])
    if info["cluster"] in ("local", "debug"):
        pid = info.get("pid", job_id)
        if not (str(pid).isascii() and str(pid).isdigit()):
            return None
        started = process_start_ticks(int(pid))
        if started is None or ("start_ticks" in info and started != info["start_ticks"]):
            return None  # gone, or its PID now belongs to another process
        return "RUNNING"
    if info["cluster"] == "slurm":
        return slurm_state(job_id)[1]
    return None


def local_processes(
    run: RunFolder, info: dict[str, Any] | None, summary: ledger.Summary | None = None
) -> dict[int, tuple[int, str]]:
    """A local job's own processes alive now, whatever became of its controller (``kill -9``,
    the OOM killer), PID -> (its start ticks, what it is): its task (the shell that waits for a slot under
    MAX_RUNNING, which then becomes the attempt: one PID and start time, through exec) from the
    file that shell writes first, and the run's open attempt from the ledger (its PID and start
    time). Each is checked by its start time, so a reused PID is never taken for it."""
    if not info or info.get("cluster") not in ("local", "debug"):
        return {}
    if summary is None:
        summary = ledger.summarize(ledger.read(run.ledger))
    out: dict[int, tuple[int, str]] = {}
    attempt = summary.open
    if attempt is not None and attempt.get("node") == socket.gethostname():
        pid = attempt.get("pid")
        if same_process(pid, attempt.get("start_ticks"), attempt.get("time")):
            ticks = process_start_ticks(pid)
            if ticks is not None:
                out[pid] = (ticks, f"attempt {attempt.get('attempt')}")
    logs = info.get("logs")
    if isinstance(logs, str) and logs:
        try:
            words = (Path(logs).parent / TASK_FILE).read_text().split()
            pid, ticks = int(words[0]), int(words[1])
        except (OSError, ValueError, IndexError):
            pid = ticks = -1
        if pid not in out and same_process(pid, ticks):
            out[pid] = (ticks, "its task (waiting for a slot, or starting)")
    return out


def run_live_state(run: RunFolder, info: dict[str, Any] | None) -> str | None:
    """:func:`live_state`, or RUNNING for a local job whose controller is gone while its own
    processes (:func:`local_processes`) live on: the run is not free to submit again, and
    cancel must end them."""
    state = live_state(info)
    if state is None and local_processes(run, info):
        return "RUNNING"
    return state


def _open_attempt_killed(run: RunFolder, info: dict[str, Any] | None, summary: ledger.Summary) -> bool:
    """Whether the run's open attempt (a start, no end) is gone: killed (``kill -9``, the OOM
    killer, a node failure) before it could record its end. On this machine by its PID and start
    time; on another node by its SLURM job having left the queue."""
    attempt = summary.open
    if attempt is None:
        return False
    if attempt.get("node") == socket.gethostname():
        gone = not same_process(attempt.get("pid"), attempt.get("start_ticks"), attempt.get("time"))
    elif info is not None and info.get("cluster") == "slurm":
        answered, state = slurm_state(str(attempt.get("job_id")))
        gone = answered and state is None
    else:
        return False
    # it may have recorded its end and exited since the ledger was read
    return gone and ledger.summarize(ledger.read(run.ledger)).open == attempt


def run_status(run: RunFolder) -> RunStatus | None:
    """One run's line; a run folder whose files hold values of the wrong kind is listed as
    ``unreadable`` with the reason, never a crash of the whole table."""
    try:
        return _run_status(run)
    except (TypeError, ValueError, KeyError, AttributeError, OSError) as e:
        return RunStatus(
            run.experiment, -1 if run.seed is None else run.seed, "unreadable",
            0, 0, None, "-", "-", None, None, None,
            f"a file of {run.root} holds a value of the wrong kind ({type(e).__name__}: {e})",
        )  # fmt: skip


def _run_status(run: RunFolder) -> RunStatus | None:
    if not run.spec_path.exists():
        return None
    spec = read_json(run.spec_path)
    try:
        total = int(spec["schedule"]["total_steps"])  # type: ignore[index]
    except (TypeError, KeyError, ValueError):
        return RunStatus(
            run.experiment, -1 if run.seed is None else run.seed, "unreadable", 0, 0, None, "-", "-",
            None, None, None, f"{run.spec_path} is empty, torn or not a spec",
        )  # fmt: skip
    newest, folder, hashed = _newest_checkpoint(run)
    final_error = None
    if folder is not None and newest is not None and newest >= total and not hashed:
        try:  # "finished" as submit and the trainer judge it: the final checkpoint hashed whole
            verify_deep_once(run, folder)
        except ckpt_io.CheckpointError as e:
            final_error = f"the final checkpoint fails verification ({e}); make submit resumes before it"
    progress = read_json(run.progress) or {}
    step = progress.get("step", newest or 0)
    if not isinstance(step, int) or isinstance(step, bool):
        log.warning("%s: step %r is not an integer; ignored", run.progress, step)
        progress, step = {}, newest or 0
    records = ledger.read(run.ledger)
    summary = ledger.summarize(records)
    info = job_info(run)
    controller = live_state(info)
    # a local job whose controller died: its attempt (or slot waiter) may go on alone
    alone = local_processes(run, info, summary) if controller is None else {}
    live = controller or ("RUNNING" if alone else None)
    last = summary.last or {}
    error = final_error
    if newest is not None and newest >= total and final_error is None:
        state = "finished"
    elif last.get("cause") == "failed":
        state, error = "failed", last.get("error")
    elif live is not None:
        requeued = last.get("event") == "end" and last.get("cause") in ("preempted", "timeout", "crash")
        state = "requeued" if (live == "PENDING" and requeued) else live.lower()
    elif info is None:
        state = "not submitted"
    elif last.get("cause") == "budget":
        # stopped at resources.budget_steps: resubmit with a larger one to go on; a search's
        # trial its pruner stopped there is "pruned" (with the rung and the reason)
        pruned = pruned_reason(run, newest)
        state, error = ("pruned", pruned) if pruned else ("budget", error)
    elif ledger.cancelled(records):
        state = "cancelled"  # make cancel: resubmit to go on
    else:
        state = "stopped" if records else "lost"
    # the submit record is written once submitit returns: a local task that took its slot at
    # once may have written its start before it (a start of the same job: not waiting)
    waiting_for_slot = (
        info is not None
        and info["cluster"] == "local"
        and last.get("event") == "submit"
        and not _started_before_its_submit(records)
    )
    if state == "running" and waiting_for_slot:
        state = "queued"  # a local array task waiting for a slot (MAX_RUNNING)
    if state != "failed" and last.get("cause") == "crash":
        error = last.get("error")
    if alone and state in ("running", "queued") and info is not None:
        pid, (_, what) = next(iter(alone.items()))
        error = (
            f"its controller (job {info['job_id']}) is gone: {what} (pid {pid}) goes on alone and "
            "nothing requeues it; make cancel stops it"
        )
    if live == "PENDING" and info is not None and info["cluster"] == "slurm":
        reason = slurm_reason(str(info["job_id"]))
        if reason:
            error = f"the scheduler says {reason}" + (
                f" ({NEVER_RUNS[reason]})" if reason in NEVER_RUNS else ""
            )
    logs = Path(info["logs"]) if info else None
    log_age = time.time() - logs.stat().st_mtime if logs and logs.exists() else None
    sps = progress.get("steps_per_s")
    if not isinstance(sps, int | float) or isinstance(sps, bool):
        sps = None
    target = target_steps(spec, total)
    eta = (target - step) / sps if sps and state in ("running", "requeued", "pending") else None
    eval_waiting, eval_mean, eval_step = _evaluation(run)
    causes = ", ".join(f"{k} {v}" for k, v in sorted(summary.by_cause.items()))
    killed = summary.lost + (live is None and _open_attempt_killed(run, info, summary))
    if killed:
        causes += (", " if causes else "") + f"killed {killed}"
    return RunStatus(
        str(spec.get("name", run.experiment)),
        int(spec.get("seed", -1)),
        state,
        step,
        target,
        newest,
        f"{summary.attempts} ({causes})" if causes else str(summary.attempts),
        str(info["job_id"]) if info else "-",
        log_age,
        sps,
        eta,
        error,
        eval_waiting,
        eval_mean,
        eval_step,
    )


def _verified_cache(run: RunFolder) -> dict[str, Any]:
    try:
        cache = json.loads(run.verified_path.read_text())
    except (OSError, ValueError):
        return {}
    return cache if isinstance(cache, dict) else {}


def _newest_checkpoint(run: RunFolder) -> tuple[int | None, Path | None, bool]:
    """(step, folder, hashed whole) of the newest checkpoint that verifies: the newest folder
    itself when its files are as they were when it was hashed whole (``.verified.json``), else
    what ``latest_verified`` finds (sizes and state.json checked)."""
    dirs = ckpt_io.committed_dirs(run.checkpoints)
    if dirs:
        cached = _verified_cache(run).get(dirs[0].name)
        if cached is not None and cached == ckpt_io.stat_signature(dirs[0]):
            return ckpt_io.step_of_name(dirs[0]), dirs[0], True
    latest = ckpt_io.latest_verified(run.checkpoints, need_replay=False, deep=False)
    return (None, None, False) if latest is None else (latest.step, latest.path, False)


def verify_deep_once(run: RunFolder, folder: Path) -> None:
    """``checkpoint.verify(folder, deep=True)``, remembered in the run folder (``.verified.json``)
    with the files' stat signature: the next status hashes it again only once a file changed.
    Raises CheckpointError as verify does (and forgets it)."""
    cache = _verified_cache(run)
    signature = ckpt_io.stat_signature(folder)
    if cache.get(folder.name) == signature:
        return
    cache.pop(folder.name, None)
    try:
        ckpt_io.verify(folder, deep=True)
    except ckpt_io.CheckpointError:
        _store(run.verified_path, cache)
        raise
    cache[folder.name] = signature
    _store(run.verified_path, cache)


def _store(path: Path, cache: dict[str, Any]) -> None:
    with contextlib.suppress(OSError):  # a read-only run folder: hash again next time
        atomic_write_text(path, json.dumps(cache) + "\n")


def _evaluation(run: RunFolder) -> tuple[int | None, float | None, int | None]:
    """(checkpoints still waiting for the evaluation that follows training, the newest
    evaluated mean reward and its step), from the RESULTS recorded in the run folder, both under
    the run's own protocol (its ``evaluation.*``; rows of another, a one-game ``make analyze``,
    are neither); Nones where nothing is recorded or nothing is evaluated yet."""
    try:
        record = json.loads(run.evaluation_path.read_text())
        results = Path(record["results"])
    except (OSError, ValueError, TypeError, KeyError):
        return None, None, None
    waiting = len(follow.waiting(run, results)) if record.get("follow") is True else None
    part = results / "summary" / f"experiment={run.experiment}" / f"seed={run.seed}"
    own = f"ckpt-*-{follow.own_protocol_id(run)}.parquet"
    files = sorted(part.glob(own)) if part.is_dir() else []
    for path in reversed(files):  # the newest that reads
        try:
            import pyarrow.parquet as pq  # here: make status and submit start without it (0.1 s)

            mean = pq.read_table(path, columns=["reward_mean"]).column(0)[0].as_py()
            return waiting, float(mean), int(path.name.split("-")[1])
        except Exception as e:
            log.warning("%s is unreadable (%s); ignored", path, " ".join(str(e).split())[:120])
    return waiting, None, None


def target_steps(spec: dict[str, Any], total: int) -> int:
    """The steps a spec.json asks for: its ``resources.budget_steps`` below ``total``, else ``total``."""
    budget = (spec.get("resources") or {}).get("budget_steps")
    return budget if isinstance(budget, int) and not isinstance(budget, bool) and budget < total else total


def _started_before_its_submit(records: list[dict[str, Any]]) -> bool:
    """Whether the newest submission's job wrote its start just before it: an attempt started
    since the submission or the attempt end before it (a local job id is a PID: a start of an
    older job of the same id came before an end or another submission)."""
    job_id = records[-1].get("job_id")
    for r in reversed(records[:-1]):
        if r.get("event") in ("submit", "end"):
            return False
        if r.get("event") == "start" and r.get("job_id") == job_id:
            return True
    return False


def pruned_reason(run: RunFolder, newest_step: int | None = None) -> str | None:
    """Why the search's pruner stopped this run's trial (its record in ``RUNS/<search>/trials/``
    says ``pruned``), or None for a run of no search, of a trial not pruned, or one trained on
    since by hand (``newest_step`` past the rung it was pruned at: a budget of the user's)."""
    record = read_json(run.variant_path)
    if not isinstance(record, dict) or not isinstance(record.get("search"), str):
        return None
    folder = run.root.parent.parent / record["search"]
    trial = read_json(folder / "trials" / f"{record.get('trial')}.json")
    if not isinstance(trial, dict) or trial.get("state") != "pruned":
        return None
    rungs = (read_json(folder / "search.json") or {}).get("rungs")
    with contextlib.suppress(TypeError, ValueError, IndexError, KeyError):
        if newest_step is not None and newest_step > int(rungs[int(trial["rung"])]):
            return None
    return f"search {record['search']}: {trial.get('reason', 'pruned')}"


def all_runs(runs_root: Path) -> list[RunFolder]:
    return find_runs(runs_root)


# the sweep table's columns of a seed's state; every state has one (sweep_column)
SWEEP_COLUMNS = ("done", "running", "queued", "failed", "stopped")
# SLURM states (lower case, as run_status passes a live job's on) of a job that holds its node
_STILL_RUNNING = ("running", "requeued", "completing", "configuring", "signaling", "stage_out", "resizing")


def sweep_column(state: str) -> str:
    """Which column of the sweep table counts a seed in ``state``: done (finished, at its
    budget), running, queued (pending, or a local task waiting for its slot), failed (failed,
    lost, unreadable), and stopped for every other state: cancelled, killed or pre-empted and
    not requeued (``stopped``), never submitted, or a scheduler's such as ``suspended``."""
    if state in COMPLETE_STATES:
        return "done"
    if state in _STILL_RUNNING:
        return "running"
    if state in ("queued", "pending"):
        return "queued"
    if state in ("failed", "lost", "unreadable"):
        return "failed"
    return "stopped"


def format_sweep_table(
    statuses: list[RunStatus], cells: list[str], values: dict[str, str] | None = None
) -> str:
    """One line per cell of a sweep: its seeds by state (each seed in one column), the newest
    step, and the mean over its seeds of each one's newest evaluated checkpoint (with how many
    seeds have one); last, the cell's values (``values``: variant -> its overrides, what a name
    made of a digest does not show)."""
    header = ["variant", "seeds", *SWEEP_COLUMNS, "newest step", "eval mean", "eval waiting", "cell"]
    values = values or {}
    rows = [header]
    for cell in cells:
        mine = [s for s in statuses if s.experiment == cell]
        count = dict.fromkeys(SWEEP_COLUMNS, 0)
        for s in mine:
            count[sweep_column(s.state)] += 1
        means = [s.eval_mean for s in mine if s.eval_mean is not None]
        waiting = [s.eval_waiting for s in mine if s.eval_waiting is not None]
        rows.append(
            [
                cell,
                str(len(mine)),
                *(str(count[k]) for k in SWEEP_COLUMNS),
                str(max((s.step for s in mine), default=0)),
                f"{sum(means) / len(means):.1f} ({seeds_text(len(means))})" if means else "-",
                str(sum(waiting)) if waiting else "-",
                values.get(cell, "-"),
            ]
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows)


def format_sweep_progress(statuses: list[RunStatus], cells: list[str]) -> str:
    """The whole sweep's agent steps done of all, and when the rest would be done at the speed
    its running runs train at together now (the same number running at once till the end): what
    a user sizes a multi-hour sweep by, where each run's ETA says only when that run ends."""
    wanted = set(cells)
    mine = [s for s in statuses if s.experiment in wanted]
    # a run stopped at its budget or by a pruner ends where it stopped: that is all of it
    stopped = ("budget", "pruned")
    ends = [min(s.step, s.total_steps) if s.state in stopped else s.total_steps for s in mine]
    total = sum(ends)
    done = sum(
        end if s.state in COMPLETE_STATES else min(s.step, end) for s, end in zip(mine, ends, strict=True)
    )
    line = f"agent steps: {done:,} of {total:,} ({100 * done / total:.0f}%)" if total else "agent steps: -"
    left = total - done
    running = [s for s in mine if s.state == "running" and s.steps_per_s]
    if left and running:
        rate = sum(s.steps_per_s or 0.0 for s in running)
        line += (
            f"; {len(running)} running at {rate:.0f} steps/s together: the other {left:,} in about "
            f"{format_duration(left / rate)} at that speed"
        )
    elif left:
        line += f"; {left:,} left, none running"
    return line


def format_table(statuses: list[RunStatus]) -> str:
    header = [
        "experiment",
        "seed",
        "state",
        "steps",
        "checkpoint",
        "attempts",
        "job",
        "log age",
        "steps/s",
        "ETA",
        "eval",
    ]
    rows = [header]
    for s in statuses:
        rows.append(
            [
                s.experiment,
                str(s.seed),
                s.state,
                f"{s.step}/{s.total_steps}",
                "-" if s.newest_checkpoint is None else str(s.newest_checkpoint),
                s.attempts,
                s.job_id,
                format_duration(s.log_age_s),
                "-" if s.steps_per_s is None else f"{s.steps_per_s:.0f}",
                format_duration(s.eta_s),
                _eval_cell(s),
            ]
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    for s in statuses:
        if s.error:
            lines.append(f"{s.experiment} seed {s.seed}: {s.state}: {s.error}")
    return "\n".join(lines)


def _eval_cell(s: RunStatus) -> str:
    """``18.7@500000, 2 waiting``: the newest evaluated mean at its step, and what waits."""
    text = "-" if s.eval_mean is None else f"{s.eval_mean:.1f}@{s.eval_step}"
    return text + (f", {s.eval_waiting} waiting" if s.eval_waiting else "")


def format_agents_by_games(statuses: list[RunStatus], cells: dict[str, list[str]]) -> str | None:
    """A sweep over ``env.game`` as agents x games (None for any other sweep): a row per agent
    (the cell's other values), a column per game, each entry its seeds done of all and the
    mean over seeds of their newest evaluated checkpoints, with how many seeds and at which
    steps. ``cells``: variant -> its cell's ``key=value`` items, as ``variant.json`` records
    them; a cell whose record is unreadable (no items) is named under the grid, not a reason to
    drop it."""
    grid: dict[str, dict[str, str]] = {}
    games: list[str] = []
    unread = [cell for cell, items in cells.items() if not items]
    for cell, items in cells.items():
        if not items:
            continue
        game = next((i.split("=", 1)[1].strip("\"'") for i in items if i.startswith("env.game=")), None)
        if game is None:
            return None
        agent = " ".join(i for i in items if not i.startswith("env.game=")) or "(the experiment)"
        if game not in games:
            games.append(game)
        mine = [s for s in statuses if s.experiment == cell]
        done = sum(s.state in COMPLETE_STATES for s in mine)
        evaluated = [
            (s.eval_mean, s.eval_step) for s in mine if s.eval_mean is not None and s.eval_step is not None
        ]
        score = ""
        if evaluated:
            means, steps = [m for m, _ in evaluated], [t for _, t in evaluated]
            at = f"{min(steps):,}" if min(steps) == max(steps) else f"{min(steps):,}-{max(steps):,}"
            seeds = f"{len(means)} seed{'' if len(means) == 1 else 's'}"
            score = f", eval {sum(means) / len(means):.1f} ({seeds} at {at})"
        grid.setdefault(agent, {})[game] = f"{done}/{len(mine)} done{score}"
    if not games or (len(games) < 2 and not unread):  # a sweep over one game: no grid to show
        return None
    rows = [["agent", *games]] + [[agent, *(by.get(g, "-") for g in games)] for agent, by in grid.items()]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    if unread:
        lines.append(f"not in the grid (no run folder with a readable variant.json yet): {', '.join(unread)}")
    return "\n".join(lines)
