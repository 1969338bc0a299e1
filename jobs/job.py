"""The submitit callable: opens the run folder, records the attempt, trains, and requeues.

It carries only the spec. Every kind of restart (pre-emption, timeout, node failure, crash
retry, a manual resubmit) resumes the same way: from the run folder's newest checkpoint.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

import submitit
from pydantic import BaseModel

from dqn_core import checkpoint as ckpt_io
from dqn_core.metrics import atomic_write_text
from dqn_core.run_folder import RunBusy, RunFolder
from jobs import follow, ledger
from jobs.executors import warning_signal
from jobs.processes import process_start_ticks
from jobs.spec import ExperimentSpec

log = logging.getLogger("jobs.job")

_RETRY = "retry"  # a local crash within resources.max_failures: the next attempt, in this process
LOCK_WAIT_S = 120.0  # how long a new attempt waits for one still writing its last checkpoint


class InjectedFault(RuntimeError):
    """The crash that ``spec.fault`` asked for."""


class RunFailed(RuntimeError):
    """The run gave up: it crashed more often than ``resources.max_failures`` allows."""


class TrainingJob:
    """Pickled by submitit and unpickled by every attempt, maybe months and many code changes
    later: it holds the spec as JSON text, so a field added since reads as its default."""

    def __init__(self, spec: ExperimentSpec, runs_root: str) -> None:
        self.spec_json = spec.to_json()
        self.runs_root = runs_root

    @property
    def spec(self) -> ExperimentSpec:
        return ExperimentSpec.model_validate_json(self.spec_json)

    def __setstate__(self, state: dict[str, Any]) -> None:
        if "spec" in state:  # pickled before the spec travelled as JSON: a model object
            state["spec_json"] = json.dumps(_plain(state.pop("spec")))
        self.__dict__.update(state)

    def __call__(self) -> str:
        _setup_logging()
        # the signal handlers first: a warning or SIGTERM that comes while the attempt waits
        # for the lock or starts up is kept, and acted on after the first step
        started_s = time.monotonic()
        warned, terminated = threading.Event(), threading.Event()
        forward = _intercept_warning_signal(warned)
        _checkpoint_on_sigterm(warned, terminated)
        try:
            env: submitit.JobEnvironment | None = submitit.JobEnvironment()
        except RuntimeError:  # called outside any submitit job (a test, one's own script)
            env = None
        run = RunFolder.of(self.runs_root, self.spec.name, self.spec.seed)
        if env is not None and env.activated() and ledger.cancelled(ledger.read(run.ledger), str(env.job_id)):
            log.info("job %s was cancelled (make cancel) before it started: nothing touched", env.job_id)
            return "cancelled"
        try:
            # one attempt per run folder; a requeued attempt may find its predecessor still
            # writing its last checkpoint, so it waits a little before giving up
            with run.exclusive(wait_s=LOCK_WAIT_S):
                _claim_job_json(run, env)
                # a retry stays in this process, whose time limit runs on: started_s is kept
                while (outcome := self._attempt(run, started_s, warned, terminated, forward)) == _RETRY:
                    pass
                return outcome
        except RunBusy as e:
            log.error("not started, nothing touched: %s", e)
            return "busy"

    def _attempt(
        self,
        run: RunFolder,
        started_s: float,
        warned: threading.Event,
        terminated: threading.Event,
        forward: Any,
    ) -> str:
        import torch  # here, not at the top: submitting a thousand runs never loads torch

        from dqn_core.trainer import train

        spec = self.spec
        env = submitit.JobEnvironment()
        job_id = env.job_id if env.activated() else "debug"
        if env.activated() and env.cluster == "local":
            _drop_pattern_folder(env.paths.folder)
        cluster = env.cluster if env.activated() else "debug"

        def cancelled() -> bool:  # make cancel records its cancel before it sends a signal
            return env.activated() and ledger.cancelled(ledger.read(run.ledger), str(job_id))

        records = ledger.read(run.ledger)
        if cancelled():  # a cancel while this job waited for the lock, or before a crash retry
            log.info("job %s was cancelled (make cancel): no attempt starts", job_id)
            return "cancelled"
        attempt = ledger.start_attempt(run.ledger, job_id)
        log.info("attempt %d of %s seed %d (job %s) in %s", attempt, spec.name, spec.seed, job_id, run.root)
        if ledger.cancel_since_start(records):  # what the cancelled attempt wrote on its way out
            _evaluate_what_waits(spec, run, self.runs_root, cluster)
        crashes_before = ledger.summarize(ledger.read(run.ledger)).crashes

        budget = spec.resources.budget_steps
        newest = _newest_step(run)
        if budget is not None and newest is not None and newest >= budget:
            log.info("%s seed %d is at its budget (step %d >= %d)", spec.name, spec.seed, newest, budget)
            ledger.end_attempt(run.ledger, attempt, "budget", newest)
            return "budget"

        def should_stop(step: int) -> bool:
            fault = spec.fault
            if step == fault.crash_at_step and crashes_before < fault.crash_attempts:
                raise InjectedFault(f"injected crash at step {step} (fault.crash_at_step)")
            return warned.is_set() or (budget is not None and step >= budget)

        def evaluate(step: int) -> None:  # a committed checkpoint: its evaluation follows
            if cancelled():  # the checkpoint a cancel asked for: its resubmit evaluates it
                log.info("step %d is not evaluated now: the run is cancelled; a resubmit evaluates it", step)
                return
            follow.start(spec, run, self.runs_root, cluster)

        try:
            outcome = train(
                spec, run, should_stop=should_stop, threads=spec.resources.cpus, on_checkpoint=evaluate
            )
        except Exception as e:
            if not cancelled():
                follow.start(spec, run, self.runs_root, cluster)  # what was committed before the crash
            step = _newest_step(run)
            error = f"{type(e).__name__}: {e}"
            ledger.end_attempt(run.ledger, attempt, "crash", step, error)
            crashes = ledger.summarize(ledger.read(run.ledger)).crashes_since_submit
            log.error("attempt %d crashed at checkpoint step %s:\n%s", attempt, step, traceback.format_exc())
            # CLUSTER=debug runs in the submitting process: nothing can requeue it
            requeueable = env.activated() and env.cluster != "debug"
            if crashes <= spec.resources.max_failures and requeueable:
                # locally, retry in this process (no new Python and torch to start), unless
                # CUDA was in use (a sticky CUDA error needs a fresh process)
                if env.cluster == "local" and not torch.cuda.is_initialized():
                    log.info("crash %d of %d allowed: retrying", crashes, spec.resources.max_failures)
                    return _RETRY
                log.info("crash %d of %d allowed: requeueing", crashes, spec.resources.max_failures)
                _requeue_now(env)
                sys.exit(-1)
            if crashes <= spec.resources.max_failures:  # debug: stop, and say how to go on
                raise RunFailed(
                    f"{spec.name} seed {spec.seed} crashed (CLUSTER=debug does not requeue; submit "
                    f"again to resume from the newest checkpoint): {error}"
                ) from e
            ledger.end_attempt(
                run.ledger, attempt, "failed", step, f"gave up after {crashes} crashes; last: {error}"
            )
            raise RunFailed(
                f"{spec.name} seed {spec.seed} failed after {crashes} crashes since it was submitted; "
                f"last: {error}"
            ) from e
        if outcome.status == "already_finished":  # a resubmit: evaluate what is still waiting
            follow.start(spec, run, self.runs_root, cluster)
        at_budget = budget is not None and outcome.step >= budget
        if outcome.status == "stopped" and at_budget and not warned.is_set():
            ledger.end_attempt(run.ledger, attempt, "budget", outcome.step)
            log.info("stopped at the budget of %d steps (resources.budget_steps)", budget)
            return "budget"
        if outcome.status == "stopped" and terminated.is_set() and cancelled():
            ledger.end_attempt(run.ledger, attempt, "cancelled", outcome.step)
            log.info("cancelled (make cancel): stopped at step %d with a full checkpoint", outcome.step)
            return "cancelled"
        if outcome.status == "stopped" and terminated.is_set():
            # SLURM pre-empts (and scancel ends) with SIGTERM, then SIGKILL after GraceTime;
            # SLURM itself requeues a pre-empted job, so no requeue of ours (nor of a cancel)
            ledger.end_attempt(run.ledger, attempt, "preempted", outcome.step, "SIGTERM")
            return "stopped"
        if outcome.status == "stopped":
            timed_out = _near_time_limit(spec, time.monotonic() - started_s)
            ledger.end_attempt(run.ledger, attempt, "timeout" if timed_out else "preempted", outcome.step)
            timeouts = ledger.summarize(ledger.read(run.ledger)).timeouts_since_submit
            if timed_out and timeouts > spec.resources.max_timeouts:
                cap = spec.resources.max_timeouts
                why = f"gave up after {timeouts} timeouts (resources.max_timeouts={cap})"
                ledger.end_attempt(run.ledger, attempt, "failed", outcome.step, why)
                raise RunFailed(f"{spec.name} seed {spec.seed} {why}; submit again to go on")
            forward()  # submitit's own handler: checkpoint() -> requeue -> exit
            return "stopped"
        ledger.end_attempt(run.ledger, attempt, outcome.status, outcome.step)
        return outcome.status

    def checkpoint(self, *args: Any, **kwargs: Any) -> submitit.helpers.DelayedSubmission:
        """State lives in the run folder, so the next attempt is just this job again."""
        return submitit.helpers.DelayedSubmission(TrainingJob(self.spec, self.runs_root))


def _evaluate_what_waits(spec: ExperimentSpec, run: RunFolder, runs_root: str, cluster: str) -> None:
    """The evaluation that follows training, for the checkpoints that wait for it: after a
    cancel, which stopped the run's evaluations and started none for the checkpoint it caused."""
    record = follow.record_of(run)
    try:
        waiting = record is not None and follow.waiting(run, record["results"])
    except OSError as e:
        log.warning("which checkpoints wait for evaluation is unknown: %s", e)
        waiting = False
    if waiting:
        log.info("checkpoints %s wait for evaluation since the cancel: evaluating them", waiting)
        follow.start(spec, run, runs_root, cluster)


def _drop_pattern_folder(job_folder: Path) -> None:
    """submitit's local controller creates the executor's folder pattern itself, literally and
    empty (``logs/%j`` beside ``logs/<job id>``), before each start: clear it away."""
    with contextlib.suppress(OSError):
        (job_folder.parent / "%j").rmdir()


# Two private submitit calls, used nowhere else (pinned by tests/test_slurm.py: its warning and
# crash-recovery tests fail if submitit renames them): the signal its sbatch scripts ask SLURM
# to send before the time limit (jobs.executors.warning_signal, beside the executor that asks for
# it), and, here, its own "scontrol requeue" of the running job.
def _requeue_now(env: submitit.JobEnvironment) -> None:
    """Requeue this SLURM job (``scontrol requeue``) before exiting after a crash."""
    env._requeue(0)


def _intercept_warning_signal(warned: threading.Event) -> Any:
    """Replace submitit's warning-signal handler (which would requeue mid-step) by one that
    asks the trainer to finish its step and write a full checkpoint; returns a function that
    then hands over to submitit's handler."""
    sig = warning_signal()
    original = signal.getsignal(sig)

    def on_warning(signum: int, frame: Any) -> None:
        log.warning("warning signal %s: checkpointing after this step", signal.Signals(signum).name)
        warned.set()

    signal.signal(sig, on_warning)

    def forward() -> None:
        if callable(original):
            original(sig, None)

    return forward


def _plain(value: Any) -> Any:
    """A pydantic model unpickled from older code (its ``__dict__`` lacks newer fields) as
    plain data, which validation then completes with the defaults."""
    if hasattr(value, "__pydantic_fields_set__") or isinstance(value, BaseModel):
        return {k: _plain(v) for k, v in value.__dict__.items()}
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _checkpoint_on_sigterm(warned: threading.Event, terminated: threading.Event) -> None:
    """SIGTERM (SLURM's pre-emption and scancel, a local kill) finishes the step and writes a
    full checkpoint, as the warning signal does: without it up to a checkpoint interval is lost."""

    def on_term(signum: int, frame: Any) -> None:
        log.warning("SIGTERM: checkpointing after this step, then exiting")
        terminated.set()
        warned.set()

    signal.signal(signal.SIGTERM, on_term)


def _claim_job_json(run: RunFolder, env: submitit.JobEnvironment | None) -> None:
    """The attempt that holds the run folder's lock is the one ``job.json`` names: two submits
    of one run at the same instant both wrote it, and the one that loses the lock exits, so
    status and cancel must know the winner (they knew whichever submit wrote last)."""
    if env is None or not env.activated() or env.cluster not in ("local", "slurm"):
        return
    try:
        info = json.loads(run.job_path.read_text())
    except (OSError, ValueError):
        info = None
    job_id = str(env.job_id)
    if isinstance(info, dict) and str(info.get("job_id")) == job_id:
        return
    claimed: dict[str, Any] = {"cluster": env.cluster, "job_id": job_id, "logs": str(env.paths.stdout)}
    if env.cluster == "local":  # a local job's id is its controller's PID
        claimed["start_ticks"] = process_start_ticks(int(job_id)) if job_id.isdigit() else None
    log.warning("job.json named job %s; this attempt (job %s) holds the run: it names this one now",
                (info or {}).get("job_id"), job_id)  # fmt: skip
    atomic_write_text(run.job_path, json.dumps(claimed) + "\n")


def _near_time_limit(spec: ExperimentSpec, elapsed_s: float) -> bool:
    """Whether a warning signal means the time limit (else a pre-emption). On SLURM from the
    job's own end time (``squeue %e``, which a pre-emption does not move close); elsewhere, or
    when SLURM cannot be asked, from this attempt's elapsed time. Either way "close" means
    within the warning lead plus a minute of slack for the signal's delivery."""
    lead_s = spec.resources.warning_lead_s + 60
    job_id = os.environ.get("SLURM_JOB_ID")
    if job_id:
        try:
            out = subprocess.run(
                ["squeue", "-h", "-j", job_id, "-o", "%e"], capture_output=True, text=True, timeout=20
            )
            end = datetime.datetime.fromisoformat(out.stdout.strip())
            return (end - datetime.datetime.now()).total_seconds() <= lead_s
        except (OSError, subprocess.TimeoutExpired, ValueError):
            pass
    return elapsed_s >= spec.resources.time_limit_min * 60 - lead_s


def _newest_step(run: RunFolder) -> int | None:
    """The newest committed checkpoint's step (its manifest and sizes checked): a folder that
    never committed, or a stray ``step-old``, is none. Never raises: the crash handler calls
    it before the ledger record."""
    try:
        latest = ckpt_io.latest_verified(run.checkpoints, need_replay=False, deep=False)
    except Exception as e:  # the crash must be recorded whatever this finds
        log.warning("the newest checkpoint's step is unknown: %s", e)
        return None
    return None if latest is None else latest.step


def _setup_logging() -> None:
    root = logging.getLogger()
    if not any(getattr(h, "_dqn", False) for h in root.handlers):
        handler = logging.StreamHandler(sys.stdout)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        handler._dqn = True  # type: ignore[attr-defined]
        root.addHandler(handler)
        root.setLevel(logging.INFO)
