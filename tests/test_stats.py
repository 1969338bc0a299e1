"""Statistics over seeds (analysis.stats, rliable's definitions) and the compare tables and plots
built on them, from a hand-made summary table (no training)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from analysis import stats, tables
from analysis.compare import compare, improvement, markdown_matched, matched_budgets

pytestmark = pytest.mark.unit


# --- the statistics, by hand ---------------------------------------------------------------


@pytest.mark.parametrize(
    "scores, expected",
    [
        ([1, 2, 3, 4], 2.5),  # int(0.25 * 4) = 1 cut from each end: mean of 2, 3
        ([1, 2, 3, 4, 5, 6, 7, 8], 4.5),  # 2 cut from each end: mean of 3..6
        ([0, 1, 2, 3, 14], 2.0),  # int(1.25) = 1: mean of 1, 2, 3
        ([4, 1, 100, 6], 5.0),  # unsorted: mean of 4, 6
        ([1, 2, 100], 103 / 3),  # int(0.75) = 0: nothing cut
        ([7], 7.0),
        ([1, 2, 3, 4, 5, 100], 3.5),  # int(1.5) = 1: mean of 2..5
    ],
)
def test_iqm_is_scipys_trim_mean_of_a_quarter(scores, expected):
    assert stats.iqm(scores) == pytest.approx(expected, abs=1e-12)


def test_iqm_along_an_axis_and_the_mean():
    a = np.array([[1, 2, 3, 4], [4, 1, 100, 6]], dtype=float)
    assert stats.iqm(a, axis=1).tolist() == [2.5, 5.0]
    assert stats.iqm(a) == 3.25  # pools all 8 (1 1 2 3 4 4 6 100): cut 2 each end, mean of 2 3 4 4
    assert stats.mean([1, 2, 3, 10]) == 4.0


def test_probability_of_improvement_by_hand():
    # pairs (1,2) (1,3) (2,2) (2,3): 0 + 0 + 0.5 + 0 over 4
    assert stats.probability_of_improvement([1, 2], [2, 3]) == 0.125
    assert stats.probability_of_improvement([2, 3], [1, 2]) == 0.875  # the complement
    assert stats.probability_of_improvement([3, 1, 2], [2]) == 0.5  # (1 + 0 + 0.5) / 3
    assert stats.probability_of_improvement([5, 5], [5, 5, 5]) == 0.5
    assert stats.probability_of_improvement([1, 4, 6, 100], [10, 20]) == 0.25  # 100 beats both: 2 / 8


def test_performance_profile_by_hand():
    profile, lo, hi = stats.performance_profile([1, 2, 3, 4], [0, 1, 2.5, 4])
    assert profile.tolist() == [1.0, 0.75, 0.5, 0.0]  # strictly above tau
    assert np.all(lo <= profile) and np.all(profile <= hi)
    assert lo[0] == hi[0] == 1.0 and lo[-1] == hi[-1] == 0.0
    one, lo1, hi1 = stats.performance_profile([3], [2, 3])
    assert one.tolist() == [1.0, 0.0] and lo1 is None and hi1 is None


def test_bootstrap_ci_brackets_the_estimate_and_is_reproducible():
    x = np.array([3.0, 9.0, 4.0, 12.0, 7.0, 1.0, 8.0])
    for statistic in (stats.iqm, stats.mean):
        lo, hi = stats.stratified_bootstrap_ci(x, statistic, reps=2000, seed=0)
        assert lo < statistic(x) < hi
        assert (lo, hi) == stats.stratified_bootstrap_ci(x, statistic, reps=2000, seed=0)
        assert min(x) <= lo and hi <= max(x)
    lo, hi = stats.probability_of_improvement_ci(x, x - 2)
    assert lo <= stats.probability_of_improvement(x, x - 2) <= hi
    assert (lo, hi) == stats.probability_of_improvement_ci(x, x - 2)
    # the seeds' mean CI is the one compare's reward_mean CI has always used (same resamples)
    assert stats.stratified_bootstrap_ci(x, stats.mean) == tables.bootstrap_mean_ci(x)


def test_one_seed_has_no_interval():
    assert stats.stratified_bootstrap_ci([5.0], stats.iqm) == (None, None)
    assert stats.probability_of_improvement_ci([5.0], [1.0, 2.0]) == (None, None)
    assert stats.probability_of_improvement_ci([1.0, 2.0], [5.0]) == (None, None)
    assert stats.probability_of_improvement([5.0], [1.0, 2.0]) == 1.0  # the estimate stays


def test_the_bootstrap_resamples_runs_within_each_task():
    scores = np.array([[0.0, 100.0], [1.0, 101.0], [2.0, 102.0]])  # runs x tasks

    def gap(s):  # >= 98 unless the bootstrap mixed the tasks' runs
        return s[:, 1].min() - s[:, 0].max()

    lo, hi = stats.stratified_bootstrap_ci(scores, gap, reps=500)
    assert 98 <= lo <= hi <= 100


def _rliable():
    try:  # installed beside this project only to check it (heavy: arch, statsmodels, pandas, seaborn)
        from rliable import library, metrics
    except Exception:  # absent, or installed against a pandas its arch does not import with
        pytest.skip("rliable is not importable here")
    return library, metrics


def test_against_rliable():
    library, metrics = _rliable()
    rng = np.random.default_rng(7)
    x, y = rng.normal(10, 3, size=(10, 1)).round(1), rng.normal(9, 3, size=(7, 1)).round(1)
    assert stats.iqm(x) == pytest.approx(metrics.aggregate_iqm(x), abs=1e-12)
    assert stats.probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
    reps = 5_000
    both = lambda s: np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s)])  # noqa: E731
    _, ci = library.get_interval_estimates({"x": x}, both, reps=reps, random_state=np.random.RandomState(0))
    for i, statistic in enumerate((stats.iqm, stats.mean)):
        lo, hi = stats.stratified_bootstrap_ci(x, statistic, reps=reps)
        assert (lo, hi) == pytest.approx((ci["x"][0][i], ci["x"][1][i]), abs=0.15)  # other RNGs
    _, ci = library.get_interval_estimates(
        {"xy": [x, y]}, metrics.probability_of_improvement, reps=reps, random_state=np.random.RandomState(1)
    )
    lo, hi = stats.probability_of_improvement_ci(x, y, reps=reps)
    assert (lo, hi) == pytest.approx((ci["xy"][0][0], ci["xy"][1][0]), abs=0.03)
    taus = np.linspace(0, 20, 41)
    np.random.seed(2)  # rliable's profile draws from numpy's global generator
    profile, band = library.create_performance_profile({"x": x}, taus, reps=reps)
    mine, lo, hi = stats.performance_profile(x, taus, reps=reps)
    np.testing.assert_allclose(mine, profile["x"], atol=1e-12)
    np.testing.assert_allclose(lo, band["x"][0], atol=0.1 + 1e-9)  # one run's worth: 1/10
    np.testing.assert_allclose(hi, band["x"][1], atol=0.1 + 1e-9)


# --- compare() on a hand-made summary table --------------------------------------------------

PROTOCOL_ID = "p-hand"
# seeds' mean rewards at steps 100 and 200: a has 4 seeds, b 2, c 1
REWARDS = {
    "a": {0: (1.0, 1.0), 1: (2.0, 4.0), 2: (3.0, 6.0), 3: (4.0, 100.0)},
    "b": {0: (2.0, 10.0), 1: (3.0, 20.0)},
    "c": {0: (5.0, 7.0)},
}


def _row(exp: str, step: int, mean: float) -> dict:
    return {
        "checkpoint_step": step, "checkpoint_frames": 4 * step, "training_lives": step // 10,
        "train_wall_s": step * 36.0, "checkpoint_sha256": f"{exp}-{step}", "protocol_id": PROTOCOL_ID,
        "spec_digest": f"digest-{exp}", "game": "breakout", "n_episodes": 100, "reward_mean": mean,
        "reward_min": mean - 1, "reward_max": mean + 1, "reward_std": 0.5, "reward_median": mean,
        "reward_iqm": mean, "reward_mean_ci_low": mean - 0.5, "reward_mean_ci_high": mean + 0.5,
        "n_truncated": 0, "human_normalized_mean": 0.0,
    }  # fmt: skip


@pytest.fixture
def results(tmp_path):
    for exp, seeds in REWARDS.items():
        for seed, means in seeds.items():
            for step, mean in zip((100, 200), means, strict=True):
                table = pa.Table.from_pylist([_row(exp, step, mean)], schema=tables.SUMMARY_SCHEMA)
                folder = tables.partition_dir(tmp_path, "summary", exp, seed)
                assert tables.write_once(table, folder / tables.file_name(step, PROTOCOL_ID))
    return tmp_path


def test_compare_writes_iqm_columns_and_the_improvement_table(results):
    every = [(x, y) for x in "abc" for y in "abc" if x != y]  # PAIRS naming every pair
    md = compare(results, ["a", "b", "c"], "steps", PROTOCOL_ID, pairs=every)
    table = pq.read_table(results / "compare" / "by-steps.parquet")
    matched = {(r["budget"], r["experiment"]): r for r in table.to_pylist()}
    a, b, c = (matched[(200.0, e)] for e in "abc")
    assert (a["n_seeds"], a["iqm"], a["mean"]) == (4, 5.0, 27.75)  # IQM of 1, 4, 6, 100: mean of 4, 6
    assert a["iqm_ci_low"] <= a["iqm"] <= a["iqm_ci_high"]
    assert a["mean_ci_low"] <= a["mean"] <= a["mean_ci_high"]
    assert (a["reward_mean"], a["basis"]) == (27.75, "seeds (4)")
    assert (a["ci_low"], a["ci_high"]) == (a["mean_ci_low"], a["mean_ci_high"])  # the same resamples
    assert (b["iqm"], b["mean"], b["seeds"], b["checkpoint_steps"]) == (15.0, 15.0, "0,1", "200,200")
    assert matched[(100.0, "a")]["iqm"] == 2.5  # 1, 2, 3, 4: mean of 2, 3
    # one seed: labelled, no interval over seeds (nulls); its CI over episodes kept as before
    assert (c["n_seeds"], c["iqm"], c["mean"], c["basis"]) == (1, 7.0, 7.0, "episodes (100)")
    assert [c[k] for k in ("iqm_ci_low", "iqm_ci_high", "mean_ci_low", "mean_ci_high")] == [None] * 4
    assert (c["ci_low"], c["ci_high"]) == (6.5, 7.5)
    assert "7.0 (1 seed; [6.5, 7.5] over 100 episodes)" in md
    assert "IQM 5.0 [" in md and "(4 seeds)" in md

    # every pair as computed; the table lists those with 2 seeds or more a side (not c's)
    rows = improvement(tables.read(results, "summary", PROTOCOL_ID), ["a", "b", "c"]).to_pylist()
    assert {r["budget_by"] for r in rows} == {"steps", "lives", "hours"} and len(rows) == 3 * 2 * 6
    poi = {(r["budget_by"], r["budget"], r["experiment_x"], r["experiment_y"]): r for r in rows}
    expected = {  # by hand over the pairs of seeds
        (200.0, "a", "b"): 0.25, (200.0, "b", "a"): 0.75, (200.0, "a", "c"): 0.25,
        (200.0, "b", "c"): 1.0, (100.0, "a", "b"): 0.5, (100.0, "a", "c"): 0.0, (100.0, "c", "b"): 1.0,
    }  # fmt: skip
    for (budget, x, y), p in expected.items():
        for by, scale in (("steps", 1), ("lives", 0.1), ("hours", 0.01)):
            assert poi[(by, budget * scale, x, y)]["probability_of_improvement"] == pytest.approx(p)
    ab = poi[("steps", 200.0, "a", "b")]
    assert (ab["n_seeds_x"], ab["n_seeds_y"]) == (4, 2) and ab["ci_low"] <= 0.25 <= ab["ci_high"]
    ac = poi[("steps", 200.0, "a", "c")]
    assert (ac["n_seeds_y"], ac["ci_low"], ac["ci_high"]) == (1, None, None)
    assert "Probability of improvement at 200 agent steps" in md
    listed = pq.read_table(results / "compare" / "improvement.parquet").to_pylist()
    assert listed == [r for r in rows if "c" not in (r["experiment_x"], r["experiment_y"])]
    said = (results / "compare" / "improvement.md").read_text()
    assert "and 24 where a side has fewer than 2 seeds" in said
    for suffix in ("parquet", "csv", "md"):
        assert (results / "compare" / f"improvement.{suffix}").is_file()
    plots = {p.name for p in (results / "plots").glob("*.png")}
    assert {"aggregate-a-vs-b-vs-c-by-steps.png", "profile-a-vs-b-vs-c-at-200-steps.png"} <= plots
    # deterministic: a second run gives the same numbers
    first = pq.read_table(results / "compare" / "improvement.parquet")
    compare(results, ["a", "b", "c"], "steps", PROTOCOL_ID, pairs=every)
    assert pq.read_table(results / "compare" / "improvement.parquet").equals(first)


def test_stat_picks_what_the_markdown_shows_first_and_the_profile_budget(results):
    md = compare(results, ["a", "b"], "lives", PROTOCOL_ID, stat="mean", profile_at=15)
    assert "| 20 | mean 27.8 [" in md and "; IQM 5.0 [" in md
    assert (results / "plots" / "profile-a-vs-b-at-10-lives.png").is_file()  # the largest <= 15
    assert (results / "plots" / "aggregate-a-vs-b-by-lives.png").is_file()
    with pytest.raises(LookupError, match=r"no budget of at most 0\.5 training hours"):
        compare(results, ["a", "b"], "hours", PROTOCOL_ID, profile_at=0.5)
    assert not (results / "compare" / "by-hours.parquet").exists()  # refused before writing
    with pytest.raises(ValueError, match="STAT='median'"):
        compare(results, ["a"], "steps", PROTOCOL_ID, stat="median")


def test_one_experiment_gives_an_empty_improvement_table(results):
    compare(results, ["c"], "hours", PROTOCOL_ID)
    table = pq.read_table(results / "compare" / "improvement.parquet")
    assert table.num_rows == 0 and "probability_of_improvement" in table.column_names
    assert (results / "plots" / "profile-c-at-2.00-hours.png").is_file()


def test_matched_table_keeps_its_columns_and_types_with_only_single_seeds():
    rows = [{**_row("c", s, float(s)), "experiment": "c", "seed": 0} for s in (100, 200)]
    table = matched_budgets(pa.Table.from_pylist(rows), ["c"], "steps")
    assert table.schema.field("iqm_ci_low").type == pa.float64()
    assert set(table.column_names) >= {
        "budget_by", "budget", "experiment", "n_seeds", "iqm", "iqm_ci_low", "iqm_ci_high", "mean",
        "mean_ci_low", "mean_ci_high", "reward_mean", "ci_low", "ci_high", "basis", "checkpoint_steps",
    }  # fmt: skip
    assert "1 seed" in markdown_matched(table, ["c"], "steps")


def test_cli_stat_is_checked(tmp_path, capsys):
    from analysis.__main__ import main

    argv = ["compare", "--exps", "a", "--results", str(tmp_path / "res")]
    assert main([*argv, "--stat", "median"]) == 2
    assert "STAT='median': choose one of iqm, mean" in capsys.readouterr().err
    assert main([*argv, "--profile-at", "-3"]) == 2
    assert "PROFILE_AT='-3'" in capsys.readouterr().err
    assert not (tmp_path / "res").exists()


@pytest.mark.unit
def test_a_plot_over_many_experiments_gets_a_file_name_a_file_system_takes():
    """A publication keeping several sweeps compared a dozen experiments in one plot, named by
    every name joined: past 255 bytes the save failed, and the publish with it."""
    from analysis.plots import _exps_name, profile_name

    few = ["image-50k-buffer.lr1e-3", "image-50k-buffer.lr2.5e-4"]
    assert _exps_name(few) == "image-50k-buffer.lr1e-3-vs-image-50k-buffer.lr2.5e-4"
    many = [f"image-50k-buffer.lr{k}e-4.bs{b}.n3" for k in range(1, 7) for b in (32, 64)]
    name = profile_name(many, "lives", 8_024)
    assert len(name.encode()) < 255 and name.startswith("profile-12-experiments-")
    assert _exps_name(many) == _exps_name(list(many)) != _exps_name(many[:-1])  # stable, distinct


def test_a_curve_by_lives_is_over_the_seeds_at_each_budget_as_compare_picks():
    """Seeds' lives counts seldom coincide: a point per distinct lives count of only the seeds
    with a checkpoint exactly there went from one seed to another (1, 10, 3, 30 here), and two
    checkpoints of one seed at one lives count were averaged together. Each point is now every
    seed trained that far, at its newest checkpoint within the budget (compare's rule)."""
    from analysis.plots import _curve

    def row(seed: int, step: int, lives: int, mean: float) -> dict:
        return {**_row("a", step, mean), "experiment": "a", "seed": seed, "training_lives": lives}

    zigzag = pa.Table.from_pylist(
        [row(0, 100, 10, 1.0), row(0, 300, 30, 3.0), row(1, 200, 20, 10.0), row(1, 400, 40, 30.0)]
    )
    c = _curve(zigzag, "a", "lives")
    assert c["x"].tolist() == [10, 20, 30, 40]
    assert c["mean"].tolist() == [1.0, 5.5, 6.5, 30.0]  # seed 1 has none by 10; seed 0 stops at 30
    assert c["seeds"].tolist() == [1, 2, 2, 1]
    assert c["min"].tolist() == [0.0, 0.0, 2.0, 29.0] and c["hi"].tolist() == [1.5, 6.0, 7.0, 30.5]
    shared = pa.Table.from_pylist(
        [row(0, 100, 10, 2.0), row(0, 200, 10, 8.0), row(0, 300, 30, 20.0), row(1, 150, 10, 4.0)]
    )
    c = _curve(shared, "a", "lives")
    assert (c["x"].tolist(), c["mean"].tolist()) == ([10, 30], [6.0, 20.0])  # (8 + 4) / 2, not / 3
    steps = _curve(shared, "a", "steps")
    assert steps["mean"].tolist() == [2.0, 3.0, 8.0, 20.0]  # at 150: seed 0's 100 with seed 1's 150


def test_hours_budgets_of_a_short_run_keep_distinct_labels():
    """A smoke run's checkpoints, seconds apart, all read 0.00 or 0.01 training hours in the
    compare tables, the report and the profile plot's file name (one plot overwrote another)."""
    from analysis.budgets import label
    from analysis.plots import profile_name

    seconds = [7.0, 14.0, 21.0, 36.0]
    labels = [label(s / 3600, "hours") for s in seconds]
    assert labels == ["0.00194", "0.00389", "0.00583", "0.0100"]
    assert len({profile_name(["a"], "hours", s / 3600) for s in seconds}) == 4
    assert [label(h, "hours") for h in (0.5, 1.0, 12.345, 1234.5)] == ["0.500", "1.00", "12.35", "1,234.50"]
    assert (label(0.0, "hours"), label(25_000.0, "steps"), label(25_000.0, "steps", thousands="")) == (
        "0.00", "25,000", "25000",
    )  # fmt: skip
    assert [label(h, "hours") for h in (0.9996, 0.09996, float("nan"))] == ["1.00", "0.100", "nan"]


def test_a_tables_hours_budgets_get_the_decimals_that_keep_them_apart():
    """Two seeds' checkpoints 0.2 s apart (952.6 s and 952.8 s in the published sweep) read
    0.265 both: one label named two rows of the table. A table's labels get as many more
    decimals as keep every budget apart, and only where needed."""
    from analysis.budgets import labels

    seconds = [952.6, 952.8, 1800.0, 7200.0]
    texts = labels([s / 3600 for s in seconds], "hours")
    assert list(texts.values()) == ["0.2646", "0.2647", "0.5000", "2.000"]  # one decimal more, each
    assert list(labels([0.25, 0.5, 2.0], "hours").values()) == ["0.250", "0.500", "2.00"]
    assert labels([2_805.0, 2_903.0], "steps") == {2_805.0: "2,805", 2_903.0: "2,903"}


def test_a_compare_over_several_games_draws_each_games_raw_plots_and_none_mixed(tmp_path):
    """A publication keeping Breakout experiments beside a sweep over games compared them all
    at once: the raw profile was skipped for every experiment (Breakout's too) and one
    aggregate curve put Breakout's and Pong's points on one axis. Each game of two or more
    experiments now gets its own, and an older mixed plot is removed."""
    for exp, game in (("a", "breakout"), ("b", "breakout"), ("p", "pong")):
        for seed in (0, 1):
            for step, mean in ((100, 1.0 + seed), (200, 5.0 + seed)):
                row = {**_row(exp, step, mean if game == "breakout" else -20.0 + mean), "game": game}
                table = pa.Table.from_pylist([row], schema=tables.SUMMARY_SCHEMA)
                folder = tables.partition_dir(tmp_path, "summary", exp, seed)
                assert tables.write_once(table, folder / tables.file_name(step, PROTOCOL_ID))
    plots_dir = tmp_path / "plots"
    plots_dir.mkdir()
    mixed = ("aggregate-a-vs-b-vs-p-by-steps.png", "profile-a-vs-b-vs-p-at-100-steps.png")
    stale = [plots_dir / n for n in mixed]
    for path in stale:
        path.write_bytes(b"an older compare's")
    compare(tmp_path, ["a", "b", "p"], "steps", PROTOCOL_ID)
    drawn = sorted(p.name for p in plots_dir.glob("*.png"))
    assert "aggregate-a-vs-b-by-steps.png" in drawn and "profile-a-vs-b-at-200-steps.png" in drawn
    assert not any(p.exists() for p in stale)
    assert not {"aggregate-p-by-steps.png", "profile-p-at-200-steps.png"} & set(drawn)  # Pong alone: none
