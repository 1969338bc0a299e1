"""Searches (issue 29): SPACE parsing and its refusals, rungs, the decision step replayed on a
journal with hand-made scores, and (local tier) a CartPole search of 6 trials x 2 rungs."""

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jobs import search as s
from jobs.__main__ import main
from jobs.catalogue import load_experiment
from tests.helpers import kill_processes_under, processes_under

ROOT = Path(__file__).resolve().parents[1]
TINY = (
    "schedule.total_steps=3000 schedule.learning_starts=500 checkpoint.dense_every_steps=1500 "
    "checkpoint.dense_until_steps=3000 checkpoint.sparse_every_steps=1500"
)


@pytest.mark.unit
def test_space_reads_sets_and_ranges_in_canonical_order_and_names_the_search():
    space = s.parse_space("replay.n_step=1,3 agent.learning_rate=log:1e-4..1e-2", "cartpole", [])
    assert [p.key for p in space] == ["agent.learning_rate", "replay.n_step"]
    lr, n = space
    assert (lr.low, lr.high, lr.log, lr.integer, lr.is_range) == (1e-4, 1e-2, True, False, True)
    assert n.values == ("1", "3") and not n.is_range
    assert s.search_name("cartpole", [p.key for p in space]) == "cartpole.search-lr-n"
    (ints,) = s.parse_space("replay.n_step=1..5", "cartpole", [])
    assert (ints.low, ints.high, ints.integer) == (1, 5, True)
    (floats,) = s.parse_space("agent.gamma=0.9..0.999", "cartpole", [])
    assert (floats.low, floats.high, floats.integer, floats.log) == (0.9, 0.999, False, False)


@pytest.mark.unit
def test_rung_defaults_follow_the_schedule_and_never_come_before_learning_starts():
    assert s.default_rungs(load_experiment("cartpole")) == [2500, 12500, 40000]
    assert s.default_rungs(load_experiment("image-50k-buffer")) == [1_500_000, 4_500_000, 13_500_000]
    tiny = load_experiment("cartpole", None, TINY.split())
    assert s.default_rungs(tiny) == [
        1500,
        3000,
    ]  # a ninth and a third fall before learning: its first checkpoint
    late = load_experiment("cartpole", None, [*TINY.replace("=500 ", "=2000 ").split()])
    assert s.default_rungs(late) == [3000]
    assert all(
        r > 1000
        for r in s.default_rungs(load_experiment("cartpole", None, ["schedule.learning_starts=2500"]))
    )
    assert s.parse_rungs("2000, 3000", tiny) == [2000, 3000]


REFUSALS = [
    ({"space": "agent.learning_rate=1e-3..1e-3"}, "an empty range"),
    ({"space": "agent.learning_rate=1e-2..1e-4"}, "is above the high"),
    ({"space": "agent.gamma=log:0..0.99"}, "a log range must lie above zero"),
    ({"space": "agent.learning_rate=-1..1"}, "the bound '-1'"),
    ({"space": "agent.nope=1,2"}, "'agent.nope': not a field of the spec"),
    ({"space": "agent=1,2"}, "not a field of the spec"),
    ({"space": "seed=1,2"}, "SPACE seed: not searched"),
    ({"space": "resources.budget_steps=10,20"}, "not searched"),
    ({"space": "env.game=breakout,pong"}, "SPACE env.game: not searched (the trials are scored on raw"),
    ({"space": "agent.learning_rate=1e-3"}, "one value is no choice"),
    ({"space": "agent.learning_rate=1e-3,0.001"}, "read as one"),
    ({"space": "replay.n_step=1,3 replay.n_step=5,7"}, "the key is given twice"),
    ({"space": "replay.n_step=1,-3"}, "SPACE replay.n_step='-3'"),
    ({"space": ""}, "SPACE is empty"),
    ({"space": "agent.learning_rate="}, "no values"),
    (
        {"space": "agent.learning_rate=1e-3,2e-3", "overrides": "agent.learning_rate=1e-4"},
        "also given in OVERRIDES",
    ),
    ({"overrides": f"{TINY} resources.budget_steps=3000"}, "OVERRIDES 'resources.budget_steps': not given"),
    ({"overrides": f"{TINY} seed=3"}, "OVERRIDES 'seed': not given to a search (SEEDS gives the seeds)"),
    ({"trials": "0"}, "TRIALS='0': expected a whole number"),
    ({"trials": "0000"}, "TRIALS='0000': expected a whole number"),
    ({"trials": ""}, "TRIALS='': expected a whole number"),
    ({"trials": "3x"}, "TRIALS='3x'"),
    ({"pruner": "asha2"}, "PRUNER='asha2': not one of sha, hyperband, median, none"),
    ({"sampler": "cmaes"}, "SAMPLER='cmaes': not one of tpe, random, grid"),
    (
        {"sampler": "grid", "space": "agent.learning_rate=log:1e-4..1e-2"},
        "SAMPLER=grid: agent.learning_rate is a range",
    ),
    ({"sampler": "grid", "trials": "9"}, "the grid has 2 points"),
    ({"rungs": "500,3000"}, "not after schedule.learning_starts"),
    ({"rungs": "2000,1500"}, "the rungs must increase"),
    ({"rungs": "2000,5000"}, "beyond schedule.total_steps"),
    ({"rungs": "2k"}, "RUNGS='2k'"),
    ({"rungs": "1501,3000", "overrides": f"{TINY} env.num_envs=2"}, "1501 not a multiple of env.num_envs"),
    ({"name": "../x"}, "NAME='../x'"),
    ({"exp": "nope"}, "unknown experiment"),
    ({"cluster": "debug"}, "CLUSTER=debug"),
    ({"max_running": "0"}, "MAX_RUNNING='0'"),
    ({"seeds": "1-0"}, "SEEDS="),
]


def _args(tmp_path: Path, **given: str) -> list[str]:
    values = {
        "exp": "cartpole", "space": "agent.learning_rate=1e-3,2e-3", "trials": "2", "overrides": TINY,
        "cluster": "local", "runs": str(tmp_path / "runs"), "results": str(tmp_path / "results"),
    }  # fmt: skip
    values.update(given)
    out = ["search"]
    for k, v in values.items():
        out += [f"--{k.replace('_', '-')}", v]
    return out


@pytest.mark.unit
@pytest.mark.parametrize("given, message", REFUSALS)
def test_every_bad_input_is_one_message_exit_2_and_nothing_written(tmp_path, capsys, given, message):
    assert main(_args(tmp_path, **given)) == 2
    out = capsys.readouterr()
    assert out.err.startswith("error: ") and message in out.err, out.err
    assert out.out == "" and "Traceback" not in out.err
    assert not (tmp_path / "runs").exists() and not (tmp_path / "results").exists()


@pytest.mark.unit
def test_a_refusal_through_the_cli_writes_nothing(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "jobs", *_args(tmp_path, space="agent.learning_rate=log:-1..1")],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2 and out.stderr.count("error:") == 1, out.stderr
    assert not (tmp_path / "runs").exists() and not (tmp_path / "results").exists()


# --- the decision step, replayed with hand-made scores -------------------------------------


class Scores(s.Backend):
    """Trials 'train' when submitted; a score appears when the test puts it in ``scores``."""

    def __init__(self):
        self.trained: list[tuple[int, int]] = []  # (trial, rung steps), in submission order
        self.scores: dict[tuple[int, int], float] = {}
        self.failed: set[int] = set()

    def progress(self, cfg, trial, rung):
        if trial["number"] in self.failed:
            return "failed", "seed 0 failed: test"
        done = (trial["number"], rung) in self.trained
        return ("at_rung", "") if done else ("training", "")

    def score(self, cfg, trial, rung):
        return self.scores.get((trial["number"], rung))

    def train(self, cfg, trial, rung):
        if (trial["number"], rung) in self.trained:
            return []
        self.trained.append((trial["number"], rung))
        return [f"seed 0 to {rung}"]


def _search(
    tmp_path: Path, trials=6, pruner="sha", sampler="random", space="agent.learning_rate=log:1e-4..1e-2"
) -> tuple[Path, s.Config]:
    space = s.parse_space(space, "cartpole", [])
    cfg = s.Config(
        "cartpole.search-lr", "cartpole", space, sampler, pruner, [100, 200], [0], [], trials, 2,
        str(tmp_path / "results"), "local",
    )  # fmt: skip
    folder = tmp_path / "runs" / cfg.search
    folder.mkdir(parents=True)
    (folder / "search.json").write_text(json.dumps(cfg.record()))
    return folder, cfg


def _states(folder: Path) -> dict[int, tuple[str, int]]:
    return {t["number"]: (t["state"], t["rung"]) for t in s.all_trials(folder)}


def _study_states(folder: Path, cfg: s.Config) -> dict[int, str]:
    return {t.number: t.state.name for t in s.load_study(folder, cfg).get_trials(deepcopy=False)}


@pytest.mark.unit
def test_the_decision_promotes_prunes_samples_next_and_does_nothing_twice(tmp_path):
    folder, cfg = _search(tmp_path)
    b, said = Scores(), []
    s.decide(folder, b, said.append)
    assert b.trained == [(0, 100), (1, 100)]  # MAX_RUNNING=2 trials sampled and trained
    assert _states(folder) == {0: ("training", 0), 1: ("training", 0)}
    s.decide(folder, b, said.append)  # trained, not evaluated yet: nothing decided, nothing new
    assert b.trained == [(0, 100), (1, 100)] and _states(folder) == {
        0: ("evaluating", 0),
        1: ("evaluating", 0),
    }
    b.scores[(0, 100)], b.scores[(1, 100)] = 10.0, 5.0
    s.decide(folder, b, said.append)
    # trial 0 is the best of those scored: promoted and trained on; trial 1 below it: pruned
    # (successive halving promotes the best 1/3, and the best one while fewer than 3 are in)
    assert _states(folder) == {0: ("training", 1), 1: ("pruned", 0), 2: ("training", 0)}
    assert b.trained == [(0, 100), (1, 100), (0, 200), (2, 100)]
    one = s.read_trial(folder, 1)
    assert one["scores"] == {"100": 5.0} and "pruned at rung 0 (100 steps) with 5" in one["reason"]
    assert _study_states(folder, cfg) == {0: "RUNNING", 1: "PRUNED", 2: "RUNNING"}
    # the same pass again: nothing applied twice (no journal entry, no record, no submission)
    # (the records may only move on from training to evaluating: these trials 'trained' at once)
    kept = lambda: {p: p.read_bytes() for p in folder.rglob("*") if p.is_file() and "trials" not in p.parts}  # noqa: E731
    files = kept()
    s.decide(folder, b, said.append)
    assert b.trained == [(0, 100), (1, 100), (0, 200), (2, 100)]
    assert kept() == files and _states(folder) == {
        0: ("evaluating", 1),
        1: ("pruned", 0),
        2: ("evaluating", 0),
    }
    # the last rung completes a trial with its score; slots refill until TRIALS
    b.scores[(0, 200)] = 30.0
    b.scores[(2, 100)] = 20.0  # better than 10: promoted
    s.decide(folder, b, said.append)
    assert _states(folder)[0] == ("complete", 1) and _states(folder)[2] == ("training", 1)
    assert s.read_trial(folder, 0)["value"] == 30.0
    study = s.load_study(folder, cfg)
    assert study.trials[0].value == 30.0 and study.trials[0].intermediate_values == {1: 10.0, 3: 30.0}
    assert len(study.trials) == 4 and _states(folder)[3] == ("training", 0)
    # a failed run fails its trial (told to the study) and frees its slot
    b.failed.add(3)
    s.decide(folder, b, said.append)
    assert _states(folder)[3][0] == "failed" and _study_states(folder, cfg)[3] == "FAIL"
    assert _states(folder)[4] == ("training", 0)
    for number, score in ((2, 1.0), (4, 0.5)):
        b.scores[(number, 200 if number == 2 else 100)] = score
    s.decide(folder, b, said.append)
    b.scores[(5, 100)] = 0.1
    s.decide(folder, b, said.append)
    states = _states(folder)
    assert len(states) == 6 and all(st in s.FINAL_STATES for st, _ in states.values()), states
    assert s.finished(folder, cfg)
    pruned = [n for n, (st, _) in states.items() if st == "pruned"]
    assert pruned and all(states[n][1] == 0 for n in pruned)
    lines = s.status_lines(tmp_path / "runs", cfg.search, backend=_Steps())
    assert lines[1].split()[:6] == ["trial", "state", "rung", "@100", "@200", "steps"]
    assert any(ln.startswith("best: trial 0 ") and "30 at rung 1 (200 steps)" in ln for ln in lines), lines
    assert "against 1,200 for 6 trials x 1 seed to 200 steps, none pruned" in lines[-2]


@pytest.mark.unit
def test_a_trial_sampled_at_an_earlier_trials_values_takes_its_result_and_is_never_trained(tmp_path):
    folder, cfg = _search(tmp_path, trials=4, space="replay.n_step=1,3")  # 4 trials, 2 points
    b = Scores()
    for _ in range(12):
        s.decide(folder, b, lambda _: None)
        for number, rung in b.trained:
            n_step = int(s.read_trial(folder, number)["values"]["replay.n_step"])
            b.scores.setdefault((number, rung), 10.0 * n_step + rung / 100)
        if s.finished(folder, cfg):
            break
    trials = {t["number"]: t for t in s.all_trials(folder)}
    assert s.finished(folder, cfg) and len(trials) == 4
    trained = {n for n, _ in b.trained}
    points = [tuple(trials[n]["values"].items()) for n in sorted(trained)]
    assert len(points) == len(set(points)) == 2  # each point trained once
    copies = [t for t in trials.values() if t.get("duplicate_of") is not None]
    assert len(copies) == 2 and not trained & {t["number"] for t in copies}
    study = {t.number: t for t in s.load_study(folder, cfg).get_trials(deepcopy=False)}
    for t in copies:
        first = trials[t["duplicate_of"]]
        assert t["values"] == first["values"] and t["number"] > first["number"]
        assert (t["state"], t["scores"]) == (first["state"], first["scores"])
        assert t.get("value") == first.get("value")
        assert study[t["number"]].state == study[first["number"]].state
        assert study[t["number"]].intermediate_values == study[first["number"]].intermediate_values
        assert f"the values of trial {first['number']}, whose result it takes" in t["reason"]
    cells = json.loads((folder / "sweep.json").read_text())["cells"]
    assert sorted(cells) == sorted(trials[n]["variant"] for n in trained)  # no runs: no cell
    lines = s.status_lines(tmp_path / "runs", cfg.search, backend=_Steps())
    assert sum("values: its result, not trained" in ln for ln in lines) == 2, lines


@pytest.mark.unit
def test_a_grid_search_ends_without_error_when_its_grid_is_used_up(tmp_path):
    folder, cfg = _search(tmp_path, trials=2, sampler="grid", space="replay.n_step=1,3")
    b = Scores()
    for _ in range(6):  # the grid sampler stops the study at its last tell: no pass may raise
        s.decide(folder, b, lambda _: None)
        for key in b.trained:
            b.scores.setdefault(key, 1.0)
    assert s.finished(folder, cfg)
    assert sorted(t["values"]["replay.n_step"] for t in s.all_trials(folder)) == ["1", "3"]


@pytest.mark.unit
def test_a_duplicate_waits_for_its_original_and_fails_with_it(tmp_path, monkeypatch):
    folder, _cfg = _search(tmp_path, trials=2, space="replay.n_step=1,3")
    real = s.suggest
    monkeypatch.setattr(s, "suggest", lambda trial, cfg: {**real(trial, cfg), "replay.n_step": "3"})
    b = Scores()  # trial 1 samples trial 0's point
    s.decide(folder, b, lambda _: None)
    assert b.trained == [(0, 100)]  # trial 1 holds no slot and trains nothing
    assert _states(folder) == {0: ("training", 0), 1: ("duplicate", 0)}
    b.failed.add(0)
    s.decide(folder, b, lambda _: None)
    # the same values and seeds would fail the same way: the failure is taken, nothing trained
    assert _states(folder) == {0: ("failed", 0), 1: ("failed", 0)} and b.trained == [(0, 100)]
    assert "the values of trial 0, whose result it takes" in s.read_trial(folder, 1)["reason"]
    assert _study_states(folder, _cfg) == {0: "FAIL", 1: "FAIL"}


@pytest.mark.unit
def test_an_unfinished_search_is_not_published_unless_partial(tmp_path):
    from analysis.publish import refuse_unfinished_searches, searches_of
    from dqn_core.run_folder import RunFolder

    folder, cfg = _search(tmp_path, trials=2)
    s.decide(folder, Scores(), lambda _: None)  # two trials training
    run = RunFolder.of(tmp_path / "runs", "cartpole.search-lr.t0", 0)
    run.root.mkdir(parents=True)
    run.variant_path.write_text(json.dumps({"search": cfg.search, "trial": 0}))
    with pytest.raises(
        LookupError, match=r"search cartpole.search-lr is not finished \(0 of 2 trials decided\)"
    ):
        refuse_unfinished_searches(tmp_path / "runs", [run])
    refuse_unfinished_searches(tmp_path / "runs", [RunFolder.of(tmp_path / "runs", "cartpole", 0)])
    (folder / "search.json").write_text('{"search": ')  # torn: one message, no traceback
    with pytest.raises(LookupError, match=r"search cartpole\.search-lr: .*nothing was touched"):
        refuse_unfinished_searches(tmp_path / "runs", [run])
    for crafted in ("../elsewhere", str(tmp_path / "runs" / cfg.search), "a/b"):  # no path is a search
        run.variant_path.write_text(json.dumps({"search": crafted, "trial": 0}))
        assert searches_of([run]) == []


class _Steps(Scores):
    def steps(self, cfg, trial):
        return 100


@pytest.mark.unit
def test_a_decision_killed_half_way_is_redone_never_applied_twice(tmp_path, monkeypatch):
    folder, cfg = _search(tmp_path)
    b = Scores()
    s.decide(folder, b, lambda _: None)
    b.scores[(0, 100)], b.scores[(1, 100)] = 10.0, 5.0
    real = s._apply

    def killed(folder_, cfg_, study, trial, decision, say):
        raise KeyboardInterrupt  # the decision is written; none of its effects are

    monkeypatch.setattr(s, "_apply", killed)
    with pytest.raises(KeyboardInterrupt):
        s.decide(folder, b, lambda _: None)
    assert s.decision_path(folder, 0, 0).exists() and _states(folder)[0] == ("training", 0)
    assert _study_states(folder, cfg)[0] == "RUNNING"
    monkeypatch.setattr(s, "_apply", real)
    s.decide(folder, b, lambda _: None)
    s.decide(folder, b, lambda _: None)
    assert _states(folder) == {0: ("evaluating", 1), 1: ("pruned", 0), 2: ("evaluating", 0)}
    assert b.trained.count((0, 200)) == 1 and b.trained.count((2, 100)) == 1
    decisions = {p.name: json.loads(p.read_text())["decision"] for p in s.decisions_dir(folder).iterdir()}
    assert decisions == {"0-rung0.json": "promote", "1-rung0.json": "prune"}


@pytest.mark.unit
def test_a_trial_asked_but_never_recorded_is_adopted_with_its_values(tmp_path):
    folder, cfg = _search(tmp_path, trials=1)
    study = s.load_study(folder, cfg)
    study.ask()  # killed before suggest and before the record
    b = Scores()
    s.decide(folder, b, lambda _: None)
    (trial,) = s.all_trials(folder)
    assert trial["number"] == 0 and b.trained == [(0, 100)]
    assert 1e-4 <= float(trial["values"]["agent.learning_rate"]) <= 1e-2
    assert len(s.load_study(folder, cfg).trials) == 1


@pytest.mark.unit
def test_a_changed_space_or_pruner_is_refused_and_more_trials_extend_the_search(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setattr(s.Runs, "train", lambda self, cfg, trial, rung: [])
    assert main(_args(tmp_path, rungs="1500,3000")) == 0
    assert "search cartpole.search-lr: 2 trials of cartpole" in capsys.readouterr().out
    assert main(_args(tmp_path, rungs="1500,3000", pruner="median")) == 2
    err = capsys.readouterr().err
    assert 'pruner: the search\'s "sha", asked "median"' in err and "another NAME" in err
    assert main(_args(tmp_path, rungs="1500,3000", space="agent.learning_rate=1e-3,5e-3")) == 2
    assert "space:" in capsys.readouterr().err
    assert main(_args(tmp_path, rungs="1500,3000", trials="3")) == 0
    assert "(resumed): 3 trials" in capsys.readouterr().out
    other = tmp_path / "elsewhere"
    assert main(_args(tmp_path, rungs="1500,3000", trials="3", results=str(other))) == 0
    said = capsys.readouterr().err  # resumed where its tables are, and told so
    assert f"note: RESULTS={other.resolve()} ignored" in said
    assert f"keeps its results in {(tmp_path / 'results').resolve()}" in said
    assert main(_args(tmp_path, rungs="1500,3000", name="mine")) == 0  # a new name: a new search
    assert (tmp_path / "runs" / "mine" / "journal.log").exists()


@pytest.mark.unit
@pytest.mark.parametrize("pruner", ["hyperband", "median", "none"])
def test_every_pruner_decides_on_the_journal(tmp_path, pruner):
    folder, _ = _search(tmp_path, trials=3, pruner=pruner)
    b = Scores()
    for _ in range(8):
        s.decide(folder, b, lambda _: None)
        for number, rung in list(b.trained):
            b.scores.setdefault((number, rung), float(10 - number))
    states = _states(folder)
    assert len(states) == 3 and all(st in ("complete", "pruned") for st, _ in states.values()), states
    if pruner == "none":
        assert all(st == "complete" for st, _ in states.values())


# --- local tier: a CartPole search through the CLI ------------------------------------------


def test_a_local_cartpole_search_prunes_at_the_first_rung_and_promotes_to_the_second(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    overrides = f"{TINY} evaluation.episodes=5 replay.capacity=5000 agent.epsilon_decay_steps=1000"
    cmd = [
        sys.executable, "-m", "jobs", "search", "--exp", "cartpole", "--trials", "6", "--max-running", "2",
        "--space", "agent.learning_rate=log:1e-5..3e-2", "--overrides", overrides, "--cluster", "local",
        "--runs", str(runs), "--results", str(results),
    ]  # fmt: skip
    name = "cartpole.search-lr"
    folder = runs / name
    try:
        # no WAIT=1: make search returns once its first trials are queued, and the search goes
        # on by itself (each decision follows an evaluation of a trial): nothing here decides
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        assert out.stdout.startswith(f"search {name}: 6 trials of cartpole, rungs 1,500, 3,000 steps")
        trials = wait_finished(folder, 6, runs, timeout_s=900)
    finally:
        kill_processes_under(runs)
    assert len(trials) == 6
    states = {t["number"]: t["state"] for t in trials}
    assert "pruned" in states.values() and "complete" in states.values(), states
    for t in trials:
        steps = json.loads((runs / t["variant"] / "seed-0" / "progress.json").read_text())["step"]
        record = json.loads((runs / t["variant"] / "seed-0" / "variant.json").read_text())
        assert record["search"] == name and record["cell"] == t["overrides"]
        assert steps == (1500 if t["state"] == "pruned" else 3000), (t, steps)
        assert set(t["scores"]) == ({"1500"} if t["state"] == "pruned" else {"1500", "3000"})
        ckpts = sorted(p.name for p in (runs / t["variant"] / "seed-0" / "checkpoints").glob("step-*"))
        summaries = sorted(
            p.name[:15] for p in (results / "summary" / f"experiment={t['variant']}").rglob("*.parquet")
        )
        assert summaries == [f"ckpt-{c.removeprefix('step-')}" for c in ckpts], (
            t["variant"],
            ckpts,
            summaries,
        )
    # never more than MAX_RUNNING trials trained at once (their attempts' start and end)
    spans = []
    for t in trials:
        records = [
            json.loads(x)
            for x in (runs / t["variant"] / "seed-0" / "attempts.jsonl").read_text().splitlines()
        ]
        starts = [r["time"] for r in records if r["event"] == "start"]
        ends = [r["time"] for r in records if r["event"] == "end"]
        spans += list(zip(starts, ends, strict=True))
    assert max(sum(1 for a, b in spans if a <= t0 < b) for t0, _ in spans) <= 2
    status = subprocess.run(
        [sys.executable, "-m", "jobs", "status", "--runs", str(runs), "--search", name],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert status.returncode == 0, status.stderr
    assert status.stdout.count("\n") >= 9 and "best: trial " in status.stdout
    assert "against 18,000 for 6 trials x 1 seed to 3,000 steps, none pruned" in status.stdout
    plain = subprocess.run(
        [sys.executable, "-m", "jobs", "status", "--runs", str(runs)],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert plain.returncode == 0, plain.stderr
    for t in trials:  # a pruned trial's run is "pruned" in plain make status, with its reason
        row = next(line for line in plain.stdout.splitlines() if line.startswith(f"{t['variant']} "))
        assert row.split()[2] == ("pruned" if t["state"] == "pruned" else "finished"), row
        if t["state"] == "pruned":
            assert f"{t['variant']} seed 0: pruned: search {name}: pruned at rung 0" in plain.stdout
    assert f"search {name}: 6 trials" in plain.stdout
    # the report page: the search's section with every trial, the best one, the steps, the plot
    report = subprocess.run(
        [sys.executable, "-m", "analysis", "report", "--runs", str(runs), "--results", str(results)],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert report.returncode == 0, report.stdout + report.stderr
    page = (results / "report" / "index.html").read_text()
    section = page[page.index(f"<h2>Search {name}</h2>") :]
    section = section[: section.index('<section class="experiment"')]
    assert section.count("<tr><td>") == 6
    for t in trials:
        row = section[section.index(f"<tr><td>{t['number']}</td>") :].split("</tr>")[0]
        assert f"<td>{t['state']}</td>" in row
        assert ("successive halving" in row) == (t["state"] == "pruned"), row
    best, _, score = s.best_trial(s.read_config(folder), trials)
    assert f"Best configuration: trial {best['number']}," in section
    assert f"{score:.4g} at 3,000 steps." in section
    assert "against 18,000 for 6 trials x 1 seed to 3,000 steps, none pruned" in section
    assert (results / "plots" / f"search-{name}.png").stat().st_size > 10_000
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert again.returncode == 0 and "(resumed)" in again.stdout and "training to" not in again.stdout
    # published: the search's record goes with its trials' runs, and the publication's page
    # shows the same section
    published = tmp_path / "published"
    pub = subprocess.run(
        [sys.executable, "-m", "analysis", "publish", "--sweep", name, "--runs", str(runs),
         "--results", str(results), "--out", str(published), "--episodes", "5", "--max-episode-steps", "500"],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
    )  # fmt: skip
    assert pub.returncode == 0, pub.stdout[-3000:] + pub.stderr[-3000:]
    record = published / "runs" / name
    assert json.loads((record / "search.json").read_text()) == json.loads(
        (folder / "search.json").read_text()
    )
    assert sorted(p.name for p in (record / "trials").iterdir()) == sorted(
        p.name for p in (folder / "trials").iterdir()
    )
    page = (published / "report" / "index.html").read_text()
    there = page[page.index(f"<h2>Search {name}</h2>") :]
    there = there[: there.index('<section class="experiment"')]
    assert there.count("<tr><td>") == 6 and f"Best configuration: trial {best['number']}," in there
    spent = re.search(r"Agent steps spent: ([\d,]+)", section).group(1)
    assert f"Agent steps spent: {spent}" in there  # the exported runs' steps: what was trained
    assert (published / "plots" / f"search-{name}.png").stat().st_size > 10_000


def wait_finished(folder: Path, n: int, runs: Path, timeout_s: float) -> list[dict]:
    """The search's trials once all ``n`` are in a final state (read only: a test that decided
    would hide a search that does not go on by itself)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        trials = s.all_trials(folder)
        if len(trials) == n and all(t["state"] in s.FINAL_STATES for t in trials):
            return trials
        time.sleep(1.0)
    lines = s.status_lines(runs, folder.name)
    raise AssertionError("the search did not finish by itself:\n" + "\n".join(lines))


def _decided(folder: Path) -> list[tuple]:
    return [
        (t["number"], t["values"], t["state"], t["rung"], t["scores"], t.get("reason"))
        for t in s.all_trials(folder)
    ]


@pytest.mark.slow
def test_a_search_killed_mid_way_and_run_again_makes_the_decisions_of_one_never_killed(tmp_path):
    """kill -9 of every process of a search (trainings, controllers, evaluations, decisions)
    while its second trial trains; the same make search again finishes it by itself with the
    decisions of the same search never interrupted (one trial at a time: the order of the
    scores, which successive halving reads, is then the same)."""
    overrides = f"{TINY} evaluation.episodes=3 replay.capacity=5000 agent.epsilon_decay_steps=1000"

    def cmd(runs: Path) -> list[str]:
        return [
            sys.executable, "-m", "jobs", "search", "--exp", "cartpole", "--trials", "4",
            "--max-running", "1", "--space", "agent.learning_rate=log:1e-5..3e-2", "--overrides", overrides,
            "--cluster", "local", "--runs", str(runs), "--results", str(runs.parent / f"{runs.name}-results"),
        ]  # fmt: skip

    name = "cartpole.search-lr"
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    try:
        for runs in (whole, killed):
            out = subprocess.run(cmd(runs), capture_output=True, text=True, cwd=ROOT, timeout=120)
            assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        deadline = time.monotonic() + 600
        while (s.read_trial(killed / name, 1) or {}).get("state") != "training":
            assert time.monotonic() < deadline, s.status_lines(killed, name)
            time.sleep(0.2)
        kill_processes_under(killed)
        time.sleep(0.5)
        assert not processes_under(killed)
        mid = _decided(killed / name)
        again = subprocess.run(cmd(killed), capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert again.returncode == 0 and "(resumed)" in again.stdout, again.stdout + again.stderr
        expected = wait_finished(whole / name, 4, whole, timeout_s=900)
        got = wait_finished(killed / name, 4, killed, timeout_s=900)
    finally:
        kill_processes_under(tmp_path)
    assert [m[2] for m in mid][1:] == ["training"], mid  # killed while its second trial trained
    assert _decided(killed / name) == _decided(whole / name), (got, expected)
    assert {t["state"] for t in got} & {"pruned", "complete"}
    for t in got:  # the killed trial trained on from its checkpoint: no step twice, none missing
        progress = json.loads((killed / t["variant"] / "seed-0" / "progress.json").read_text())
        assert progress["step"] == (1500 if t["state"] == "pruned" else 3000)
    for number in range(4):  # each decision made once: its file's time is the only difference
        for k in (0, 1):
            paths = [s.decision_path(r / name, number, k) for r in (whole, killed)]
            if paths[0].exists() or paths[1].exists():
                a, b = (json.loads(p.read_text()) for p in paths)
                assert {**a, "time": 0} == {**b, "time": 0}


# --- the decision that follows a trial's evaluation (jobs.trial_evaluation) ----------------


def _trial_run(tmp_path: Path, rung_reached: bool) -> tuple[Path, Path]:
    """A search folder with trial 0 training to rung 0 (100 steps) and its run folder, with
    a committed checkpoint at 100 steps where ``rung_reached``, else at 50."""
    from dqn_core import checkpoint as ck

    folder, cfg = _search(tmp_path)
    s.write_trial(folder, {"number": 0, "variant": "cartpole.search-lr.t0", "values": {}, "overrides": [],
                           "state": "training", "rung": 0, "scores": {}})  # fmt: skip
    run = tmp_path / "runs" / "cartpole.search-lr.t0" / "seed-0"
    run.mkdir(parents=True)
    (run / "variant.json").write_text(json.dumps({"search": cfg.search, "trial": 0}))
    step = 100 if rung_reached else 50
    ck.write_checkpoint(run / "checkpoints" / f"step-{step:010d}", step, {}, {}, {})
    return folder, run


def _wrapper(folder: Path, child: list[str], lowest: bool = False) -> list[str]:
    return [
        "--search-folder", str(folder), "--runs", str(folder.parent), "--exp", "cartpole.search-lr.t0",
        "--seed", "0", *(["--lowest"] if lowest else []), "--", *child,
    ]  # fmt: skip


@pytest.mark.unit
def test_the_trial_evaluation_decides_after_an_evaluation_that_ended_well_at_the_rung_only(
    tmp_path, monkeypatch
):
    from jobs import trial_evaluation as te

    calls = []
    monkeypatch.setattr(s, "decide", lambda folder, backend, say: calls.append(backend.automatic))
    folder, _ = _trial_run(tmp_path / "a", rung_reached=True)
    assert te.main(_wrapper(folder, [sys.executable, "-c", "raise SystemExit(3)"])) == 3
    assert calls == []  # a failed evaluation makes no decision (its restart would loop)
    assert te.main(_wrapper(folder, [sys.executable, "-c", "pass"])) == 0
    assert calls == [True]  # an automatic decision: it leaves a cancelled run alone
    early, _ = _trial_run(tmp_path / "b", rung_reached=False)
    assert te.main(_wrapper(early, [sys.executable, "-c", "pass"])) == 0
    assert calls == [True]  # a checkpoint before the rung: no decision (a second of CPU saved)
    (folder / "search.json").unlink()  # the search was removed: nothing decided, nothing made
    assert te.main(_wrapper(folder, [sys.executable, "-c", "pass"])) == 0 and calls == [True]
    assert not (folder / ".decide.lock").exists()
    assert te.exit_status(-15) == 143 and te.exit_status(2) == 2


@pytest.mark.unit
def test_the_trial_evaluation_keeps_the_clusters_settings_and_drops_the_attempts_job_variables(monkeypatch):
    from jobs import trial_evaluation as te

    keys = ("SLURM_CONF", "SBATCH_ACCOUNT", "SLURM_JOB_ID", "SLURM_CPUS_PER_TASK", "SUBMITIT_JOB_ID")
    for key in keys:
        monkeypatch.setenv(key, "x")
    te._clean_environment()
    kept = {k for k in keys if k in os.environ}
    assert kept == {"SLURM_CONF", "SBATCH_ACCOUNT"}


@pytest.mark.unit
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_a_cancelled_trial_evaluation_stops_its_child_and_decides_nothing_at_normal_priority(tmp_path):
    """The wrapper stays at normal priority (what its decision submits must not inherit
    SCHED_IDLE), its child runs at the lowest in a session of its own and is in the run's
    evaluation ledger; a SIGTERM reaches the child and the wrapper exits 143 with no decision."""
    import signal

    folder, run = _trial_run(tmp_path, rung_reached=True)
    cmd = [sys.executable, "-m", "jobs.trial_evaluation",
           *_wrapper(folder, [sys.executable, "-c", "import time; time.sleep(60)"], lowest=True)]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ledger_path = run / "evaluation-jobs.jsonl"
    deadline = time.monotonic() + 30
    while not (ledger_path.exists() and ledger_path.read_text().endswith("\n")):  # created, then written
        assert time.monotonic() < deadline and proc.poll() is None, proc.stdout.read() if proc.poll() else ""
        time.sleep(0.05)
    child = json.loads(ledger_path.read_text().splitlines()[-1])["pid"]
    deadline = time.monotonic() + 30
    while "jobs.lowest_cpu" in Path(f"/proc/{child}/cmdline").read_bytes().decode(errors="replace"):
        assert time.monotonic() < deadline  # past jobs.lowest_cpu's exec (it names the command too)
        time.sleep(0.05)
    assert os.getpriority(os.PRIO_PROCESS, proc.pid) == 0
    assert os.getpriority(os.PRIO_PROCESS, child) == 19 and os.sched_getscheduler(child) == os.SCHED_IDLE
    assert os.getsid(child) == child != os.getsid(proc.pid)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 143, out
    assert "no decision" in out and "decided" not in out
    deadline = time.monotonic() + 10
    while Path(f"/proc/{child}").exists() and "Z" not in Path(f"/proc/{child}/stat").read_text().split()[2]:
        assert time.monotonic() < deadline, "the child outlived the cancel"
        time.sleep(0.05)


@pytest.mark.unit
def test_a_sigterm_while_the_trial_evaluation_starts_its_child_still_reaches_the_child(
    tmp_path, monkeypatch, capsys
):
    """A cancel that comes while the child is being started (after the wrapper's check, before
    it holds the child) is passed on once it does: the child does not evaluate on unwatched."""
    import signal

    from jobs import trial_evaluation as te

    real_popen = subprocess.Popen

    def popen_then_sigterm(*args, **kwargs):
        child = real_popen(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGTERM)  # its handler runs here, before main holds child
        return child

    monkeypatch.setattr(te.subprocess, "Popen", popen_then_sigterm)
    folder, _ = _trial_run(tmp_path, rung_reached=True)
    try:
        rc = te.main(_wrapper(folder, [sys.executable, "-c", "import time; time.sleep(30)"]))
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    assert rc == te.CANCELLED
    assert "the evaluation ended with 143 (stopped)" in capsys.readouterr().out  # the child's own end


@pytest.mark.unit
def test_an_automatic_decision_leaves_a_cancelled_search_and_a_cancelled_run_alone(tmp_path):
    from jobs import ledger

    folder, cfg = _search(tmp_path)
    (folder / s.CANCELLED_MARK).write_text("make cancel\n")
    backend = Scores()
    backend.automatic = True
    said: list[str] = []
    assert s.decide(folder, backend, said.append) == [] and backend.trained == []
    assert "cancelled" in said[0]
    backend.automatic = False  # make search again: it resumes (and removes the mark itself)
    s.decide(folder, backend, said.append)
    assert backend.trained == [(0, 100), (1, 100)]
    # a run of a trial whose newest submission was cancelled: not resubmitted automatically
    runs = s.Runs(tmp_path / "runs", automatic=True)
    trial = s.read_trial(folder, 0)
    run = tmp_path / "runs" / trial["variant"] / "seed-0"
    run.mkdir(parents=True)
    ledger.record_submit(run / "attempts.jsonl", "12", "local")
    ledger.record_cancel(run / "attempts.jsonl", "12")
    assert runs.train(cfg, trial, 100) == []


@pytest.mark.unit
def test_a_pruned_trials_run_reads_pruned_with_its_reason_and_a_torn_trial_is_left_out(tmp_path):
    from dqn_core.run_folder import RunFolder
    from jobs import status

    folder, _ = _trial_run(tmp_path, rung_reached=True)
    run = RunFolder.of(tmp_path / "runs", "cartpole.search-lr.t0", 0)
    assert status.pruned_reason(run) is None  # training
    record = s.read_trial(folder, 0)
    s.write_trial(folder, {**record, "state": "pruned", "reason": "pruned at rung 0 (100 steps) with 5"})
    assert status.pruned_reason(run) == "search cartpole.search-lr: pruned at rung 0 (100 steps) with 5"
    assert status.pruned_reason(run, 100) is not None  # stopped at its rung
    assert status.pruned_reason(run, 150) is None  # trained on by hand since: not the pruner's stop
    (folder / "trials" / "0.json").write_text("[1, 2]")
    assert status.pruned_reason(run) is None and s.all_trials(folder) == []


@pytest.mark.unit
def test_an_integer_field_samples_integers_however_its_bounds_are_typed():
    for text in ("replay.n_step=1.0..5.0", "replay.n_step=1..5"):
        (p,) = s.parse_space(text, "cartpole", [])
        assert (p.low, p.high, p.integer) == (1, 5, True), text
    (p,) = s.parse_space("replay.capacity=1e4..1e5", "cartpole", [])
    assert (p.low, p.high, p.integer) == (10_000, 100_000, True)
    (p,) = s.parse_space("agent.max_grad_norm=1..5", "cartpole", [])  # a float field: floats
    assert (p.low, p.high, p.integer) == (1.0, 5.0, False) and isinstance(p.low, float)
    assert s.parse_trials("0005") == 5


@pytest.mark.unit
@pytest.mark.parametrize("held", ["sweep", "experiment"])
def test_a_search_never_takes_a_sweeps_or_an_experiments_folder(tmp_path, capsys, held):
    runs = tmp_path / "runs"
    if held == "sweep":
        name, mine = "cartpole.sweep-lr", runs / "cartpole.sweep-lr" / "sweep.json"
        mine.parent.mkdir(parents=True)
        mine.write_text('{"sweep": "cartpole.sweep-lr", "cells": ["cartpole.lr-0.001"]}')
    else:
        name, mine = "cartpole", runs / "cartpole" / "seed-0" / "spec.json"
        mine.parent.mkdir(parents=True)
        mine.write_text("{}")
    before = sorted(p.relative_to(runs) for p in runs.rglob("*"))
    assert main(_args(tmp_path, name=name)) == 2
    err = capsys.readouterr().err
    assert f"NAME={name}: " in err and "give the search another NAME" in err, err
    assert sorted(p.relative_to(runs) for p in runs.rglob("*")) == before  # nothing written there


@pytest.mark.unit
def test_make_search_wait_stops_at_a_cancel_and_never_resubmits_what_it_stopped(
    tmp_path, monkeypatch, capsys
):
    backend = Scores()
    made: list[bool] = []

    def runs_backend(runs_root, automatic=False):
        made.append(automatic)
        backend.automatic = automatic
        return backend

    real = s.decide
    passes: list[int] = []

    def decide_then_cancel(folder, b, say=print):
        if len(passes) > 3:
            raise RuntimeError("make search WAIT=1 kept deciding after the cancel")
        out = real(folder, b, say)
        passes.append(len(backend.trained))
        (folder / s.CANCELLED_MARK).write_text("make cancel SWEEP\n")  # make cancel, while it waits
        return out

    monkeypatch.setattr(s, "Runs", runs_backend)
    monkeypatch.setattr(s, "decide", decide_then_cancel)
    monkeypatch.setattr(s, "POLL_S", 0.0)
    assert main([*_args(tmp_path, trials="4"), "--wait"]) == 1
    err = capsys.readouterr().err
    assert "was cancelled (make cancel) while this waited" in err, err
    assert len(passes) == 1 and len(backend.trained) == passes[0] > 0  # nothing decided after the cancel
    assert made == [False, True]  # the polls decide as an evaluation does: a cancel holds
    assert (tmp_path / "runs" / "cartpole.search-lr" / s.CANCELLED_MARK).exists()  # still cancelled


@pytest.mark.unit
def test_a_trial_failed_before_training_is_no_cell_of_the_searchs_grid(tmp_path):
    folder, _ = _search(tmp_path, trials=2)
    backend = Scores()
    backend.check = lambda cfg, trial: "refused: test" if trial["number"] == 0 else None
    s.decide(folder, backend, lambda line: None)
    assert _states(folder)[0][0] == "failed"
    grid = json.loads((folder / "sweep.json").read_text())
    assert grid["cells"] == ["cartpole.search-lr.t1"]


@pytest.mark.unit
def test_the_median_pruners_reason_names_the_best_score_it_judged(tmp_path):
    cfg = _search(tmp_path, pruner="median")[1]
    reason = s._reason(cfg, False, 1, 100.0, best=300.0)
    assert "with 100 (its best so far 300)" in reason and "best score so far is below the median" in reason


@pytest.mark.unit
def test_make_search_wait_ends_when_nothing_left_would_decide_the_search(tmp_path, monkeypatch, capsys):
    """A trial's run cancelled by hand (make cancel EXP=<trial>) or killed: no evaluation will
    end and decide, so WAIT=1 says the search is stalled and ends (it waited for good)."""

    class Idle(Scores):  # trained to its rung, never scored, nothing of it alive
        def alive(self, cfg, trial):
            return False

    backend = Idle()
    monkeypatch.setattr(s, "Runs", lambda runs_root, automatic=False: backend)
    monkeypatch.setattr(s, "POLL_S", 0.0)
    assert main([*_args(tmp_path, trials="2"), "--wait"]) == 1
    err = capsys.readouterr().err
    said = "search cartpole.search-lr stalled: nothing runs that would decide it (trials waiting: 0)"
    assert said in err, err


@pytest.mark.unit
def test_a_cancel_during_a_pass_ends_its_wait_for_an_ending_run_and_its_submissions(tmp_path, monkeypatch):
    """Review: a pass waits up to ENDING_WAIT_S for each run at its rung to end before its
    promotion is submitted, and make cancel waited for that pass: minutes. The pass now sees
    the cancel's mark, stops waiting and submits nothing more (make search again resubmits)."""
    import threading

    folder, cfg = _search(tmp_path)
    runs = s.Runs(tmp_path / "runs", automatic=True)
    trial = {"number": 0, "variant": "cartpole.search-lr.t0", "overrides": []}
    run = tmp_path / "runs" / trial["variant"] / "seed-0"
    run.mkdir(parents=True)
    monkeypatch.setattr(s, "run_live_state", lambda run, info: "running")  # at its rung, ending
    monkeypatch.setattr(s, "newest_step", lambda run: 100)
    monkeypatch.setattr(s, "_asked_steps", lambda run: 100)
    monkeypatch.setattr(s, "ENDING_POLL_S", 0.05)

    def no_submit(*args, **kwargs):
        raise AssertionError("submitted after the cancel")

    monkeypatch.setattr(s.sub, "submit", no_submit)
    marker = threading.Timer(0.5, lambda: (folder / s.CANCELLED_MARK).write_text("make cancel\n"))
    marker.start()
    t = time.monotonic()
    assert runs.train(cfg, trial, 200) == []
    assert time.monotonic() - t < 10, "it waited for the run as if nobody had cancelled"
    assert runs.evaluate(cfg, trial, 100) == []


@pytest.mark.unit
def test_a_run_still_ending_after_the_wait_is_watched_and_its_trial_decided_once_it_ends(
    tmp_path, monkeypatch
):
    """Review: a run at its rung that took over ENDING_WAIT_S to end left its trial's promotion
    unsubmitted, and with no other evaluation to come, the search stalled until make search.
    The evaluation that decided now watches it and decides again once it has ended."""
    from dqn_core.run_folder import RunFolder

    folder, _ = _search(tmp_path)
    backend = s.Runs(tmp_path / "runs", automatic=True)
    run = RunFolder.of(tmp_path / "runs", "cartpole.search-lr.t0", 0)
    polls = iter(["running", "running", None])
    monkeypatch.setattr(s, "run_live_state", lambda r, info: next(polls))
    monkeypatch.setattr(s, "ENDING_WATCH_POLL_S", 0.01)
    decided: list[Path] = []
    monkeypatch.setattr(s, "decide", lambda f, b, say=print: decided.append(f))
    backend.waited[run.root] = run
    assert s.decide_once_ended(folder, backend) is True
    assert decided == [folder] and backend.waited == {}  # waited for again, in full, if it must
    # cancelled meanwhile: it stops watching and decides nothing
    backend.waited[run.root] = run
    monkeypatch.setattr(s, "run_live_state", lambda r, info: "running")
    (folder / s.CANCELLED_MARK).write_text("make cancel\n")
    assert s.decide_once_ended(folder, backend) is False and decided == [folder]
    # never ends: given up after ENDING_WATCH_S (status then says stalled)
    (folder / s.CANCELLED_MARK).unlink()
    monkeypatch.setattr(s, "ENDING_WATCH_S", 0.05)
    assert s.decide_once_ended(folder, backend) is False and decided == [folder]


@pytest.mark.unit
def test_the_trial_evaluation_decides_again_once_a_run_it_waited_for_in_vain_has_ended(
    tmp_path, monkeypatch, capsys
):
    from dqn_core.run_folder import RunFolder
    from jobs import trial_evaluation as te

    folder, run = _trial_run(tmp_path, rung_reached=True)

    def decide_leaving_one_ending(f, backend, say):
        backend.waited[run] = RunFolder(run)

    watched = []
    monkeypatch.setattr(s, "decide", decide_leaving_one_ending)
    monkeypatch.setattr(s, "decide_once_ended", lambda f, backend, say: watched.append(f) or True)
    assert te.main(_wrapper(folder, [sys.executable, "-c", "pass"])) == 0
    assert watched == [folder]
    out = capsys.readouterr().out
    assert "cartpole.search-lr.t0 seed 0 still ending; deciding again once ended" in out
    assert "trial evaluation: decided again" in out
