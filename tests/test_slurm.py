"""Against the real one-node SLURM of `make slurm-up` (CI starts it): pre-emption warnings,
node-failure requeues, crash retries and their caps, through `make submit CLUSTER=slurm`."""

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from dqn_core.run_folder import RunFolder
from dqn_core.trainer import train
from jobs.catalogue import load_experiment, parse_overrides
from jobs.job import warning_signal
from tests.helpers import final_weights, ledger, make, progress_step, same_weights, wait_for


def _slurm_up() -> bool:
    if shutil.which("sinfo") is None:
        return False
    out = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    return out.returncode == 0 and any(s in out.stdout for s in ("idle", "mixed", "alloc"))


if not _slurm_up():
    if os.environ.get("REQUIRE_SLURM") == "1":
        raise RuntimeError("REQUIRE_SLURM=1 but no SLURM cluster answers: run `make slurm-up`")
    pytest.skip("no SLURM here (make slurm-up starts one)", allow_module_level=True)

pytestmark = [pytest.mark.slurm, pytest.mark.slow]


@pytest.fixture(autouse=True)
def _cancel_what_the_test_left(tmp_path):
    """A test that fails mid-way leaves its job queued or running: on a one-node cluster it
    would hold the node, and every later test would time out behind it. Only jobs whose
    batch script lies in this test's folder are cancelled."""
    yield
    for _ in range(60):  # again: a job may submit another (evaluation follows training)
        out = subprocess.run(["squeue", "-h", "-r", "-o", "%i|%T|%o"], capture_output=True, text=True)
        rows = [line.split("|", 2) for line in out.stdout.splitlines() if line.count("|") >= 2]
        mine = [jid for jid, state, script in rows
                if script.startswith(f"{tmp_path}/") and state != "COMPLETING"]  # fmt: skip
        if out.returncode == 0 and not mine:
            return  # a COMPLETING job has ended: SLURM runs its epilog, it holds nothing new
        if mine:
            subprocess.run(["scancel", *mine], check=False)
        time.sleep(1)
    pytest.fail(f"jobs of this test still queued after scancel (squeue: {out.returncode}): {mine}")


LONG = (
    "schedule.total_steps=12000 checkpoint.dense_every_steps=2000 checkpoint.dense_until_steps=12000 "
    "checkpoint.sparse_every_steps=2000 schedule.log_every_steps=100"
)


def submit(runs, overrides: str = "", wait: bool = False):
    args = ["submit", "EXP=smoke-ram", "CLUSTER=slurm", f"RUNS={runs}", f"OVERRIDES={overrides}"]
    out = make(*args, *(["WAIT=1"] if wait else []), timeout=600)
    assert "Traceback" not in out.stdout, out.stdout
    return out


def job_id(run) -> str:
    return json.loads((run / "job.json").read_text())["job_id"]


def ends(run) -> list[str]:
    return [r["cause"] for r in ledger(run) if r["event"] == "end"]


def test_smoke_job_finishes_on_slurm(tmp_path):
    out = submit(tmp_path / "runs", wait=True)
    assert out.returncode == 0 and "smoke-ram seed 0: finished" in out.stdout
    assert ends(tmp_path / "runs" / "smoke-ram" / "seed-0") == ["finished"]


def test_two_preemption_warnings_lose_nothing_and_change_nothing(tmp_path):
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    submit(runs, LONG)
    for n, at_step in enumerate((2500, 6500), start=1):
        wait_for(lambda s=at_step: progress_step(run) >= s, 240, f"step {at_step}")
        subprocess.run(["scancel", "--signal=USR2", job_id(run)], check=True)
        wait_for(lambda n=n: ends(run).count("preempted") == n, 60, f"pre-emption {n} in the ledger")
    wait_for(lambda: ends(run)[-1:] == ["finished"], 400, "the run to finish")
    assert ends(run) == ["preempted", "preempted", "finished"]
    steps = [r["step"] for r in ledger(run) if r["event"] == "end"]
    assert steps[0] >= 2500 and steps[1] >= 6500  # each warning checkpointed where it stood
    spec = load_experiment("smoke-ram", overrides=parse_overrides(LONG))
    reference = RunFolder.of(tmp_path / "ref", spec.name, 0)
    train(spec, reference)
    assert same_weights(final_weights(reference.root, 12000), final_weights(run, 12000))
    status = make("status", f"RUNS={runs}").stdout
    assert "finished" in status and "preempted 2" in status


def test_node_failure_requeue_resumes_from_the_checkpoint(tmp_path):
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    submit(runs, LONG)
    wait_for(lambda: progress_step(run) >= 4500, 240, "step 4500")
    subprocess.run(["scontrol", "requeue", job_id(run)], check=True)  # no USR2 warning: only SIGTERM
    wait_for(lambda: ends(run)[-1:] == ["finished"], 400, "the run to finish")
    starts = [r for r in ledger(run) if r["event"] == "start"]
    assert len(starts) == 2 and ends(run) == ["preempted", "finished"]
    first_end = next(r for r in ledger(run) if r["event"] == "end")
    assert first_end["error"] == "SIGTERM"  # issue 10 item 9: SIGTERM writes a full checkpoint
    log = (run / "logs" / job_id(run) / f"{job_id(run)}_0_log.out").read_text()
    resumed = [int(x.split("at step ")[1]) for x in log.splitlines() if "resumed from" in x]
    assert resumed == [first_end["step"]] and first_end["step"] >= 4500  # nothing redone
    assert "preempted 1" in make("status", f"RUNS={runs}").stdout


def test_a_job_that_always_crashes_stops_after_max_failures(tmp_path):
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    out = submit(runs, "fault.crash_at_step=1200 fault.crash_attempts=99 resources.max_failures=1", wait=True)
    assert out.returncode != 0 and "failed after 2 crashes" in out.stderr
    assert ends(run) == ["crash", "crash", "failed"]
    status = make("status", f"RUNS={runs}").stdout
    assert "failed" in status and "injected crash at step 1200" in status


def test_a_job_that_crashes_once_recovers(tmp_path):
    runs = tmp_path / "runs"
    out = submit(runs, "fault.crash_at_step=1200 fault.crash_attempts=1", wait=True)
    assert out.returncode == 0, out.stdout + out.stderr
    assert ends(runs / "smoke-ram" / "seed-0") == ["crash", "finished"]


def test_seeds_make_one_job_array_with_a_run_folder_each(tmp_path):
    runs = tmp_path / "runs"
    out = make("submit", "EXP=smoke-ram", "CLUSTER=slurm", "SEEDS=0-1", "WAIT=1", f"RUNS={runs}", timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    ids = [json.loads((runs / "smoke-ram" / f"seed-{s}" / "job.json").read_text())["job_id"] for s in (0, 1)]
    assert ids[0].split("_")[0] == ids[1].split("_")[0] and ids[0] != ids[1]  # one array, two tasks
    for s in (0, 1):
        assert ends(runs / "smoke-ram" / f"seed-{s}") == ["finished"]
        assert json.loads((runs / "smoke-ram" / f"seed-{s}" / "spec.json").read_text())["seed"] == s


def test_a_spec_the_cluster_cannot_run_is_refused_before_submission(tmp_path):
    runs = tmp_path / "runs"
    out = make(
        "submit", "EXP=smoke-ram", "CLUSTER=slurm", f"RUNS={runs}", "OVERRIDES=resources.partition=gpu-huge"
    )
    assert out.returncode != 0 and "resources.partition: 'gpu-huge' is not a partition" in out.stderr
    assert "sinfo lists: debug" in out.stderr
    out = make(
        "submit",
        "EXP=smoke-ram",
        "CLUSTER=slurm",
        f"RUNS={runs}",
        "OVERRIDES=resources.time_limit_min=1 resources.warning_lead_s=120",
    )
    assert out.returncode != 0 and "resources.time_limit_min (1 min) must be longer" in out.stderr
    assert not runs.exists()


def test_an_interval_the_time_limit_cannot_reach_is_refused(tmp_path):
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    run.mkdir(parents=True)
    (run / "progress.json").write_text(
        json.dumps({"step": 1000, "steps_per_s": 1.0})
    )  # a slow earlier attempt
    out = make(
        "submit", "EXP=smoke-ram", "CLUSTER=slurm", f"RUNS={runs}", "OVERRIDES=resources.time_limit_min=5"
    )
    assert out.returncode != 0 and "a checkpoint interval of 1000 steps takes 17 min" in out.stderr
    assert sorted(p.name for p in run.iterdir()) == ["progress.json"]


def test_analysis_runs_as_a_slurm_job(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    assert submit(runs, wait=True).returncode == 0
    out = make(
        "analyze",
        "EXP=smoke-ram",
        "CLUSTER=slurm",
        "WAIT=1",
        f"RUNS={runs}",
        f"RESULTS={results}",
        "EPISODES=4",
        "MAX_EPISODE_STEPS=2000",
        timeout=600,
    )
    assert out.returncode == 0 and "submitted analysis job" in out.stdout, out.stdout + out.stderr
    import pyarrow.dataset as ds

    assert ds.dataset(results / "summary", partitioning="hive").to_table().num_rows == 3


def test_a_job_sbatch_refuses_leaves_nothing_behind(tmp_path):
    runs = tmp_path / "runs"
    out = make(
        "submit", "EXP=smoke-ram", "CLUSTER=slurm", f"RUNS={runs}",
        "OVERRIDES=resources.extra_sbatch.constraint=no-such-feature",
    )  # fmt: skip
    assert out.returncode != 0 and "slurm refused the job" in out.stderr and "Traceback" not in out.stderr
    assert not runs.exists()


@pytest.mark.parametrize(
    "overrides, refusal",
    [
        ("resources.cpus=1000", "resources.cpus: 1000 CPUs per job, but the nodes of partition 'debug' have"),
        ("resources.mem_gb=100000", "resources.mem_gb: 100000 GiB per job, but the nodes of partition"),
        ("resources.gpus=1", "resources.gpus: 1 GPUs per job, but the nodes of partition 'debug' have none"),
    ],
)  # fmt: skip
def test_a_job_no_node_can_run_is_refused_not_left_pending(tmp_path, overrides, refusal):
    """Issue 21 item 23: such a job was queued and left pending for good (PartitionConfig)."""
    runs = tmp_path / "runs"
    out = make("submit", "EXP=smoke-ram", "CLUSTER=slurm", f"RUNS={runs}", f"OVERRIDES={overrides}")
    assert out.returncode == 2 and refusal in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert not runs.exists()


def test_wait_returns_when_the_job_dies_without_a_result(tmp_path):
    """Issue 10 item 15: WAIT=1 waited forever for a job killed without a result (no sacct)."""
    import sys

    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    cmd = [sys.executable, "-m", "jobs", "submit", "--exp", "smoke-ram", "--cluster", "slurm", "--wait"]
    args = ["--runs", str(runs), "--overrides", LONG]
    waiter = subprocess.Popen(cmd + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: progress_step(run) >= 200, 120, "the job to run")
    attempt_pid = next(r["pid"] for r in ledger(run) if r["event"] == "start")
    os.kill(attempt_pid, 9)  # as the OOM killer does: no signal handler, no result
    t = time.monotonic()
    _, err = waiter.communicate(timeout=300)
    assert waiter.returncode == 1 and "left the queue without a result" in err, err
    assert time.monotonic() - t < 60  # squeue answered: a short grace, not the 90 s for no answer


def _starting_python(run: Path) -> tuple[int, int] | None:
    """The ignored and caught signal masks (/proc SigIgn, SigCgt) of the attempt's process once
    ``sh`` has exec'd Python (its argv is ``python -u -m submitit.core._submit <run>/logs/..``);
    None before. This one-node cluster's tasks run on this machine."""
    for proc in Path("/proc").iterdir():
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
            folder = argv[4] if len(argv) > 4 else b""
            ours = argv[1:4] == [b"-u", b"-m", b"submitit.core._submit"]
            if not ours or not folder.startswith(f"{run}/logs/".encode()):
                continue  # not the attempt (srun's and sh's argv hold the same words, later on)
            fields = dict(
                line.split(":\t", 1) for line in (proc / "status").read_text().splitlines() if ":\t" in line
            )
            return int(fields["SigIgn"], 16), int(fields["SigCgt"], 16)
        except (OSError, ValueError, KeyError):
            continue
    return None


def _what_the_job_shows(run: Path, jid: str) -> str:
    def out(*cmd: str) -> str:
        return subprocess.run(cmd, capture_output=True, text=True).stdout.strip()

    logs = sorted(run.glob("logs/*/*_log.err"))
    return "\n".join([
        f"ledger: {[(r['event'], r.get('cause')) for r in ledger(run)]}",
        f"squeue: {out('squeue', '-h', '-j', jid, '-o', '%i %T %r')}",
        f"sacct: {out('sacct', '-n', '-X', '-j', jid, '-o', 'JobID,State,ExitCode')}",
        *(f"{p.name}: ...{p.read_text()[-1500:]}" for p in logs[-2:]),
    ])  # fmt: skip


def test_a_warning_while_the_attempt_starts_does_not_kill_it(tmp_path):
    """Issue 10 item 9: a USR2 that reached an attempt while Python was still starting (no
    handler yet: the default action kills) ended the run for good, with no requeue.

    The warning is sent once ``sh`` has exec'd Python, whose /proc status, read just before,
    shows USR2 ignored (the trap) and no handler yet: the seconds of imports this is about.
    The milliseconds of ``sh``'s own start, before its ``trap``, stay unprotected; a real
    warning comes its lead time before the limit (the spec keeps that lead below the limit),
    so never then, but a signal sent the moment the job step appears in squeue could land
    there, and made this test flaky."""
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    submit(runs)
    jid = job_id(run)
    masks: list[tuple[int, int]] = []

    def python_started() -> bool:
        got = _starting_python(run)
        masks[:] = [] if got is None else [got]
        return got is not None

    details = lambda: _what_the_job_shows(run, jid)  # noqa: E731
    wait_for(python_started, 120, "the attempt's Python to start", poll_s=0.02, details=details)
    subprocess.run(["scancel", "--signal=USR2", jid], check=True)
    ignored, caught = masks[0]
    usr2 = 1 << (warning_signal() - 1)
    assert not caught & usr2, "Python was found only after its handler was installed"
    assert ignored & usr2, "the attempt's Python starts with the warning signal's default (death)"
    # killed, the job would leave the queue with no ledger end at all
    wait_for(lambda: ends(run)[-1:] == ["finished"], 300, "the run to finish", details=details)


def test_evaluation_follows_training_in_jobs_of_its_own_and_redoes_a_killed_one(tmp_path):
    """Issue 22: a run with 3 checkpoints ends with 3 evaluated summaries and nobody ran make
    analyze; each evaluation is a SLURM job of its own (CPU only), and one killed with kill -9
    while it plays a checkpoint's games leaves no table of it, which a later one then writes."""
    import glob
    import signal

    import pyarrow.parquet as pq

    runs, results = tmp_path / "runs", tmp_path / "results"
    run = runs / "smoke-ram" / "seed-0"
    overrides = (
        "resources.cpus=1 evaluation.resources.cpus=1 evaluation.resources.mem_gb=2 "
        "evaluation.episodes=40 evaluation.max_episode_steps=3000"
    )
    out = make(
        "submit", "EXP=smoke-ram", "CLUSTER=slurm", f"RUNS={runs}", f"RESULTS={results}",
        "EVAL_FOLLOW=1", f"OVERRIDES={overrides}", timeout=600,
    )  # fmt: skip
    assert out.returncode == 0 and "evaluation: each checkpoint" in out.stdout, out.stdout + out.stderr
    part = results / "summary" / "experiment=smoke-ram" / "seed=0"

    def playing_first() -> list[int]:  # an evaluation playing step 1000's games, no table yet
        logs = glob.glob(str(run / "logs" / "evaluation" / "*" / "*_log.err"))
        if not any("step 1000 (1/" in Path(p).read_text(errors="replace") for p in logs):
            return []
        if list(part.glob("ckpt-0000001000-*.parquet")):
            return []
        pattern = "analysis follow --exp smoke-ram"
        found = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True)
        return [int(p) for p in found.stdout.split()] if found.returncode == 0 else []

    wait_for(lambda: bool(playing_first()), 300, "an evaluation playing the first checkpoint")
    for pid in playing_first():
        os.kill(pid, signal.SIGKILL)
    time.sleep(1)
    assert not list(part.glob("ckpt-0000001000-*.parquet"))  # no partial table of it
    wait_for(lambda: ends(run)[-1:] == ["finished"], 400, "the training run to finish")
    wait_for(lambda: len(list(part.glob("ckpt-*.parquet"))) == 3, 300, "3 evaluated summaries")
    steps = sorted(int(p.name.split("-")[1]) for p in part.glob("ckpt-*.parquet"))
    assert steps == [1000, 2000, 3000]
    for p in (results / "episodes").rglob("ckpt-*.parquet"):
        assert pq.read_table(p).num_rows == 40  # whole tables only
    assert not list(results.rglob(".tmp-*"))
    eval_jobs = {Path(p).name for p in glob.glob(str(run / "logs" / "evaluation" / "*")) if Path(p).is_dir()}
    assert len(eval_jobs) >= 3 and job_id(run) not in eval_jobs  # jobs of their own
    status = make("status", f"RUNS={runs}").stdout
    assert "@3000" in status and "waiting" not in status, status


def test_a_sweep_larger_than_one_array_is_refused_before_anything_is_written(tmp_path):
    """Audit: 11 cells x 100 seeds reached sbatch after every run folder was written, and its
    refusal blamed resources.*; the cluster's MaxArraySize is asked first."""
    limit = subprocess.run(["scontrol", "show", "config"], capture_output=True, text=True).stdout
    max_array = int(next(ln.split("=")[1] for ln in limit.splitlines() if ln.startswith("MaxArraySize")))
    seeds = max_array // 10 + 1  # 11 cells of that many seeds: more than one array holds
    values = ",".join(str(500 + 10 * k) for k in range(11))
    out = make(
        "submit", "EXP=smoke-ram", "CLUSTER=slurm", f"RUNS={tmp_path / 'runs'}", f"SEEDS=0-{seeds - 1}",
        f"SWEEP=schedule.target_update_every={values}", timeout=300,
    )  # fmt: skip
    assert out.returncode != 0 and f"MaxArraySize ({max_array})" in out.stderr, out.stdout + out.stderr
    assert "Traceback" not in out.stderr and not (tmp_path / "runs").exists()


def _queued_under(folder: Path) -> list[str]:
    """Ids of the queued or running jobs whose batch script lies under ``folder``."""
    out = subprocess.run(["squeue", "-h", "-r", "-o", "%i|%o"], capture_output=True, text=True)
    return [jid for jid, _, script in (line.partition("|") for line in out.stdout.splitlines())
            if script.startswith(f"{folder}/")]  # fmt: skip


def _status_line(runs: Path) -> str:
    status = make("status", f"RUNS={runs}").stdout
    return next(ln for ln in status.splitlines() if ln.startswith("smoke-ram "))


def test_make_cancel_of_a_running_job_is_a_cancel_not_a_preemption(tmp_path):
    """Audit item 28: make cancel of a running job ended its attempt with ledger cause
    `preempted` (status `preempted 1`); a cancel is recorded as one, in the ledger before the
    signal, and shown as `cancelled`."""
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    assert submit(runs, LONG).returncode == 0
    jid = job_id(run)
    wait_for(lambda: progress_step(run) >= 600, 300, "the job to train")
    out = make("cancel", "EXP=smoke-ram", f"RUNS={runs}", timeout=300)
    assert out.returncode == 0 and f"cancelled job {jid}" in out.stdout, out.stdout + out.stderr
    gone_on_return = _queued_under(tmp_path) == []
    wait_for(lambda: _queued_under(tmp_path) == [], 60, "the cancelled job to leave the queue")
    events = [(r["event"], r.get("cause")) for r in ledger(run)]
    assert events == [("submit", None), ("start", None), ("cancel", None), ("end", "cancelled")], events
    assert gone_on_return  # cancel returns once the job has left the queue
    assert f"attempt 1 checkpointed at step {ledger(run)[-1]['step']}" in out.stdout
    line = _status_line(runs)
    assert " cancelled " in line and "1 (cancelled 1)" in line and "preempted" not in line, line


def test_make_cancel_stops_the_runs_evaluation_jobs_and_its_checkpoint_is_evaluated_on_resubmit(tmp_path):
    """Audit item 29: after make cancel, the checkpoint the cancelled attempt wrote on its way
    out started an evaluation job nobody asked for. Cancel stops the run's evaluation jobs,
    starts none, says what it stopped; the resubmit evaluates that checkpoint."""
    runs, results = tmp_path / "runs", tmp_path / "results"
    run = runs / "smoke-ram" / "seed-0"
    evaluations = run / "logs" / "evaluation"
    fit = "resources.cpus=1 evaluation.resources.cpus=1 evaluation.resources.mem_gb=2"
    args = ["submit", "EXP=smoke-ram", "CLUSTER=slurm", f"RUNS={runs}", f"RESULTS={results}", "EVAL_FOLLOW=1"]
    slow_eval = "evaluation.episodes=30 evaluation.max_episode_steps=3000"
    out = make(*args, f"OVERRIDES={LONG} {fit} {slow_eval}", timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    wait_for(lambda: bool(_queued_under(evaluations)), 300, "an evaluation job in the queue")
    cancel = make("cancel", "EXP=smoke-ram", f"RUNS={runs}", timeout=300)
    assert cancel.returncode == 0 and "stopped evaluation job" in cancel.stdout, cancel.stdout + cancel.stderr
    started = sorted(p.name for p in evaluations.iterdir())
    wait_for(lambda: _queued_under(tmp_path) == [], 60, "the cancelled jobs to leave the queue")
    time.sleep(10)
    assert _queued_under(tmp_path) == [] and sorted(p.name for p in evaluations.iterdir()) == started
    step = ledger(run)[-1]["step"]
    assert ledger(run)[-1]["cause"] == "cancelled"
    summary = results / "summary" / "experiment=smoke-ram" / "seed=0"
    assert not list(summary.glob(f"ckpt-{step:010d}-*.parquet"))

    budget = f"resources.budget_steps={step // 1000 * 1000 + 1000}"  # to the next checkpoint
    quick = f"evaluation.episodes=1 evaluation.max_episode_steps=200 {budget}"
    again = make(*args, f"OVERRIDES={LONG} {fit} {quick}", "WAIT=1", timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    wait_for(lambda: bool(list(summary.glob(f"ckpt-{step:010d}-*.parquet"))), 300, f"step {step} evaluated")


def test_a_search_on_slurm_goes_on_by_itself_through_its_evaluation_jobs(tmp_path):
    """Issue 29's SLURM tier: make search queues the first trial and returns; each rung's
    evaluation, a SLURM job of its own, makes the decision that submits the next job, until
    every trial is pruned or complete with its checkpoints evaluated; nothing runs after."""
    from jobs import search as s

    runs, results = tmp_path / "runs", tmp_path / "results"
    overrides = (
        "schedule.total_steps=3000 schedule.learning_starts=500 checkpoint.dense_every_steps=1500 "
        "checkpoint.dense_until_steps=3000 checkpoint.sparse_every_steps=1500 evaluation.episodes=3 "
        "replay.capacity=5000 agent.epsilon_decay_steps=1000 resources.cpus=1 resources.mem_gb=2 "
        "evaluation.resources.cpus=1 evaluation.resources.mem_gb=2"
    )
    out = make(
        "search", "EXP=cartpole", "SPACE=agent.learning_rate=log:1e-5..3e-2", "TRIALS=3", "MAX_RUNNING=1",
        "CLUSTER=slurm", f"RUNS={runs}", f"RESULTS={results}", f"OVERRIDES={overrides}", timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert "as slurm job" in out.stdout and "training to rung 0" in out.stdout, out.stdout
    folder = runs / "cartpole.search-lr"

    def finished() -> bool:
        trials = s.all_trials(folder)
        return len(trials) == 3 and all(t["state"] in s.FINAL_STATES for t in trials)

    wait_for(finished, 900, "the search to finish by itself")
    trials = s.all_trials(folder)
    assert {t["state"] for t in trials} <= {"pruned", "complete"}, trials
    assert any(t["state"] == "complete" for t in trials)
    for t in trials:
        run = runs / t["variant"] / "seed-0"
        steps = json.loads((run / "progress.json").read_text())["step"]
        assert steps == (1500 if t["state"] == "pruned" else 3000), (t, steps)
        summaries = list((results / "summary" / f"experiment={t['variant']}").rglob("ckpt-*.parquet"))
        assert len(summaries) == steps // 1500, (t["variant"], summaries)
        assert any((run / "logs" / "evaluation").iterdir())  # evaluated by SLURM jobs of its own
    decided = [
        p for p in (runs / "cartpole.search-lr.t0" / "seed-0" / "logs" / "evaluation").rglob("*_log.out")
    ]
    assert any("trial evaluation: decided" in p.read_text(errors="replace") for p in decided)
