"""PNG plots from the Parquet tables: learning curves (the paper's Figure 5), comparison
curves, aggregate curves over seeds and performance profiles (rliable's), and Q-values of each
action along an episode (its Figure 4)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pyarrow as pa

from analysis import budgets, stats
from analysis.protocol import HUMAN_SCORE, LITERATURE, RANDOM_SCORE
from analysis.scores import reference

DQN_SCORE = LITERATURE["DQN"]
X_AXES = {"steps": "agent steps", "lives": "training lives"}  # hours: the curves are drawn against steps


def _save(fig: plt.Figure, path: Path) -> None:
    """Every plot is written the same way: tight, 110 dpi, and its figure closed."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _reference_lines(ax: plt.Axes, top: float, games: set[str] | None = None) -> None:
    """The game's random and human scores always; its DQN score only when the curve comes near
    enough for it to not flatten everything else. Breakout's are the paper's (1.7, 30.5, DQN
    385.5); another game's from ``analysis.scores``; none for curves of several games (their
    scores are on other scales) or a game without reference scores."""
    games = games or {"breakout"}
    if games == {"breakout"}:
        random, human, dqn = RANDOM_SCORE, HUMAN_SCORE, DQN_SCORE
    elif len(games) == 1 and (ref := reference(next(iter(games)))) is not None:
        random, human, dqn = ref.random, ref.human, ref.dqn
    else:
        return
    lines = [(random, f"random {random:g}", ":"), (human, f"human {human:g}", "--")]
    if dqn is not None and top >= 0.25 * dqn:
        lines.append((dqn, f"DQN {dqn:g}", "-."))
    for score, label, style in lines:
        ax.axhline(score, color="grey", linestyle=style, linewidth=1, label=label)


def games_of(summary: pa.Table, experiments: list[str]) -> set[str]:
    if "game" not in summary.column_names:
        return {"breakout"}
    return {
        r["game"] or "breakout"
        for r in summary.select(["experiment", "game"]).to_pylist()
        if r["experiment"] in experiments
    }


def _curve(summary: pa.Table, experiment: str, by: str) -> dict[str, np.ndarray]:
    """A point at every checkpoint budget of the experiment's seeds (``by``: steps or lives),
    over the seeds trained that far, each at its newest checkpoint within the budget: compare's
    rule (analysis.budgets). Seeds' lives counts seldom coincide, so a point of only the seeds
    with a checkpoint at exactly that x would zigzag from one seed to another."""
    per: dict[int, list[dict]] = {}
    for r in summary.to_pylist():
        if r["experiment"] == experiment:
            per.setdefault(r["seed"], []).append(r)
    column, scale = budgets.BUDGETS[by]
    xs, points = [], []
    for budget in budgets.grid(r[column] * scale for rows in per.values() for r in rows):
        picks = [p for rows in per.values() if (p := budgets.newest_within(rows, by, budget)) is not None]
        if picks:
            xs.append(budget)
            points.append(picks)
    pick = lambda key, f: np.array([f([r[key] for r in rows]) for rows in points])  # noqa: E731
    return {
        "x": np.array(xs),
        "mean": pick("reward_mean", np.mean),
        "min": pick("reward_min", np.min),
        "max": pick("reward_max", np.max),
        "lo": pick("reward_mean_ci_low", np.mean),
        "hi": pick("reward_mean_ci_high", np.mean),
        "seeds": np.array([len(rows) for rows in points]),
    }


def learning_curves(summary: pa.Table, experiment: str, out_dir: Path) -> list[Path]:
    """Mean with min/max band and 95% CI, against steps and against lives."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for axis, label in X_AXES.items():
        c = _curve(summary, experiment, axis)
        fig, ax = plt.subplots(figsize=(8, 4.5))
        ax.fill_between(c["x"], c["min"], c["max"], alpha=0.15, label="min-max over episodes")
        # one seed at a point: its mean's bootstrap CI; several: their CIs' bounds averaged, no CI
        band = "95% CI of the mean" if c["seeds"].max(initial=1) == 1 else "seeds' 95% CIs, averaged"
        ax.fill_between(c["x"], c["lo"], c["hi"], alpha=0.35, label=band)
        ax.plot(c["x"], c["mean"], marker="o", label="mean")
        _reference_lines(ax, float(c["max"].max()), games_of(summary, [experiment]))
        ax.set(
            xlabel=label, ylabel="evaluation reward (whole game)", title=f"{experiment}: evaluation reward"
        )
        ax.legend(fontsize=8)
        path = out_dir / f"learning-curve-{experiment}-by-{axis}.png"
        _save(fig, path)
        paths.append(path)
    return paths


def comparison_curves(summary: pa.Table, experiments: list[str], by: str, out_dir: Path) -> Path:
    by = by if by in X_AXES else "steps"
    label = X_AXES[by]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    top = 0.0
    for exp in experiments:
        c = _curve(summary, exp, by)
        ax.fill_between(c["x"], c["lo"], c["hi"], alpha=0.25)
        ax.plot(c["x"], c["mean"], marker="o", label=exp)
        top = max(top, float(c["hi"].max()))
    _reference_lines(ax, top, games_of(summary, experiments))
    ax.set(xlabel=label, ylabel="mean evaluation reward", title="comparison")
    ax.legend(fontsize=8)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"compare-{_exps_name(experiments)}-by-{by}.png"
    _save(fig, path)
    return path


EXPS_NAME_MAX_CHARS = 160  # a file name holds 255 bytes; the rest is the kind and the budget


def _exps_name(experiments: list[str]) -> str:
    """The experiments a plot compares, as its file name says them: every name, or for a
    long list (a publication of many sweeps) how many and a digest of them."""
    joined = "-vs-".join(experiments)
    if len(joined) <= EXPS_NAME_MAX_CHARS:
        return joined
    return f"{len(experiments)}-experiments-{hashlib.sha256(joined.encode()).hexdigest()[:10]}"


def aggregate_curves(
    matched: pa.Table, experiments: list[str], by: str, out_dir: Path, games: set[str] | None = None
) -> Path:
    """The IQM over seeds of each experiment against the budget, with its 95% stratified
    bootstrap CI over seeds (a matched-budget table of analysis.compare; a budget of one seed
    is a point with no band)."""
    rows = matched.to_pylist()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    top = 0.0
    for exp in experiments:
        mine = sorted((r for r in rows if r["experiment"] == exp), key=lambda r: r["budget"])
        if not mine:
            continue
        x = np.array([r["budget"] for r in mine])
        y = np.array([r["iqm"] for r in mine])
        nan = float("nan")
        lo = np.array([nan if r["iqm_ci_low"] is None else r["iqm_ci_low"] for r in mine])
        hi = np.array([nan if r["iqm_ci_high"] is None else r["iqm_ci_high"] for r in mine])
        seeds = max(r["n_seeds"] for r in mine)
        (line,) = ax.plot(x, y, marker="o", label=f"{exp} ({_of_seeds(seeds, 'IQM of up to ')})")
        ax.fill_between(x, lo, hi, alpha=0.25, color=line.get_color())
        top = max(top, float(np.nanmax(np.concatenate([y, hi]))))
    _reference_lines(ax, top, games)
    ax.set(
        xlabel=budgets.UNITS[by],
        ylabel="IQM over seeds of the mean reward",
        title="aggregate over seeds: IQM with 95% stratified bootstrap CI",
    )
    ax.legend(fontsize=8)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / aggregate_name(experiments, by)
    _save(fig, path)
    return path


def aggregate_name(experiments: list[str], by: str) -> str:
    return f"aggregate-{_exps_name(experiments)}-by-{by}.png"


def remove_raw_plots(experiments: list[str], by: str, out_dir: Path) -> None:
    """Remove the aggregate and comparison curves and the profiles of ``experiments`` together
    (a compare of them, of several games, draws raw plots game by game: an older one of all of
    them on one axis would be shown as current)."""
    (out_dir / aggregate_name(experiments, by)).unlink(missing_ok=True)
    (out_dir / f"compare-{_exps_name(experiments)}-by-{by}.png").unlink(missing_ok=True)
    for old in out_dir.glob(profile_name(experiments, by, None)):
        old.unlink(missing_ok=True)


def profile_name(experiments: list[str], by: str, budget: float | None) -> str:
    """The profile plot's file name at ``budget`` (None: a glob of it at every budget)."""
    at = "*" if budget is None else budgets.label(budget, by, thousands="")
    return f"profile-{_exps_name(experiments)}-at-{at}-{by}.png"


Profile = tuple[str, np.ndarray, np.ndarray | None, np.ndarray | None]  # label, share, band low, high


def _profile_figure(taus: np.ndarray, profiles: list[Profile], labels: dict[str, str], path: Path) -> Path:
    """One performance-profile figure: a step curve per agent, its band shaded."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, profile, lo, hi in profiles:
        (line,) = ax.plot(taus, profile, drawstyle="steps-post", label=label)
        if lo is not None:
            ax.fill_between(taus, lo, hi, step="post", alpha=0.25, color=line.get_color())
    if "human" in labels:
        ax.axvline(1.0, color="grey", linestyle="--", linewidth=1, label=labels["human"])
    ax.set(xlabel=labels["x"], ylabel=labels["y"], title=labels["title"], ylim=(-0.02, 1.02))
    ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    _save(fig, path)
    return path


def performance_profile_plot(
    scores: dict[str, list[float]], by: str, budget: float, out_dir: Path, taus: np.ndarray | None = None
) -> Path:
    """rliable's performance profile at one budget: the share of each experiment's seeds
    whose score (mean reward) is above each threshold, with a 95% bootstrap band over seeds."""
    everything = np.concatenate([np.asarray(v, dtype=np.float64) for v in scores.values()])
    if taus is None:
        low, high = min(0.0, float(everything.min())), float(everything.max())
        taus = np.linspace(low, high + max(1.0, 0.05 * (high - low)), 201)
    profiles = [
        (f"{exp} ({_of_seeds(len(v))})", *stats.performance_profile(v, taus)) for exp, v in scores.items()
    ]
    at = budgets.label(budget, by)
    labels = {
        "x": "threshold tau (mean evaluation reward)",
        "y": "share of seeds scoring above tau",
        "title": f"performance profile at {at} {budgets.UNITS[by]} (95% bootstrap band over seeds)",
    }
    return _profile_figure(taus, profiles, labels, out_dir / profile_name(list(scores), by, budget))


def games_profile_plot(scores: dict[str, list[np.ndarray]], budget: int, out_dir: Path) -> Path:
    """rliable's performance profile over games: the share of runs (game by game, averaged over
    games) whose human-normalised score is above each threshold, with its 95% stratified band."""
    everything = np.concatenate([g for games in scores.values() for g in games])
    taus = np.linspace(min(0.0, float(everything.min())), max(1.0, float(everything.max())) * 1.05, 201)
    profiles = [
        (
            f"{agent} ({len(games)} games, {sum(len(g) for g in games)} runs)",
            *stats.games_performance_profile(games, taus),
        )
        for agent, games in scores.items()
    ]
    labels = {
        "x": "threshold tau (human-normalised score)",
        "y": "share of runs scoring above tau",
        "title": f"performance profile over games at {budget:,} agent steps (95% stratified band)",
        "human": "human (1.0)",
    }
    path = out_dir / f"profile-games-{_exps_name(list(scores))}-steps-{budget}.png"
    return _profile_figure(taus, profiles, labels, path)


def q_values_plot(q_values: np.ndarray, action_names: list[str], title: str, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(9, 4))
    for a, name in enumerate(action_names):
        ax.plot(q_values[:, a], label=name, linewidth=1)
    ax.set(xlabel="agent step in the episode", ylabel="Q-value", title=title)
    ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    _save(fig, path)
    return path


def _of_seeds(n: int, lead: str = "") -> str:
    """A legend's seed count: one seed is said so (no IQM, no band), never "1 seeds"."""
    from jobs.inputs import seeds_text

    return seeds_text(n) if n == 1 else f"{lead}{seeds_text(n)}"


def search_plot(
    curves: dict[str, tuple[list[int], list[float], str]], rungs: list[int], title: str, path: Path
) -> Path:
    """A search's trials' learning curves (mean over each trial's seeds), one line each: solid
    for those that reached the last rung, dashed and ended by an x where the pruner stopped a
    trial, the rungs as vertical lines. ``curves``: label -> (steps, means, state)."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, (steps, means, state) in curves.items():
        if not steps:
            continue
        pruned = state == "pruned"
        style = "--" if pruned else "-"
        (line,) = ax.plot(steps, means, linestyle=style, marker=".", label=f"{label} ({state})")
        if pruned:
            ax.plot(steps[-1], means[-1], marker="x", markersize=10, color=line.get_color())
    for rung in rungs:
        ax.axvline(rung, color="grey", linestyle=":", linewidth=1)
    ax.set(xlabel="agent steps (dotted: the rungs)", ylabel="evaluation reward, mean over seeds", title=title)
    ax.legend(fontsize=7, ncol=2)
    path.parent.mkdir(parents=True, exist_ok=True)
    _save(fig, path)
    return path
