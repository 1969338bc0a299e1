"""Results across games, as the field reports them: runs group into an *agent* (an experiment's
science without ``env.game``) and a *task* (its game); an agent run on several games is judged
by its human-normalised scores over games x seeds (rliable's IQM, median, mean and optimality
gap, each with a 95% stratified bootstrap CI), and two agents on the games they share.

An agent is named by its experiments: a sweep over ``env.game`` names each cell
``<experiment>.<game>``, and an experiment whose name ends in ``.<its game>`` is that agent's
run on that game; any other experiment is an agent of its own (``image-50k-buffer`` is Breakout's
run of the agent ``image-50k-buffer``, so ``image-50k-buffer.pong`` joins it). Budgets are in
agent steps only: training lives and hours mean different things in different games.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
import pyarrow as pa

from analysis import scores, stats

# (budget in agent steps, experiment, each seed's newest checkpoint row within the budget), as
# ``analysis.compare.seed_scores(summary, experiments, "steps")`` gives them: compare builds
# these tables from them, so this module imports nothing of compare's
Scored = list[tuple[float, str, list[dict]]]

GAMES_SCHEMA = pa.schema(
    [
        pa.field("budget_steps", pa.int64()),
        pa.field("agent", pa.string()),
        pa.field("game", pa.string()),
        pa.field("experiment", pa.string()),
        pa.field("n_seeds", pa.int64()),
        # over seeds' mean evaluation rewards (raw, the game's own points)
        pa.field("reward_iqm", pa.float64()),
        pa.field("reward_mean", pa.float64()),
        # (score - random) / (human - random) with the game's reference scores (analysis.scores)
        pa.field("human_normalized_iqm", pa.float64()),
        pa.field("human_normalized_mean", pa.float64()),
        pa.field("random_score", pa.float64()),
        pa.field("human_score", pa.float64()),
        pa.field("dqn_score", pa.float64()),  # Nature DQN at 50M steps (null where unpublished)
        # Data-Efficient Rainbow at 100k steps (null outside the Atari 100k games): the figure the
        # Atari 100k protocol compares with, whatever the row's own budget
        pa.field("der_100k_score", pa.float64()),
        pa.field("seeds", pa.string()),
        pa.field("checkpoint_steps", pa.string()),
    ]
)
_STAT_FIELDS = [
    pa.field(f"{name}{part}", pa.float64())
    for name in stats.GAMES_STATISTICS
    for part in ("", "_ci_low", "_ci_high")
]
AGGREGATE_SCHEMA = pa.schema(
    [
        pa.field("budget_steps", pa.int64()),
        pa.field("agent", pa.string()),
        # "own": over every game the agent has at this budget; "shared": over the games every
        # agent of the comparison has (the basis on which agents are compared)
        pa.field("over", pa.string()),
        pa.field("games", pa.string()),
        pa.field("n_games", pa.int64()),
        pa.field("n_runs", pa.int64()),
        *_STAT_FIELDS,  # of human-normalised scores; CIs null where no game has 2 seeds
    ]
)
PAIRS_SCHEMA = pa.schema(
    [
        pa.field("budget_steps", pa.int64()),
        pa.field("agent_x", pa.string()),
        pa.field("agent_y", pa.string()),
        pa.field("games", pa.string()),  # the games they share, the only ones compared
        pa.field("probability_of_improvement", pa.float64()),
        pa.field("ci_low", pa.float64()),
        pa.field("ci_high", pa.float64()),
    ]
)


@dataclass(frozen=True)
class Agents:
    """``members[agent][game]`` is the experiment that ran ``agent`` on ``game``."""

    members: dict[str, dict[str, str]]

    def multi_game(self) -> list[str]:
        return [a for a, games in self.members.items() if len(games) >= 2]

    def shared_games(self, agents: list[str]) -> list[str]:
        common = set.intersection(*(set(self.members[a]) for a in agents)) if agents else set()
        return sorted(common)


def game_of_experiments(summary: pa.Table, experiments: list[str]) -> dict[str, str]:
    """Each experiment's game from its rows; ValueError naming one with rows of two games."""
    seen: dict[str, set[str]] = {}
    for r in summary.select(["experiment", "game"]).to_pylist():
        if r["experiment"] in experiments:
            seen.setdefault(r["experiment"], set()).add(r["game"])
    mixed = {e: sorted(g) for e, g in seen.items() if len(g) > 1}
    if mixed:
        named = "; ".join(f"{e}: {', '.join(g)}" for e, g in mixed.items())
        raise ValueError(f"an experiment's rows are of more than one game ({named})")
    return {e: next(iter(g)) for e, g in seen.items()}


def _without_game(science: dict | None) -> dict | None:
    if science is None:
        return None
    env = {k: v for k, v in science.get("env", {}).items() if k != "game"}
    return {**science, "env": env}


def group_agents(
    summary: pa.Table, experiments: list[str], science: dict[str, dict | None] | None = None
) -> Agents:
    """The agents of ``experiments`` (module docstring), in the order they come first. With
    ``science`` (each experiment's stored science, ``tables.science_of_file``), an experiment
    joins an agent only where its science without ``env.game`` equals the agent's (a game
    sweep run with other OVERRIDES is another agent, named by its experiment); one whose
    science is unknown (rows from before it was stored) joins by its name. The grouping does
    not depend on the order given: a sweep's cells (``<agent>.<game>``) are grouped first, so an
    experiment named as their agent, of other science, never takes the agent's name from them."""
    games = game_of_experiments(summary, experiments)
    science = science or {}
    listed = [e for e in experiments if e in games]
    members: dict[str, dict[str, str]] = {}
    agent_science: dict[str, dict | None] = {}
    for exp in sorted(listed, key=lambda e: (not e.endswith(f".{games[e]}"), e)):
        game = games[exp]
        agent = exp[: -len(game) - 1] if exp.endswith(f".{game}") else exp
        mine, theirs = _without_game(science.get(exp)), agent_science.get(agent)
        other_science = agent in members and mine is not None and theirs is not None and mine != theirs
        if game in members.get(agent, {}) or other_science:  # not one agent: keep it apart
            agent = _apart(exp, game, members)
        members.setdefault(agent, {})[game] = exp
        if agent_science.get(agent) is None:
            agent_science[agent] = mine
    first = {e: i for i, e in enumerate(listed)}
    return Agents(dict(sorted(members.items(), key=lambda item: min(first[e] for e in item[1].values()))))


def _apart(exp: str, game: str, members: dict[str, dict[str, str]]) -> str:
    """The agent name of an experiment kept apart: its own, or where an agent has that name
    already (the sweep it is named like), its own marked apart (never another experiment's)."""
    name, n = exp, 1
    while name in members:
        name, n = f"{exp} ({game}, apart{'' if n == 1 else f' {n}'})", n + 1
    return name


def unscored_games(agents: Agents) -> list[str]:
    """The multi-game agents' games with no reference scores (outside Atari-57): they have no
    human-normalised score, so the aggregates leave them out (and say so)."""
    games = {g for a in agents.multi_game() for g in agents.members[a]}
    return sorted(g for g in games if scores.reference(g) is None)


def _hn(picks: list[dict]) -> np.ndarray:
    return np.array([scores.human_normalized(p["reward_mean"], p["game"]) for p in picks])


def member_experiments(agents: Agents) -> list[str]:
    """The experiments of the multi-game agents: what :data:`Scored` must cover."""
    return [exp for a in agents.multi_game() for exp in agents.members[a].values()]


def _of_experiment(agents: Agents) -> dict[str, tuple[str, str]]:
    return {exp: (a, g) for a in agents.multi_game() for g, exp in agents.members[a].items()}


def games_table(scored: Scored, agents: Agents) -> pa.Table:
    """One row per (budget, agent, game) of the multi-game agents: each seed's newest
    evaluated checkpoint within the budget, raw and normalised."""
    of_exp = _of_experiment(agents)
    rows = []
    for budget, exp, picks in scored:
        if exp not in of_exp:
            continue
        agent, game = of_exp[exp]
        raw, hn = np.array([p["reward_mean"] for p in picks]), _hn(picks)
        ref = scores.reference(game)
        rows.append(
            {
                "budget_steps": int(budget),
                "agent": agent,
                "game": game,
                "experiment": exp,
                "n_seeds": len(picks),
                "reward_iqm": stats.iqm(raw),
                "reward_mean": float(raw.mean()),
                # null, not NaN, for a game outside Atari-57 (no reference scores: left out)
                "human_normalized_iqm": None if ref is None else stats.iqm(hn),
                "human_normalized_mean": None if ref is None else float(hn.mean()),
                "random_score": None if ref is None else ref.random,
                "human_score": None if ref is None else ref.human,
                "dqn_score": None if ref is None else ref.dqn,
                "der_100k_score": None if ref is None else ref.der_100k,
                "seeds": ",".join(str(p["seed"]) for p in picks),
                "checkpoint_steps": ",".join(str(p["checkpoint_step"]) for p in picks),
            }
        )
    return pa.Table.from_pylist(rows, schema=GAMES_SCHEMA)


def _per_game_scores(scored: Scored, agents: Agents) -> dict[int, dict[str, dict[str, np.ndarray]]]:
    """``[budget][agent][game]``: the human-normalised scores of the seeds at that budget."""
    of_exp = _of_experiment(agents)
    unscored = set(unscored_games(agents))
    out: dict[int, dict[str, dict[str, np.ndarray]]] = {}
    for budget, exp, picks in scored:
        if exp not in of_exp or of_exp[exp][1] in unscored:
            continue
        agent, game = of_exp[exp]
        out.setdefault(int(budget), {}).setdefault(agent, {})[game] = _hn(picks)
    return out


def _aggregate_row(budget: int, agent: str, over: str, per_game: dict[str, np.ndarray]) -> dict:
    games = sorted(per_game)
    arrays = [per_game[g] for g in games]
    row: dict = {
        "budget_steps": budget,
        "agent": agent,
        "over": over,
        "games": ",".join(games),
        "n_games": len(games),
        "n_runs": int(sum(a.size for a in arrays)),
    }
    for name, statistic in stats.GAMES_STATISTICS.items():
        row[name] = statistic(arrays)
        row[f"{name}_ci_low"], row[f"{name}_ci_high"] = stats.games_bootstrap_ci(arrays, statistic)
    return row


def aggregate_tables(scored: Scored, agents: Agents) -> tuple[pa.Table, pa.Table]:
    """(aggregates per agent and budget, probability of improvement per pair of agents). An
    agent's "own" row is over every game it has a seed of at that budget; where the agents'
    games differ, a "shared" row is over the games every one of them has, and the pairs are
    always over the games both have."""
    names = agents.multi_game()
    unscored = set(unscored_games(agents))  # left out of every score, so of "shared" too
    everyone = [g for g in agents.shared_games(names) if g not in unscored]
    rows, pairs = [], []
    for budget, by_agent in sorted(_per_game_scores(scored, agents).items()):
        for agent in names:
            per_game = by_agent.get(agent, {})
            if len(per_game) >= 2:
                rows.append(_aggregate_row(budget, agent, "own", per_game))
            shared = {g: per_game[g] for g in everyone if g in per_game}
            if (
                len(names) > 1
                and set(everyone) != set(agents.members[agent]) - unscored
                and len(shared) == len(everyone) > 0
            ):
                rows.append(_aggregate_row(budget, agent, "shared", shared))
        for x, y in combinations(names, 2):
            both = [
                g
                for g in agents.shared_games([x, y])
                if g in by_agent.get(x, {}) and g in by_agent.get(y, {})
            ]
            if not both:
                continue
            xs, ys = [by_agent[x][g] for g in both], [by_agent[y][g] for g in both]
            lo, hi = stats.games_probability_of_improvement_ci(xs, ys)
            pairs.append(
                {
                    "budget_steps": budget,
                    "agent_x": x,
                    "agent_y": y,
                    "games": ",".join(both),
                    "probability_of_improvement": stats.games_probability_of_improvement(xs, ys),
                    "ci_low": lo,
                    "ci_high": hi,
                }
            )
    return pa.Table.from_pylist(rows, schema=AGGREGATE_SCHEMA), pa.Table.from_pylist(
        pairs, schema=PAIRS_SCHEMA
    )


def profile_scores(scored: Scored, agents: Agents, budget: int | None = None) -> tuple[int, dict]:
    """The largest budget every multi-game agent has on every one of its games (at most
    ``budget``) and ``{agent: [scores of each game]}`` there, for the performance profile."""
    per = _per_game_scores(scored, agents)
    unscored = set(unscored_games(agents))  # never in the scores: no reference to normalise by
    names = [
        a for a in agents.multi_game() if set(agents.members[a]) - unscored
    ]  # a profile of none: no line
    complete = [
        b
        for b, by_agent in per.items()
        if (budget is None or b <= budget)
        and all(set(by_agent.get(a, {})) == set(agents.members[a]) - unscored for a in names)
    ]
    if not complete:
        return 0, {}
    at = max(complete)
    return at, {a: [per[at][a][g] for g in sorted(per[at][a])] for a in names}


# --- markdown ---------------------------------------------------------------------------------


def _num(v: float | None, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{digits}f}"


def _ci(r: dict, name: str) -> str:
    lo, hi = r[f"{name}_ci_low"], r[f"{name}_ci_high"]
    value = _num(r[name])
    return value if lo is None else f"{value} [{_num(lo)}, {_num(hi)}]"


def markdown_games(table: pa.Table) -> str:
    lines = [
        "| agent steps | agent | game | seeds | reward IQM | reward mean | human-norm. IQM | "
        "random | human | Nature DQN | DER at 100k |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table.to_pylist():
        cells = [
            f"{r['budget_steps']:,}", r["agent"], r["game"], str(r["n_seeds"]), _num(r["reward_iqm"], 1),
            _num(r["reward_mean"], 1), _num(r["human_normalized_iqm"], 3), _num(r["random_score"], 1),
            _num(r["human_score"], 1), _num(r["dqn_score"], 1), _num(r["der_100k_score"], 1),
        ]  # fmt: skip
        lines.append(f"| {' | '.join(cells)} |")
    return "\n".join(lines) + "\n"


def markdown_aggregate(aggregate: pa.Table, unscored: list[str] | None = None) -> str:
    left_out = f" Left out (no random and human reference scores): {', '.join(unscored)}." if unscored else ""
    lines = [
        "Human-normalised scores over games x seeds (rliable's definitions), each with its 95% "
        "stratified bootstrap CI (seeds resampled within each game; none where no game has 2 seeds). "
        "The IQM and the optimality gap pool every run, so a game with more seeds weighs more in "
        "them; the median and the mean are of the per-game means, every game weighing the same. "
        f"Optimality gap: lower is better.{left_out}",
        "",
        "| agent steps | agent | over | games | runs | IQM | median | mean | optimality gap |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in aggregate.to_pylist():
        lines.append(
            f"| {r['budget_steps']:,} | {r['agent']} | {r['over']} | {r['games']} | {r['n_runs']} | "
            f"{_ci(r, 'iqm')} | {_ci(r, 'median')} | {_ci(r, 'mean')} | {_ci(r, 'optimality_gap')} |"
        )
    return "\n".join(lines) + "\n"


def markdown_pairs(pairs: pa.Table) -> str:
    if not pairs.num_rows:
        return "(one multi-game agent: no pair of agents to compare)\n"
    lines = [
        "Probability of improvement P(X > Y) with its 95% CI, averaged over the games both agents have:",
        "",
        "| agent steps | X | Y | games | P(X > Y) |",
        "|---|---|---|---|---|",
    ]
    for r in pairs.to_pylist():
        p = _num(r["probability_of_improvement"])
        cell = p if r["ci_low"] is None else f"{p} [{_num(r['ci_low'])}, {_num(r['ci_high'])}]"
        lines.append(f"| {r['budget_steps']:,} | {r['agent_x']} | {r['agent_y']} | {r['games']} | {cell} |")
    return "\n".join(lines) + "\n"
