"""Audit items 2, 11 and 29, through the real CLI and real processes: a local attempt (or a task
waiting for a slot) whose controller was killed is still the run's, and make cancel ends it; an
attempt killed with -9 counts as killed at once; cancel stops the run's evaluations, starts none
for the checkpoint it caused, and that checkpoint is evaluated when the run is resubmitted."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jobs.status import process_start_ticks
from tests.helpers import ROOT, kill_processes_under, ledger, processes_under, progress_step, wait_for

pytestmark = pytest.mark.slow

# a smoke-ram run far longer than any test waits for, a checkpoint every 1,000 steps
LONG = "schedule.total_steps=200000 checkpoint.dense_until_steps=200000 schedule.log_every_steps=100"


def jobs_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "jobs", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(autouse=True)
def _kill_what_the_test_left(tmp_path):
    """A failing test must not leave training behind on a 2-core machine."""
    yield
    kill_processes_under(tmp_path)


def cells(status_out: str, experiment: str) -> list[str]:
    """The status table's cells of one run's row (columns are two or more spaces apart)."""
    import re

    line = next(ln for ln in status_out.splitlines() if ln.startswith(f"{experiment} "))
    return re.split(r"\s{2,}", line.strip())


def controller(run: Path) -> int:
    return int(json.loads((run / "job.json").read_text())["job_id"])


def kill_and_wait(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)
    wait_for(lambda: process_start_ticks(pid) is None, 30, f"process {pid} to end")


def test_an_attempt_whose_controller_was_killed_is_running_and_cancel_ends_it(tmp_path):
    """Item 2: with its submitit controller killed, the attempt trained on while status said
    `stopped`, cancel said "no live job" and a resubmit said the folder was in use."""
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    out = jobs_cli(
        "submit", "--exp", "smoke-ram", "--cluster", "local", "--runs", str(runs), "--overrides", LONG
    )
    assert out.returncode == 0, out.stdout + out.stderr
    wait_for(lambda: progress_step(run) >= 600, 180, "the attempt to train")
    kill_and_wait(controller(run))  # as the OOM killer would
    before = progress_step(run)
    status = jobs_cli("status", "--runs", str(runs))
    assert cells(status.stdout, "smoke-ram")[2] == "running", status.stdout
    assert f"its controller (job {controller(run)}) is gone: attempt 1" in status.stdout
    wait_for(lambda: progress_step(run) > before, 60, "the orphaned attempt to go on training")
    again = jobs_cli(
        "submit", "--exp", "smoke-ram", "--cluster", "local", "--runs", str(runs), "--overrides", LONG
    )
    assert again.returncode == 2 and "is already running as job" in again.stderr, again.stderr
    assert "make cancel EXP=smoke-ram SEED=0" in again.stderr

    cancel = jobs_cli("cancel", "--exp", "smoke-ram", "--runs", str(runs))
    assert cancel.returncode == 0, cancel.stdout + cancel.stderr
    assert "asked attempt 1" in cancel.stdout and "checkpoint and stop" in cancel.stdout, cancel.stdout
    assert "cancelled job" in cancel.stdout and "no live job" not in cancel.stdout
    assert processes_under(tmp_path) == {}  # cancel returns once the attempt has ended
    events = [(r["event"], r.get("cause")) for r in ledger(run)]
    assert events == [("submit", None), ("start", None), ("cancel", None), ("end", "cancelled")], events
    status = jobs_cli("status", "--runs", str(runs)).stdout
    assert cells(status, "smoke-ram")[2] == "cancelled" and cells(status, "smoke-ram")[5] == "1 (cancelled 1)"


def test_a_local_attempt_killed_with_sigkill_counts_as_killed_at_once(tmp_path):
    """Item 11: an attempt killed with -9 showed attempts `1`, never `killed 1`, until another
    attempt started."""
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    out = jobs_cli(
        "submit", "--exp", "smoke-ram", "--cluster", "local", "--runs", str(runs), "--overrides", LONG
    )
    assert out.returncode == 0, out.stdout + out.stderr
    wait_for(lambda: progress_step(run) >= 600, 180, "the attempt to train")
    kill_and_wait(next(r["pid"] for r in ledger(run) if r["event"] == "start"))
    wait_for(lambda: processes_under(tmp_path) == {}, 30, "its controller to end")
    status = jobs_cli("status", "--runs", str(runs)).stdout
    assert cells(status, "smoke-ram")[2] == "stopped", status
    assert cells(status, "smoke-ram")[5] == "1 (killed 1)", status


def test_a_queued_task_whose_controller_was_killed_is_queued_and_cancel_stops_it_untrained(tmp_path):
    """Item 2: a sweep task waiting for a slot (MAX_RUNNING) whose controller was killed took
    the slot when it freed and trained, though status said `stopped` and cancel passed it by."""
    runs = tmp_path / "runs"
    out = jobs_cli(
        "submit", "--exp", "smoke-ram", "--cluster", "local", "--runs", str(runs), "--seeds", "0",
        "--sweep", "agent.gamma=0.99,0.9", "--max-running", "1", "--overrides", LONG,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    a, b = (runs / f"smoke-ram.gamma{g}" / "seed-0" for g in ("0.99", "0.9"))
    wait_for(lambda: max(progress_step(a), progress_step(b)) >= 600, 180, "one of the two to train")
    training, queued = (a, b) if progress_step(a) >= 600 else (b, a)
    assert [r["event"] for r in ledger(queued)] == ["submit"]
    kill_and_wait(controller(queued))
    status = jobs_cli("status", "--runs", str(runs)).stdout
    assert cells(status, queued.parent.name)[2] == "queued", status
    assert cells(status, training.parent.name)[2] == "running", status

    cancel = jobs_cli("cancel", "--runs", str(runs), "--sweep", "smoke-ram.sweep-gamma")
    assert cancel.returncode == 0, cancel.stdout + cancel.stderr
    said = {ln.split(":")[0]: ln for ln in cancel.stdout.splitlines() if "cancelled job" in ln}
    assert "stopped its task" in said[str(queued)], cancel.stdout
    assert "attempt 1 checkpointed at step" in said[str(training)], cancel.stdout
    assert processes_under(tmp_path) == {}
    time.sleep(8)  # longer than a slot waiter's poll: a survivor would have taken the freed slot
    assert processes_under(tmp_path) == {}
    assert [r["event"] for r in ledger(queued)] == ["submit", "cancel"]  # it never started
    status = jobs_cli("status", "--runs", str(runs)).stdout
    assert cells(status, queued.parent.name)[2] == "cancelled", status


def test_cancel_stops_the_evaluations_and_the_checkpoint_it_caused_is_evaluated_on_resubmit(tmp_path):
    """Item 29: after make cancel, the checkpoint the cancelled attempt wrote on its way out
    started an evaluation nobody asked for, and the evaluations running went on."""
    runs, results = tmp_path / "runs", tmp_path / "results"
    run = runs / "smoke-ram" / "seed-0"
    base = ["--exp", "smoke-ram", "--cluster", "local", "--runs", str(runs), "--results", str(results)]
    slow_eval = "evaluation.episodes=30 evaluation.max_episode_steps=3000"
    out = jobs_cli("submit", *base, "--follow", "1", "--overrides", f"{LONG} {slow_eval}")
    assert out.returncode == 0, out.stdout + out.stderr

    def evaluating() -> list[int]:
        return [p for p, cmd in processes_under(tmp_path).items() if "analysis follow" in cmd]

    wait_for(lambda: bool(evaluating()), 240, "the evaluation of the first checkpoint to run")
    cancel = jobs_cli("cancel", "--exp", "smoke-ram", "--runs", str(runs))
    assert cancel.returncode == 0, cancel.stdout + cancel.stderr
    assert "stopped evaluation (pid" in cancel.stdout, cancel.stdout
    end = [r for r in ledger(run) if r["event"] == "end"]
    assert [r["cause"] for r in end] == ["cancelled"]
    step = end[0]["step"]
    assert processes_under(tmp_path) == {}, processes_under(tmp_path)
    time.sleep(5)
    assert processes_under(tmp_path) == {}  # nothing started behind the user's back
    summary = results / "summary" / "experiment=smoke-ram" / "seed=0"
    assert not list(summary.glob(f"ckpt-{step:010d}-*.parquet"))

    # the resubmit's attempt evaluates what waits as it starts, before it trains on (at the
    # lowest CPU priority that evaluation may starve on a busy machine: it is seen started)
    quick = "evaluation.episodes=1 evaluation.max_episode_steps=200"
    budget = f"resources.budget_steps={(step // 1000 + 1) * 1000}"
    again = jobs_cli("submit", *base, "--follow", "1", "--overrides", f"{LONG} {quick} {budget}")
    assert again.returncode == 0, again.stdout + again.stderr
    wait_for(lambda: bool(evaluating()), 120, "the resubmit's evaluation of what the cancel left")
    log = Path(json.loads((run / "job.json").read_text())["logs"]).read_text()
    said = [line for line in log.splitlines() if "wait for evaluation since the cancel: evaluating" in line]
    assert said and re.search(rf"[\[ ]{step}\]", said[-1]), log  # by the attempt's start, for the cancel's
    assert [r["event"] for r in ledger(run)][-2:] == ["submit", "start"]
    cancel = jobs_cli("cancel", "--exp", "smoke-ram", "--runs", str(runs))
    assert cancel.returncode == 0 and "stopped evaluation (pid" in cancel.stdout, cancel.stdout
    assert processes_under(tmp_path) == {}
