"""The audit's items on results: the evaluation that follows training and corrupt checkpoints
(10, 14), publish's leftovers (15), one schema per published table (22), and the improvement
table's pairs (23). Each through the real command where the defect lives there."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dqn_core import checkpoint as ck
from dqn_core.run_folder import RunFolder
from jobs.catalogue import load_experiment, parse_overrides
from tests.helpers import ROOT, untrained_run

MAX_EPISODE_STEPS = "500"  # cartpole's evaluation.max_episode_steps: the rest of its protocol
EPISODES = "2"  # the fake runs' own protocol (evaluation.episodes): the follow's and status's


def fake_run(
    runs: Path, seed: int, steps: tuple[int, ...], results: Path | None = None, experiment: str = "cartpole"
) -> RunFolder:
    """A cartpole run folder (named ``experiment``) with real checkpoints of an untrained
    network, evaluated under 2 games a checkpoint; with ``results``, the evaluation follows
    training into it."""
    overrides = parse_overrides(f"evaluation.episodes={EPISODES}")
    spec = load_experiment("cartpole", seed, overrides=overrides, variant=experiment)
    run = untrained_run(runs, spec, steps, lives_per_step=10)
    if results is not None:
        run.evaluation_path.write_text(json.dumps({"follow": True, "results": str(results)}))
    return run


def cli(module: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", module, *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout
    )


def flip_a_byte(path: Path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x01  # the same size: only the sha256 tells
    path.write_bytes(bytes(raw))


def follow_cli(runs: Path, results: Path) -> subprocess.CompletedProcess:
    out = cli(
        "analysis", "follow", "--exp", "cartpole", "--seed", "0", "--runs", str(runs),
        "--results", str(results), "--episodes", EPISODES, "--max-episode-steps", MAX_EPISODE_STEPS,
    )  # fmt: skip
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stdout + out.stderr
    return out


# -- 10, 14: a corrupt checkpoint off the schedule, met by the evaluation that follows training --
@pytest.mark.unit
def test_follow_counts_names_and_moves_aside_a_corrupt_checkpoint_off_the_schedule_once(tmp_path):
    """One corrupt checkpoint read "2 failed verification" (once per pass), and one off the
    checkpoint schedule (150: a stop's or a budget's) stayed a step-* folder for good, so it
    waited for evaluation for ever (status's eval column)."""
    from jobs.follow import waiting

    runs, results = tmp_path / "runs", tmp_path / "results"
    run = fake_run(runs, 0, (100, 150, 200), results)
    flip_a_byte(run.checkpoint_dir(150) / "model.pt")
    out = follow_cli(runs, results)
    assert "evaluated 2 checkpoints" in out.stdout and "1 failed verification" in out.stdout, out.stdout
    named = [ln for ln in out.stdout.splitlines() if "step-0000000150" in ln]
    assert len(named) == 1 and "fails verification" in named[0]
    assert "moved aside to corrupt-step-0000000150-" in named[0]
    assert not run.checkpoint_dir(150).exists()
    aside = [p.name for p in run.checkpoints.iterdir() if p.name.startswith("corrupt-step-0000000150-")]
    assert len(aside) == 1 and (run.checkpoints / aside[0] / "model.pt").is_file()  # never deleted
    assert waiting(run, results) == []
    again = follow_cli(runs, results)  # nothing left to do, nothing counted again
    assert "evaluated 0 checkpoints" in again.stdout and "0 failed verification" in again.stdout


@pytest.mark.unit
def test_follow_keeps_and_evaluates_the_weights_of_a_checkpoint_whose_replay_alone_is_corrupt(tmp_path):
    """Its replay set aside, not the whole checkpoint: the weights are evaluated in the same
    follow, and none waits or is counted as failed."""
    import shutil

    from jobs.follow import waiting

    runs, results = tmp_path / "runs", tmp_path / "results"
    run = fake_run(runs, 0, (100, 150, 200), results)
    old = ck.verify(run.checkpoint_dir(150))
    model, state = ck.load_torch(old, "model"), ck.load_state(old)
    shutil.rmtree(old.path)  # written again with a replay, as the newest checkpoint keeps one
    replay = {"replay/frames": ck.np.arange(64, dtype="uint8")}
    ck.write_checkpoint(old.path, 150, {"model": model}, replay, state)
    flip_a_byte(run.checkpoint_dir(150) / "replay" / "frames.npy.zst")
    out = follow_cli(runs, results)
    assert "evaluated 3 checkpoints" in out.stdout and "0 failed verification" in out.stdout, out.stdout
    assert ck.verify(run.checkpoint_dir(150)).has_replay is False
    assert len(list(run.checkpoints.glob("corrupt-replay-step-0000000150-*"))) == 1
    assert not list(run.checkpoints.glob("corrupt-step-*")) and waiting(run, results) == []


@pytest.mark.unit
def test_a_corrupt_checkpoint_met_while_an_attempt_holds_the_run_never_waits(tmp_path):
    """While a training attempt holds the run folder nothing but it may move its checkpoints:
    the evaluation leaves the corrupt one where it is, and neither jobs.follow.waiting nor
    make status's eval column counts it; the next evaluation with the run free moves it aside."""
    from jobs.follow import waiting

    runs, results = tmp_path / "runs", tmp_path / "results"
    run = fake_run(runs, 0, (100, 150), results)
    flip_a_byte(run.checkpoint_dir(150) / "model.pt")
    holder = subprocess.Popen(
        [
            sys.executable, "-c",
            "import sys, time; from pathlib import Path; from dqn_core.run_folder import RunFolder\n"
            f"with RunFolder(Path({str(run.root)!r})).exclusive():\n"
            "    print('held', flush=True); sys.stdin.read()",
        ],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        out = follow_cli(runs, results)
        assert "1 failed verification" in out.stdout and "a training attempt holds the run" in out.stdout
        assert run.checkpoint_dir(150).is_dir()  # not touched under a running attempt
        assert waiting(run, results) == []
        status = cli("jobs", "status", "--runs", str(runs))
        assert status.returncode == 0, status.stderr
        row = next(ln for ln in status.stdout.splitlines() if ln.startswith("cartpole "))
        assert "waiting" not in row, status.stdout
    finally:
        holder.communicate("", timeout=30)
    assert waiting(run, results) == []
    out = follow_cli(runs, results)
    assert "moved aside to corrupt-step-0000000150-" in out.stdout
    assert not run.checkpoint_dir(150).exists() and not run.unverifiable_path.exists()
    # a checkpoint written anew at that step is another one: it waits until it is evaluated
    ck.write_checkpoint(run.checkpoint_dir(150), 150, {"model": {}}, {}, {"counters": {}})
    assert waiting(run, results) == [150]


def test_a_resume_moves_aside_a_corrupt_checkpoint_off_the_schedule(tmp_path):
    """The trainer moved a corrupt checkpoint aside only when it wrote that step again, which a
    stop's (or a budget's) step off the schedule never is: it stayed a step-* folder for good."""
    from dqn_core.trainer import train
    from tests.test_audit_faults import SHORT, short_spec, submit

    runs = tmp_path / "runs"
    spec = short_spec()
    run = RunFolder.of(runs, spec.name, spec.seed)
    assert train(spec, run, should_stop=lambda step: step == 300).status == "stopped"  # 200, 400, ...
    assert ck.step_of_name(run.checkpoint_dir(300)) == 300 and ck.verify(run.checkpoint_dir(300))
    flip_a_byte(run.checkpoint_dir(300) / "model.pt")
    out = submit(runs, SHORT, "--cluster", "debug")
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stdout + out.stderr
    assert "moved unverifiable step-0000000300 aside" in out.stdout + out.stderr
    assert not run.checkpoint_dir(300).exists()
    assert [p.name.startswith("corrupt-step-0000000300-") for p in run.checkpoints.iterdir()].count(True) == 1
    assert [ck.step_of_name(d) for d in ck.committed_dirs(run.checkpoints)] == [600, 400, 200]


# -- 15: what a killed publish leaves beside PUBLISHED ------------------------------------------
def evaluated_fake_runs(tmp_path: Path) -> tuple[Path, Path]:
    """A cartpole run of 2 checkpoints, evaluated (2 games each): publishable with PARTIAL=1."""
    runs, results = tmp_path / "runs", tmp_path / "results"
    fake_run(runs, 0, (100, 200))
    out = cli(
        "analysis", "evaluate", "--exp", "cartpole", "--runs", str(runs), "--results", str(results),
        "--episodes", EPISODES, "--cluster", "debug",
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    return runs, results


def publish_args(runs: Path, results: Path, out: Path, *extra: str) -> list[str]:
    return [
        "analysis", "publish", "--exps", "cartpole", "--runs", str(runs), "--results", str(results),
        "--out", str(out), "--episodes", EPISODES, "--partial", "1", *extra,
    ]  # fmt: skip


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.unit
def test_a_later_publish_removes_the_build_folder_of_a_publish_killed_with_sigkill(tmp_path):
    import os
    import signal
    import time

    from jobs.status import process_start_ticks

    runs, results = evaluated_fake_runs(tmp_path)
    out = tmp_path / "pub"
    killed = subprocess.Popen([sys.executable, "-m", *publish_args(runs, results, out)], cwd=ROOT)
    build = tmp_path / f".tmp-pub-{killed.pid}"
    deadline = time.monotonic() + 240
    while not (build / "summary").is_dir() and killed.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.kill(killed.pid, signal.SIGKILL)
    killed.wait(timeout=30)
    assert build.is_dir() and not out.exists()  # killed mid-build: its build folder is left
    # a build whose PID now names another process (its recorded start differs): dead as well;
    # one whose process still runs (a publish on a file system without locks) is left alone
    reused = tmp_path / f".tmp-pub-{os.getpid()}"
    reused.mkdir()
    (reused / ".builder.json").write_text(json.dumps({"pid": os.getpid(), "start_ticks": 1}))
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"])
    try:
        running = tmp_path / f".tmp-pub-{sleeper.pid}"
        running.mkdir()
        ticks = process_start_ticks(sleeper.pid)
        (running / ".builder.json").write_text(json.dumps({"pid": sleeper.pid, "start_ticks": ticks}))
        other = tmp_path / f".tmp-pub-x-{killed.pid}"  # PUBLISHED=pub-x's, not this one's
        other.mkdir()
        done = cli(*publish_args(runs, results, out))
        assert done.returncode == 0, done.stdout + done.stderr
        assert not build.exists() and not reused.exists()
        assert f"removed .tmp-pub-{killed.pid}, the build folder of a publish that died" in done.stdout
        assert running.is_dir() and other.is_dir()
    finally:
        sleeper.kill()
        sleeper.wait()
    assert (out / ".publication.json").is_file() and not (out / ".builder.json").exists()


@pytest.mark.unit
def test_a_publication_left_aside_beside_an_existing_one_is_refused_and_both_kept(tmp_path):
    """A publish killed after its swap, while it removed the earlier publication, leaves that
    one as .old-<name>-<pid> beside the new one; the next publish neither refused nor cleaned
    it. Now it is refused, with one message saying what to do, and both copies stay whole."""
    import shutil

    runs, results = evaluated_fake_runs(tmp_path)
    out = tmp_path / "pub"
    first = cli(*publish_args(runs, results, out))
    assert first.returncode == 0, first.stdout + first.stderr
    aside = tmp_path / ".old-pub-4242"
    shutil.copytree(out, aside)
    (aside / "report" / "index.html").unlink()  # partly removed already
    before, before_aside = tree(out), tree(aside)
    again = cli(*publish_args(runs, results, out))
    errors = [ln for ln in again.stderr.splitlines() if ln.startswith("error:")]
    assert again.returncode == 2 and len(errors) == 1 and "Traceback" not in again.stderr, again.stderr
    assert ".old-pub-4242" in errors[0] and "nothing was touched" in errors[0]
    assert tree(out) == before and tree(aside) == before_aside


# -- 22: one schema for every file of a published table -------------------------------------------
def as_written_before(results: Path) -> None:
    """Rewrite every table file under ``results`` as files were written before spec_digest and
    game (the columns absent, no science in the metadata), as the older runs' files are."""
    import pyarrow.parquet as pq

    for path in sorted(results.glob("*/experiment=*/seed=*/ckpt-*.parquet")):
        t = pq.read_table(path)
        t = t.drop_columns(["spec_digest", "game"])
        meta = {k: v for k, v in (t.schema.metadata or {}).items() if k != b"science"}
        pq.write_table(t.replace_schema_metadata(meta), path, compression="zstd")


def schema_of(table: str):
    from analysis import tables

    return tables.EPISODES_SCHEMA if table == "episodes" else tables.SUMMARY_SCHEMA


def assert_current_schema(root: Path, expected: dict[str, tuple[str, str]]) -> None:
    """Every table file under ``root`` is in today's schema, with ``expected[experiment]``
    (spec_digest, game) in every row, and pyarrow's plain dataset reads those columns."""
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq

    for table in ("summary", "episodes"):
        files = sorted((root / table).glob("experiment=*/seed=*/ckpt-*.parquet"))
        assert files, table
        for path in files:
            assert pq.read_schema(path).remove_metadata().equals(schema_of(table)), path
        rows = ds.dataset(root / table, format="parquet", partitioning="hive").to_table()
        for r in rows.select(["experiment", "spec_digest", "game"]).to_pylist():
            assert (r["spec_digest"], r["game"]) == expected[r["experiment"]], (table, r)


@pytest.mark.unit
def test_publish_writes_older_table_files_in_todays_schema_and_keeps_their_values(tmp_path):
    """Files written before spec_digest (older runs) and game (all of them, until today) were
    copied as they were, so a published table mixed schemas, and pyarrow's dataset or pandas,
    taking the first file's, gave no spec_digest (nor game) for any row. Publish writes each in
    today's schema, the digest from the run's spec.json, the game from its env.game; so are the
    files of an experiment kept (KEEP) from an earlier publication."""
    import pyarrow.parquet as pq

    from analysis.analyze import spec_of

    runs, results = evaluated_fake_runs(tmp_path)
    spec = spec_of(RunFolder.of(runs, "cartpole", 0))
    new_results = tmp_path / "results-b"  # a second experiment, its files of today
    fake_run(runs, 0, (100,), experiment="cartpole-b")
    out = cli(
        "analysis", "evaluate", "--exp", "cartpole-b", "--runs", str(runs), "--results", str(new_results),
        "--episodes", EPISODES, "--cluster", "debug",
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    b_digest = spec_of(RunFolder.of(runs, "cartpole-b", 0)).science_digest()
    as_written_before(results)

    def values(t) -> str:  # NaN equals NaN here (CartPole has no human score)
        return json.dumps(t.to_pylist(), default=repr)

    before = {
        p.relative_to(results): values(pq.read_table(p))
        for p in sorted(results.glob("*/experiment=*/seed=*/ckpt-*.parquet"))
    }
    pub = tmp_path / "pub"
    done = cli(*publish_args(runs, results, pub))
    assert done.returncode == 0, done.stdout + done.stderr
    assert_current_schema(pub, {"cartpole": (spec.science_digest(), "cartpole")})
    for rel, rows in before.items():  # every value kept, the two columns added
        assert values(pq.read_table(pub / rel).drop_columns(["spec_digest", "game"])) == rows
    assert json.loads(pq.read_schema(pub / rel).metadata[b"science"]) == spec.science()

    as_written_before(pub)  # an earlier publication of older files: kept, and written anew
    args = publish_args(runs, new_results, pub, "--keep", "all")
    args[args.index("--exps") + 1] = "cartpole-b"
    done = cli(*args)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "cartpole: kept from the earlier publication as it was" in done.stdout
    expected = {"cartpole": (spec.science_digest(), "cartpole"), "cartpole-b": (b_digest, "cartpole")}
    assert_current_schema(pub, expected)


@pytest.mark.unit
@pytest.mark.parametrize("table", ["summary", "episodes"])
def test_every_published_table_reads_whole_with_plain_pyarrow(table):
    """results/published as committed: pyarrow's plain dataset (the first file's schema, as
    pandas takes it too) gives every column of today's schema, of its type, with no nulls, for
    every row: spec_digest and game included."""
    import pyarrow as pa
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq

    root = ROOT / "results" / "published" / table
    schema = schema_of(table)
    rows = ds.dataset(root, format="parquet", partitioning="hive").to_table()
    partitions = [pa.field("experiment", pa.string()), pa.field("seed", pa.int32())]
    assert [(f.name, f.type) for f in rows.schema] == [(f.name, f.type) for f in [*schema, *partitions]]
    files = sorted(root.glob("experiment=*/seed=*/ckpt-*.parquet"))
    assert rows.num_rows == sum(pq.read_metadata(p).num_rows for p in files) > 0
    for name in rows.column_names:
        assert rows[name].null_count == 0, name
    assert set(rows["game"].to_pylist()) == {"breakout"}
    for path in files:  # each file alike, not only the first one the dataset read
        assert pq.read_schema(path).remove_metadata().equals(schema), path


# -- 23: the improvement table lists the pairs asked for, each with 2 seeds or more ----------------
def hand_summary(root: Path, exp: str, seeds: int, science: dict) -> None:
    """Summary rows of ``seeds`` seeds at steps 100 and 200, written as the evaluation writes
    them (the science in the files' metadata)."""
    import pyarrow as pa

    from analysis import tables
    from analysis.protocol import Protocol

    protocol = Protocol()
    schema = tables.with_metadata(tables.SUMMARY_SCHEMA, protocol, science)
    for seed in range(seeds):
        for step in (100, 200):
            mean = step / 100 + seed + len(exp)
            row = {
                "checkpoint_step": step, "checkpoint_frames": 4 * step, "training_lives": step // 10,
                "train_wall_s": step * 36.0, "checkpoint_sha256": f"{exp}-{seed}-{step}",
                "protocol_id": protocol.protocol_id, "spec_digest": f"digest-{exp}", "game": "breakout",
                "n_episodes": 100, "reward_mean": mean, "reward_min": mean - 1, "reward_max": mean + 1,
                "reward_std": 0.5, "reward_median": mean, "reward_iqm": mean,
                "reward_mean_ci_low": mean - 0.5, "reward_mean_ci_high": mean + 0.5, "n_truncated": 0,
                "human_normalized_mean": 0.0,
            }  # fmt: skip
            folder = tables.partition_dir(root, "summary", exp, seed)
            assert tables.write_once(
                pa.Table.from_pylist([row], schema=schema),
                folder / tables.file_name(step, protocol.protocol_id),
            )


def improvement_of(results: Path) -> tuple[set[tuple[str, str]], list[str], str]:
    import pyarrow.parquet as pq

    table = pq.read_table(results / "compare" / "improvement.parquet")
    pairs = {(r["experiment_x"], r["experiment_y"]) for r in table.to_pylist()}
    return pairs, table.schema.names, (results / "compare" / "improvement.md").read_text()


@pytest.mark.unit
def test_compare_lists_one_sweeps_neighbours_or_the_pairs_asked_for_with_two_seeds_each(tmp_path):
    """improvement.md listed every ordered pair of experiments at every budget, most of them
    single runs against single runs (P is then 0, 1 or 0.5, "no CI: 1 seed"). By default it
    lists a sweep's cells one key apart, PAIRS lists the pairs asked for, each only where both
    sides have 2 seeds or more, and one line says what was left out; the Parquet keeps its
    columns."""
    from analysis.compare import IMPROVEMENT_SCHEMA

    results = tmp_path / "results"
    lr = {"agent": {"learning_rate": 0.00025}}
    hand_summary(results, "s.lr1", 3, {})
    hand_summary(results, "s.lr2", 3, lr)
    hand_summary(results, "s.lr2.n3", 2, {**lr, "replay": {"n_step": 3}})  # two keys from s.lr1
    hand_summary(results, "s.pong", 3, {"env": {"game": "pong"}})  # another game: the agents' tables
    hand_summary(results, "one", 1, {"agent": {"dueling": True}})
    hand_summary(results, "two", 1, {"agent": {"dueling": True, "double_dqn": True}})  # 1 seed each
    exps = "s.lr1 s.lr2 s.lr2.n3 s.pong one two"

    def compare(*extra: str) -> subprocess.CompletedProcess:
        return cli("analysis", "compare", "--exps", exps, "--by", "steps", "--results", str(results), *extra)

    out = compare()
    assert out.returncode == 0, out.stdout + out.stderr
    pairs, columns, md = improvement_of(results)
    neighbours = {("s.lr1", "s.lr2"), ("s.lr2", "s.lr1"), ("s.lr2", "s.lr2.n3"), ("s.lr2.n3", "s.lr2")}
    assert pairs == neighbours and columns == IMPROVEMENT_SCHEMA.names
    rows = [ln for ln in md.splitlines() if ln.startswith("| ")]  # by each budget kind: a header, 4 pairs x 2
    assert "no CI: 1 seed" not in md and len(rows) == 3 * (1 + 4 * 2)
    said = [ln for ln in md.splitlines() if "left out" in ln]
    assert len(said) == 1 and "fewer than 2 seeds" in said[0], md

    out = compare("--pairs", "s.lr1:s.lr2.n3 one:two")
    assert out.returncode == 0, out.stdout + out.stderr
    pairs, columns, md = improvement_of(results)
    assert pairs == {("s.lr1", "s.lr2.n3")} and columns == IMPROVEMENT_SCHEMA.names
    said = [ln for ln in md.splitlines() if "left out" in ln]
    assert len(said) == 1 and "not named in PAIRS" in said[0] and "and 6 where a side has fewer" in said[0]
    for bad, named in (("s.lr1:nope", "nope"), ("s.lr1", "s.lr1"), ("s.lr1:s.lr1", "s.lr1")):
        out = compare("--pairs", bad)
        errors = [ln for ln in out.stderr.splitlines() if ln.startswith("error:")]
        assert out.returncode == 2 and len(errors) == 1 and "PAIRS=" in errors[0] and named in errors[0]
        assert "Traceback" not in out.stderr


@pytest.mark.unit
def test_publish_lists_the_pairs_asked_for_and_its_page_keeps_them(tmp_path):
    """PAIRS reaches publish: the publication's improvement table, its mark, and the page make
    report builds again from it (which rebuilds the compare tables) keep the pairs asked for."""
    import pyarrow.parquet as pq

    runs, results = tmp_path / "runs", tmp_path / "results"
    for exp in ("cartpole", "cartpole-b"):  # the same science: no pair by default
        for seed in (0, 1):
            fake_run(runs, seed, (100, 200), experiment=exp)
        out = cli(
            "analysis", "evaluate", "--exp", exp, "--runs", str(runs), "--results", str(results),
            "--episodes", EPISODES, "--cluster", "debug",
        )  # fmt: skip
        assert out.returncode == 0, out.stdout + out.stderr
    pub = tmp_path / "pub"
    args = publish_args(runs, results, pub, "--pairs", "cartpole-b:cartpole")
    args[args.index("--exps") + 1] = "cartpole cartpole-b"
    done = cli(*args)
    assert done.returncode == 0, done.stdout + done.stderr
    assert improvement_of(pub)[0] == {("cartpole-b", "cartpole")}
    assert json.loads((pub / ".publication.json").read_text())["pairs"] == [["cartpole-b", "cartpole"]]
    page = cli("analysis", "report", "--results", str(pub), "--episodes", EPISODES)
    assert page.returncode == 0, page.stdout + page.stderr
    assert improvement_of(pub)[0] == {("cartpole-b", "cartpole")}
    note = pq.read_schema(pub / "compare" / "improvement.parquet").metadata[b"left_out"].decode()
    assert "not named in PAIRS" in note and note in (pub / "report" / "index.html").read_text()
    refused = cli(*[*args[:-2], "--pairs", "cartpole:elsewhere"])
    assert refused.returncode == 2 and "elsewhere" in refused.stderr and "Traceback" not in refused.stderr
