"""Issue 10's faults, each injected for real (bit flips, truncated files, a second process)."""

from __future__ import annotations

import json

import pytest

from dqn_core import checkpoint as ck
from dqn_core.run_folder import RunFolder
from dqn_core.trainer import train
from tests.conftest import small_spec


def ram_spec(**extra: object):
    dotted: dict[str, object] = {
        "schedule__total_steps": 1_500,
        "schedule__learning_starts": 300,
        "checkpoint__dense_every_steps": 500,
        "checkpoint__dense_until_steps": 1_500,
        "checkpoint__sparse_every_steps": 500,
    }
    return small_spec("smoke-ram", **{**dotted, **extra})


def flip_a_bit(path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    path.write_bytes(bytes(raw))


def rows(run: RunFolder) -> list[dict]:
    return [json.loads(x) for x in run.metrics_jsonl.read_text().splitlines()]


@pytest.mark.parametrize("num_envs", [1, 2])
def test_a_corrupt_newest_replay_costs_the_replay_not_the_weights(tmp_path, caplog, num_envs):
    """Item 1: with one kept replay, the newest checkpoint's replay corrupt: resume from that
    checkpoint's own weights (not the older one's, not step 0), refill the replay, keep the
    metrics up to that step; with two games side by side too (each game's replay lane refilled)."""
    spec = ram_spec(env__num_envs=num_envs)
    run = RunFolder.of(tmp_path, spec.name, spec.seed)
    first = train(spec, run, should_stop=lambda step: step == 1_000)
    assert (first.status, first.step) == ("stopped", 1_000)
    assert [ck.verify(d).has_replay for d in ck.committed_dirs(run.checkpoints)] == [True, False]
    lane = "lane-0/" if num_envs > 1 else ""
    flip_a_bit(run.checkpoint_dir(1_000) / "replay" / f"{lane}frames.npy.zst")
    steps_before = {r["step"] for r in rows(run)}

    again = train(spec, run)
    assert (again.status, again.step) == ("finished", 1_500)
    assert "resumed from the weights of step-0000001000 at step 1000" in caplog.text
    # the history up to the resumed step survived; nothing after it was kept twice
    after = [r["step"] for r in rows(run)]
    assert {s for s in steps_before if s <= 1_000} <= set(after)
    assert after == sorted(after) and len(after) == len(set((r["kind"], r["step"]) for r in rows(run)))
    # the corrupt replay was moved aside, not deleted; 1,000 stays, whole, as weights
    assert len(list(run.checkpoints.glob("corrupt-replay-step-0000001000-*"))) == 1
    assert not ck.verify(run.checkpoint_dir(1_000)).has_replay
    assert ck.verify(run.checkpoint_dir(1_500)).has_replay
    # refilled: no update in the 300 steps after the resume (the learning_starts of the spec)
    state = ck.load_state(ck.verify(run.checkpoint_dir(1_500)))
    assert state["counters"]["updates_resume_step"] == 1_300


def test_prune_never_counts_a_corrupt_checkpoint_as_the_kept_replay(tmp_path):
    """Item 1: prune_replays trusted the manifest, so a corrupt newest kept no replay alive."""
    for step in (100, 200):
        ck.write_checkpoint(
            tmp_path / f"step-{step:010d}", step, {}, {"replay/frames": ck.np.full((4, 3), step % 7)}, {}
        )
    flip_a_bit(tmp_path / "step-0000000200" / "replay" / "frames.npy.zst")
    ck.prune_replays(tmp_path, keep_last=1)
    assert ck.latest_verified(tmp_path, need_replay=True).step == 100


def test_metrics_of_a_restart_from_nothing_are_kept_aside(tmp_path):
    """Item 1: a restart at step 0 (every checkpoint lost) truncated train.jsonl."""
    spec = ram_spec()
    run = RunFolder.of(tmp_path, spec.name, spec.seed)
    train(spec, run, should_stop=lambda step: step == 600)
    old = run.metrics_jsonl.read_text()
    for d in ck.committed_dirs(run.checkpoints):
        (d / "manifest.json").write_text("")  # torn
    train(spec, run, should_stop=lambda step: step == 100)
    aside = list(run.metrics.glob("train.before-restart-*.jsonl"))
    assert len(aside) == 1 and aside[0].read_text() == old


@pytest.mark.parametrize("damage", ["no files", "not json", "a list"])
def test_a_malformed_manifest_is_a_checkpoint_error(tmp_path, damage):
    """Item 11: a manifest without ``files`` escaped verify() as KeyError."""
    c = ck.write_checkpoint(tmp_path / "step-0000000001", 1, {}, {"obs": ck.np.zeros(3)}, {})
    text = {
        "no files": json.dumps({"format": 1, "step": 1, "has_replay": False}),
        "not json": "{",
        "a list": "[]",
    }
    (c.path / "manifest.json").write_text(text[damage])
    with pytest.raises(ck.CheckpointError):
        ck.verify(c.path)
    assert ck.latest_verified(tmp_path, need_replay=False) is None


def test_a_second_attempt_in_a_held_run_folder_touches_nothing(tmp_path, caplog, monkeypatch):
    """Item 10: another process holds the run (a split brain after a requeue): this attempt
    neither records itself nor cleans or writes a checkpoint."""
    import subprocess
    import sys
    import time

    from jobs.job import TrainingJob

    spec = ram_spec()
    run = RunFolder.of(tmp_path, spec.name, spec.seed)
    run.checkpoints.mkdir(parents=True)
    inflight = run.checkpoints / ".tmp-step-0000000500-99999"  # the other attempt's write
    inflight.mkdir()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from dqn_core.run_folder import RunFolder\n"
            f"from pathlib import Path\nwith RunFolder(Path({str(run.root)!r})).exclusive():\n"
            "    print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        before = sorted(p.name for p in run.root.rglob("*"))
        t = time.monotonic()
        job = TrainingJob(spec, str(tmp_path))
        import jobs.job

        monkeypatch.setattr(jobs.job, "LOCK_WAIT_S", 1.0)  # for this test only
        assert job() == "busy"
        assert time.monotonic() - t < 30
        assert sorted(p.name for p in run.root.rglob("*")) == before  # no ledger, no cleaning
        assert inflight.exists()
        assert "in use by another attempt" in caplog.text and '"pid"' in caplog.text
    finally:
        holder.kill()
        holder.wait()
    # the holder died (SIGKILL): the kernel released the lock, and the run goes on
    assert train(spec, run).status == "finished"


def test_a_torn_ledger_line_never_swallows_the_next_record(tmp_path):
    """Item 4: a kill mid-append left no newline; the next start was glued on and lost."""
    from jobs import ledger

    path = tmp_path / "attempts.jsonl"
    assert ledger.start_attempt(path, "1") == 1
    with open(path, "a") as f:
        f.write('{"event": "end", "attempt": 1, "cau')  # killed mid-write
    assert ledger.start_attempt(path, "2") == 2
    ledger.end_attempt(path, 2, "finished", 100)
    records = ledger.read(path)
    assert [(r["event"], r["attempt"]) for r in records] == [("start", 1), ("start", 2), ("end", 2)]
    assert records[0]["code"]  # the code version each attempt ran
    assert ledger.summarize(records).lost == 1


def test_crash_retries_count_per_submission(tmp_path):
    """Item 6: crashes counted over the run's whole life; a resubmit starts the count anew."""
    from jobs import ledger

    path = tmp_path / "attempts.jsonl"
    ledger.record_submit(path, "1", "local")
    for attempt in (1, 2, 3):
        ledger.start_attempt(path, "1")
        ledger.end_attempt(path, attempt, "crash", 0, "boom")
    assert ledger.summarize(ledger.read(path)).crashes_since_submit == 3
    ledger.record_submit(path, "2", "local")
    s = ledger.summarize(ledger.read(path))
    assert (s.crashes, s.crashes_since_submit) == (3, 0)


def test_a_reused_pid_is_not_our_job(tmp_path):
    """Item 5: a finished local job's PID taken by an unrelated process looked alive."""
    import os

    from jobs.status import live_state, process_start_ticks

    me = os.getpid()
    assert live_state({"cluster": "local", "job_id": str(me), "start_ticks": process_start_ticks(me)})
    assert live_state({"cluster": "local", "job_id": str(me), "start_ticks": 1}) is None


@pytest.mark.parametrize("name", ["spec.json", "job.json", "progress.json"])
def test_status_survives_an_empty_file(tmp_path, caplog, name):
    """Item 11: an empty spec.json, job.json or progress.json broke `make status` for all runs."""
    from jobs.status import all_runs, format_table, run_status

    spec = ram_spec()
    for seed in (0, 1):
        run = RunFolder.of(tmp_path, spec.name, seed)
        run.root.mkdir(parents=True)
        run.spec_path.write_text(spec.model_copy(update={"seed": seed}).to_json())
        run.job_path.write_text('{"cluster": "local", "job_id": "999999999", "logs": "x"}')
        run.progress.write_text('{"step": 10, "steps_per_s": "fast"}' if seed else '{"step": 10}')
    (RunFolder.of(tmp_path, spec.name, 0).root / name).write_text("")
    statuses = [run_status(r) for r in all_runs(tmp_path)]
    assert [s.seed for s in statuses] == [0, 1]  # every run still listed
    assert statuses[1].step == 10 and statuses[1].state == "lost"
    table = format_table(statuses)
    if name == "spec.json":
        assert statuses[0].state == "unreadable" and "spec.json is empty, torn" in table
    else:
        assert f"{name} is unreadable" in caplog.text


def test_local_jobs_honour_warning_lead_and_submitit_never_caps_timeouts_first(tmp_path):
    """Item 7: local jobs took submitit's local defaults (3 timeouts, a warning 30 s early).
    The job caps timeouts itself (resources.max_timeouts, from the ledger), so submitit's own
    countdown, which judges timeouts by another rule, must never refuse first."""
    from jobs.submit import SUBMITIT_NEVER_REFUSES, make_executor

    spec = ram_spec(resources__max_timeouts=17, resources__warning_lead_s=77)
    ex = make_executor(spec, "local", tmp_path / "%j")
    assert ex.max_num_timeout == SUBMITIT_NEVER_REFUSES and ex.parameters["signal_delay_s"] == 77


def test_preemption_is_not_a_timeout_for_short_limits(monkeypatch):
    """Item 8: with time_limit_min <= 10 every warning counted as a timeout."""
    from jobs.job import _near_time_limit

    monkeypatch.delenv("SLURM_JOB_ID", raising=False)
    spec = ram_spec(resources__time_limit_min=5, resources__warning_lead_s=30)
    assert not _near_time_limit(spec, elapsed_s=60)  # a warning a minute in: pre-empted
    assert _near_time_limit(spec, elapsed_s=5 * 60 - 30)  # at the warning lead: the time limit
    long = ram_spec(resources__time_limit_min=1440)
    assert not _near_time_limit(long, elapsed_s=0.85 * 1440 * 60)  # 80% was "timeout" before


@pytest.mark.slow
def test_sigterm_writes_a_full_checkpoint_and_the_run_resumes(tmp_path):
    """Item 9: SIGTERM (SLURM's pre-emption, scancel) was ignored: up to an interval lost."""
    import signal
    import subprocess
    import sys

    from tests.helpers import ROOT, ledger, progress_step, wait_for

    runs = tmp_path / "runs"
    cmd = [sys.executable, "-m", "jobs", "submit", "--exp", "smoke-ram", "--cluster", "debug"]
    args = ["--runs", str(runs), "--overrides", "schedule.total_steps=20000 schedule.log_every_steps=100"]
    proc = subprocess.Popen(cmd + args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run = runs / "smoke-ram" / "seed-0"
    wait_for(lambda: progress_step(run) >= 1_300, 120, "the run to pass step 1,300")
    from jobs.status import run_status

    live = run_status(RunFolder(run))  # item 5: a CLUSTER=debug run in progress is running
    assert live is not None and live.state == "running" and live.eta_s is not None
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    ends = [r for r in ledger(run) if r["event"] == "end"]
    assert [(r["cause"], r["error"]) for r in ends] == [("preempted", "SIGTERM")], out
    stopped_at = ends[0]["step"]
    assert stopped_at > 1_300  # at the signal (on the schedule's 1,000s only by chance)
    assert ck.verify(RunFolder(run).checkpoint_dir(stopped_at)).has_replay


def test_torch_threads_beyond_the_cores_are_capped_with_a_warning(caplog):
    """Item 12: agent.torch_threads beyond the cores oversubscribed them in silence."""
    import os

    from dqn_core.machine import usable_threads

    cores = len(os.sched_getaffinity(0))
    assert usable_threads(cores + 63, explicit=True) == cores
    assert "may use" in caplog.text


def test_a_corrupt_final_checkpoint_is_not_finished(tmp_path):
    """Audit: a bit flip in the last checkpoint still read as "already finished"."""
    from jobs.submit import check_run_folder

    spec = ram_spec(schedule__total_steps=600, checkpoint__dense_every_steps=300)
    run = RunFolder.of(tmp_path, spec.name, spec.seed)
    assert train(spec, run).status == "finished"
    assert check_run_folder(spec, tmp_path)[1]
    flip_a_bit(run.checkpoint_dir(600) / "model.pt")
    assert not check_run_folder(spec, tmp_path)[1]
    assert train(spec, run).status == "finished"  # resumed from 300 and wrote 600 again
    assert ck.verify(run.checkpoint_dir(600)).step == 600


def test_submit_refuses_while_an_attempt_holds_the_run(tmp_path):
    """Audit: with the lock held, submit still wrote a submit record and a new job.json."""
    import subprocess
    import sys

    from tests.helpers import ROOT

    spec = ram_spec()
    run = RunFolder.of(tmp_path / "runs", spec.name, spec.seed)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import time; from pathlib import Path; from dqn_core.run_folder import RunFolder\n"
            f"with RunFolder(Path({str(run.root)!r})).exclusive():\n"
            "    print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        before = sorted(p.name for p in run.root.rglob("*"))
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "jobs",
                "submit",
                "--exp",
                "smoke-ram",
                "--cluster",
                "local",
                "--runs",
                str(tmp_path / "runs"),
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=120,
        )
        assert out.returncode == 2 and "in use by another attempt" in out.stderr, out.stderr
        assert sorted(p.name for p in run.root.rglob("*")) == before
    finally:
        holder.kill()
        holder.wait()


def test_runs_that_must_not_resume_are_refused_with_a_message(tmp_path):
    """Audit: a RAM run trained before the action fix (no LEFT) resumed silently with its
    actions' meaning changed; published weights (make publish) crash-looped on target.pt."""
    from dqn_core.trainer import NotResumable
    from jobs.catalogue import SpecError
    from jobs.submit import check_run_folder

    spec = ram_spec(schedule__total_steps=600, checkpoint__dense_every_steps=300)
    run = RunFolder.of(tmp_path, spec.name, spec.seed)
    assert train(spec, run, should_stop=lambda step: step == 300).status == "stopped"
    newest = ck.verify(run.checkpoint_dir(300))
    state = ck.load_state(newest)
    del state["action_map"]  # as every checkpoint written before the fix
    ck.write_checkpoint(
        run.checkpoint_dir(300),
        300,
        {n: ck.load_torch(newest, n) for n in ("model", "target", "optimizer", "torch_rng")},
        {rel.removesuffix(".npy.zst"): ck.load_array(newest, rel.removesuffix(".npy.zst"))
         for rel in newest.manifest["files"] if rel.endswith(".npy.zst")},
        state,
    )  # fmt: skip
    with pytest.raises(SpecError, match="no LEFT"):
        check_run_folder(spec, tmp_path)
    with pytest.raises(NotResumable, match="no LEFT"):
        train(spec, run)
    export = RunFolder.of(tmp_path / "pub", spec.name, spec.seed)
    ck.export_weights(ck.verify(run.checkpoint_dir(300)), export.checkpoint_dir(300))
    with pytest.raises(SpecError, match="published weights"):
        check_run_folder(spec, tmp_path / "pub")
