"""Results across games: agents x games, human-normalised aggregates with stratified CIs."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from analysis import across_games as ag
from analysis import scores, stats, tables
from analysis.compare import compare, seed_scores

pytestmark = pytest.mark.unit

PROTOCOL_ID = "p-games"
# seeds' mean rewards at 1,000 agent steps: agent "a" on three games (pong with one seed),
# agent "b" on two of them (no freeway), and the single-game experiment "solo"
REWARDS = {
    "a.breakout": {0: 16.1, 1: 30.5, 2: 1.7},
    "a.pong": {0: -3.05},
    "a.freeway": {0: 14.8, 1: 29.6},
    "b.breakout": {0: 1.7, 1: 1.7},
    "b.pong": {0: -20.7, 1: 14.6},
    "solo": {0: 5.0},
}
GAME = {"a.breakout": "breakout", "a.pong": "pong", "a.freeway": "freeway", "b.breakout": "breakout",
        "b.pong": "pong", "solo": "breakout"}  # fmt: skip


def _row(exp: str, seed: int, step: int, mean: float) -> dict:
    game = GAME[exp]
    return {
        "checkpoint_step": step, "checkpoint_frames": 4 * step, "training_lives": seed, "train_wall_s": 1.0,
        "checkpoint_sha256": f"{exp}-{seed}-{step}", "protocol_id": PROTOCOL_ID, "spec_digest": f"d-{exp}",
        "game": game, "n_episodes": 100, "reward_mean": mean, "reward_min": mean, "reward_max": mean,
        "reward_std": 0.0, "reward_median": mean, "reward_iqm": mean, "reward_mean_ci_low": mean,
        "reward_mean_ci_high": mean, "n_truncated": 0,
        "human_normalized_mean": scores.human_normalized(mean, game),
    }  # fmt: skip


@pytest.fixture
def results(tmp_path):
    for exp, seeds in REWARDS.items():
        for seed, mean in seeds.items():
            table = pa.Table.from_pylist([_row(exp, seed, 1000, mean)], schema=tables.SUMMARY_SCHEMA)
            folder = tables.partition_dir(tmp_path, "summary", exp, seed)
            assert tables.write_once(table, folder / tables.file_name(1000, PROTOCOL_ID))
    return tmp_path


def test_agents_are_experiments_without_their_game_label(results):
    summary = tables.read(results, "summary", PROTOCOL_ID)
    agents = ag.group_agents(summary, list(REWARDS))
    assert agents.members == {
        "a": {"breakout": "a.breakout", "pong": "a.pong", "freeway": "a.freeway"},
        "b": {"breakout": "b.breakout", "pong": "b.pong"},
        "solo": {"breakout": "solo"},
    }
    assert agents.multi_game() == ["a", "b"] and agents.shared_games(["a", "b"]) == ["breakout", "pong"]


def test_the_aggregates_equal_hand_computed_values_with_a_one_seed_game_and_a_missing_game(results):
    summary = tables.read(results, "summary", PROTOCOL_ID)
    agents = ag.group_agents(summary, list(REWARDS))
    aggregate, pairs = ag.aggregate_tables(
        seed_scores(summary, ag.member_experiments(agents), "steps"), agents
    )
    rows = {(r["agent"], r["over"]): r for r in aggregate.to_pylist()}
    # a's human-normalised scores: breakout 0.5, 1, 0; pong 0.5; freeway 0.5, 1
    own = rows[("a", "own")]
    assert (own["games"], own["n_games"], own["n_runs"]) == ("breakout,freeway,pong", 3, 6)
    assert own["iqm"] == pytest.approx(0.625)  # sorted 0, .5, .5, .5, 1, 1: middle four
    assert own["mean"] == pytest.approx((0.5 + 0.75 + 0.5) / 3)  # of the per-game means
    assert own["median"] == pytest.approx(0.5)
    assert own["optimality_gap"] == pytest.approx(1 - 3.5 / 6)
    assert own["iqm_ci_low"] <= own["iqm"] <= own["iqm_ci_high"]
    # compared on the games both have: a gets a "shared" row over breakout and pong only
    shared = rows[("a", "shared")]
    assert (shared["games"], shared["n_runs"]) == ("breakout,pong", 4)
    assert shared["mean"] == pytest.approx((0.5 + 0.5) / 2)
    assert ("b", "shared") not in rows  # b has no other games: its own row is the shared basis
    (pair,) = pairs.to_pylist()
    # breakout: a (.5, 1, 0) vs b (0, 0): wins 4, ties 2 of 6 -> 5/6; pong: .5 vs (0, 1) -> 1/2
    assert pair["games"] == "breakout,pong"
    assert pair["probability_of_improvement"] == pytest.approx((5 / 6 + 1 / 2) / 2)
    assert pair["ci_low"] <= pair["probability_of_improvement"] <= pair["ci_high"]


def test_a_stratified_bootstrap_never_mixes_games():
    # game 0 scores 0 or 1, game 1 scores 10 or 11: any resample's mean of per-game means is
    # between 5 and 6 only when each game's runs stay in their game
    per_game = [np.array([0.0, 1.0, 0.0]), np.array([10.0, 11.0])]
    lo, hi = stats.games_bootstrap_ci(per_game, stats.games_mean, reps=500)
    assert 5.0 <= lo <= hi <= 6.0
    assert stats.games_bootstrap_ci([np.array([1.0]), np.array([2.0])], stats.games_mean) == (None, None)


def test_compare_writes_games_and_aggregate_tables_and_a_single_game_compare_does_not(results):
    md = compare(results, list(REWARDS), "steps", PROTOCOL_ID)
    out = results / "compare"
    games = pq.read_table(out / "games.parquet").to_pylist()
    assert {(r["agent"], r["game"]) for r in games} == {
        ("a", "breakout"),
        ("a", "pong"),
        ("a", "freeway"),
        ("b", "breakout"),
        ("b", "pong"),
    }
    pong = next(r for r in games if (r["agent"], r["game"]) == ("b", "pong"))
    assert (
        pong["reward_mean"],
        pong["human_normalized_mean"],
        pong["random_score"],
        pong["dqn_score"],
        pong["der_100k_score"],
    ) == (pytest.approx(-3.05), pytest.approx(0.5), -20.7, 18.9, -19.3)
    games_md = (out / "games.md").read_text()
    assert "| DER at 100k |" in games_md and "| -19.3 |" in games_md  # pong's DER beside its row
    assert {r["over"] for r in pq.read_table(out / "aggregate.parquet").to_pylist()} == {"own", "shared"}
    assert (out / "aggregate.md").is_file() and (out / "agents-improvement.parquet").is_file()
    assert "## Across games" in md and "optimality gap" in md
    assert list((results / "plots").glob("profile-games-*.png"))
    for f in out.glob("*"):
        f.unlink()
    md = compare(results, ["solo", "b.breakout"], "steps", PROTOCOL_ID)
    assert "Across games" not in md and not (out / "games.parquet").exists()


def test_against_rliable_on_equal_seeds_per_game():
    try:
        from rliable import metrics
    except Exception:
        pytest.skip("rliable is not importable here")
    rng = np.random.default_rng(3)
    a = rng.normal(0.5, 0.4, size=(5, 4))  # 5 runs x 4 games
    per_game = [a[:, g] for g in range(4)]
    assert stats.games_iqm(per_game) == pytest.approx(metrics.aggregate_iqm(a))
    assert stats.games_mean(per_game) == pytest.approx(metrics.aggregate_mean(a))
    assert stats.games_median(per_game) == pytest.approx(metrics.aggregate_median(a))
    assert stats.games_optimality_gap(per_game) == pytest.approx(metrics.aggregate_optimality_gap(a))


def test_the_literature_table_normalises_each_experiment_by_its_own_game(results):
    compare(results, ["a.pong", "b.breakout"], "steps", PROTOCOL_ID)
    rows = {r["agent"]: r for r in pq.read_table(results / "compare" / "literature.parquet").to_pylist()}
    pong = rows["a.pong (final, step 1000)"]
    assert pong["human_normalized"] == pytest.approx(0.5)  # (-3.05 + 20.7) / 35.3, not Breakout's scale
    assert rows["pong: random"]["score"] == -20.7 and rows["pong: Nature DQN"]["score"] == 18.9
    assert rows["human"]["score"] == 30.5  # Breakout's rows as before
    assert rows["DER at 100k steps"]["score"] == 1.9 and rows["pong: DER at 100k steps"]["score"] == -19.3


def test_a_game_without_reference_scores_is_left_out_of_the_aggregates_and_named(results):
    """Both agents also ran pooyan (no reference scores): it is left out and named, and (audit)
    no longer takes the profile over games and the "shared" rows with it."""
    for agent in ("a", "b"):
        row = {**_row("a.pong", 0, 1000, 500.0), "checkpoint_sha256": f"p{agent}", "game": "pooyan"}
        row["human_normalized_mean"] = float("nan")
        table = pa.Table.from_pylist([row], schema=tables.SUMMARY_SCHEMA)
        folder = tables.partition_dir(results, "summary", f"{agent}.pooyan", 0)
        assert tables.write_once(table, folder / "x.parquet")
    md = compare(results, [*REWARDS, "a.pooyan", "b.pooyan"], "steps", PROTOCOL_ID)
    rows = pq.read_table(results / "compare" / "aggregate.parquet").to_pylist()
    own = next(r for r in rows if (r["agent"], r["over"]) == ("a", "own"))
    assert own["games"] == "breakout,freeway,pong" and own["iqm"] == pytest.approx(0.625)
    assert "Left out (no random and human reference scores): pooyan" in md
    assert next(r for r in rows if (r["agent"], r["over"]) == ("a", "shared"))["games"] == "breakout,pong"
    assert [p.name for p in (results / "plots").glob("profile-games-*.png")] == [
        "profile-games-a-vs-b-steps-1000.png"
    ]
    # (audit) its per-game rows hold nulls, not NaN the page printed as "nan", and the page says so
    games = pq.read_table(results / "compare" / "games.parquet").to_pylist()
    pooyan = [r for r in games if r["game"] == "pooyan"]
    assert pooyan and all(
        r["human_normalized_iqm"] is None and r["human_normalized_mean"] is None for r in pooyan
    )
    assert all(r["human_normalized_mean"] is not None for r in games if r["game"] != "pooyan")
    from analysis import report

    page = report.write_report(results, None, [*REWARDS, "a.pooyan", "b.pooyan"]).read_text()
    assert ">nan<" not in page
    assert "the aggregates (no random and human reference scores): pooyan" in page


def test_a_compare_of_other_experiments_removes_the_last_ones_tables_across_games(results):
    """Audit: a compare without a multi-game agent left the last compare's games, aggregate and
    profile over games in place, and the report showed them as this compare's."""
    compare(results, list(REWARDS), "steps", PROTOCOL_ID)
    assert (results / "compare" / "games.parquet").is_file()
    compare(results, ["a.breakout", "solo"], "steps", PROTOCOL_ID)
    left = [
        p.name
        for p in (results / "compare").glob("*")
        if p.stem in ("games", "aggregate", "agents-improvement")
    ]
    assert left == [] and not list((results / "plots").glob("profile-games-*.png"))


def test_an_experiment_of_other_science_is_an_agent_of_its_own(results):
    summary = tables.read(results, "summary", PROTOCOL_ID)
    science = {e: {"agent": {"learning_rate": 0.001}, "env": {"game": GAME[e]}} for e in REWARDS}
    science["a.pong"] = {"agent": {"learning_rate": 0.00025}, "env": {"game": "pong"}}
    agents = ag.group_agents(summary, list(REWARDS), science)
    assert agents.members["a"] == {"breakout": "a.breakout", "freeway": "a.freeway"}
    assert agents.members["a.pong"] == {"pong": "a.pong"}


def test_rows_before_the_game_column_take_their_experiments_game():
    t = pa.table({"experiment": ["cp", "cp", "old"], "game": [None, "cartpole", None]})
    assert tables._with_game(t)["game"].to_pylist() == ["cartpole", "cartpole", "breakout"]


def test_the_report_names_the_games_a_newer_budget_leaves_out(results):
    """Audit: the per-game table stood at the newest budget, where only the games trained that
    far have rows: a game still training vanished from it, and nothing said so."""
    from analysis import report

    for seed, mean in REWARDS["a.breakout"].items():  # breakout alone trains on to 2,000 steps
        table = pa.Table.from_pylist([_row("a.breakout", seed, 2000, mean)], schema=tables.SUMMARY_SCHEMA)
        folder = tables.partition_dir(results, "summary", "a.breakout", seed)
        assert tables.write_once(table, folder / tables.file_name(2000, PROTOCOL_ID))
    experiments = ["a.breakout", "a.pong", "a.freeway"]
    compare(results, experiments, "steps", PROTOCOL_ID)
    section = report._games_section(results, report._compare_tables(results / "compare"), experiments)
    assert section is not None
    html = section.html
    # the per-game table stands at the aggregate's budget, with every game, and names the newer one
    assert "Per game at 1,000 agent steps" in html and "over games at 1,000 agent steps" in html
    per_game = html.split("Per game at 1,000 agent steps")[1].split("</table>")[0]
    assert all(f">{g}<" in per_game for g in ("breakout", "pong", "freeway"))
    assert "Budgets not every game has reached yet: 2,000 (breakout)" in html
    # without an aggregate the table stands at the newest budget and names the games not there
    (results / "compare" / "aggregate.parquet").unlink()
    html = report._games_section(results, report._compare_tables(results / "compare"), experiments).html
    assert "Per game at 2,000 agent steps" in html
    assert "Not at 2,000 agent steps: freeway (newest 1,000), pong (newest 1,000)" in html
    # a page of one of the agent's games has no section across games (it showed "1 games")
    assert report._games_section(results, report._compare_tables(results / "compare"), ["a.breakout"]) is None


def test_compare_across_games_defaults_to_steps_and_refuses_pairs_of_two_games(results, capsys):
    """Audit: BY defaulted to training lives (a whole game in games without lives) across
    games, PAIRS of two games compared raw points, and a raw profile drew them on one axis."""
    from analysis.__main__ import main
    from analysis.protocol import Protocol

    base = ["compare", "--results", str(results), "--episodes", "1"]
    pid = Protocol(episodes=1).protocol_id
    for exp, seeds in REWARDS.items():  # the rows again, under the CLI's protocol
        for seed, mean in seeds.items():
            row = pa.Table.from_pylist(
                [{**_row(exp, seed, 1000, mean), "protocol_id": pid}], schema=tables.SUMMARY_SCHEMA
            )
            folder = tables.partition_dir(results, "summary", exp, seed)
            assert tables.write_once(row, folder / tables.file_name(1000, pid))
    rc = main([*base, "--exps", "a.breakout a.pong", "--pairs", "a.breakout:a.pong"])
    err = capsys.readouterr().err
    assert rc == 2 and "error: PAIRS a.breakout:a.pong: a.breakout is breakout and a.pong is pong" in err
    assert "Traceback" not in err and not (results / "compare").exists()
    assert main([*base, "--exps", "a.breakout a.pong"]) == 0
    assert (results / "compare" / "by-steps.md").is_file() and not (
        results / "compare" / "by-lives.md"
    ).exists()
    assert not list((results / "plots").glob("profile-a.breakout-vs-a.pong-*"))  # no raw profile
    assert main([*base, "--exps", "a.breakout a.pong", "--by", "lives"]) == 0
    assert "warning: BY=lives across 2 games (breakout, pong)" in capsys.readouterr().err
    assert main([*base, "--exps", "a.breakout b.breakout"]) == 0  # one game: the paper's lives, as before
    assert list((results / "plots").glob("profile-a.breakout-vs-b.breakout-at-*-lives.png"))


def test_old_rows_of_cartpole_take_its_game_from_the_stored_science_and_lose_breakouts_scale(tmp_path):
    """Audit: a CartPole experiment with only rows from before the game column read as
    Breakout, with the Breakout-normalised score its rows stored (17.30 for 500 points)."""
    import json

    folder = tmp_path / "summary" / "experiment=cp" / "seed=0"
    folder.mkdir(parents=True)
    science = {"env": {"observation": "cartpole"}}
    marked = pa.table({"x": [1]}).replace_schema_metadata({"science": json.dumps(science)})
    pq.write_table(marked, folder / "ckpt-0000000100-p.parquet")
    t = pa.table(
        {
            "experiment": ["cp", "old"],
            "game": pa.array([None, None], pa.string()),
            "reward_mean": [500.0, 30.5],
            "human_normalized_mean": [scores.human_normalized(500.0), 1.0],
        }
    )
    filled = tables._with_game(t, tmp_path / "summary")
    assert filled["game"].to_pylist() == ["cartpole", "breakout"]
    cartpole, breakout = filled["human_normalized_mean"].to_pylist()
    assert np.isnan(cartpole) and breakout == pytest.approx(1.0)


def test_a_page_without_a_multi_game_agent_shows_no_tables_across_games(results):
    """Audit: with no section across games on the page, the games, aggregate and
    agents-improvement tables and the profile over games of the last compare showed among the
    page's own tables and plots."""
    from analysis import report

    compare(results, list(REWARDS), "steps", PROTOCOL_ID)  # a compare of every experiment
    page = report.write_report(results, None, ["a.breakout", "b.breakout"]).read_text()
    assert all(f'data-table="{t}"' not in page for t in ("games", "aggregate", "agents-improvement"))
    assert "profile-games-" not in page and "Across games" not in page
    assert "<title>DQN on Atari Breakout: results</title>" in page


def test_the_default_title_names_the_games_of_the_page():
    from analysis.report import DEFAULT_TITLE, page_title

    assert page_title({"breakout"}) == page_title(set()) == DEFAULT_TITLE == "DQN on Atari Breakout: results"
    assert page_title({"pong"}) == "DQN on Atari pong: results"
    assert page_title({"breakout", "pong", "freeway"}) == "DQN on Atari, 3 games: results"
    assert page_title({"cartpole"}) == "DQN on CartPole: results"


def test_an_agent_of_unscored_games_only_draws_no_line_and_breaks_nothing(results):
    """Review: an agent whose every game lacks reference scores made the profile over games
    raise KeyError, after the last compare's tables were removed."""
    for game in ("pooyan", "carnival"):
        row = {**_row("a.pong", 0, 1000, 500.0), "checkpoint_sha256": f"c{game}", "game": game}
        row["human_normalized_mean"] = float("nan")
        table = pa.Table.from_pylist([row], schema=tables.SUMMARY_SCHEMA)
        assert tables.write_once(
            table, tables.partition_dir(results, "summary", f"c.{game}", 0) / "x.parquet"
        )
    md = compare(results, ["a.breakout", "a.pong", "c.pooyan", "c.carnival"], "steps", PROTOCOL_ID)
    assert "Left out (no random and human reference scores): carnival, pooyan" in md
    assert [p.name for p in (results / "plots").glob("profile-games-*.png")] == [
        "profile-games-a-steps-1000.png"
    ]
    assert {r["agent"] for r in pq.read_table(results / "compare" / "aggregate.parquet").to_pylist()} == {"a"}


@pytest.mark.unit
def test_the_agents_do_not_depend_on_the_order_the_experiments_are_given_in():
    """A sweep's cells a.pong and a.freeway, and a Breakout experiment named a of other science:
    given last it joined the agent a (pooled into its aggregates); given first it split the
    sweep into one-game agents, so no table across games was written."""
    game = {"a.pong": "pong", "a.freeway": "freeway", "a": "breakout"}
    summary = pa.Table.from_pylist([{"experiment": e, "game": g} for e, g in game.items()])
    cells, other = {"agent": {"lr": 1e-4}, "env": {}}, {"agent": {"lr": 1e-3}, "env": {}}
    science = {"a.pong": cells, "a.freeway": cells, "a": other}
    expected = {"a": {"pong": "a.pong", "freeway": "a.freeway"}, "a (breakout, apart)": {"breakout": "a"}}
    for order in (["a.pong", "a.freeway", "a"], ["a", "a.pong", "a.freeway"], ["a.freeway", "a", "a.pong"]):
        agents = ag.group_agents(summary, order, science)
        assert agents.members == expected and agents.multi_game() == ["a"], order


def test_a_table_by_lives_across_games_says_a_life_differs_and_which_games_have_none(results):
    """Audit: a publish's by-lives table put Freeway's and Pong's training "lives" (whole games:
    they have no lives) beside Breakout's with no word; the CLI's warning was all."""
    compare(results, list(REWARDS), "lives", PROTOCOL_ID)
    md = (results / "compare" / "by-lives.md").read_text()
    assert "Training lives across 3 games (breakout, freeway, pong)" in md
    assert "in freeway, pong (no lives) a training life is a whole game" in md
    compare(results, list(REWARDS), "steps", PROTOCOL_ID)
    assert "Training lives across" not in (results / "compare" / "by-steps.md").read_text()
    compare(results, ["solo", "b.breakout"], "lives", PROTOCOL_ID)  # one game: the paper's budget
    assert "Training lives across" not in (results / "compare" / "by-lives.md").read_text()
