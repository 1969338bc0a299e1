"""PNG plots from the Parquet tables: learning curves (the paper's Figure 5), comparison
curves, and Q-values of each action along an episode (its Figure 4)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pyarrow as pa

from analysis.protocol import HUMAN_SCORE, LITERATURE, RANDOM_SCORE

DQN_SCORE = LITERATURE["DQN"]
X_AXES = {"steps": ("checkpoint_step", "agent steps"), "lives": ("training_lives", "training lives")}


def _reference_lines(ax: plt.Axes, top: float) -> None:
    """Random and human always; DQN's 385.5 only when the curve comes near enough for it to
    not flatten everything else."""
    lines = [(RANDOM_SCORE, "random 1.7", ":"), (HUMAN_SCORE, "human 30.5", "--")]
    if top >= 0.25 * DQN_SCORE:
        lines.append((DQN_SCORE, "DQN 385.5", "-."))
    for score, label, style in lines:
        ax.axhline(score, color="grey", linestyle=style, linewidth=1, label=label)


def _curve(summary: pa.Table, experiment: str, column: str) -> dict[str, np.ndarray]:
    rows = sorted((r for r in summary.to_pylist() if r["experiment"] == experiment), key=lambda r: r[column])
    by_x: dict[float, list[dict]] = {}
    for r in rows:
        by_x.setdefault(r[column], []).append(r)
    xs = np.array(sorted(by_x))
    pick = lambda key, f: np.array([f([r[key] for r in by_x[x]]) for x in xs])  # noqa: E731
    return {
        "x": xs,
        "mean": pick("reward_mean", np.mean),
        "min": pick("reward_min", np.min),
        "max": pick("reward_max", np.max),
        "lo": pick("reward_mean_ci_low", np.mean),
        "hi": pick("reward_mean_ci_high", np.mean),
    }


def learning_curves(summary: pa.Table, experiment: str, out_dir: Path) -> list[Path]:
    """Mean with min/max band and 95% CI, against steps and against lives."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for axis, (column, label) in X_AXES.items():
        c = _curve(summary, experiment, column)
        fig, ax = plt.subplots(figsize=(8, 4.5))
        ax.fill_between(c["x"], c["min"], c["max"], alpha=0.15, label="min-max over episodes")
        ax.fill_between(c["x"], c["lo"], c["hi"], alpha=0.35, label="95% CI of the mean")
        ax.plot(c["x"], c["mean"], marker="o", label="mean")
        _reference_lines(ax, float(c["max"].max()))
        ax.set(
            xlabel=label, ylabel="evaluation reward (whole game)", title=f"{experiment}: evaluation reward"
        )
        ax.legend(fontsize=8)
        path = out_dir / f"learning-curve-{experiment}-by-{axis}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def comparison_curves(summary: pa.Table, experiments: list[str], by: str, out_dir: Path) -> Path:
    by = by if by in X_AXES else "steps"  # hours: the curves are drawn against steps
    column, label = X_AXES[by]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    top = 0.0
    for exp in experiments:
        c = _curve(summary, exp, column)
        ax.fill_between(c["x"], c["lo"], c["hi"], alpha=0.25)
        ax.plot(c["x"], c["mean"], marker="o", label=exp)
        top = max(top, float(c["hi"].max()))
    _reference_lines(ax, top)
    ax.set(xlabel=label, ylabel="mean evaluation reward", title="comparison")
    ax.legend(fontsize=8)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"compare-{'-vs-'.join(experiments)}-by-{by}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def q_values_plot(q_values: np.ndarray, action_names: list[str], title: str, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(9, 4))
    for a, name in enumerate(action_names):
        ax.plot(q_values[:, a], label=name, linewidth=1)
    ax.set(xlabel="agent step in the episode", ylabel="Q-value", title=title)
    ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
