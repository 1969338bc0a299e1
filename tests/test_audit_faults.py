"""Issue 21's hostile audit: each defect through the real command or on a real run folder."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from dqn_core import checkpoint as ck
from dqn_core.run_folder import RunFolder
from dqn_core.trainer import train
from jobs.catalogue import load_experiment, parse_overrides
from tests.conftest import small_spec
from tests.helpers import ROOT, ledger, progress_step, wait_for

# a RAM run of 600 steps, a checkpoint every 200: seconds of training
SHORT = (
    "schedule.total_steps=600 schedule.learning_starts=100 schedule.log_every_steps=100 "
    "checkpoint.dense_every_steps=200 checkpoint.dense_until_steps=600 checkpoint.sparse_every_steps=200"
)


def jobs_cli(*args: str, env: dict | None = None, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "jobs", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        **kw,
    )


def submit(runs: Path, overrides: str, *extra: str, **kw) -> subprocess.CompletedProcess:
    args = ["submit", "--exp", "smoke-ram", "--runs", str(runs), "--overrides", overrides]
    return jobs_cli(*args, *extra, **kw)


def short_spec(extra: str = ""):
    return load_experiment("smoke-ram", overrides=parse_overrides(f"{SHORT} {extra}"))


def same_size_corruption(path: Path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] = 0xFF  # not UTF-8: a decode error for a reader that does not verify
    path.write_bytes(bytes(raw))


def hand_run(tmp_path: Path, **info: object) -> RunFolder:
    """A run folder with a spec and a job.json, no training."""
    spec = small_spec("smoke-ram")
    run = RunFolder.of(tmp_path / "runs", spec.name, spec.seed)
    run.root.mkdir(parents=True)
    run.spec_path.write_text(spec.to_json())
    run.job_path.write_text(json.dumps({"cluster": "local", "job_id": str(2**22 + 7), **info}))
    return run


def fake_commands(tmp_path: Path, **scripts: str) -> dict:
    """An environment whose PATH finds ``name`` -> shell script body first."""
    bin_ = tmp_path / "bin"
    bin_.mkdir(exist_ok=True)
    for name, body in scripts.items():
        (bin_ / name).write_text(f"#!/bin/sh\n{body}\n")
        (bin_ / name).chmod(0o755)
    return {**os.environ, "PATH": f"{bin_}:{os.environ['PATH']}"}


# -- 5: stray folders under checkpoints/ ---------------------------------------------------------
@pytest.mark.unit
def test_stray_and_uncommitted_folders_are_no_checkpoints(tmp_path):
    from jobs.job import _newest_step

    run = RunFolder(tmp_path / "run")
    ck.write_checkpoint(run.checkpoint_dir(200), 200, {}, {"obs": ck.np.zeros(3)}, {})
    for stray in ("step-0000000001.bak", "step-old", "step-0000009999"):  # the last never committed
        (run.checkpoints / stray).mkdir()
    assert [d.name for d in ck.committed_dirs(run.checkpoints)] == ["step-0000009999", "step-0000000200"]
    assert _newest_step(run) == 200


def test_a_crash_with_stray_checkpoint_folders_is_recorded_and_retried(tmp_path):
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    (run / "checkpoints").mkdir(parents=True)
    for stray in ("step-0000000001.bak", "step-old", "step-0000009999"):
        (run / "checkpoints" / stray).mkdir()
    out = submit(runs, f"{SHORT} fault.crash_at_step=300", "--cluster", "local", "--wait")
    assert out.returncode == 0 and "smoke-ram seed 0: finished" in out.stdout, out.stdout + out.stderr
    ends = [(r["cause"], r["step"]) for r in ledger(run) if r["event"] == "end"]
    assert ends == [("crash", 200), ("finished", 600)]


# -- 6: a same-size corruption of the newest state.json --------------------------------------------
@pytest.mark.unit
def test_a_corrupt_state_json_is_a_checkpoint_error_even_to_a_shallow_verify(tmp_path):
    c = ck.write_checkpoint(tmp_path / "step-0000000100", 100, {}, {"obs": ck.np.zeros(3)}, {"a": "xyz"})
    same_size_corruption(c.path / "state.json")
    with pytest.raises(ck.CheckpointError, match=r"state\.json fails its sha256"):
        ck.load_state(c)
    with pytest.raises(ck.CheckpointError, match=r"state\.json fails its sha256"):
        ck.verify(c.path, deep=False)


def test_a_ram_run_resumes_past_a_corrupt_state_json(tmp_path):
    runs = tmp_path / "runs"
    spec = short_spec()
    run = RunFolder.of(runs, spec.name, spec.seed)
    assert train(spec, run, should_stop=lambda step: step == 400).status == "stopped"
    same_size_corruption(run.checkpoint_dir(400) / "state.json")
    out = submit(runs, SHORT, "--cluster", "local", "--wait")
    assert "Traceback" not in out.stderr, out.stderr
    assert out.returncode == 0 and "smoke-ram seed 0: finished" in out.stdout, out.stdout + out.stderr
    assert "state.json fails its sha256 check" in out.stderr  # the skip, named
    assert ck.verify(run.checkpoint_dir(600)).step == 600


# -- 7: status and submit agree on a corrupt final checkpoint ----------------------------------------
def test_status_does_not_call_a_run_with_a_corrupt_final_checkpoint_finished(tmp_path):
    from jobs.submit import check_run_folder

    runs = tmp_path / "runs"
    spec = short_spec()
    run = RunFolder.of(runs, spec.name, spec.seed)
    assert train(spec, run).status == "finished"
    raw = bytearray((run.checkpoint_dir(600) / "model.pt").read_bytes())
    raw[len(raw) // 2] ^= 0x01
    (run.checkpoint_dir(600) / "model.pt").write_bytes(bytes(raw))
    out = jobs_cli("status", "--runs", str(runs))
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    row = next(ln for ln in out.stdout.splitlines() if ln.startswith("smoke-ram "))
    assert " finished " not in row, out.stdout
    assert "the final checkpoint fails verification" in out.stdout
    assert not check_run_folder(spec, runs)[1]  # submit: not finished either


# -- 15: make logs without a logs entry -----------------------------------------------------------
@pytest.mark.unit
def test_logs_of_a_job_json_without_logs_names_the_file(tmp_path):
    run = hand_run(tmp_path)
    args = ["logs", "--exp", "smoke-ram", "--seed", "0", "--runs", str(tmp_path / "runs"), "--no-follow"]
    out = jobs_cli(*args)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert str(run.job_path) in out.stderr and "'logs'" in out.stderr


# -- 16: a killed local attempt under WAIT=1 --------------------------------------------------------
def test_wait_says_a_local_attempt_was_killed_and_by_which_signal(tmp_path):
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    cmd = [sys.executable, "-m", "jobs", "submit", "--exp", "smoke-ram", "--cluster", "local", "--wait"]
    overrides = "schedule.total_steps=20000 schedule.log_every_steps=100"
    waiter = subprocess.Popen(
        [*cmd, "--runs", str(runs), "--overrides", overrides],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for(lambda: progress_step(run) >= 200, 180, "the attempt to train")
        pid = next(r["pid"] for r in ledger(run) if r["event"] == "start")
        os.kill(pid, signal.SIGKILL)  # as the OOM killer does
        _, err = waiter.communicate(timeout=120)
    finally:
        waiter.kill()
    assert waiter.returncode == 1, err
    assert f"attempt 1 (pid {pid}) was killed by SIGKILL" in err and "Powered by Stella" not in err, err
    assert "log: " in err and "_log.err" in err


# -- 17: a wrong-typed progress.json ----------------------------------------------------------------
@pytest.mark.unit
def test_a_wrong_typed_progress_json_is_ignored_with_a_warning_naming_it(tmp_path):
    run = hand_run(tmp_path, logs="x")
    run.progress.write_text('{"step": "abc"}')
    out = jobs_cli("status", "--runs", str(tmp_path / "runs"))
    assert out.returncode == 0 and "unreadable" not in out.stdout, out.stdout
    assert f"{run.progress}: step 'abc' is not an integer; ignored" in out.stderr


# -- 21: a crash under CLUSTER=debug ----------------------------------------------------------------
def test_a_crash_under_debug_is_one_message_not_a_pdb_prompt(tmp_path):
    out = submit(
        tmp_path / "runs", f"{SHORT} fault.crash_at_step=50", "--cluster", "debug", stdin=subprocess.DEVNULL
    )
    assert "(Pdb)" not in out.stdout + out.stderr, out.stdout
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    failed = [ln for ln in out.stderr.splitlines() if "job failed" in ln]
    assert len(failed) == 1 and "injected crash at step 50" in failed[0], out.stderr
    assert "CLUSTER=debug does not requeue" in failed[0]


# -- 23: a job no node of the partition can run ------------------------------------------------------
SINFO = """\
debug* 2 5934 (null)
gpu 32 257000 gpu:a100:4(S:0-1),shard:8
gpu 16 128000 gpu:a100:2
"""


@pytest.mark.unit
def test_sinfo_nodes_parse_into_each_partitions_sizes():
    from jobs.submit import NodeSize, parse_sinfo_nodes

    nodes, default = parse_sinfo_nodes(SINFO)
    assert default == "debug"
    assert nodes == {
        "debug": [NodeSize(2, 5934, 0)],
        "gpu": [NodeSize(32, 257000, 4), NodeSize(16, 128000, 2)],
    }


@pytest.mark.unit
@pytest.mark.parametrize(
    "overrides, refusal",
    [
        ("resources.gpus=0", "resources.cpus: 4 CPUs per job, but the nodes of partition 'debug' have "
         "at most 2"),
        ("resources.gpus=0 resources.cpus=2", "resources.mem_gb: 16 GiB per job, but the nodes of partition"),
        ("resources.cpus=2 resources.mem_gb=4", "resources.gpus: 1 GPUs per job, but the nodes of "
         "partition 'debug' have none"),
        ("resources.partition=gpu resources.gpus=8", "resources.gpus: 8 GPUs per job, but the nodes of "
         "partition 'gpu' have at most 4"),
    ],
)  # fmt: skip
def test_submit_refuses_a_job_no_node_of_its_partition_can_run(tmp_path, overrides, refusal):
    called = tmp_path / "sbatch-called"
    env = fake_commands(
        tmp_path,
        sinfo=f"printf '%s' '{SINFO}'",
        sbatch=f"touch {called}; echo 'Submitted batch job 77'",
        squeue="exit 0",
        sacct="exit 0",
        srun="exit 0",
    )
    runs = tmp_path / "runs"
    args = ["submit", "--exp", "image-50k-buffer", "--cluster", "slurm", "--runs", str(runs)]
    out = jobs_cli(*args, "--overrides", overrides, env=env)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert refusal in out.stderr, out.stderr
    assert not called.exists() and not runs.exists()


@pytest.mark.unit
def test_status_shows_why_a_slurm_job_is_pending(tmp_path):
    env = fake_commands(
        tmp_path,
        # status reads the whole queue once (%i %T %r); single-job queries as before
        squeue='case "$*" in *%i*) echo "77 PENDING PartitionConfig";; *%r*) echo PartitionConfig;; '
        "*) echo PENDING;; esac",
    )
    hand_run(tmp_path, cluster="slurm", job_id="77", logs="x")
    out = jobs_cli("status", "--runs", str(tmp_path / "runs"), env=env)
    assert out.returncode == 0, out.stderr
    assert "pending" in out.stdout and "the scheduler says PartitionConfig" in out.stdout, out.stdout
    assert "make cancel" in out.stdout


def test_two_submits_at_once_job_json_names_the_attempt_that_holds_the_run(tmp_path):
    """Item 4: two `make submit` of one run at the same instant were both submitted, and
    job.json named whichever submit wrote last, so status said `stopped` and cancel "no live
    job" while the other trained. The attempt holding the lock claims job.json."""
    runs = tmp_path / "runs"
    run = runs / "smoke-ram" / "seed-0"
    long = SHORT.replace("total_steps=600", "total_steps=200000")
    long = long.replace("until_steps=600", "until_steps=200000")
    argv = [sys.executable, "-m", "jobs", "submit", "--exp", "smoke-ram", "--runs", str(runs),
            "--cluster", "local", "--overrides", long]  # fmt: skip
    procs = [
        subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in "ab"
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    submitted = [o for o, _ in outs if "submitted smoke-ram seed 0" in o]
    assert submitted, outs

    def winner() -> str | None:
        starts = [r for r in ledger(run) if r["event"] == "start"]
        return str(starts[0]["job_id"]) if starts else None

    wait_for(lambda: winner() is not None and progress_step(run) > 0, 120, "an attempt training")
    wait_for(lambda: json.loads((run / "job.json").read_text())["job_id"] == winner(), 30, "job.json claimed")
    status = jobs_cli("status", "--runs", str(runs)).stdout
    assert " running " in status, status
    cancelled = jobs_cli("cancel", "--runs", str(runs), "--exp", "smoke-ram", "--seed", "0").stdout
    assert f"cancelled job {winner()}" in cancelled, cancelled
    import time

    time.sleep(5)  # the other submit's attempt, waiting for the lock, takes the run once it is free
    jobs_cli("cancel", "--runs", str(runs), "--exp", "smoke-ram", "--seed", "0")
    stopped = lambda: " running " not in jobs_cli("status", "--runs", str(runs)).stdout  # noqa: E731
    wait_for(stopped, 150, "the run stopped")
