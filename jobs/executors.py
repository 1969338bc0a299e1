"""``spec.resources`` -> a submitit executor, and one command submitted as a SLURM job: the one
place that knows submitit's parameter names and SLURM's options.

Below the training job (:mod:`jobs.job`) and the evaluation that follows it (:mod:`jobs.follow`),
which both submit through it; it imports neither.
"""

from __future__ import annotations

import contextlib
import shlex
import signal
import sys
from pathlib import Path
from typing import Any

import submitit

from jobs.processes import TASK_FILE
from jobs.spec import ExperimentSpec

SUBMITIT_NEVER_REFUSES = 1_000_000  # submitit's timeout countdown; ours is resources.max_timeouts


def warning_signal() -> int:
    """The signal submitit's sbatch line ``--signal=USR2@lead`` names (USR2 by default)."""
    return submitit.JobEnvironment._usr_sig()


def python_ignoring_early_warnings() -> str:
    """The command that starts an attempt's Python with the warning signal ignored.

    Python's default for USR2 is to die, and neither submitit's handler nor ours exists
    until submitit has loaded the job's pickle (seconds, with torch): a warning (or a
    pre-emption's USR2) in that window killed the attempt for good, with no requeue and no
    ledger record. An ignored signal stays ignored through exec, until a handler replaces it;
    a warning ignored so early is covered by the SIGTERM checkpoint at the time limit."""
    return _python_command()


def _python_command(slots: Path | None = None, max_running: int = 0, job_folder: Path | None = None) -> str:
    """:func:`python_ignoring_early_warnings`; with ``slots``, the attempt first waits for one
    of ``max_running`` slot locks in that folder (``flock``, held by the attempt's Python through
    exec, dropped by the kernel when it ends): a local sweep trains at most that many at once.
    With ``job_folder`` (a local executor's folder, ``%j`` for the job id), the shell first
    writes its PID and start time there (``task.pid``): the waiter, then the attempt in its
    place, is found (and cancelled) even when its controller is gone."""
    name = signal.Signals(warning_signal()).name.removeprefix("SIG")
    start = 'exec "$0" "$@"'
    if job_folder is not None:
        where = '"$SUBMITIT_LOCAL_JOB_ID"'.join(shlex.quote(part) for part in str(job_folder).split("%j"))
        record = f"echo \"$$ $(cut -d' ' -f22 /proc/$$/stat)\" > {where}/{TASK_FILE}"
        start = f'[ -n "$SUBMITIT_LOCAL_JOB_ID" ] && ({record}) 2>/dev/null; {start}'
    if slots is not None:
        slot = f"{shlex.quote(str(slots))}/slot-$i"
        start = start.removesuffix('exec "$0" "$@"') + (
            f"while :; do i=0; while [ $i -lt {max_running} ]; do exec 9>{slot}; "
            f'flock -n 9 && exec "$0" "$@"; i=$((i+1)); done; sleep 5; done'
        )
    script = f'trap "" {name}; {start}'
    return f"sh -c {shlex.quote(script)} {shlex.quote(sys.executable)}"


SUBMITIT_CONTROLLER = "submitit.local._local"  # what submitit starts a local job's controller as
OUR_CONTROLLER = "jobs.local_controller"


class LocalExecutor(submitit.LocalExecutor):
    """submitit's local executor whose job controller is :mod:`jobs.local_controller`: the same
    controller, without submitit's cap of 6 starts (a timeout's requeue past it was dropped).
    Everything else (the controller's environment, its job id, the logs) is submitit's own."""

    def _submit_command(self, command: str) -> Any:
        import submitit.local.local as local

        real = local.subprocess

        class _Popen:  # only the controller's command line changes, only in this call
            @staticmethod
            def Popen(cmd: Any, *args: Any, **kwargs: Any) -> Any:
                if not (isinstance(cmd, list) and cmd[1:3] == ["-m", SUBMITIT_CONTROLLER]):
                    why = f"submitit starts its local controller as {cmd!r}, not as -m {SUBMITIT_CONTROLLER}"
                    raise RuntimeError(why)
                return real.Popen([cmd[0], "-m", OUR_CONTROLLER, *cmd[3:]], *args, **kwargs)

        local.subprocess = _Popen  # type: ignore[assignment]
        try:
            return super()._submit_command(command)
        finally:
            local.subprocess = real


def interruptible_children() -> None:
    """Undo an ignored SIGINT before local jobs start: a process started from a background
    shell (``nohup make submit ... &``) ignores SIGINT, every child inherits that, and the
    local controller, which ``make cancel`` stops by SIGINT while its task waits for a slot,
    could then never be stopped. A handler of Python's is reset to the default in a child."""
    with contextlib.suppress(ValueError):  # not the main thread: nothing to undo from here
        if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
            signal.signal(signal.SIGINT, signal.default_int_handler)


def make_executor(
    spec: ExperimentSpec,
    cluster: str,
    folder: Path,
    max_running: int | None = None,
    resources: Any = None,
) -> submitit.Executor:
    """Map ``spec.resources`` (or ``resources``: the evaluation's) onto submitit's parameters
    for ``cluster``; ``max_running``: an array's throttle (SLURM's ``%N``, locally slot locks)."""
    r = spec.resources if resources is None else resources
    executor: submitit.Executor
    # the job decides timeout or pre-emption and caps timeouts (resources.max_timeouts) itself,
    # from the ledger: submitit's own countdown must never refuse a requeue first
    slots = None
    if cluster == "local" and max_running:
        slots = folder.parent / "slots"
        slots.mkdir(parents=True, exist_ok=True)
    python = _python_command(slots, max_running or 0, folder if cluster == "local" else None)
    if cluster == "local":  # the local executor itself: AutoExecutor hides its timeout options
        interruptible_children()
        executor = LocalExecutor(folder=folder, max_num_timeout=SUBMITIT_NEVER_REFUSES, python=python)
    else:
        executor = submitit.AutoExecutor(
            folder=folder,
            cluster=cluster,
            slurm_max_num_timeout=SUBMITIT_NEVER_REFUSES,
            slurm_python=python,
        )
    params: dict[str, Any] = {
        "name": f"{spec.name}",
        "timeout_min": r.time_limit_min,
        "cpus_per_task": r.cpus,
        "mem_gb": r.mem_gb,
        "tasks_per_node": 1,
        "nodes": 1,
    }
    if cluster == "local":
        params["signal_delay_s"] = getattr(r, "warning_lead_s", 30)  # else submitit's 30 s
    if cluster == "slurm":
        if max_running:
            params["slurm_array_parallelism"] = max_running
        if r.gpus:
            params["gpus_per_node"] = r.gpus
        params["slurm_signal_delay_s"] = getattr(r, "warning_lead_s", 30)
        if r.partition:
            params["slurm_partition"] = r.partition
        if r.account:
            params["slurm_account"] = r.account
        if r.qos:
            params["slurm_qos"] = r.qos
        params["slurm_additional_parameters"] = {"requeue": True, **getattr(r, "extra_sbatch", {})}
    executor.update_parameters(**params)
    return executor


def submit_command(
    command: list[str], spec: ExperimentSpec, log_dir: Path, name: str, wait: bool, resources: Any = None
) -> tuple[str, str]:
    """Run ``command`` as one SLURM job with ``spec``'s resources (or ``resources``; requeued
    like a training job), logs under ``log_dir``; returns (job id, log path). ``wait``: until
    it ends."""
    executor = make_executor(spec, "slurm", log_dir / "%j", resources=resources)
    executor.update_parameters(name=name)
    job = executor.submit(submitit.helpers.CommandFunction(command, cwd=str(Path.cwd())))
    if wait:
        job.result()
    return str(job.job_id), str(job.paths.stdout)
