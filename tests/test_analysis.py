"""The analysis stage on the checkpoints of a real smoke run."""

import contextlib
import os
import shutil
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest
import torch

from analysis import tables
from analysis.analyze import analyze
from analysis.compare import compare
from analysis.evaluate import evaluate, load_network
from analysis.protocol import Protocol
from analysis.publish import publish
from analysis.videos import videos_for_checkpoint
from dqn_core import checkpoint as ck
from dqn_core.run_folder import RunFolder
from dqn_core.trainer import train
from tests.conftest import small_spec

PROTOCOL = Protocol(episodes=6, max_episode_steps=3_000, parallel_games=3)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("runs")
    spec = small_spec("smoke-ram")
    train(spec, RunFolder.of(root, spec.name, spec.seed))
    return root


def test_rows_stats_and_hive_layout(runs, tmp_path):
    report = analyze(runs, tmp_path, "smoke-ram", None, PROTOCOL)
    assert (report.evaluated, report.episodes) == (3, 18)
    episodes = ds.dataset(tmp_path / "episodes", partitioning="hive").to_table()
    summary = ds.dataset(tmp_path / "summary", partitioning="hive").to_table()
    assert episodes.num_rows == 3 * 6 and summary.num_rows == 3
    for row in summary.to_pylist():
        assert row["reward_min"] <= row["reward_mean"] <= row["reward_max"]
        assert row["reward_mean_ci_low"] <= row["reward_mean"] <= row["reward_mean_ci_high"]
        assert row["experiment"] == "smoke-ram" and row["seed"] == 0 and row["n_episodes"] == 6
        assert row["checkpoint_frames"] == 4 * row["checkpoint_step"]
    assert sorted(summary["checkpoint_step"].to_pylist()) == [1000, 2000, 3000]
    meta = pq.read_schema(next((tmp_path / "summary").rglob("*.parquet"))).metadata
    assert PROTOCOL.protocol_id.encode() in meta[b"protocol"] and b"code_version" in meta
    cols = set(episodes.column_names)
    assert {
        "checkpoint_step",
        "training_lives",
        "train_wall_s",
        "checkpoint_sha256",
        "protocol_id",
        "episode",
        "episode_seed",
        "reward",
        "length_steps",
        "terminated",
        "truncated",
    } <= cols


def test_same_seeds_same_rewards_and_rerun_is_idempotent(runs, tmp_path):
    analyze(runs, tmp_path / "a", "smoke-ram", None, PROTOCOL)
    analyze(runs, tmp_path / "b", "smoke-ram", None, PROTOCOL)
    a = tables.read(tmp_path / "a", "episodes").sort_by(
        [("checkpoint_step", "ascending"), ("episode", "ascending")]
    )
    b = tables.read(tmp_path / "b", "episodes").sort_by(
        [("checkpoint_step", "ascending"), ("episode", "ascending")]
    )
    assert a["reward"].to_pylist() == b["reward"].to_pylist()
    assert a["actions"].to_pylist() == b["actions"].to_pylist()
    files = sorted((tmp_path / "a").rglob("*"))
    again = analyze(runs, tmp_path / "a", "smoke-ram", None, PROTOCOL)
    assert (again.evaluated, again.skipped_done) == (0, 3)
    assert sorted((tmp_path / "a").rglob("*")) == files


def test_batched_evaluation_equals_one_game_at_a_time(runs):
    spec = small_spec("smoke-ram")
    c = ck.verify(RunFolder.of(runs, spec.name, 0).checkpoint_dir(1000))
    net, _ = load_network(spec, ck.load_torch(c, "model"), torch.device("cpu"))
    batched = evaluate(spec, net, PROTOCOL, torch.device("cpu"), parallel_games=3)
    single = evaluate(spec, net, PROTOCOL, torch.device("cpu"), parallel_games=1)
    assert [e.reward for e in batched] == [e.reward for e in single]
    assert [e.actions for e in batched] == [e.actions for e in single]
    seen = []
    in_workers = evaluate(
        spec, net, PROTOCOL, torch.device("cpu"), parallel_games=4, workers=2, on_episode=seen.append
    )
    assert [e.episode for e in in_workers] == list(range(PROTOCOL.episodes))
    assert sorted(e.episode for e in seen) == list(range(PROTOCOL.episodes))  # progress, once each
    assert [e.reward for e in in_workers] == [e.reward for e in single]
    assert [e.actions for e in in_workers] == [e.actions for e in single]


def test_a_failing_worker_is_an_error_not_a_short_result(runs):
    spec = small_spec("smoke-ram")
    net = torch.nn.Linear(3, 2)  # the wrong network for this spec: workers cannot load it
    with pytest.raises(RuntimeError, match="state_dict"):
        evaluate(spec, net, PROTOCOL, torch.device("cpu"), parallel_games=2, workers=2)


def test_new_checkpoint_adds_only_its_rows_and_corrupt_one_is_skipped(runs, tmp_path, caplog):
    copy = tmp_path / "runs"
    shutil.copytree(runs, copy)
    checkpoints = copy / "smoke-ram" / "seed-0" / "checkpoints"
    shutil.rmtree(checkpoints / "step-0000003000")
    analyze(copy, tmp_path / "res", "smoke-ram", None, PROTOCOL)
    shutil.copytree(
        runs / "smoke-ram" / "seed-0" / "checkpoints" / "step-0000003000", checkpoints / "step-0000003000"
    )
    model = checkpoints / "step-0000002000" / "model.pt"
    raw = bytearray(model.read_bytes())
    raw[100] ^= 0x01
    model.write_bytes(bytes(raw))  # an evaluated checkpoint that no longer verifies: reported, not re-read
    report = analyze(copy, tmp_path / "res", "smoke-ram", None, PROTOCOL)
    assert (report.evaluated, report.skipped_done, report.skipped_bad) == (1, 1, 1)
    assert "fails its sha256 check" in caplog.text
    assert tables.read(tmp_path / "res", "summary").num_rows == 3


def test_killed_write_leaves_no_partial_table(runs, tmp_path, monkeypatch):
    def torn_write(table, where, **kwargs):
        Path(where).write_bytes(b"PAR1 half a file")
        raise KeyboardInterrupt  # the process dies mid-write

    monkeypatch.setattr(tables.pq, "write_table", torn_write)
    with pytest.raises(KeyboardInterrupt):
        analyze(runs, tmp_path, "smoke-ram", None, PROTOCOL)
    assert not list(tmp_path.rglob("*.parquet"))
    # a temporary left by a kill -9 is ignored by readers
    part = tables.partition_dir(tmp_path, "summary", "smoke-ram", 0)
    part.mkdir(parents=True, exist_ok=True)
    (part / ".tmp-deadbeef").write_bytes(b"PAR1 torn")
    monkeypatch.undo()
    analyze(runs, tmp_path, "smoke-ram", None, PROTOCOL)
    assert ds.dataset(tmp_path / "summary", partitioning="hive").to_table().num_rows == 3


def test_two_analyses_at_once_do_not_duplicate_rows(runs, tmp_path):
    threads = [
        threading.Thread(target=analyze, args=(runs, tmp_path, "smoke-ram", None, PROTOCOL)) for _ in range(2)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    summary = tables.read(tmp_path, "summary")
    assert summary.num_rows == 3
    assert tables.read(tmp_path, "episodes").num_rows == 18


def test_compare_reads_only_parquet_and_videos_replay_exactly(runs, tmp_path):
    analyze(runs, tmp_path, "smoke-ram", None, PROTOCOL)
    shutil.copytree(tmp_path / "summary", tmp_path / "only" / "summary")  # no runs, no checkpoints
    md = compare(tmp_path / "only", ["smoke-ram"], "lives", PROTOCOL.protocol_id)
    assert "| training lives | smoke-ram |" in md and "episodes (6)" in md
    assert "DQN | 385.5" in md and "selected after the fact" in md
    for suffix in ("parquet", "csv", "md"):
        assert (tmp_path / "only" / "compare" / f"by-lives.{suffix}").exists()
    spec = small_spec("smoke-ram")
    paths = videos_for_checkpoint(tmp_path, spec, 3000, PROTOCOL)  # raises if a replay earns another reward
    assert len(paths) == 2 and all(p.stat().st_size > 1000 for p in paths)
    for path in paths:  # H.264 (the avc1 sample entry), which browsers play; readable back
        assert b"avc1" in path.read_bytes()
        video = cv2.VideoCapture(str(path))
        ok, frame = video.read()
        assert ok and frame.shape == (420, 320, 3) and video.get(cv2.CAP_PROP_FRAME_COUNT) > 10


def test_summary_statistics_by_hand():
    stats = tables.summarize_rewards(np.array([0.0, 1.0, 2.0, 3.0, 14.0]), np.array([False] * 4 + [True]))
    assert stats["reward_mean"] == 4.0 and stats["reward_median"] == 2.0
    assert stats["reward_iqm"] == 2.0 and stats["n_truncated"] == 1
    assert stats["human_normalized_mean"] == pytest.approx((4.0 - 1.7) / (30.5 - 1.7))


def test_a_checkpoint_rewritten_at_its_step_is_evaluated_anew(runs, tmp_path, caplog):
    """Issue 10 item 13: rows were keyed by step alone, so a checkpoint rewritten at the same
    step (a resume from older weights) kept the rows of the weights it replaced."""
    copy = tmp_path / "runs"
    shutil.copytree(runs, copy)
    analyze(copy, tmp_path / "res", "smoke-ram", None, PROTOCOL)
    checkpoints = copy / "smoke-ram" / "seed-0" / "checkpoints"
    newest = ck.verify(checkpoints / "step-0000003000")
    state = {k: v for k, v in ck.load_state(newest).items()}
    weights = ck.load_torch(ck.verify(checkpoints / "step-0000001000"), "model")
    shutil.rmtree(newest.path)
    ck.write_checkpoint(newest.path, 3000, {"model": weights}, {}, state)  # other weights, same step
    report = analyze(copy, tmp_path / "res", "smoke-ram", None, PROTOCOL)
    assert (report.evaluated, report.skipped_done) == (1, 2)
    assert "was of other weights at that step" in caplog.text
    summary = tables.read(tmp_path / "res", "summary")
    assert summary.num_rows == 3  # the stale row is not read any more
    by_step = dict(
        zip(summary["checkpoint_step"].to_pylist(), summary["checkpoint_sha256"].to_pylist(), strict=True)
    )
    assert by_step[3000] == by_step[1000]


def test_publish_gathers_a_results_root_that_re_evaluates_from_its_own_weights(runs, tmp_path):
    results, out = tmp_path / "results", tmp_path / "published"
    analyze(runs, results, "smoke-ram", None, PROTOCOL)
    done = publish(runs, results, ["smoke-ram"], out, PROTOCOL)
    assert tables.read(out, "summary").num_rows == 3 and tables.read(out, "episodes").num_rows == 18
    assert (out / ".publication.json").is_file()  # the mark that lets a later publish replace it
    for name in ("by-lives", "by-steps", "by-hours", "literature"):
        assert (out / "compare" / f"{name}.md").exists() and (out / "compare" / f"{name}.csv").exists()
    pngs = {p.name for p in (out / "plots").glob("*.png")}
    assert {"learning-curve-smoke-ram-by-steps.png", "learning-curve-smoke-ram-by-lives.png"} <= pngs
    assert any(n.startswith("q-values-smoke-ram-seed-0-step-") for n in pngs)
    (video,) = (out / "videos").glob("best-smoke-ram-seed-0-step-*.mp4")
    assert b"avc1" in video.read_bytes() and video in done.files
    page = out / "report" / "index.html"  # the one page (tests/test_report.py opens such pages)
    assert page in done.files and f'src="../videos/{video.name}"' in page.read_text()
    assert "published weights" in page.read_text()
    # the newest evaluated weights, byte for byte the ones the summary rows name
    exported = ck.verify(out / "runs" / "smoke-ram" / "seed-0" / "checkpoints" / "step-0000003000")
    assert set(exported.manifest["files"]) == {"model.pt", "state.json"}
    newest = tables.read(out, "summary").filter(pc.equal(pc.field("checkpoint_step"), 3000))
    assert exported.manifest["files"]["model.pt"]["sha256"] == newest["checkpoint_sha256"][0].as_py()
    # a reader re-evaluates them: under the same protocol nothing is new; under another, rows come
    assert analyze(out / "runs", out, "smoke-ram", None, PROTOCOL).evaluated == 0
    other = Protocol(episodes=2, max_episode_steps=500, parallel_games=2)
    assert analyze(out / "runs", tmp_path / "again", "smoke-ram", None, other).evaluated == 1
    with pytest.raises(LookupError, match="nothing evaluated under this protocol"):
        publish(runs, tmp_path / "empty", ["smoke-ram"], tmp_path / "p2", PROTOCOL)
    # published again under another protocol: the folder holds that protocol's rows alone
    analyze(runs, results, "smoke-ram", None, other)
    publish(runs, results, ["smoke-ram"], out, other)
    assert set(tables.read(out, "summary")["protocol_id"].to_pylist()) == {other.protocol_id}
    # never in or over the training runs; never over a training checkpoint
    shutil.copytree(runs, tmp_path / "w" / "runs")
    with pytest.raises(LookupError, match="in or over RUNS"):  # PUBLISHED=. with RUNS=runs
        publish(tmp_path / "w" / "runs", results, ["smoke-ram"], tmp_path / "w", PROTOCOL)
    training = ck.verify(runs / "smoke-ram" / "seed-0" / "checkpoints" / "step-0000003000")
    with pytest.raises(ValueError, match="replace"):
        ck.export_weights(training, training.path)
    with pytest.raises(ValueError, match="training checkpoint"):
        ck.export_weights(exported, training.path)
    assert ck.verify(training.path).has_replay  # untouched


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["evaluate", "--exp", ""], "EXP='': expected an experiment name"),
        (["evaluate", "--exp", "/etc"], "EXP='/etc': expected an experiment name"),
        (["evaluate", "--exp", "*"], "EXP='*': expected an experiment name"),
        (["videos", "--exp", ""], "EXP='': expected an experiment name"),
        (["evaluate", "--exp", "nope"], "no runs of EXP='nope'"),
        (["publish", "--exps", "../x"], "EXP='../x': expected an experiment name"),
        (["evaluate", "--exp", "smoke-ram", "--episodes", "many"], "expected positive integers"),
        (["compare", "--exps", ""], "EXPS is required"),
        (["compare", "--exps", "smoke-ram", "--by", "weeks"], "BY='weeks': choose one of"),
        (["publish", "--exps", ""], "EXPS is required"),
        (["publish", "--exps", "nope"], "no runs of 'nope'"),
        (["publish", "--exps", "smoke-ram", "--partial", "maybe"], "PARTIAL='maybe': expected 1"),
        (
            ["publish", "--exps", "smoke-ram", "--keep", "all smoke-ram"],
            "'all' or experiment names, not both",
        ),
        (
            ["publish", "--exps", "smoke-ram", "--keep", "../x"],
            "KEEP='../x': '../x' is not an experiment name",
        ),
        (["publish", "--exps", "smoke-ram", "--drop", "a all"], "DROP='a all': 'all' or experiment names"),
    ],
)
def test_analysis_cli_bad_input_is_one_message_and_exit_2(tmp_path, capsys, argv, expected):
    from analysis.__main__ import main

    paths = ["--results", str(tmp_path / "res")]
    if argv[0] != "compare":
        paths += ["--runs", str(tmp_path / "runs")]
    if argv[0] == "publish":
        paths += ["--out", str(tmp_path / "pub")]
    assert main([*argv, *paths]) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err and err.count("\n") == 1
    assert not (tmp_path / "res").exists() and not (tmp_path / "pub").exists()


@pytest.mark.unit
def test_matched_budgets_never_carry_a_run_past_its_newest_checkpoint():
    """A run trained to 200k steps has no result at 300k: its 200k checkpoint is not shown
    there as if it were the 300k agent (a run still training looked finished)."""
    import pyarrow as pa

    from analysis.compare import matched_budgets

    def row(exp, step, mean):
        return {
            "experiment": exp, "seed": 0, "checkpoint_step": step, "reward_mean": mean,
            "reward_mean_ci_low": mean - 1, "reward_mean_ci_high": mean + 1, "n_episodes": 100,
        }  # fmt: skip

    long_run = [row("long", 100_000, 1.0), row("long", 200_000, 2.0), row("long", 300_000, 3.0)]
    short_run = [row("short", 100_000, 10.0), row("short", 150_000, 15.0), row("short", 200_000, 20.0)]
    # the budgets are every checkpoint of either, whichever comes first (never cut off at its end)
    for order in (["long", "short"], ["short", "long"]):
        table = matched_budgets(pa.Table.from_pylist([*long_run, *short_run]), order, "steps")
        got = {(r["budget"], r["experiment"]): r["reward_mean"] for r in table.to_pylist()}
        assert got == {
            (100_000, "long"): 1.0, (100_000, "short"): 10.0,
            (150_000, "long"): 1.0, (150_000, "short"): 15.0,
            (200_000, "long"): 2.0, (200_000, "short"): 20.0,
            (300_000, "long"): 3.0,
        }  # fmt: skip


def test_seeds_of_different_science_are_never_pooled(runs, tmp_path):
    """Issue 21 item 3: a seed 1 resubmitted with another learning rate under the same name was
    averaged with seed 0 as "seeds (2)". Every row carries its spec's digest; compare and publish
    refuse to pool two digests, naming the seeds and the field that differs."""
    import json
    import subprocess
    import sys

    mixed = tmp_path / "runs"
    shutil.copytree(runs / "smoke-ram" / "seed-0", mixed / "smoke-ram" / "seed-0")
    shutil.copytree(runs / "smoke-ram" / "seed-0", mixed / "smoke-ram" / "seed-1")
    spec_path = mixed / "smoke-ram" / "seed-1" / "spec.json"
    spec = json.loads(spec_path.read_text())
    spec["seed"], spec["agent"]["learning_rate"] = 1, 0.5
    spec_path.write_text(json.dumps(spec))
    results = tmp_path / "results"
    analyze(mixed, results, "smoke-ram", None, PROTOCOL)
    summary = tables.read(results, "summary")
    digests = {r["seed"]: r["spec_digest"] for r in summary.to_pylist()}
    assert len(set(digests.values())) == 2 and None not in digests.values()
    episodes = tables.read(results, "episodes")
    assert set(episodes["spec_digest"].to_pylist()) == set(digests.values())
    protocol_args = ["--episodes", str(PROTOCOL.episodes)]
    protocol_args += ["--max-episode-steps", str(PROTOCOL.max_episode_steps)]
    out = subprocess.run(
        [sys.executable, "-m", "analysis", "compare", "--exps", "smoke-ram", "--results", str(results),
         *protocol_args],
        capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 2, out.stdout + out.stderr
    assert "seeds 0: " in out.stderr and "seeds 1: " in out.stderr, out.stderr
    assert "agent.learning_rate (" in out.stderr and "0.5" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr and not (results / "compare").exists()
    with pytest.raises(LookupError, match="not pooled"):
        publish(mixed, results, ["smoke-ram"], tmp_path / "pub", PROTOCOL)
    assert not (tmp_path / "pub").exists()
    # one science again (seed 1 under seed 0's spec, into fresh results): pooled as before
    spec["agent"]["learning_rate"] = json.loads((runs / "smoke-ram" / "seed-0" / "spec.json").read_text())[
        "agent"
    ]["learning_rate"]
    spec_path.write_text(json.dumps(spec))
    analyze(mixed, tmp_path / "same", "smoke-ram", None, PROTOCOL)
    assert "seeds (2)" in compare(tmp_path / "same", ["smoke-ram"], "steps", PROTOCOL.protocol_id)


@pytest.mark.unit
@pytest.mark.parametrize("layout", ["foreign", "holds-results", "holds-runs", "a-file"])
def test_publish_never_replaces_a_folder_it_did_not_write(tmp_path, layout):
    """Issue 21 item 1: PUBLISHED naming an existing folder of someone else's (or one holding
    RESULTS or RUNS) was deleted whole after "published N files". Now: exit 2, nothing touched."""
    import subprocess
    import sys

    runs, results, out = tmp_path / "runs", tmp_path / "results", tmp_path / "pub"
    if layout == "foreign":
        (out / "notes").mkdir(parents=True)
        (out / "notes" / "mine.txt").write_text("keep me")
    elif layout == "holds-results":
        results = out / "results"
        (results / "summary").mkdir(parents=True)
    elif layout == "holds-runs":
        runs = out / "training"
        (runs / "smoke-ram" / "seed-0").mkdir(parents=True)
    else:
        out.write_text("a file")
    before = sorted((p, p.read_bytes() if p.is_file() else b"") for p in tmp_path.rglob("*"))
    got = subprocess.run(
        [sys.executable, "-m", "analysis", "publish", "--exps", "smoke-ram", "--runs", str(runs),
         "--results", str(results), "--out", str(out)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert got.returncode == 2, got.stdout + got.stderr
    assert got.stderr.startswith("error: PUBLISHED=") and "Traceback" not in got.stderr, got.stderr
    assert sorted((p, p.read_bytes() if p.is_file() else b"") for p in tmp_path.rglob("*")) == before


def test_publish_of_real_results_into_a_foreign_folder_touches_nothing(runs, tmp_path):
    """Issue 21 item 1 with something to publish: before, the folder was replaced whole."""
    results, out = tmp_path / "results", tmp_path / "mine"
    analyze(runs, results, "smoke-ram", None, PROTOCOL)
    (out / "runs-of-a-colleague").mkdir(parents=True)
    (out / "runs-of-a-colleague" / "notes.txt").write_text("keep me")
    with pytest.raises(LookupError, match="did not write"):
        publish(runs, results, ["smoke-ram"], out, PROTOCOL)
    assert [p.name for p in out.rglob("*")] == ["runs-of-a-colleague", "notes.txt"]
    assert not list(tmp_path.glob(".tmp-*")) and not list(tmp_path.glob(".old-*"))


def test_publish_refuses_an_unfinished_run_unless_partial_and_then_says_so(runs, tmp_path):
    """A run still short of its target, or with a committed checkpoint not evaluated, was
    published like a finished one (the page said "published weights"). Now it is refused,
    nothing written, naming the run and why; PARTIAL publishes it with the reason on the page."""
    import json

    short = tmp_path / "runs"
    shutil.copytree(runs, short)
    shutil.rmtree(short / "smoke-ram" / "seed-0" / "checkpoints" / "step-0000003000")
    results, out = tmp_path / "results", tmp_path / "published"
    analyze(short, results, "smoke-ram", None, PROTOCOL)
    with pytest.raises(
        LookupError, match=r"smoke-ram seed 0: not submitted, newest checkpoint 2,000 of 3,000 steps"
    ):
        publish(short, results, ["smoke-ram"], out, PROTOCOL)
    assert not out.exists() and not list(tmp_path.glob(".tmp-*"))
    # the whole run trained; one checkpoint's rows gone, another's measured other weights (a
    # row of an older checkpoint at that step): both are "not evaluated"
    whole = tmp_path / "whole-results"
    analyze(runs, whole, "smoke-ram", None, PROTOCOL)
    (gone,) = (whole / "summary").rglob("ckpt-0000001000-*.parquet")
    gone.unlink()
    (other_weights,) = (whole / "summary").rglob("ckpt-0000002000-*.parquet")
    table = pq.read_table(other_weights)
    sha = table.schema.get_field_index("checkpoint_sha256")
    pq.write_table(table.set_column(sha, "checkpoint_sha256", [["0" * 64] * table.num_rows]), other_weights)
    with pytest.raises(LookupError, match=r"checkpoint\(s\) 1,000, 2,000 not evaluated"):
        publish(runs, whole, ["smoke-ram"], out, PROTOCOL)
    assert not out.exists()

    done = publish(short, results, ["smoke-ram"], out, PROTOCOL, partial=True)
    assert any("PARTIAL" in n for n in done.notes)
    marker = json.loads((out / ".publication.json").read_text())
    assert marker["partial"] == [
        {"experiment": "smoke-ram", "seed": 0, "why": "not submitted, newest checkpoint 2,000 of 3,000 steps"}
    ]
    record = json.loads((out / "runs" / "smoke-ram" / "seed-0" / "training.json").read_text())
    assert (record["complete"], record["newest_checkpoint_step"], record["target_steps"]) == (
        False,
        2000,
        3000,
    )
    page = (out / "report" / "index.html").read_text()
    assert (
        'data-partial="1"' in page and "partial (not submitted)" in page and "published weights" not in page
    )
    # a finished run fully evaluated: complete, no banner
    analyze(runs, tmp_path / "all", "smoke-ram", None, PROTOCOL)
    publish(runs, tmp_path / "all", ["smoke-ram"], out, PROTOCOL)
    record = json.loads((out / "runs" / "smoke-ram" / "seed-0" / "training.json").read_text())
    assert (record["complete"], record["state"], record["not_evaluated_steps"]) == (True, "finished", [])
    assert json.loads((out / ".publication.json").read_text())["partial"] == []
    assert "data-partial" not in (out / "report" / "index.html").read_text()


def test_publish_keeps_an_earlier_publications_experiments_whose_runs_are_gone(runs, tmp_path):
    """Publishing a new sweep replaced the whole publication, so the experiments whose run
    folders were gone (published sessions before) were deleted with it. KEEP carries them over,
    rows, weights, plots and videos unchanged, and the tables compare them with the new ones."""
    import json

    results, out = tmp_path / "results", tmp_path / "published"
    analyze(runs, results, "smoke-ram", None, PROTOCOL)
    publish(runs, results, ["smoke-ram"], out, PROTOCOL)
    before = {
        p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file() and "smoke-ram" in str(p)
    }
    before = {
        k: v
        for k, v in before.items()
        if k.parts[0] in ("summary", "episodes", "runs", "videos") and k.name != ".verified.json"  # a cache
    }
    # a second experiment, in run folders of its own; the first one's run folders are gone
    other = tmp_path / "other-runs"
    shutil.copytree(runs / "smoke-ram", other / "smoke-ram-b")
    spec_path = other / "smoke-ram-b" / "seed-0" / "spec.json"
    spec_path.write_text(json.dumps({**json.loads(spec_path.read_text()), "name": "smoke-ram-b"}))
    analyze(other, results, "smoke-ram-b", None, PROTOCOL)

    for keep, why in ((["nope"], "not in the publication"), (["smoke-ram-b"], "not in the publication")):
        with pytest.raises(LookupError, match=why):
            publish(other, results, ["smoke-ram-b"], out, PROTOCOL, keep=keep)
    with pytest.raises(LookupError, match="also published now"):
        publish(runs, results, ["smoke-ram"], out, PROTOCOL, keep=["smoke-ram"])
    with pytest.raises(LookupError, match="evaluated under protocol"):
        other_protocol = Protocol(episodes=2, max_episode_steps=500, parallel_games=2)
        publish(other, results, ["smoke-ram-b"], out, other_protocol, keep=["all"])
    with pytest.raises(LookupError, match=r"nothing \(no earlier publication\)"):
        publish(other, results, ["smoke-ram-b"], tmp_path / "new", PROTOCOL, keep=["smoke-ram"])
    assert {
        p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.relative_to(out) in before
    } == before

    done = publish(other, results, ["smoke-ram-b"], out, PROTOCOL, keep=["all"])
    assert "smoke-ram: kept from the earlier publication as it was" in done.notes
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.relative_to(out) in before}
    assert after == before  # rows, weights, training record and video byte for byte
    # the earlier experiment stays first: the tables' columns keep their order
    assert json.loads((out / ".publication.json").read_text())["experiments"] == ["smoke-ram", "smoke-ram-b"]
    assert set(tables.read(out, "summary")["experiment"].to_pylist()) == {"smoke-ram", "smoke-ram-b"}
    by_steps = pq.read_table(out / "compare" / "by-steps.parquet")
    assert set(by_steps["experiment"].to_pylist()) >= {"smoke-ram", "smoke-ram-b"}
    page = (out / "report" / "index.html").read_text()
    assert 'id="s-exp-smoke-ram"' in page and 'id="s-exp-smoke-ram-b"' in page
    assert any(p.name.startswith("q-values-smoke-ram-seed-0-") for p in (out / "plots").glob("*.png"))
    # published again naming neither: refused, since it may be the only copy; DROP deletes it
    with pytest.raises(LookupError, match="holds smoke-ram, not named now"):
        publish(other, results, ["smoke-ram-b"], out, PROTOCOL)
    assert (out / "runs" / "smoke-ram").is_dir()
    publish(other, results, ["smoke-ram-b"], out, PROTOCOL, drop=["smoke-ram"])
    assert not (out / "runs" / "smoke-ram").exists()
    assert json.loads((out / ".publication.json").read_text())["experiments"] == ["smoke-ram-b"]


@pytest.mark.unit
def test_a_sweep_published_beside_earlier_experiments_does_not_cut_their_tables():
    """Publishing a 300k-step sweep beside 1M-step experiments (KEEP=all) made the sweep the
    first experiment, whose checkpoints were the comparison's budgets: every row past 300k of
    the earlier tables was gone. The earlier publication's order stays first, and the budgets
    are every experiment's checkpoints whatever the order."""
    from analysis.compare import seed_scores
    from analysis.publish import publication_order

    order = publication_order(["long", "other"], published=["sweep.a", "sweep.b"], kept=["long", "other"])
    assert order == ["long", "other", "sweep.a", "sweep.b"]
    assert publication_order(["long", "other"], ["long"], ["other"]) == ["long", "other"]  # published again
    assert publication_order(["long", "other"], ["new"], ["other"]) == ["other", "new"]  # long dropped
    assert publication_order([], ["b", "a"], []) == ["b", "a"]  # no earlier one: EXPS's order

    def row(exp: str, seed: int, step: int) -> dict:
        return {"experiment": exp, "seed": seed, "checkpoint_step": step, "reward_mean": step / 1e5}

    rows = [row("long", 0, s) for s in (100_000, 500_000, 1_000_000)]
    rows += [row(e, seed, s) for e in ("sweep.a", "sweep.b") for seed in (0, 1) for s in (100_000, 300_000)]
    rows += [row("other", 0, s) for s in (100_000, 1_000_000)]
    summary = pa.Table.from_pylist(rows)
    scores = seed_scores(summary, order, "steps")
    assert sorted({b for b, _, _ in scores}) == [100_000, 300_000, 500_000, 1_000_000]  # every one's
    assert {b: picks[0]["reward_mean"] for b, e, picks in scores if e == "long"} == {
        100_000: 1.0, 300_000: 1.0, 500_000: 5.0, 1_000_000: 10.0
    }  # fmt: skip
    sweep_first = seed_scores(summary, ["sweep.a", "sweep.b", "long", "other"], "steps")
    assert sorted({b for b, _, _ in sweep_first}) == [100_000, 300_000, 500_000, 1_000_000]  # none cut


def _hand_summary(root: Path, exp: str, seed: int, steps: list[int], protocol_id: str) -> None:
    """Summary rows of one seed at ``steps`` (its lives and hours per seed, as real runs have)."""
    for step in steps:
        mean = step / 1e5 + seed
        row = {
            "checkpoint_step": step, "checkpoint_frames": 4 * step, "training_lives": step // 97 + seed,
            "train_wall_s": step * (0.036 + 0.001 * seed), "checkpoint_sha256": f"{exp}-{seed}-{step}",
            "protocol_id": protocol_id, "spec_digest": f"digest-{exp}", "game": "breakout", "n_episodes": 100,
            "reward_mean": mean, "reward_min": mean - 1, "reward_max": mean + 1, "reward_std": 0.5,
            "reward_median": mean, "reward_iqm": mean, "reward_mean_ci_low": mean - 0.5,
            "reward_mean_ci_high": mean + 0.5, "n_truncated": 0, "human_normalized_mean": 0.0,
        }  # fmt: skip
        table = pa.Table.from_pylist([row], schema=tables.SUMMARY_SCHEMA)
        folder = tables.partition_dir(root, "summary", exp, seed)
        assert tables.write_once(table, folder / tables.file_name(step, protocol_id))


def _md_cells(md: str) -> dict[tuple[str, str], str]:
    """The markdown matched table as {(budget label, experiment): cell}."""
    lines = [ln for ln in md.splitlines() if ln.startswith("| ")]
    head = [c.strip() for c in lines[0].strip("|").split("|")][1:]
    out = {}
    for ln in lines[1:]:
        cells = [c.strip() for c in ln.strip("|").split("|")]
        out.update({(cells[0], e): c for e, c in zip(head, cells[1:], strict=True)})
    return out


@pytest.mark.unit
def test_compare_keeps_every_experiments_and_seeds_checkpoints(tmp_path):
    """Audit item 4: a sweep published beside an earlier experiment (KEEP=all) whose checkpoints
    were not on the earlier one's steps lost every row (its columns '-', its improvement rows
    none): the budgets were the first experiment's first seed's checkpoints. So were an
    experiment's later budgets when its first seed stopped before the others. The budgets are
    every checkpoint of every seed of every experiment, through the compare CLI, and a '-'
    where an experiment has a checkpoint within the budget says why."""
    import subprocess
    import sys

    from analysis.compare import BUDGETS, absent_note
    from tests.helpers import ROOT

    results, pid = tmp_path / "published", Protocol().protocol_id
    _hand_summary(results, "paper", 0, [250_000, 500_000, 750_000, 1_000_000], pid)
    for exp in ("paper.lr1e-3", "paper.lr2.5e-4"):
        for seed in (0, 1, 2):
            _hand_summary(results, exp, seed, [80_000, 160_000, 240_000], pid)
    # a first seed that stopped at 200k, the others at 400k
    _hand_summary(results, "uneven", 0, [100_000, 200_000], pid)
    for seed in (1, 2):
        _hand_summary(results, "uneven", seed, [100_000, 200_000, 300_000, 400_000], pid)

    def cli(exps: str, by: str, pairs: str = "") -> str:
        out = subprocess.run(
            [sys.executable, "-m", "analysis", "compare", "--exps", exps, "--by", by,
             "--results", str(results), "--pairs", pairs],
            capture_output=True, text=True, cwd=ROOT, timeout=300,
        )  # fmt: skip
        assert out.returncode == 0, out.stdout + out.stderr
        return (results / "compare" / f"by-{by}.md").read_text()

    sweep = ["paper.lr1e-3", "paper.lr2.5e-4"]
    for by in ("steps", "lives", "hours"):
        md = cli(" ".join(["paper", *sweep]), by, f"{sweep[0]}:{sweep[1]} {sweep[1]}:{sweep[0]}")
        rows = pq.read_table(results / "compare" / f"by-{by}.parquet").to_pylist()
        column, scale = BUDGETS[by]
        summary = tables.read(results, "summary", pid).to_pylist()
        for exp in [*sweep, "paper"]:  # every checkpoint of every seed is a budget with a row there
            theirs = {r[column] * scale for r in summary if r["experiment"] == exp}
            shown = {r["budget"] for r in rows if r["experiment"] == exp}
            assert all(any(abs(b - x) <= 1e-9 * x for x in shown) for b in theirs), (exp, by)
        improved = pq.read_table(results / "compare" / "improvement.parquet").to_pylist()
        pairs = {(r["experiment_x"], r["experiment_y"]) for r in improved}
        assert {tuple(sweep), tuple(sweep[::-1])} <= pairs
        cells = _md_cells(md)
        for (label, exp), cell in cells.items():  # a bare '-' only where nothing was evaluated by then
            if cell == "-" and by != "hours":  # (hours are labelled rounded)
                budget = float(label.replace(",", ""))
                firsts = [r[column] * scale for r in summary if r["experiment"] == exp]
                assert min(firsts) > budget * (1 + 1e-6), (by, label, exp)
        if by == "steps":
            assert cells[("240,000", "paper.lr1e-3")].startswith("IQM 3.4 [")  # 2.4 + seeds 0, 1, 2
            assert cells[("250,000", "paper.lr1e-3")] == "- (trained to 240,000)"
            assert cells[("240,000", "paper")] == "-"  # nothing of it evaluated by then
            assert [r["budget"] for r in rows if r["experiment"] == "paper.lr1e-3"] == [80e3, 160e3, 240e3]
    # the column names are the contract they were
    assert pq.read_table(results / "compare" / "by-steps.parquet").schema.names[:4] == [
        "budget_by", "budget", "experiment", "n_seeds"
    ]  # fmt: skip
    # the page: the sweep's cells in its table, and its '-' past its end says why
    page = subprocess.run(
        [sys.executable, "-m", "analysis", "report", "--exps", " ".join(["paper", *sweep]),
         "--results", str(results)],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert page.returncode == 0, page.stdout + page.stderr
    html = (results / "report" / "index.html").read_text()
    assert "<td>- (trained to 240,000)</td>" in html and "<td>-</td>" in html  # paper before 250k

    cli("uneven", "steps")
    rows = {r["budget"]: r for r in pq.read_table(results / "compare" / "by-steps.parquet").to_pylist()}
    assert sorted(rows) == [100e3, 200e3, 300e3, 400e3]
    assert (rows[400e3]["seeds"], rows[400e3]["checkpoint_steps"]) == ("1,2", "400000,400000")
    assert rows[200e3]["n_seeds"] == 3
    # seeds evaluated by a budget that stop before it, the others first evaluated after it: said
    assert absent_note([50.0, 90.0, 150.0, 300.0], 100.0, "steps") == (
        "- (the seeds evaluated by then stop before it; the others are first evaluated after it)"
    )
    assert absent_note([150.0, 300.0], 100.0, "steps") == "-"
    assert absent_note([50.0, 90.0], 100.0, "steps") == "- (trained to 90)"


@pytest.mark.unit
def test_trained_to_reads_as_the_tables_own_label_of_that_budget():
    """Audit: a table whose hours budgets need more decimals to stay apart labelled its rows
    with them, but "- (trained to N)" used the single budget's shorter label (0.500 beside the
    row labelled 0.5000), so the note named no row of its table."""
    from analysis.compare import markdown_matched

    def row(exp: str, budget_h: float) -> dict:
        return {"budget": budget_h, "experiment": exp, "n_seeds": 1, "basis": "episodes (100)",
                "reward_mean": 1.0, "ci_low": 0.5, "ci_high": 1.5}  # fmt: skip

    a_end_h, later_h = 1800 / 3600, 1800.4 / 3600  # 0.4 s apart: 0.500 both at 3 digits
    table = pa.Table.from_pylist([row("a", a_end_h), row("b", a_end_h), row("b", later_h)])
    cells = _md_cells(markdown_matched(table, ["a", "b"], "hours"))
    assert {label for label, _ in cells} == {"0.5000", "0.5001"}
    assert cells[("0.5001", "a")] == "- (trained to 0.5000)"


@pytest.mark.unit
def test_keep_and_drop_name_every_experiment_a_publish_would_delete():
    """What KEEP and DROP accept, checked on the earlier publication's mark alone."""
    from analysis.publish import kept_experiments

    earlier = {"experiments": ["a", "a.lr1e-3", "b"], "protocol_id": PROTOCOL.protocol_id}
    out = Path("/nowhere")

    def kept(exps, keep=(), drop=(), mark=earlier, protocol=PROTOCOL):
        return kept_experiments(out, mark, list(exps), list(keep), list(drop), protocol)

    assert kept(["a", "a.lr1e-3", "b"]) == []  # all published again
    assert kept(["c"], keep=["all"]) == ["a", "a.lr1e-3", "b"]
    assert kept(["a"], keep=["a.lr1e-3"], drop=["b"]) == ["a.lr1e-3"]  # exact names, not prefixes
    assert kept(["c"], drop=["all"]) == []
    assert kept(["c"], keep=["all"], drop=["b"]) == ["a", "a.lr1e-3"]  # DROP wins over KEEP=all
    assert kept(["c"], keep=["all"], mark={}) == []  # no earlier publication: nothing to keep
    for args, why in (
        ((["c"],), r"holds a, a\.lr1e-3, b, not named now"),
        ((["a"], ["a.lr1e-3"]), "holds b, not named now"),
        ((["c"], ["x"]), "KEEP: not in the publication"),
        ((["c"], [], ["x"]), "DROP: not in the publication"),
        ((["a"], ["a"]), "KEEP: a also published now"),
        ((["c"], ["a"], ["a"]), "KEEP and DROP both name a"),
        ((["c"], ["a"], [], {"experiments": "abc"}), "KEEP: not in the publication"),  # not a list
    ):
        with pytest.raises(LookupError, match=why):
            kept(*args)
    other = Protocol(episodes=2, max_episode_steps=500, parallel_games=2)
    with pytest.raises(LookupError, match="evaluated under protocol"):
        kept(["c"], keep=["all"], protocol=other)
    assert kept(["c"], drop=["all"], protocol=other) == []  # nothing kept: no rows to compare


@pytest.mark.unit
def test_a_training_record_of_the_wrong_shape_is_not_trusted(tmp_path):
    """A torn or hand-edited training.json crashed publish and the page (None formatted as a
    number); now it reads as no record."""
    import json

    from analysis.publish import read_record

    good = {
        "state": "budget", "newest_checkpoint_step": 300_000, "target_steps": 300_000,
        "checkpoints_committed": 3, "not_evaluated_steps": [], "unevaluable_steps": [], "error": None,
        "complete": True, "published_at": "2026-12-17T16:00:00Z",
    }  # fmt: skip
    path = tmp_path / "training.json"
    path.write_text(json.dumps(good))
    assert read_record(path) == good
    for bad in (
        {"complete": False},
        {**good, "newest_checkpoint_step": None},
        {**good, "target_steps": True},
        {**good, "not_evaluated_steps": ["x"]},
        {**good, "error": 3},
        {k: v for k, v in good.items() if k != "error"},  # why_partial reads it
        [good],
    ):
        path.write_text(json.dumps(bad))
        assert read_record(path) is None, bad
    path.write_text('{"state": "bud')
    assert read_record(path) is None


@pytest.mark.unit
def test_a_publication_whose_contents_are_unknown_is_never_replaced(tmp_path):
    """An unreadable mark skipped the check of what a publish would delete; a publish killed
    between its two renames left the publication aside as .old-*, and the next one then saw
    nothing to keep. Both are refused now, before any run is read."""
    runs, results = tmp_path / "runs", tmp_path / "results"
    out = tmp_path / "published"
    out.mkdir()
    (out / ".publication.json").write_text('{"kind": "publ')
    (out / "summary").mkdir()
    with pytest.raises(LookupError, match="unreadable or not a publication's mark"):
        publish(runs, results, ["smoke-ram"], out, PROTOCOL)
    (out / ".publication.json").write_text("[1, 2]")
    with pytest.raises(LookupError, match="unreadable or not a publication's mark"):
        publish(runs, results, ["smoke-ram"], out, PROTOCOL)
    assert sorted(p.name for p in out.iterdir()) == [".publication.json", "summary"]
    out.rename(tmp_path / ".old-published-4242")
    with pytest.raises(LookupError, match=r"\.old-published-4242 holds the publication a killed publish"):
        publish(runs, results, ["smoke-ram"], out, PROTOCOL)
    assert not out.exists() and (tmp_path / ".old-published-4242" / "summary").is_dir()


def test_each_checkpoint_is_evaluated_inside_its_slot_asking_for_the_cores_it_can_use(
    runs, tmp_path, monkeypatch
):
    import analysis.analyze

    monkeypatch.setattr(analysis.analyze, "pick_device", lambda kind: torch.device("cpu"))  # a GPU too
    asked: list[int] = []

    @contextlib.contextmanager
    def slot(most: int):
        asked.append(most)
        yield 1  # one slot held: one worker, in this process

    report = analyze(runs, tmp_path, "smoke-ram", None, PROTOCOL, slot=slot)
    assert report.evaluated == 3 and asked == [len(os.sched_getaffinity(0))] * 3  # CPU: a worker per core


@pytest.mark.unit
def test_ctrl_c_during_analyze_is_one_line_naming_what_was_evaluated_and_what_waits(
    tmp_path, capsys, monkeypatch
):
    import analysis.analyze as analyze_module
    from analysis.__main__ import main
    from tests.helpers import untrained_run

    spec = small_spec("smoke-ram", seed=0)
    for seed in (0, 1):
        untrained_run(tmp_path / "runs", small_spec("smoke-ram", seed=seed), (1000, 2000, 3000))
    real = analyze_module._evaluate_with_progress
    calls = []

    def ctrl_c_on_the_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(analyze_module, "_evaluate_with_progress", ctrl_c_on_the_second)
    argv = ["evaluate", "--exp", spec.name, "--runs", str(tmp_path / "runs")]
    argv += ["--results", str(tmp_path / "res"), "--episodes", "2", "--max-episode-steps", "200"]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert "interrupted: smoke-ram: 1 checkpoint evaluated and written (2 episodes)" in err
    assert "still waiting: seed 0 at steps 2,000, 3,000; seed 1 not looked at" in err
    done = tables.read(tmp_path / "res", "summary")
    assert (done["seed"].to_pylist(), done["checkpoint_step"].to_pylist()) == ([0], [1000])
    assert not list((tmp_path / "res").rglob(".tmp-*"))  # nothing half-written
    monkeypatch.undo()
    # a Ctrl-C while a seed's checkpoints are verified (hashed: the long part with a replay)
    real_evaluable = analyze_module.evaluable
    monkeypatch.setattr(analyze_module, "evaluable", lambda *a: (_ for _ in ()).throw(KeyboardInterrupt))
    assert main(argv) == 130
    assert "still waiting: seed 0, whose checkpoints were being verified; seed 1 not looked at" in (
        capsys.readouterr().err
    )
    monkeypatch.setattr(analyze_module, "evaluable", real_evaluable)
    assert main(argv) == 0  # the next analyze evaluates exactly what waited
    assert tables.read(tmp_path / "res", "summary").num_rows == 6


@pytest.mark.unit
def test_an_interrupted_evaluation_ends_its_workers_at_once(tmp_path):
    import multiprocessing as mp
    import signal

    from tests.helpers import untrained_run

    spec = small_spec("smoke-ram")
    run = untrained_run(tmp_path / "runs", spec, (1000,))
    weights = ck.load_torch(ck.verify(run.checkpoint_dir(1000)), "model")
    net, _ = load_network(spec, weights, torch.device("cpu"))
    workers: list = []

    def ctrl_c(episode):  # each worker has hundreds of capped games left to play
        workers.extend(mp.active_children())
        raise KeyboardInterrupt

    long = Protocol(episodes=400, max_episode_steps=27_000, parallel_games=2)
    with pytest.raises(KeyboardInterrupt):
        evaluate(spec, net, long, torch.device("cpu"), on_episode=ctrl_c, workers=2)
    assert len(workers) == 2
    # ended by the parent (SIGTERM), not left to play out their shares (exit 0)
    assert [w.exitcode for w in workers] == [-signal.SIGTERM] * 2


@pytest.mark.unit
def test_a_ctrl_c_in_a_workers_start_is_not_its_end(tmp_path):
    """A Ctrl-C reaches the terminal's whole process group, workers included. In a worker's
    first second (importing torch, before its initializer ignores SIGINT) it ended the worker
    with a traceback of its own, and the pool broke. Each worker here gets SIGINT every 20 ms
    from the moment it exists: the evaluation still ends whole."""
    import multiprocessing as mp
    import signal

    from tests.helpers import untrained_run

    spec = small_spec("smoke-ram")
    run = untrained_run(tmp_path / "runs", spec, (1000,))
    weights = ck.load_torch(ck.verify(run.checkpoint_dir(1000)), "model")
    net, _ = load_network(spec, weights, torch.device("cpu"))
    stop, hit = threading.Event(), set()

    def ctrl_c_the_workers() -> None:
        while not stop.wait(0.02):
            for child in mp.active_children():
                with contextlib.suppress(ProcessLookupError, TypeError):
                    os.kill(child.pid, signal.SIGINT)
                    hit.add(child.pid)

    sender = threading.Thread(target=ctrl_c_the_workers, daemon=True)
    sender.start()
    try:
        done = evaluate(spec, net, PROTOCOL, torch.device("cpu"), parallel_games=2, workers=2)
    finally:
        stop.set()
        sender.join()
    assert len(hit) == 2  # both workers were sent it
    assert [e.episode for e in done] == list(range(PROTOCOL.episodes))


@pytest.mark.unit
def test_a_ctrl_c_while_workers_are_spawned_is_raised_once_they_all_are():
    """Audit: with a second thread in the process (tqdm's monitor), a Ctrl-C while workers were
    spawned was taken there and raised at once, between a worker's start and its registration
    (a worker the parent could not end). It is now recorded and raised after the window."""
    import signal

    from analysis.workers import _ctrl_c_held

    idle = threading.Event()
    other = threading.Thread(target=idle.wait, daemon=True)  # SIGINT not blocked in this one
    other.start()
    reached = []
    try:
        with pytest.raises(KeyboardInterrupt), _ctrl_c_held():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)
            reached.append("the whole window")
    finally:
        idle.set()
    assert reached == ["the whole window"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # as it was
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, set())


@pytest.mark.unit
def test_two_checkpoints_at_one_lives_budget_count_as_the_newest():
    """No life lost between two checkpoints (Pong, Freeway, dense checkpoints): one budget of
    lives, where the seed's newer checkpoint is its result, not the older one."""
    from analysis.compare import seed_scores

    rows = [
        {"experiment": "x", "seed": 0, "checkpoint_step": 100, "training_lives": 10, "reward_mean": 1.0},
        {"experiment": "x", "seed": 0, "checkpoint_step": 200, "training_lives": 10, "reward_mean": 5.5},
    ]
    ((budget, exp, picks),) = seed_scores(pa.Table.from_pylist(rows), ["x"], "lives")
    assert (budget, exp, [p["checkpoint_step"] for p in picks]) == (10.0, "x", [200])


@pytest.mark.unit
def test_q_values_follow_each_seeds_own_rows_not_another_seeds_at_the_same_step(tmp_path, capsys):
    """Seed 0's newest checkpoint unevaluated (here: trained with the old RAM actions) while
    seed 1 has a row at that step: analyze drew seed 0's Q-values from rows it does not have
    and stopped with a bare FileNotFoundError after writing the tables."""
    from analysis.__main__ import main
    from dqn_core.networks import build_q_network
    from tests.helpers import untrained_run

    runs = tmp_path / "runs"
    old = untrained_run(runs, small_spec("smoke-ram", seed=0), (1000,))
    untrained_run(runs, small_spec("smoke-ram", seed=1), (1000, 2000))
    net = build_q_network("ram", 3, (128,), small_spec("smoke-ram").agent.mlp_hidden_sizes)
    state = {"counters": {"lives_lost": 0, "train_wall_s": 1.0}, "action_map": "before-left"}
    ck.write_checkpoint(old.checkpoint_dir(2000), 2000, {"model": net.state_dict()}, {}, state)
    argv = ["evaluate", "--exp", "smoke-ram", "--runs", str(runs), "--results", str(tmp_path / "res")]
    assert main([*argv, "--episodes", "2", "--max-episode-steps", "200"]) == 0, capsys.readouterr().err
    plots = sorted(p.name for p in (tmp_path / "res" / "plots").glob("q-values-*"))
    assert plots == [
        "q-values-smoke-ram-seed-0-step-0000001000.png",
        "q-values-smoke-ram-seed-1-step-0000002000.png",
    ]


@pytest.mark.unit
def test_an_experiment_named_twice_in_exps_is_compared_once(tmp_path):
    from analysis.__main__ import main

    for exp in ("a", "b"):
        for seed in (0, 1):
            _hand_summary(tmp_path, exp, seed, [1000, 2000], PROTOCOL.protocol_id)
    argv = ["compare", "--exps", "a b a", "--results", str(tmp_path), "--by", "steps"]
    assert main([*argv, "--episodes", str(PROTOCOL.episodes), "--max-episode-steps", "3000"]) == 0
    rows = pq.read_table(tmp_path / "compare" / "by-steps.parquet").to_pylist()
    keys = [(r["budget"], r["experiment"]) for r in rows]
    assert len(keys) == len(set(keys)) == 4


@pytest.mark.unit
def test_videos_skip_a_seed_not_yet_evaluated_and_refuse_cartpole(tmp_path, capsys):
    from analysis.__main__ import main
    from jobs.catalogue import load_experiment
    from tests.helpers import untrained_run

    runs, res = tmp_path / "runs", tmp_path / "res"
    for seed in (0, 1):
        untrained_run(runs, small_spec("smoke-ram", seed=seed), (1000,))
    protocol = ["--episodes", "2", "--max-episode-steps", "200", "--runs", str(runs), "--results", str(res)]
    assert main(["evaluate", "--exp", "smoke-ram", "--seed", "1", *protocol]) == 0
    capsys.readouterr()
    assert main(["videos", "--exp", "smoke-ram", *protocol]) == 0  # seed 0 is queued: not a stop
    out = capsys.readouterr().out
    assert "note: smoke-ram seed 0: nothing evaluated" in out and "seed-1" in out
    assert not list((res / "videos").rglob("seed-0/*")) and list((res / "videos").rglob("seed-1/*.mp4"))
    untrained_run(runs, load_experiment("cartpole", 0), (1000,))
    assert main(["videos", "--exp", "cartpole", *protocol]) == 2
    assert "CartPole has no screen to record" in capsys.readouterr().err


@pytest.mark.unit
def test_the_literature_rows_stand_at_the_steps_every_seed_reached():
    """Seed 1 stopped at 100: seed 0's 200 alone was the experiment's "final" and "best"."""
    from analysis.compare import against_literature

    rows = [
        {"experiment": "y", "seed": 0, "checkpoint_step": 100, "reward_mean": 10.0, "game": "breakout"},
        {"experiment": "y", "seed": 0, "checkpoint_step": 200, "reward_mean": 50.0, "game": "breakout"},
        {"experiment": "y", "seed": 1, "checkpoint_step": 100, "reward_mean": 2.0, "game": "breakout"},
    ]
    table = against_literature(pa.Table.from_pylist(rows), ["y"]).to_pylist()
    ours = [(r["agent"], r["score"]) for r in table if r["agent"].startswith("y ")]
    assert ours == [("y (final, step 100)", 6.0), ("y (best, step 100)", 6.0)]
    alone = [{**r, "checkpoint_step": 300} if r["seed"] == 1 else r for r in rows]  # no step of both
    labels = [r["agent"] for r in against_literature(pa.Table.from_pylist(alone), ["y"]).to_pylist()]
    assert "y (final, step 300, 1 of 2 seeds)" in labels and "y (best, step 200, 1 of 2 seeds)" in labels


@pytest.mark.unit
def test_the_page_shows_only_its_experiments_plots_and_one_profile_per_compare(tmp_path):
    from analysis import report
    from analysis.__main__ import main

    for exp in ("a", "b", "c"):
        for seed in (0, 1):
            _hand_summary(tmp_path, exp, seed, [1000, 2000], PROTOCOL.protocol_id)
    argv = ["compare", "--results", str(tmp_path), "--by", "steps", "--episodes", str(PROTOCOL.episodes)]
    argv += ["--max-episode-steps", "3000"]
    assert main([*argv, "--exps", "a c"]) == 0  # an earlier compare, of another set
    assert main([*argv, "--exps", "a b", "--profile-at", "1000"]) == 0
    assert main([*argv, "--exps", "a b"]) == 0  # its profile now at 2000: the one at 1000 is gone
    profiles = sorted(p.name for p in (tmp_path / "plots").glob("profile-a-vs-b-*"))
    assert profiles == ["profile-a-vs-b-at-2000-steps.png"]
    html = report.write_report(tmp_path, None, ["a", "b"]).read_text()
    assert "compare-a-vs-b-by-steps.png" in html and "profile-a-vs-b-at-2000-steps.png" in html
    assert "a-vs-c" not in html  # another set's plots are not this page's


@pytest.mark.unit
def test_make_report_is_told_the_protocol_and_names_experiments_of_another(tmp_path, capsys):
    from analysis.__main__ import main

    other = Protocol(episodes=4, max_episode_steps=3_000)
    for seed in (0, 1):
        _hand_summary(tmp_path, "a", seed, [1000, 2000], PROTOCOL.protocol_id)
        _hand_summary(tmp_path, "b", seed, [1000, 2000], other.protocol_id)
    mine = ["--episodes", str(PROTOCOL.episodes), "--max-episode-steps", "3000"]
    assert main(["report", "--results", str(tmp_path), *mine]) == 0
    err = capsys.readouterr().err
    assert f"warning: b has no rows under EPISODES={PROTOCOL.episodes} MAX_EPISODE_STEPS=3000" in err, err
    rows = pq.read_table(tmp_path / "compare" / "by-steps.parquet").to_pylist()
    assert {r["experiment"] for r in rows} == {"a"}  # a, under the protocol asked for


def test_over_the_episodes_cap_a_publication_keeps_the_episodes_of_its_weights(runs, tmp_path, monkeypatch):
    """Above the cap a run's episodes went wholly: now those of the exported newest weights and
    of the best checkpoint (its video) stay, and the note says what was left out."""
    import analysis.publish as publish_module

    results, out = tmp_path / "results", tmp_path / "published"
    analyze(runs, results, "smoke-ram", None, PROTOCOL)
    monkeypatch.setattr(publish_module, "EPISODES_MAX_BYTES", 1)
    done = publish(runs, results, ["smoke-ram"], out, PROTOCOL)
    kept = set(tables.read(out, "episodes")["checkpoint_step"].to_pylist())
    summary = tables.read(out, "summary").to_pylist()
    best = max(summary, key=lambda r: (r["reward_mean"], r["checkpoint_step"]))["checkpoint_step"]
    assert kept == {3000, best} and len(summary) == 3
    (note,) = [n for n in done.notes if "episodes" in n]
    assert "kept" in note and f"{3 - len(kept)} other checkpoints' left out" in note
