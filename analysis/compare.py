"""Comparison tables from the Parquet summary alone (never from run folders or checkpoints).

Table 1 style: mean evaluation reward of each experiment at matched training budgets (steps,
training lives or training hours). A cell is the mean over seeds with a 95% bootstrap CI over
seeds when an experiment has two or more seeds, else that seed's mean with its CI over
episodes; the table says which. A second table puts the final and the best checkpoint (best
is selected after the fact, as the literature's best-snapshot numbers are) against published
Breakout scores with human-normalised scores.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from analysis import science, tables
from analysis.protocol import LITERATURE, human_normalized

BUDGETS = {
    "steps": ("checkpoint_step", 1.0),
    "lives": ("training_lives", 1.0),
    "hours": ("train_wall_s", 1 / 3600),
}


def matched_budgets(summary: pa.Table, experiments: list[str], by: str) -> pa.Table:
    """One row per (budget, experiment): the newest checkpoint of each seed within the budget,
    from the seeds trained that far (a run not yet at a budget is no result there: its newest
    checkpoint is not carried forward)."""
    column, scale = BUDGETS[by]
    rows = summary.to_pylist()
    per: dict[str, dict[int, list[dict]]] = {}
    for r in rows:
        if r["experiment"] in experiments:
            per.setdefault(r["experiment"], {}).setdefault(r["seed"], []).append(r)
    missing = [e for e in experiments if e not in per]
    if missing:
        raise LookupError(
            f"no evaluated checkpoints of {', '.join(missing)} in the summary table "
            "(run make analyze EXP=... first)"
        )
    first_seed = min(per[experiments[0]])
    grid = sorted({r[column] * scale for r in per[experiments[0]][first_seed]})
    out = []
    for budget in grid:
        for exp in experiments:
            picks = []
            for seed_rows in per[exp].values():
                if max(r[column] for r in seed_rows) * scale < budget * (1 - 1e-9):
                    continue  # this seed has not been trained to the budget yet
                within = [r for r in seed_rows if r[column] * scale <= budget * (1 + 1e-9)]
                if within:
                    picks.append(max(within, key=lambda r: r[column]))
            if not picks:
                continue
            means = np.array([p["reward_mean"] for p in picks])
            if len(picks) >= 2:
                lo, hi = tables.bootstrap_mean_ci(means)
                basis = f"seeds ({len(picks)})"
            else:
                lo, hi = picks[0]["reward_mean_ci_low"], picks[0]["reward_mean_ci_high"]
                basis = f"episodes ({picks[0]['n_episodes']})"
            out.append(
                {
                    "budget_by": by,
                    "budget": float(budget),
                    "experiment": exp,
                    "checkpoint_steps": ",".join(str(p["checkpoint_step"]) for p in picks),
                    "reward_mean": float(means.mean()),
                    "ci_low": lo,
                    "ci_high": hi,
                    "n_seeds": len(picks),
                    "basis": basis,
                }
            )
    return pa.Table.from_pylist(out)


def against_literature(summary: pa.Table, experiments: list[str]) -> pa.Table:
    rows = summary.to_pylist()
    out = []
    for exp in experiments:
        exp_rows = [r for r in rows if r["experiment"] == exp]
        by_step: dict[int, list[float]] = {}
        for r in exp_rows:
            by_step.setdefault(r["checkpoint_step"], []).append(r["reward_mean"])
        means = {s: float(np.mean(v)) for s, v in by_step.items()}
        final = max(means)
        best = max(means, key=lambda s: means[s])
        out.append(
            {
                "agent": f"{exp} (final, step {final})",
                "score": means[final],
                "human_normalized": human_normalized(means[final]),
                "note": "final checkpoint",
            }
        )
        out.append(
            {
                "agent": f"{exp} (best, step {best})",
                "score": means[best],
                "human_normalized": human_normalized(means[best]),
                "note": "best checkpoint, selected after the fact",
            }
        )
    for name, score in LITERATURE.items():
        out.append(
            {
                "agent": name,
                "score": score,
                "human_normalized": human_normalized(score),
                "note": "literature (Hessel et al. 2018)",
            }
        )
    return pa.Table.from_pylist(out)


def markdown_matched(table: pa.Table, experiments: list[str], by: str) -> str:
    rows = table.to_pylist()
    budgets = sorted({r["budget"] for r in rows})
    unit = {"steps": "agent steps", "lives": "training lives", "hours": "training hours"}[by]
    lines = [f"| {unit} | " + " | ".join(experiments) + " |", "|---" * (len(experiments) + 1) + "|"]
    for b in budgets:
        cells = []
        for exp in experiments:
            r = next((x for x in rows if x["budget"] == b and x["experiment"] == exp), None)
            cells.append(
                "-" if r is None else f"{r['reward_mean']:.1f} [{r['ci_low']:.1f}, {r['ci_high']:.1f}]"
            )
        label = f"{b:.2f}" if by == "hours" else f"{int(b):,}"
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    bases = sorted({f"{r['experiment']}: {r['basis']}" for r in rows})
    lines.append("")
    lines.append("Cells: mean evaluation reward [95% bootstrap CI]; the CI is over " + "; ".join(bases) + ".")
    return "\n".join(lines)


def markdown_literature(table: pa.Table) -> str:
    lines = ["| agent | score | human-normalised | note |", "|---|---|---|---|"]
    for r in table.to_pylist():
        lines.append(f"| {r['agent']} | {r['score']:.1f} | {r['human_normalized']:.2f} | {r['note']} |")
    return "\n".join(lines)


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


def compare(results_root: Path, experiments: list[str], by: str, protocol_id: str) -> str:
    """Build both tables from the rows of one protocol, write them under RESULTS/compare/,
    return the markdown."""
    if by not in BUDGETS:
        raise ValueError(f"BY={by!r}: choose one of {', '.join(BUDGETS)}")
    summary = tables.read(results_root, "summary", protocol_id)
    science.refuse_mixed(summary, experiments, results_root)
    matched = matched_budgets(summary, experiments, by)
    literature = against_literature(summary, experiments)
    md_matched = markdown_matched(matched, experiments, by)
    md_lit = markdown_literature(literature)
    out = results_root / "compare"
    write_all(out, f"by-{by}", matched, md_matched)
    write_all(out, "literature", literature, md_lit)
    return f"## Mean evaluation reward by {by}\n\n{md_matched}\n\n## Against the literature\n\n{md_lit}"
