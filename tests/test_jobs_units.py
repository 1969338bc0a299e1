"""Unit tier (``make test-unit``): the ledger, the status state machine and the sbatch
parameters, each from hand-built inputs, no training and no cluster."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import submitit

from dqn_core.run_folder import RunFolder
from jobs import ledger, status
from jobs.submit import make_executor
from tests.conftest import small_spec

pytestmark = pytest.mark.unit


# -- the ledger ------------------------------------------------------------------------------
def test_attempts_number_up_and_a_start_without_end_counts_as_killed(tmp_path):
    path = tmp_path / "attempts.jsonl"
    ledger.record_submit(path, "11", "slurm")
    assert ledger.start_attempt(path, "11") == 1
    assert ledger.start_attempt(path, "11") == 2  # attempt 1 never ended: killed (kill -9, node)
    ledger.end_attempt(path, 2, "timeout", 500)
    assert ledger.start_attempt(path, "11") == 3
    ledger.end_attempt(path, 3, "crash", 700, "RuntimeError: boom")
    s = ledger.summarize(ledger.read(path))
    assert (s.attempts, s.lost, s.by_cause) == (3, 1, {"timeout": 1, "crash": 1})
    assert (s.crashes_since_submit, s.timeouts_since_submit) == (1, 1)
    assert s.last is not None and s.last["cause"] == "crash" and s.last["step"] == 700
    start = ledger.read(path)[1]
    assert {"node", "pid", "code", "time"} <= start.keys() and start["job_id"] == "11"


def test_a_new_submission_restarts_the_crash_and_timeout_counts_not_the_totals(tmp_path):
    path = tmp_path / "attempts.jsonl"
    ledger.record_submit(path, "1", "local")
    for n in (1, 2):
        ledger.start_attempt(path, "1")
        ledger.end_attempt(path, n, "crash", 10 * n, "x")
    ledger.record_submit(path, "2", "local")
    ledger.start_attempt(path, "2")
    ledger.end_attempt(path, 3, "crash", 30, "x")
    s = ledger.summarize(ledger.read(path))
    assert s.crashes == 3 and s.crashes_since_submit == 1 and s.timeouts_since_submit == 0


def test_a_torn_line_is_skipped_and_never_swallows_the_next_record(tmp_path, caplog):
    path = tmp_path / "attempts.jsonl"
    ledger.start_attempt(path, "7")
    with open(path, "ab") as f:  # a kill in the middle of an append
        f.write(b'{"event": "end", "attempt": 1, "cau')
    assert ledger.start_attempt(path, "7") == 2  # numbered from what is readable
    records = ledger.read(path)
    assert [(r["event"], r["attempt"]) for r in records] == [("start", 1), ("start", 2)]
    assert "torn" in caplog.text
    assert path.read_bytes().count(b"\n") == 3  # the torn line was ended, not glued onto


def test_end_refuses_an_unknown_cause(tmp_path):
    with pytest.raises(AssertionError):
        ledger.end_attempt(tmp_path / "a.jsonl", 1, "exploded", 0)


# -- the status state machine ----------------------------------------------------------------
def _run(tmp_path: Path, total_steps: int = 1000) -> RunFolder:
    spec = small_spec("smoke-ram", schedule__total_steps=total_steps)
    run = RunFolder.of(tmp_path, spec.name, spec.seed)
    run.root.mkdir(parents=True)
    run.spec_path.write_text(spec.to_json())
    return run


def _job(run: RunFolder, **info: object) -> None:
    logs = str(run.root / "job.log")
    run.job_path.write_text(json.dumps({"cluster": "local", "job_id": "1", "logs": logs, **info}))


def _state(run: RunFolder) -> str:
    s = status.run_status(run)
    assert s is not None
    return s.state


def _ticks(pid: int) -> int:
    ticks = status.process_start_ticks(pid)
    assert ticks is not None
    return ticks


def test_status_states_from_the_run_folder(tmp_path, monkeypatch):
    run = _run(tmp_path)
    assert _state(run) == "not submitted"
    _job(run, pid=2**22 + 12345)  # no such process
    assert _state(run) == "lost"  # a job that left no ledger line
    ledger.start_attempt(run.ledger, "1")
    ledger.end_attempt(run.ledger, 1, "preempted", 300)
    assert _state(run) == "stopped"
    me = os.getpid()
    _job(run, pid=me, start_ticks=_ticks(me))
    assert _state(run) == "running"
    _job(run, pid=me, start_ticks=_ticks(me) + 1)  # the PID now names another process
    assert _state(run) == "stopped"
    ledger.start_attempt(run.ledger, "1")
    ledger.end_attempt(run.ledger, 2, "failed", 300, "gave up after 4 crashes")
    s = status.run_status(run)
    assert s is not None and (s.state, s.error) == ("failed", "gave up after 4 crashes")
    assert s.attempts == "2 (failed 1, preempted 1)"


def test_status_requeued_only_for_a_pending_job_whose_last_attempt_ended_interrupted(tmp_path, monkeypatch):
    run = _run(tmp_path)
    _job(run, cluster="slurm", job_id="42")
    monkeypatch.setattr(status, "live_state", lambda info: "PENDING")
    assert _state(run) == "pending"
    ledger.start_attempt(run.ledger, "42")
    ledger.end_attempt(run.ledger, 1, "timeout", 400)
    assert _state(run) == "requeued"
    run.progress.write_text(json.dumps({"step": 400, "steps_per_s": 100.0}))
    s = status.run_status(run)
    assert s is not None and s.eta_s == pytest.approx(6.0)  # (1000 - 400) / 100


def test_a_local_task_that_started_before_its_submit_was_recorded_is_running_not_queued(tmp_path):
    """Seen on a real sweep: the task took its slot at once and wrote its start a moment before
    the submitter wrote the submit record; status called it queued while it trained."""
    run = _run(tmp_path)
    me = os.getpid()
    _job(run, job_id="7", pid=me, start_ticks=_ticks(me))
    ledger.record_submit(run.ledger, "6", "local")
    ledger.start_attempt(run.ledger, "7")
    ledger.record_submit(run.ledger, "7", "local")
    assert _state(run) == "running"
    _job(run, job_id="8", pid=me, start_ticks=_ticks(me))
    ledger.record_submit(run.ledger, "8", "local")  # a later submission still waiting for its slot
    assert _state(run) == "queued"
    ledger.start_attempt(run.ledger, "8")
    ledger.end_attempt(run.ledger, 2, "preempted", 10)
    ledger.record_submit(run.ledger, "8", "local")  # the PID again, another job: waiting
    assert _state(run) == "queued"


def test_status_of_torn_files_is_unreadable_not_a_crash(tmp_path):
    run = _run(tmp_path)
    run.spec_path.write_text('{"schedule": ')
    s = status.run_status(run)
    assert s is not None and s.state == "unreadable" and "spec" in (s.error or "")
    run = _run(tmp_path / "b")
    run.progress.write_text('{"step": "many"}')  # a wrong-typed progress.json: ignored (issue 21)
    s = status.run_status(run)
    assert s is not None and s.state == "not submitted" and s.step == 0


@pytest.mark.parametrize(
    "stdout, stderr, rc, expected",
    [
        ("RUNNING\n", "", 0, (True, "RUNNING")),
        ("", "", 0, (True, None)),  # finished, still in the controller's memory
        ("", "slurm_load_jobs error: Invalid job id specified", 1, (True, None)),  # purged
        ("", "slurm_load_jobs error: Unable to contact slurm controller", 1, (False, None)),
    ],
)
def test_slurm_state_tells_a_job_gone_from_a_squeue_that_did_not_answer(
    tmp_path, monkeypatch, stdout, stderr, rc, expected
):
    """``make submit WAIT=1`` gives up on a gone job after a short grace, but waits out a
    controller that cannot be reached: the two must not look alike."""
    fake = tmp_path / "squeue"
    fake.write_text(f"#!/bin/sh\nprintf '%s' '{stdout}'\nprintf '%s' '{stderr}' >&2\nexit {rc}\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{tmp_path}:{os.environ['PATH']}")
    assert status.slurm_state("42") == expected


def _waiting_on(tmp_path, monkeypatch, answers, result_at_s=None, finished=False):
    """Run WAIT=1's wait loop on a fake clock: squeue answers ``answers(t)``; the result file
    appears at ``result_at_s``. Returns (what the wait said, the fake seconds it took)."""
    import time
    from types import SimpleNamespace

    from jobs import __main__ as cli

    result = tmp_path / "result.pkl"
    run = SimpleNamespace(ledger=tmp_path / "attempts.jsonl")
    ledger.record_submit(run.ledger, "7", "slurm")
    attempt = ledger.start_attempt(run.ledger, "7")
    if finished:
        ledger.end_attempt(run.ledger, attempt, "finished", 100)
    now = [0.0]

    def sleep(dt):
        now[0] += dt
        if result_at_s is not None and now[0] >= result_at_s:
            result.write_bytes(b"x")

    monkeypatch.setattr(time, "monotonic", lambda: now[0])
    monkeypatch.setattr(time, "sleep", sleep)
    monkeypatch.setattr(status, "slurm_state", lambda job_id: answers(now[0]))
    job = SimpleNamespace(job_id="7", paths=SimpleNamespace(result_pickle=result, stderr="err.log"))
    s = SimpleNamespace(job=job, run=run, spec=SimpleNamespace(name="smoke-ram", seed=0))
    return cli._slurm_result_comes(s), now[0]


def test_wait_gives_up_soon_on_a_job_squeue_says_is_gone(tmp_path, monkeypatch, capsys):
    came, waited_s = _waiting_on(tmp_path, monkeypatch, lambda t: (True, None))
    assert not came and 15 <= waited_s <= 20
    assert "left the queue without a result" in capsys.readouterr().err


def test_wait_gives_a_finished_attempt_time_for_its_result_to_show(tmp_path, monkeypatch):
    """A shared filesystem can show the compute node's result file late: when the ledger says
    the attempt finished, the wait gives it the long grace, and the result then counts."""
    came, waited_s = _waiting_on(tmp_path, monkeypatch, lambda t: (True, None), result_at_s=40, finished=True)
    assert came and 40 <= waited_s < 45


def test_wait_times_each_kind_of_answer_anew(tmp_path, monkeypatch, capsys):
    """60 s of no answer, then "gone": the short grace starts at the first answer."""
    came, waited_s = _waiting_on(tmp_path, monkeypatch, lambda t: (t >= 60, None))
    assert not came and 75 <= waited_s <= 80
    assert "left the queue" in capsys.readouterr().err


def test_wait_on_a_squeue_that_never_answers_ends_after_the_long_grace(tmp_path, monkeypatch, capsys):
    came, waited_s = _waiting_on(tmp_path, monkeypatch, lambda t: (False, None))
    assert not came and 90 <= waited_s <= 95
    assert "no answer from squeue" in capsys.readouterr().err


# -- the sbatch parameters (golden values) ----------------------------------------------------
def test_make_executor_writes_the_sbatch_lines_the_spec_asks_for(tmp_path):
    spec = small_spec(
        "smoke-ram",
        resources__partition="gpu",
        resources__account="rl",
        resources__qos="low",
        resources__gpus=2,
        resources__cpus=6,
        resources__mem_gb=20,
        resources__time_limit_min=90,
        resources__warning_lead_s=180,
        resources__extra_sbatch='{constraint = "a100"}',
    )
    executor = make_executor(spec, "slurm", tmp_path / "%j")
    inner = executor._executor  # the SlurmExecutor behind AutoExecutor
    assert isinstance(inner, submitit.SlurmExecutor)
    text = inner._make_submission_file_text("python -c pass", "uid")
    lines = {ln.strip() for ln in text.splitlines() if ln.startswith("#SBATCH")}
    for expected in (
        "#SBATCH --job-name=smoke-ram",
        "#SBATCH --partition=gpu",
        "#SBATCH --account=rl",
        "#SBATCH --qos=low",
        "#SBATCH --gpus-per-node=2",
        "#SBATCH --cpus-per-task=6",
        "#SBATCH --mem=20GB",
        "#SBATCH --time=90",
        "#SBATCH --signal=USR2@180",
        "#SBATCH --requeue",
        "#SBATCH --constraint=a100",
        "#SBATCH --nodes=1",
        "#SBATCH --ntasks-per-node=1",
    ):
        assert expected in lines, (expected, sorted(lines))


def test_make_executor_local_uses_the_spec_lead_and_never_refuses_a_requeue(tmp_path):
    from jobs.submit import SUBMITIT_NEVER_REFUSES

    spec = small_spec("smoke-ram", resources__warning_lead_s=45)
    executor = make_executor(spec, "local", tmp_path)
    assert isinstance(executor, submitit.LocalExecutor)
    assert executor.parameters["signal_delay_s"] == 45
    assert executor.max_num_timeout == SUBMITIT_NEVER_REFUSES


@pytest.mark.parametrize("cluster", ["local", "slurm"])
def test_an_attempt_survives_a_warning_before_any_handler_exists(tmp_path, cluster):
    """A USR2 that reaches an attempt while Python starts (before submitit or the job installs
    a handler) must not kill it: the executor's python command starts with USR2 ignored, and a
    handler installed later still receives the next one."""
    executor = make_executor(small_spec("smoke-ram"), cluster, tmp_path / "%j")
    python = executor.python if cluster == "local" else executor._executor.python
    probe = (
        "import os, signal\n"
        "os.kill(os.getpid(), signal.SIGUSR2)\n"  # before any handler: ignored, not fatal
        "seen = []\n"
        "signal.signal(signal.SIGUSR2, lambda s, f: seen.append(s))\n"
        "os.kill(os.getpid(), signal.SIGUSR2)\n"
        "print('alive', len(seen))\n"
    )
    done = subprocess.run(f"{python} -c {shlex.quote(probe)}", shell=True, capture_output=True, text=True)
    assert done.returncode == 0, (done.returncode, done.stderr)
    assert done.stdout.split() == ["alive", "1"]
    # the plain interpreter, as submitit would start it by default, dies of the same signal
    plain = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert plain.returncode == -signal.SIGUSR2


@pytest.mark.unit
def test_local_jobs_start_interruptible_from_a_process_that_ignores_sigint():
    import signal

    from jobs.executors import interruptible_children

    before = signal.getsignal(signal.SIGINT)
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # as under `nohup make submit ... &`
        interruptible_children()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        signal.signal(signal.SIGINT, handler := (lambda s, f: None))
        interruptible_children()  # a handler of one's own is left alone
        assert signal.getsignal(signal.SIGINT) is handler
    finally:
        signal.signal(signal.SIGINT, before)


@pytest.mark.unit
def test_a_local_job_is_restarted_past_submitits_six_starts(tmp_path):
    """A local run that times out a 7th time is requeued again: submitit's own controller
    restarts a job that asks for a requeue (exit 144) 6 times at most, then ends silently."""
    from jobs.executors import LocalExecutor

    count = tmp_path / "starts"
    executor = LocalExecutor(folder=tmp_path / "submitit")
    executor.update_parameters(timeout_min=1)
    requeue_7_times = (
        f"sh -c 'n=$(cat {count} 2>/dev/null || echo 0); echo $((n + 1)) > {count}; "
        "[ $n -lt 7 ] && exit 144; exit 0'"
    )
    job = executor._submit_command(requeue_7_times)
    job._process.wait(timeout=60)
    assert int(count.read_text()) == 8  # 7 requeues and the start that ended it


def _controller(folder: Path, command: str, timeout_s: int) -> str:
    """``python -m jobs.local_controller`` run on ``command`` as submitit's local executor
    starts it; the task's stderr log, once the controller has ended."""
    env = {**os.environ, "SUBMITIT_LOCAL_NTASKS": "1", "SUBMITIT_LOCAL_COMMAND": command,
           "SUBMITIT_LOCAL_TIMEOUT_S": str(timeout_s), "SUBMITIT_LOCAL_SIGNAL_DELAY_S": "0",
           "SUBMITIT_STDERR_TO_STDOUT": "", "SUBMITIT_LOCAL_WITH_SHELL": ""}  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-m", "jobs.local_controller", str(folder)], env=env)
    assert proc.wait(timeout=60) == 0
    return (folder / f"{proc.pid}_0_log.err").read_text()


@pytest.mark.unit
def test_the_local_controller_records_the_signal_that_killed_its_task(tmp_path):
    """A task killed by a signal records nothing itself: its controller, the parent that reaps
    it, writes the signal into its log, for its own kill (a time limit) too."""
    from jobs.local_controller import KILLED_LINE

    oom = f"{sys.executable} -c 'import os, signal; os.kill(os.getpid(), signal.SIGKILL)'"
    log = _controller(tmp_path / "a", oom, timeout_s=60)
    assert [m.group(2) for m in KILLED_LINE.finditer(log)] == ["SIGKILL"], log
    deaf = "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); time.sleep(60)"
    deaf = f"{sys.executable} -c '{deaf}'"
    log = _controller(tmp_path / "b", deaf, timeout_s=2)  # past its limit, deaf to SIGINT: killed
    found = [m.group(2) for m in KILLED_LINE.finditer(log)]
    assert found == ["SIGKILL (its controller's kill: a time limit or a cancel)"], log


@pytest.mark.unit
def test_a_cancel_waits_for_every_runs_evaluations_at_once_and_kills_the_deaf(tmp_path, monkeypatch):
    """A sweep's cancel signals the evaluations of all its runs, then waits STOP_WAIT_S once (it
    waited once a run: a 12-run sweep with evaluations slow to stop took 12 times as long);
    an evaluation deaf to SIGTERM is killed, and gone when stop returns."""
    import time

    from jobs import follow

    monkeypatch.setattr(follow, "STOP_WAIT_S", 2.0)
    deaf = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print(flush=True)"
    deaf += "; time.sleep(60)"
    runs, procs = [], []
    for name in ("a", "b", "c"):
        run = RunFolder(tmp_path / name)
        run.root.mkdir()
        proc = subprocess.Popen([sys.executable, "-c", deaf], stdout=subprocess.PIPE, text=True)
        proc.stdout.readline()  # its handler is set
        follow.remember(run, {"cluster": "local", "pid": proc.pid})
        runs.append(run)
        procs.append(proc)
    start = time.monotonic()
    stopped = follow.stop(runs)
    took_s = time.monotonic() - start
    assert stopped == {run.root: [f"evaluation (pid {p.pid})"] for run, p in zip(runs, procs, strict=True)}
    assert [p.wait(timeout=5) for p in procs] == [-signal.SIGKILL] * 3
    assert took_s < 2 * follow.STOP_WAIT_S, took_s  # once, not once a run (3 x 2 s)
