"""Evaluation that follows training: each committed checkpoint starts an evaluation of the run.

The training attempt only *starts* it, as a command (``python -m analysis follow ...``) in a
process or job of its own: on SLURM a job with ``evaluation.resources`` (CPU only by default),
never inside the training job's allocation; locally a detached process in a session of its
own at the lowest CPU priority (``jobs.lowest_cpu``: nice 19, SCHED_IDLE, and its session's
autogroup at nice 19, without which nice does nothing against another session). Nothing here
can fail or slow training: every error is logged and swallowed. The command is idempotent (a
checkpoint already in the tables is skipped) and one at a time per run (a lock): a start while
another evaluation runs leaves the new checkpoint to that one, and an evaluation lost to a kill
is redone by the next start, the last one at the end of the attempt.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from dqn_core import checkpoint as ckpt_io
from dqn_core.protocol import Protocol
from dqn_core.run_folder import RunFolder
from jobs.executors import submit_command
from jobs.processes import process_start_ticks, same_process, slurm_state
from jobs.spec import EvaluationSpec, ExperimentSpec

log = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parents[1]


def record_of(run: RunFolder) -> dict[str, Any] | None:
    """``evaluation.json`` when it asks for evaluation to follow, else None."""
    try:
        record = json.loads(run.evaluation_path.read_text())
    except (OSError, ValueError):
        return None
    if (
        not isinstance(record, dict)
        or record.get("follow") is not True
        or not isinstance(record.get("results"), str)
    ):
        return None
    return record


def command(spec: ExperimentSpec, runs_root: str, results: str) -> list[str]:
    """The evaluation of one run, as the analysis stage's own command line."""
    e = spec.evaluation
    return [
        sys.executable, "-m", "analysis", "follow", "--exp", spec.name, "--seed", str(spec.seed),
        "--runs", str(Path(runs_root).resolve()), "--results", results,
        "--episodes", str(e.episodes), "--max-episode-steps", str(e.max_episode_steps),
    ]  # fmt: skip


def lowest_cpu(cmd: list[str]) -> list[str]:
    """``cmd`` at the lowest CPU priority (``python -m jobs.lowest_cpu``: nice 19, SCHED_IDLE and
    its session's autogroup at nice 19, so that it yields to training in another session too),
    to be started in a session of its own."""
    return [sys.executable, "-m", "jobs.lowest_cpu", *cmd]


def search_of(run: RunFolder, runs_root: str) -> Path | None:
    """The folder of the search the run is a trial of (its ``variant.json`` names it), or None."""
    try:
        record = json.loads(run.variant_path.read_text())
    except (OSError, ValueError):
        return None
    name = record.get("search") if isinstance(record, dict) else None
    return Path(runs_root).resolve() / name if isinstance(name, str) and name else None


def trial_command(cmd: list[str], run: RunFolder, runs_root: str, search: Path, lowest: bool) -> list[str]:
    """``cmd`` followed by its search's decision (``python -m jobs.trial_evaluation``), the
    evaluation at the lowest CPU priority where ``lowest`` (locally), the decision never."""
    return [
        sys.executable, "-m", "jobs.trial_evaluation", "--search-folder", str(search),
        "--runs", str(Path(runs_root).resolve()), "--exp", run.experiment, "--seed", str(run.seed),
        *(["--lowest"] if lowest else []), "--", *cmd,
    ]  # fmt: skip


def spawn_local(cmd: list[str], log_file: Path, lowest: bool = True) -> subprocess.Popen:
    """Start ``cmd`` on this machine as the evaluation is started: detached, in a session of
    its own, at the lowest CPU priority (unless ``cmd`` lowers what it starts itself), its
    output appended to ``log_file``."""
    log_file.parent.mkdir(parents=True, exist_ok=True)
    with open(log_file, "ab") as out:
        return subprocess.Popen(
            lowest_cpu(cmd) if lowest else cmd,
            cwd=REPO,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=out,
            # outlives this attempt (a cancel of it is not ours), and a session of its own is
            # an autogroup of its own, which jobs.lowest_cpu lowers to nice 19
            start_new_session=True,
        )


def start(spec: ExperimentSpec, run: RunFolder, runs_root: str, cluster: str) -> str | None:
    """Start the evaluation that follows training, if the run folder asks for it; returns
    what was started (a job id or a PID) or None. Never raises."""
    try:
        record = record_of(run)
        if record is None:
            return None
        cmd = command(spec, runs_root, record["results"])
        if cluster != "slurm":  # the machine's evaluations share a slot per core
            cmd.append("--machine-slots")
        search = search_of(run, runs_root)
        if search is not None:  # a search's trial: its decision follows its evaluation
            cmd = trial_command(cmd, run, runs_root, search, lowest=cluster != "slurm")
        if cluster == "slurm":
            job_id, _ = submit_command(
                cmd, spec, run.logs / "evaluation", f"eval-{spec.name}-{spec.seed}", wait=False,
                resources=spec.evaluation.resources,
            )  # fmt: skip
            log.info("evaluation of %s seed %d submitted as SLURM job %s", spec.name, spec.seed, job_id)
            remember(run, {"cluster": "slurm", "job_id": job_id})
            return job_id
        proc = spawn_local(cmd, run.logs / "evaluation.log", lowest=search is None)
        log.info("evaluation of %s seed %d started (pid %d)", spec.name, spec.seed, proc.pid)
        remember(run, {"cluster": "local", "pid": proc.pid})
        return str(proc.pid)
    except Exception as e:
        log.warning("evaluation of %s seed %d not started: %s", spec.name, spec.seed, e)
        return None


def own_protocol_id(run: RunFolder, evaluation: EvaluationSpec | None = None) -> str:
    """The protocol id of the run's own evaluation: ``evaluation`` (or the ``evaluation.*`` of
    its spec.json) as :func:`command` passes it to ``python -m analysis follow``, which names
    its tables by it. Raises ValueError for a spec.json that does not read (status: unreadable)."""
    if evaluation is None:
        spec = json.loads(run.spec_path.read_text())
        section = spec.get("evaluation") if isinstance(spec, dict) else None
        evaluation = EvaluationSpec.model_validate(section or {})
    return Protocol(episodes=evaluation.episodes, max_episode_steps=evaluation.max_episode_steps).protocol_id


def waiting(run: RunFolder, results: str | Path, evaluation: EvaluationSpec | None = None) -> list[int]:
    """The committed checkpoints of ``run`` with no summary row under ``results`` yet under the
    run's own protocol (:func:`own_protocol_id`; rows of another protocol, a one-game ``make
    analyze``, are not its evaluation): a cheap look at file names, for status and resubmits."""
    suffix = f"-{own_protocol_id(run, evaluation)}.parquet"
    name, seed = run.experiment, run.seed
    part = Path(results) / "summary" / f"experiment={name}" / f"seed={seed}"
    done = {p.name.split("-")[1] for p in part.glob(f"ckpt-*{suffix}")} if part.is_dir() else set()
    corrupt = read_unverifiable(run)
    steps = []
    for d in ckpt_io.committed_dirs(run.checkpoints):
        step = ckpt_io.step_of_name(d)
        if step is not None and f"{step:010d}" not in done and (d / ckpt_io.MANIFEST).exists():
            if d.name in corrupt and corrupt[d.name] == checkpoint_signature(d):
                continue  # failed verification (the evaluation could not move it aside yet)
            steps.append(step)
    return sorted(steps)


def read_unverifiable(run: RunFolder) -> dict[str, Any]:
    """``.unverifiable.json``: the checkpoints the evaluation found failing verification and
    could not move aside (an attempt held the run), by folder name, with their files' stat
    signature then ({} when there is none, or it does not read)."""
    try:
        value = json.loads(run.unverifiable_path.read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def checkpoint_signature(folder: Path) -> list[list[Any]]:
    """Every file of a checkpoint folder with its size, mtime, ctime and inode (as ``make
    status`` remembers a hashed checkpoint): a checkpoint rewritten since is another one."""
    return ckpt_io.stat_signature(folder)


def started_path(run: RunFolder) -> Path:
    """Every evaluation started for the run, one JSON line each (a SLURM job id, or a PID with
    its start time): what ``make cancel`` stops."""
    return run.root / "evaluation-jobs.jsonl"


def remember(run: RunFolder, entry: dict[str, Any]) -> None:
    """Add a started evaluation (its job id, or its PID with its start time) to the run's ledger."""
    if entry["cluster"] == "local":
        entry["start_ticks"] = process_start_ticks(entry["pid"])
    with open(started_path(run), "a") as f:
        f.write(json.dumps(entry) + "\n")


STOP_WAIT_S = 30.0  # for stopped evaluations to end before they are killed
KILL_WAIT_S = 10.0  # for killed ones to be gone


def stop(runs: list[RunFolder]) -> dict[Path, list[str]]:
    """Stop the runs' evaluations that still run or wait (``make cancel``): SLURM jobs by
    ``scancel``, local processes by SIGTERM (SIGKILL after ``STOP_WAIT_S``), each checked by its
    start time, so a reused PID is never signalled. Every run's are signalled first, then all
    are waited for at once: a sweep's cancel waits ``STOP_WAIT_S`` once, not once a run. Tables
    appear whole, so nothing partial is left; what they did not finish waits for the next
    start. Returns what was stopped, by run folder."""
    stopped: dict[Path, list[str]] = {}
    local: list[dict[str, Any]] = []
    for run in runs:
        stopped[run.root] = []
        for entry in _evaluations_started(run):
            if entry.get("cluster") == "slurm" and slurm_state(str(entry.get("job_id")))[1] is not None:
                subprocess.run(["scancel", str(entry["job_id"])], check=False)
                stopped[run.root].append(f"evaluation job {entry['job_id']}")
            elif entry.get("cluster") == "local" and signal_process(
                entry.get("pid"), entry.get("start_ticks"), signal.SIGTERM
            ):
                local.append(entry)
                stopped[run.root].append(f"evaluation (pid {entry['pid']})")
    for entry in _still_running(local, STOP_WAIT_S):
        signal_process(entry["pid"], entry["start_ticks"], signal.SIGKILL)
    _still_running(local, KILL_WAIT_S)  # returned once they are gone: nothing runs on
    return stopped


def _still_running(entries: list[dict[str, Any]], within_s: float) -> list[dict[str, Any]]:
    """The local evaluations of ``entries`` still running after up to ``within_s``."""
    deadline = time.monotonic() + within_s
    while (entries := [e for e in entries if same_process(e["pid"], e["start_ticks"])]) and (
        time.monotonic() < deadline
    ):
        time.sleep(0.1)
    return entries


def _evaluations_started(run: RunFolder) -> list[dict[str, Any]]:
    """The entries of the run's evaluation ledger, each once (a line torn by a kill skipped)."""
    try:
        lines = started_path(run).read_text().splitlines()
    except OSError:
        return []
    entries: list[dict[str, Any]] = []
    for line in lines:
        try:
            entry = json.loads(line)
        except ValueError:
            continue  # torn by a kill mid-write
        if isinstance(entry, dict) and entry not in entries:
            entries.append(entry)
    return entries


def signal_process(pid: Any, start_ticks: Any, sig: int) -> bool:
    """Send ``sig`` to process ``pid`` only if it is still the one that started at
    ``start_ticks`` (through a pidfd where the system has them, so the PID cannot be taken over
    between the check and the signal); True when it was sent."""
    if not isinstance(start_ticks, int) or not same_process(pid, start_ticks):
        return False
    try:
        fd = os.pidfd_open(pid)
    except (AttributeError, OSError):
        fd = None
    try:
        if fd is not None and not same_process(pid, start_ticks):  # the fd holds the one checked
            return False
        if fd is not None:
            signal.pidfd_send_signal(fd, sig)
        else:
            os.kill(pid, sig)
        return True
    except (ProcessLookupError, PermissionError):
        return False
    finally:
        if fd is not None:
            os.close(fd)
