"""Issue 10's faults, each injected for real (bit flips, truncated files, a second process)."""

from __future__ import annotations

import json

import pytest

from dqn_core import checkpoint as ck
from dqn_core.run_folder import RunFolder
from dqn_core.trainer import train
from tests.conftest import small_spec


def ram_spec(**extra: object):
    return small_spec(
        "smoke-ram",
        schedule__total_steps=1_500,
        schedule__learning_starts=300,
        checkpoint__dense_every_steps=500,
        checkpoint__dense_until_steps=1_500,
        checkpoint__sparse_every_steps=500,
        **extra,
    )


def flip_a_bit(path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    path.write_bytes(bytes(raw))


def rows(run: RunFolder) -> list[dict]:
    return [json.loads(x) for x in run.metrics_jsonl.read_text().splitlines()]


def test_a_corrupt_newest_checkpoint_costs_one_interval_not_the_run(tmp_path, caplog):
    """Item 1: with one kept replay, the newest checkpoint corrupt: resume from the older
    checkpoint's weights (not step 0), refill the replay, keep the metrics up to that step."""
    spec = ram_spec()
    run = RunFolder.of(tmp_path, spec.name, spec.seed)
    first = train(spec, run, should_stop=lambda step: step == 1_000)
    assert (first.status, first.step) == ("stopped", 1_000)
    assert [ck.verify(d).has_replay for d in ck.committed_dirs(run.checkpoints)] == [True, False]
    flip_a_bit(run.checkpoint_dir(1_000) / "replay" / "frames.npy.zst")
    steps_before = {r["step"] for r in rows(run)}

    again = train(spec, run, should_stop=lambda step: step == 1_200)
    assert (again.status, again.step) == ("stopped", 1_200)
    assert "resumed from the weights of step-0000000500 at step 500" in caplog.text
    # the history up to the resumed step survived; nothing after it was kept twice
    after = [r["step"] for r in rows(run)]
    assert {s for s in steps_before if s <= 500} <= set(after)
    assert after == sorted(after) and len(after) == len(set((r["kind"], r["step"]) for r in rows(run)))
    # the corrupt folder was moved aside, not deleted, and the new 1,000 is whole
    assert [p.name.startswith("corrupt-step-0000001000") for p in run.checkpoints.iterdir()].count(True) == 1
    assert ck.verify(run.checkpoint_dir(1_000)).step == 1_000
    assert ck.verify(run.checkpoint_dir(1_200)).has_replay
    # refilled: no update in the 300 steps after the resume (the learning_starts of the spec)
    state = ck.load_state(ck.verify(run.checkpoint_dir(1_200)))
    assert state["counters"]["updates_resume_step"] == 800
    assert train(spec, run).status == "finished"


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
