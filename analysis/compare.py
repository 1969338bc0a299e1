"""Comparison tables from the Parquet summary alone (never from run folders or checkpoints).

Table 1 style: the evaluation reward of each experiment at matched training budgets (steps,
training lives or training hours). A seed's score at a budget is the mean reward over episodes
of its newest checkpoint within the budget; a cell gives the IQM and the mean of the seeds'
scores, each with a 95% stratified bootstrap CI over seeds (analysis.stats, rliable's
definitions). A cell of one seed has no interval over seeds: it is labelled "1 seed" and shows
that seed's CI over its episodes, labelled so. The probability of improvement of every
experiment over every other at every matched budget (of every budget kind) goes to
``improvement``. A last table puts the final and the best checkpoint (best is selected after
the fact, as the literature's best-snapshot numbers are) against published Breakout scores
with human-normalised scores.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from analysis import across_games as ag
from analysis import budgets as budgets_of
from analysis import science, stats, tables
from analysis import scores as reference_scores
from analysis.budgets import BUDGETS, UNITS
from analysis.budgets import label as _budget_label
from analysis.protocol import LITERATURE, human_normalized

STATS = tuple(stats.STATISTICS)  # iqm, mean: STAT picks which the markdown shows first

MATCHED_SCHEMA = pa.schema(
    [
        pa.field("budget_by", pa.string()),
        pa.field("budget", pa.float64()),
        pa.field("experiment", pa.string()),
        pa.field("n_seeds", pa.int64()),
        # over seeds (a 95% stratified bootstrap over seeds); the CIs null for one seed
        pa.field("iqm", pa.float64()),
        pa.field("iqm_ci_low", pa.float64()),
        pa.field("iqm_ci_high", pa.float64()),
        pa.field("mean", pa.float64()),
        pa.field("mean_ci_low", pa.float64()),
        pa.field("mean_ci_high", pa.float64()),
        # as before: the mean, its CI over seeds, or over episodes for one seed (basis says)
        pa.field("reward_mean", pa.float64()),
        pa.field("ci_low", pa.float64()),
        pa.field("ci_high", pa.float64()),
        pa.field("basis", pa.string()),
        pa.field("seeds", pa.string()),
        pa.field("checkpoint_steps", pa.string()),
    ]
)
IMPROVEMENT_SCHEMA = pa.schema(
    [
        pa.field("budget_by", pa.string()),
        pa.field("budget", pa.float64()),
        pa.field("experiment_x", pa.string()),
        pa.field("experiment_y", pa.string()),
        pa.field("n_seeds_x", pa.int64()),
        pa.field("n_seeds_y", pa.int64()),
        # P(X > Y) + 0.5 P(X = Y) over pairs of seeds; CI null when either has one seed
        pa.field("probability_of_improvement", pa.float64()),
        pa.field("ci_low", pa.float64()),
        pa.field("ci_high", pa.float64()),
    ]
)


def _per_seed(summary: pa.Table, experiments: list[str]) -> dict[str, dict[int, list[dict]]]:
    """The rows of each experiment's each seed; LookupError naming an experiment with none."""
    per: dict[str, dict[int, list[dict]]] = {}
    for r in summary.to_pylist():
        if r["experiment"] in experiments:
            per.setdefault(r["experiment"], {}).setdefault(r["seed"], []).append(r)
    missing = [e for e in experiments if e not in per]
    if missing:
        raise LookupError(
            f"no evaluated checkpoints of {', '.join(missing)} in the summary table "
            "(run make analyze EXP=... first)"
        )
    return per


def budgets(summary: pa.Table, experiments: list[str], by: str) -> list[float]:
    """The matched budgets: every evaluated checkpoint of every seed of every experiment (its
    step, training lives or hours), so no experiment's checkpoint is lost whatever the order
    of the experiments, their checkpoint schedules or the seed that stopped first; values
    within a relative 1e-9 are one budget."""
    return _grid(_per_seed(summary, experiments), by)


def _grid(per: dict[str, dict[int, list[dict]]], by: str) -> list[float]:
    column, scale = BUDGETS[by]
    return budgets_of.grid(r[column] * scale for seeds in per.values() for rs in seeds.values() for r in rs)


def absent_note(shown: list[float], budget: float, by: str, texts: dict[float, str] | None = None) -> str:
    """The cell of an experiment with no result at ``budget``, from the budgets where the
    matched table does show it (``shown``; the budgets are every checkpoint, so its newest is
    the last of them): ``-`` where nothing of it was evaluated by then; where something was,
    why it is not shown there (a run is never carried past its newest checkpoint). ``texts``:
    the table's labels of its budgets, so "trained to" reads as that budget's row does."""
    below = [b for b in shown if b < budget]
    if not below:
        return "-"
    if not any(b > budget for b in shown):
        newest = max(below)
        return f"- (trained to {(texts or {}).get(newest) or _budget_label(newest, by)})"
    return "- (the seeds evaluated by then stop before it; the others are first evaluated after it)"


def seed_scores(summary: pa.Table, experiments: list[str], by: str) -> list[tuple[float, str, list[dict]]]:
    """``(budget, experiment, picks)`` in budget order: the newest checkpoint row of each seed
    within the budget, from the seeds trained that far (a run not yet at a budget is no result
    there: its newest checkpoint is not carried forward). The budgets are :func:`budgets`:
    every checkpoint of every seed of every experiment."""
    per = _per_seed(summary, experiments)
    out = []
    for budget in _grid(per, by):
        for exp in experiments:
            picks = [
                pick
                for _, seed_rows in sorted(per[exp].items())
                if (pick := budgets_of.newest_within(seed_rows, by, budget)) is not None
            ]
            if picks:
                out.append((float(budget), exp, picks))
    return out


def matched_budgets(summary: pa.Table, experiments: list[str], by: str) -> pa.Table:
    """One row per (budget, experiment) of :func:`seed_scores`: the IQM and the mean over
    seeds with their 95% stratified bootstrap CIs over seeds (null for one seed), and, as
    before, ``reward_mean`` with ``ci_low``/``ci_high`` over seeds, or over episodes for one."""
    out = []
    for budget, exp, picks in seed_scores(summary, experiments, by):
        means = np.array([p["reward_mean"] for p in picks])
        iqm_lo, iqm_hi = stats.stratified_bootstrap_ci(means, stats.iqm)
        mean_lo, mean_hi = stats.stratified_bootstrap_ci(means, stats.mean)
        if len(picks) >= 2:
            lo, hi = tables.bootstrap_mean_ci(means)
            basis = f"seeds ({len(picks)})"
        else:
            lo, hi = picks[0]["reward_mean_ci_low"], picks[0]["reward_mean_ci_high"]
            basis = f"episodes ({picks[0]['n_episodes']})"
        out.append(
            {
                "budget_by": by,
                "budget": budget,
                "experiment": exp,
                "n_seeds": len(picks),
                "iqm": stats.iqm(means),
                "iqm_ci_low": iqm_lo,
                "iqm_ci_high": iqm_hi,
                "mean": stats.mean(means),
                "mean_ci_low": mean_lo,
                "mean_ci_high": mean_hi,
                "reward_mean": float(means.mean()),
                "ci_low": lo,
                "ci_high": hi,
                "basis": basis,
                "seeds": ",".join(str(p["seed"]) for p in picks),
                "checkpoint_steps": ",".join(str(p["checkpoint_step"]) for p in picks),
            }
        )
    return pa.Table.from_pylist(out, schema=MATCHED_SCHEMA)


def improvement(
    summary: pa.Table, experiments: list[str], kinds: tuple[str, ...] = tuple(BUDGETS)
) -> pa.Table:
    """For every budget kind, every matched budget and every ordered pair (X, Y) of
    experiments that both have seeds there: the probability of improvement of X over Y and its
    95% bootstrap CI (X's and Y's seeds resampled independently; null when either has one)."""
    out = []
    for by in kinds:
        at: dict[float, dict[str, np.ndarray]] = {}
        for budget, exp, picks in seed_scores(summary, experiments, by):
            at.setdefault(budget, {})[exp] = np.array([p["reward_mean"] for p in picks])
        for budget, scores in at.items():
            for x in experiments:
                for y in experiments:
                    if x == y or x not in scores or y not in scores:
                        continue
                    lo, hi = stats.probability_of_improvement_ci(scores[x], scores[y])
                    out.append(
                        {
                            "budget_by": by,
                            "budget": budget,
                            "experiment_x": x,
                            "experiment_y": y,
                            "n_seeds_x": len(scores[x]),
                            "n_seeds_y": len(scores[y]),
                            "probability_of_improvement": stats.probability_of_improvement(
                                scores[x], scores[y]
                            ),
                            "ci_low": lo,
                            "ci_high": hi,
                        }
                    )
    return pa.Table.from_pylist(out, schema=IMPROVEMENT_SCHEMA)


# a probability of improvement between single runs is 0, 1 or 0.5: a pair is listed only where
# each side has at least this many seeds
MIN_SEEDS = 2


def default_pairs(results_root: Path, experiments: list[str]) -> list[tuple[str, str]]:
    """The pairs compared when none are asked for: within a sweep, the cells one key apart;
    that is, each two of ``experiments`` whose science (the sections stored in their summary
    files' metadata) differs in exactly one field, ``env.game`` aside (across games there are
    the agents' tables), in both orders. An experiment whose files carry no science is in none."""
    flat: dict[str, dict[str, str]] = {}
    for exp in experiments:
        for path in sorted((results_root / "summary" / f"experiment={exp}").glob("seed=*/ckpt-*.parquet")):
            try:
                found = tables.science_of_file(path)
            except (OSError, ValueError, pa.ArrowException):
                continue
            if found is not None:
                flat[exp] = {k: json.dumps(v) for k, v in science._flat(found).items()}
                break
    pairs = []
    for x in experiments:
        for y in experiments:
            if x == y or x not in flat or y not in flat:
                continue
            differ = {k for k in flat[x].keys() | flat[y].keys() if flat[x].get(k) != flat[y].get(k)}
            if len(differ) == 1 and differ != {"env.game"}:
                pairs.append((x, y))
    return pairs


def listed_pairs(table: pa.Table, pairs: list[tuple[str, str]], asked: bool) -> tuple[pa.Table, str]:
    """The rows of :func:`improvement` of ``pairs`` where each side has :data:`MIN_SEEDS`
    seeds or more (the same columns), and one line saying what was left out (``asked``: the
    pairs are PAIRS, else :func:`default_pairs`'s)."""
    wanted = set(pairs)
    rows = table.to_pylist()
    kept = [r for r in rows if (r["experiment_x"], r["experiment_y"]) in wanted]
    listed = [r for r in kept if min(r["n_seeds_x"], r["n_seeds_y"]) >= MIN_SEEDS]
    if asked:
        which = "not named in PAIRS"
    else:
        which = "not one sweep's cells one key apart (the default; PAIRS='x:y ...' names others)"
    note = (
        f"Listed: {len(listed)} of {len(rows)} rows (ordered pairs of experiments at matched budgets); "
        f"left out: {len(rows) - len(kept)} of pairs {which}, and {len(kept) - len(listed)} where a "
        f"side has fewer than {MIN_SEEDS} seeds (between single runs P is 0, 1 or 0.5, with no interval)."
    )
    return pa.Table.from_pylist(listed, schema=IMPROVEMENT_SCHEMA.with_metadata({"left_out": note})), note


def common_budget(matched: pa.Table, experiments: list[str], at: float | None = None) -> float | None:
    """The largest budget of ``matched`` that every experiment reached (at most ``at`` when
    given); None when there is none."""
    rows = matched.to_pylist()
    common = [
        b
        for b in sorted({r["budget"] for r in rows})
        if {r["experiment"] for r in rows if r["budget"] == b} >= set(experiments)
        and (at is None or b <= at * (1 + 1e-9))
    ]
    return common[-1] if common else None


def against_literature(summary: pa.Table, experiments: list[str]) -> pa.Table:
    """Each experiment's final and best checkpoint, human-normalised by its own game's scores,
    then the literature of each game compared: Breakout's rows as the paper quotes them, any
    other game's random, human and Nature DQN scores (``analysis.scores``)."""
    rows = summary.to_pylist()
    out = []
    games: list[str] = []
    for exp in experiments:
        exp_rows = [r for r in rows if r["experiment"] == exp]
        game = exp_rows[0]["game"] if exp_rows and exp_rows[0].get("game") else "breakout"
        if game not in games:
            games.append(game)
        by_step: dict[int, list[float]] = {}
        for r in exp_rows:
            by_step.setdefault(r["checkpoint_step"], []).append(r["reward_mean"])
        # the steps every seed was evaluated at: a mean over the seeds that went further alone
        # would stand for the experiment unlabelled (where no step has them all, each is labelled)
        n_seeds = len({r["seed"] for r in exp_rows})
        whole = {s: v for s, v in by_step.items() if len(v) == n_seeds} or by_step
        means = {s: float(np.mean(v)) for s, v in whole.items()}
        final = max(means)
        best = max(means, key=lambda s: means[s])
        of = {s: "" if len(v) == n_seeds else f", {len(v)} of {n_seeds} seeds" for s, v in whole.items()}

        out.append(
            {
                "agent": f"{exp} (final, step {final}{of[final]})",
                "score": means[final],
                "human_normalized": _normalized(means[final], game),
                "note": "final checkpoint",
            }
        )
        out.append(
            {
                "agent": f"{exp} (best, step {best}{of[best]})",
                "score": means[best],
                "human_normalized": _normalized(means[best], game),
                "note": "best checkpoint, selected after the fact",
            }
        )
    for game in games:
        out += _literature_of(game)
    return pa.Table.from_pylist(out, schema=LITERATURE_SCHEMA)


LITERATURE_SCHEMA = pa.schema(
    [
        pa.field("agent", pa.string()),
        pa.field("score", pa.float64()),
        pa.field("human_normalized", pa.float64()),  # null for a game with no reference scores
        pa.field("note", pa.string()),
    ]
)


def _normalized(score: float, game: str) -> float | None:
    """The human-normalised score, or None (a null, not NaN) for a game outside Atari-57."""
    value = human_normalized(score, game)
    return None if math.isnan(value) else value


DER_NOTE = "literature (van Hasselt et al. 2019, Atari 100k)"


def _literature_of(game: str) -> list[dict]:
    ref = reference_scores.reference(game)
    if game == "breakout":  # the study's table, names as the paper gives them
        named = [(name, score, "literature (Hessel et al. 2018)") for name, score in LITERATURE.items()]
        prefix = ""
    elif ref is None:
        return []
    else:
        named = [
            ("random", ref.random, "Atari-57 no-op table (DQN Zoo)"),
            ("human", ref.human, "Atari-57 no-op table (DQN Zoo)"),
        ]
        if ref.dqn is not None:
            named.append(("Nature DQN", ref.dqn, "literature (Mnih et al. 2015)"))
        prefix = f"{game}: "
    if ref is not None and ref.der_100k is not None:
        named.append(("DER at 100k steps", ref.der_100k, DER_NOTE))
    return [
        {"agent": f"{prefix}{name}", "score": v, "human_normalized": _normalized(v, game), "note": note}
        for name, v, note in named
    ]


def _cell(r: dict, stat: str) -> str:
    if r["n_seeds"] == 1:  # no interval over seeds: the one seed's CI over its episodes
        episodes = r["basis"].removeprefix("episodes (").removesuffix(")")
        ci = f"[{r['ci_low']:.1f}, {r['ci_high']:.1f}]"
        return f"{r['reward_mean']:.1f} (1 seed; {ci} over {episodes} episodes)"
    shown = {
        s: f"{'IQM' if s == 'iqm' else 'mean'} {r[s]:.1f} [{r[f'{s}_ci_low']:.1f}, {r[f'{s}_ci_high']:.1f}]"
        for s in STATS
    }
    order = [stat, *(s for s in STATS if s != stat)]
    return "; ".join(shown[s] for s in order) + f" ({r['n_seeds']} seeds)"


def markdown_matched(table: pa.Table, experiments: list[str], by: str, stat: str = "iqm") -> str:
    rows = table.to_pylist()
    lines = [f"| {UNITS[by]} | " + " | ".join(experiments) + " |", "|---" * (len(experiments) + 1) + "|"]
    texts = budgets_of.labels((r["budget"] for r in rows), by)
    for b in sorted({r["budget"] for r in rows}):
        cells = []
        for exp in experiments:
            r = next((x for x in rows if x["budget"] == b and x["experiment"] == exp), None)
            shown = [x["budget"] for x in rows if x["experiment"] == exp]
            cells.append(absent_note(shown, b, by, texts) if r is None else _cell(r, stat))
        lines.append(f"| {texts[b]} | " + " | ".join(cells) + " |")
    bases = sorted({f"{r['experiment']}: {r['basis']}" for r in rows})
    first, second = ("IQM", "mean") if stat == "iqm" else ("mean", "IQM")
    lines.append("")
    lines.append(
        f"Cells: {first} and {second} over seeds of each seed's mean evaluation reward, each [95% "
        f"stratified bootstrap CI over seeds, {stats.REPS} resamples]; a cell of 1 seed has no CI over "
        "seeds and shows that seed's mean [95% bootstrap CI over its episodes]. The CIs are over "
        + "; ".join(bases)
        + ". Budgets: every evaluated checkpoint of every seed of every experiment; a seed's score at a "
        "budget is its newest checkpoint within it, from the seeds trained that far. `-`: no checkpoint "
        "within the budget; `- (trained to N)`: its runs stop at N, before the budget (a run is never "
        "carried past its newest checkpoint)."
    )
    return "\n".join(lines)


def _poi_cell(r: dict) -> str:
    ci = "no CI: 1 seed" if r["ci_low"] is None else f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}]"
    return f"{r['probability_of_improvement']:.2f} {ci}"


def markdown_improvement(table: pa.Table, note: str = "") -> str:
    """The rows of ``table`` by budget kind, and ``note`` (what :func:`listed_pairs` left out)."""
    rows = table.to_pylist()
    if not rows:
        return "No pair of experiments listed." + (f"\n\n{note}" if note else "")
    lines = [note, ""] if note else []
    for by in BUDGETS:
        mine = [r for r in rows if r["budget_by"] == by]
        if not mine:
            continue
        lines += [
            f"### by {by}",
            "",
            f"| {UNITS[by]} | X | Y | P(X > Y) [95% CI] | seeds X, Y |",
            "|---|---|---|---|---|",
        ]
        texts = budgets_of.labels((r["budget"] for r in mine), by)
        for r in mine:
            lines.append(
                f"| {texts[r['budget']]} | {r['experiment_x']} | {r['experiment_y']} | "
                f"{_poi_cell(r)} | {r['n_seeds_x']}, {r['n_seeds_y']} |"
            )
        lines.append("")
    lines.append(
        "P(X > Y): the probability that a seed of X scores above a seed of Y (ties count half), over "
        "all pairs of seeds (Mann-Whitney U / (m n)); a seed's score is its checkpoint's mean evaluation "
        f"reward. 95% CI: percentile bootstrap, {stats.REPS} resamples, X's and Y's seeds resampled "
        "independently."
    )
    return "\n".join(lines)


def markdown_improvement_at(table: pa.Table, experiments: list[str], by: str, budget: float) -> str:
    """The matrix P(row > column) at one budget (what compare prints)."""
    rows = {
        (r["experiment_x"], r["experiment_y"]): r
        for r in table.to_pylist()
        if r["budget_by"] == by and r["budget"] == budget
    }
    lines = ["| P(row > column) | " + " | ".join(experiments) + " |", "|---" * (len(experiments) + 1) + "|"]
    for x in experiments:
        cells = ["-" if (x, y) not in rows else _poi_cell(rows[(x, y)]) for y in experiments]
        lines.append(f"| {x} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_literature(table: pa.Table) -> str:
    lines = ["| agent | score | human-normalised | note |", "|---|---|---|---|"]
    for r in table.to_pylist():
        normalized = "-" if r["human_normalized"] is None else f"{r['human_normalized']:.2f}"
        lines.append(f"| {r['agent']} | {r['score']:.1f} | {normalized} | {r['note']} |")
    return "\n".join(lines)


class PairsAcrossGames(ValueError):
    """PAIRS names two experiments of two games."""


def refuse_pairs_across_games(game_of: dict[str, str], pairs: list[tuple[str, str]] | None) -> None:
    """PairsAcrossGames at the first pair of two games (``game_of``: each experiment's game)."""
    across = [(x, y) for x, y in pairs or [] if x in game_of and y in game_of and game_of[x] != game_of[y]]
    if across:
        x, y = across[0]
        raise PairsAcrossGames(
            f"PAIRS {x}:{y}: {x} is {game_of[x]} and {y} is {game_of[y]}, whose raw points do not compare; "
            "pair experiments of one game (across games, compare/agents-improvement compares the agents on "
            "human-normalised scores)"
        )


def write_all(out_dir: Path, name: str, table: pa.Table, markdown: str) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    for suffix, write in (
        (".parquet", lambda p: pq.write_table(table, p)),
        (".csv", lambda p: pacsv.write_csv(table, p)),
        (".md", lambda p: p.write_text(markdown + "\n")),
    ):
        final = out_dir / f"{name}{suffix}"
        tmp = out_dir / f".tmp-{name}{suffix}"
        write(tmp)
        tmp.replace(final)


def compare(
    results_root: Path,
    experiments: list[str],
    by: str,
    protocol_id: str,
    *,
    stat: str = "iqm",
    profile_at: float | None = None,
    plots_dir: Path | None = None,
    pairs: list[tuple[str, str]] | None = None,
) -> str:
    """Build the tables from the rows of one protocol, write them under RESULTS/compare/
    (``by-<by>``, ``improvement`` over every budget kind, ``literature``) and the aggregate
    and performance-profile plots under ``plots_dir`` (default RESULTS/plots/; the profile at
    the largest budget every experiment reached, at most ``profile_at``); return the markdown,
    ``stat`` (iqm or mean) shown first. The improvement table lists ``pairs`` ((X, Y): P(X > Y);
    default :func:`default_pairs`), each where both have 2 seeds or more (:func:`listed_pairs`)."""
    from analysis import plots

    if by not in BUDGETS:
        raise ValueError(f"BY={by!r}: choose one of {', '.join(BUDGETS)}")
    if stat not in STATS:
        raise ValueError(f"STAT={stat!r}: choose one of {', '.join(STATS)}")
    summary = tables.read(results_root, "summary", protocol_id)
    science.refuse_mixed(summary, experiments, results_root)
    try:  # before anything is written: an experiment is of one game
        game_of = ag.game_of_experiments(summary, experiments)
    except ValueError as e:
        raise LookupError(str(e)) from None
    refuse_pairs_across_games(game_of, pairs)
    one_game = len(set(game_of.values())) <= 1
    matched = matched_budgets(summary, experiments, by)
    at = common_budget(matched, experiments, profile_at)
    if at is None and profile_at is not None:  # before anything is written
        raise LookupError(
            f"no budget of at most {profile_at:g} {UNITS[by]} that every one of "
            f"{', '.join(experiments)} reached"
        )
    if pairs is not None and (unknown := sorted({e for p in pairs for e in p} - set(experiments))):
        raise ValueError(f"PAIRS names {', '.join(unknown)}, not among the experiments compared")
    chosen = default_pairs(results_root, experiments) if pairs is None else pairs
    improved, left_out = listed_pairs(improvement(summary, experiments), chosen, pairs is not None)
    literature = against_literature(summary, experiments)
    md_matched = markdown_matched(matched, experiments, by, stat)
    if by == "lives" and not one_game:
        md_matched = f"{budgets_of.lives_across_games(game_of.values())}\n\n{md_matched}"
    md_lit = markdown_literature(literature)
    out = results_root / "compare"
    write_all(out, f"by-{by}", matched, md_matched)
    write_all(out, "improvement", improved, markdown_improvement(improved, left_out))
    write_all(out, "literature", literature, md_lit)
    plots_dir = results_root / "plots" if plots_dir is None else plots_dir
    if not one_game:  # raw points of several games share no axis: the plots of each game's below
        plots.remove_raw_plots(experiments, by, plots_dir)
    for group in raw_groups(summary, experiments):
        plots.aggregate_curves(matched, group, by, plots_dir, plots.games_of(summary, group))
        _raw_profile(summary, matched, group, by, profile_at, plots_dir)
    md = f"## Evaluation reward by {by} (IQM and mean over seeds)\n\n{md_matched}"
    if at is not None:
        there = [r for r in improved.to_pylist() if r["budget_by"] == by and r["budget"] == at]
        paired = [e for e in experiments if any(e in (r["experiment_x"], r["experiment_y"]) for r in there)]
        if len(experiments) >= 2:
            md += f"\n\n## Probability of improvement at {_budget_label(at, by)} {UNITS[by]}\n\n"
            if paired:
                md += f"{markdown_improvement_at(improved, paired, by, at)}\n\n"
            md += f"{left_out}\n\n(every matched budget, of every budget kind: compare/improvement.md)"
    # the profile over games is at an agent-step budget: PROFILE_AT counts in BY's units
    md += across_games_tables(summary, experiments, out, plots_dir, profile_at if by == "steps" else None)
    return f"{md}\n\n## Against the literature\n\n{md_lit}"


def raw_groups(summary: pa.Table, experiments: list[str]) -> list[list[str]]:
    """The experiments whose raw points share one axis (a plot of rewards): all of them where
    they are of one game; else those of each game that has two or more (a game's one
    experiment is its learning curves), in the order given. Each has rows in ``summary``."""
    game_of = ag.game_of_experiments(summary, experiments)
    games = list(dict.fromkeys(game_of[e] for e in experiments))
    if len(games) <= 1:
        return [experiments]
    groups = [[e for e in experiments if game_of[e] == g] for g in games]
    return [g for g in groups if len(g) >= 2]


def _raw_profile(
    summary: pa.Table, matched: pa.Table, group: list[str], by: str, profile_at: float | None, plots_dir: Path
) -> None:
    """The performance profile of ``group`` (one game) at the largest budget every one of them
    reached (at most ``profile_at``); this compare's profile of them is at that budget alone:
    one at an older budget would be shown beside it as current."""
    from analysis import plots

    at = common_budget(matched, group, profile_at)
    for old in plots_dir.glob(plots.profile_name(group, by, None)):
        if at is None or old.name != plots.profile_name(group, by, at):
            old.unlink(missing_ok=True)
    if at is not None:
        scores = {
            exp: [p["reward_mean"] for p in picks]
            for b, exp, picks in seed_scores(summary, group, by)
            if b == at
        }
        plots.performance_profile_plot(scores, by, at, plots_dir)


def stored_science(results_root: Path, experiments: list[str]) -> dict[str, dict | None]:
    """Each experiment's science as its newest summary file stores it (None: stored by none)."""
    out: dict[str, dict | None] = {}
    for exp in experiments:
        files = sorted((results_root / "summary").glob(f"experiment={exp}/seed=*/*.parquet"))
        out[exp] = None
        for f in reversed(files):
            try:
                out[exp] = tables.science_of_file(f)
            except (OSError, pa.ArrowException, ValueError):
                continue
            if out[exp] is not None:
                break
    return out


def across_games_tables(
    summary: pa.Table, experiments: list[str], out: Path, plots_dir: Path, profile_at: float | None
) -> str:
    """Where an agent ran on several games: ``games.*``, ``aggregate.*`` and
    ``agents-improvement.*`` under ``out``, the profile over games in ``plots_dir``, and their
    markdown; for single-game experiments "" and none of them (an earlier compare's are removed:
    the tables of a compare are of exactly its experiments)."""
    from analysis import plots  # matplotlib: imported where a plot is drawn

    agents = ag.group_agents(summary, experiments, stored_science(out.parent, experiments))
    # these tables and plots are this compare's, of exactly its experiments: an earlier
    # compare's (other experiments) would be shown by the report as this one's
    for name in ("games", "aggregate", "agents-improvement"):
        for suffix in (".parquet", ".csv", ".md"):
            (out / f"{name}{suffix}").unlink(missing_ok=True)
    for old in plots_dir.glob("profile-games-*.png") if plots_dir.is_dir() else []:
        old.unlink(missing_ok=True)
    if not agents.multi_game():
        return ""
    scored = seed_scores(summary, ag.member_experiments(agents), "steps")
    games = ag.games_table(scored, agents)
    aggregate, pairs = ag.aggregate_tables(scored, agents)
    md_games, md_aggregate, md_pairs = (
        ag.markdown_games(games),
        ag.markdown_aggregate(aggregate, ag.unscored_games(agents)),
        ag.markdown_pairs(pairs),
    )
    write_all(out, "games", games, md_games)
    write_all(out, "aggregate", aggregate, md_aggregate)
    write_all(out, "agents-improvement", pairs, md_pairs)
    at, profile = ag.profile_scores(scored, agents, None if profile_at is None else int(profile_at))
    if profile:
        plots.games_profile_plot(profile, at, plots_dir)
    return f"\n\n## Across games (human-normalised)\n\n{md_aggregate}\n{md_pairs}\n## Per game\n\n{md_games}"
