"""One static page of a results root: ``RESULTS/report/index.html``.

It opens from disk with no server and no network: the style is inline, there is no script, and
every image and video is a relative link to a file under RESULTS (``../plots/...``,
``../videos/...``). Per sweep (the experiments whose run folders' ``variant.json`` name the
same sweep; every other experiment under "Experiments") it shows the matched-budget tables and
the improvement table, read from ``RESULTS/compare/*.parquet``, and per experiment the status
of its runs (from the run folders, when they are given), its evaluated checkpoints, its
learning curves, its Q-value plots and each run's best-episode video. Where an agent ran on
several games (``compare/games.parquet``, analysis.across_games), an "Across games" section
gives each such agent its human-normalised aggregates over games with their CIs, its per-game
table beside the reference scores, the profile over games and each game's best episode; a
single-game comparison has no such section. Every table cell carries
its raw value (``data-column``, ``data-value``; ``data-null`` for a null) beside the number as
shown, so a reader (or a test) can check the page against the Parquet.
"""

from __future__ import annotations

import contextlib
import html
import json
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from analysis import plots, tables
from analysis import scores as reference_scores
from analysis.budgets import UNITS, lives_across_games
from analysis.budgets import label as _budget_text
from analysis.budgets import labels as budget_labels
from analysis.compare import absent_note
from analysis.publication import MARKER, TRAINING, TrainingRecord, read_record, why_partial
from dqn_core.run_folder import RunFolder, find_runs
from jobs import follow, search
from jobs.catalogue import SpecError
from jobs.status import run_status, squeue_snapshot
from jobs.sweep import cell_values
from jobs.sweep import read_record as read_variant

REPORT_DIR = "report"
PAGE = "index.html"
OTHERS = "Experiments"  # the group of the experiments that belong to no sweep
TITLES = {"literature": "Against the literature (final and best checkpoints; best selected after the fact)"}
SHORT = {  # headers of the evaluated-checkpoints table (the column names stay in data-column)
    "evaluated_checkpoints": "checkpoints evaluated", "checkpoint_step": "newest step",
    "training_lives": "lives", "n_episodes": "episodes", "reward_mean": "mean",
    "reward_mean_ci_low": "CI low", "reward_mean_ci_high": "CI high", "reward_iqm": "IQM",
    "human_normalized_mean": "human-normalised",
}  # fmt: skip
PUBLISHED_WEIGHTS = "published weights"
# compare's tables across games (analysis.across_games): the "Across games" section shows them
GAMES_TABLES = ("games", "aggregate", "agents-improvement")
AGGREGATE_STATISTICS = {"iqm": "IQM", "median": "median", "mean": "mean", "optimality_gap": "optimality gap"}
GAMES_COLUMNS = {  # the per-game table's columns as shown, raw (the game's points) then normalised
    "n_seeds": "seeds", "reward_iqm": "reward IQM", "reward_mean": "reward mean",
    "human_normalized_iqm": "human-norm. IQM", "human_normalized_mean": "human-norm. mean",
    "random_score": "random", "human_score": "human", "dqn_score": "Nature DQN",
    "der_100k_score": "DER at 100k",
}  # fmt: skip
DEFAULT_TITLE = "DQN on Atari Breakout: results"
PUBLICATION_MARKER = MARKER  # analysis.publication.MARKER: the folder is a publication
# what a run folder holds once it has been submitted; a published run has none of them
SUBMITTED_FILES = ("job.json", "attempts.jsonl", "progress.json")

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0 auto;max-width:1400px;
padding:1em 2em;color:#1b1f24;background:#fff;line-height:1.4}
h1{font-size:1.6em;margin-bottom:.2em}h2{border-bottom:2px solid #d0d7de;padding-bottom:.2em;margin-top:2em}
h3{margin-top:1.6em}h4{margin:1em 0 .4em}
nav ul{columns:3;list-style:none;padding-left:0}nav a{text-decoration:none}
.meta,.note{color:#57606a;font-size:.9em}
table.data{display:block;overflow-x:auto;max-width:100%;border-collapse:collapse;
font-size:.85em;margin:.4em 0 1em;font-variant-numeric:tabular-nums}
table.data th,table.data td{border:1px solid #d0d7de;padding:.2em .5em;text-align:right;white-space:nowrap}
table.data th{background:#f6f8fa}.ci{color:#57606a}
details{margin:0 0 1em}summary{cursor:pointer;color:#57606a;font-size:.85em}
details.budget>summary{font-weight:600;color:#1b1f24;font-size:1em}
table.data td.text{text-align:left}
table.data td.state-finished,table.data td.state-published{color:#1a7f37}
table.data td.state-partial{color:#9a6700;font-weight:600}
.partial{border:2px solid #d4a72c;background:#fff8c5;padding:.5em 1em;margin:1em 0}
table.data td.state-failed,table.data td.state-lost,table.data td.state-unreadable{color:#cf222e}
.gallery{display:flex;flex-wrap:wrap;gap:1em;align-items:flex-start}
figure{margin:0;max-width:460px}figure img{max-width:100%;height:auto;border:1px solid #d0d7de}
figure video{width:320px;max-width:100%;background:#000}
figcaption{font-size:.8em;color:#57606a;word-break:break-all}
section.experiment{border-left:3px solid #d0d7de;padding-left:1em;margin-left:.2em}
"""


@dataclass
class _Media:
    """What RESULTS holds of one experiment, as paths relative to RESULTS."""

    curves: list[str] = field(default_factory=list)
    q_values: list[str] = field(default_factory=list)
    videos: list[str] = field(default_factory=list)  # one per seed: its best episode
    best: str | None = None  # the best of ``videos`` (the highest reward, then the newest step)


def page_title(games: set[str]) -> str:
    """The page's default title, naming what it holds: Breakout's (the study's) for Breakout, or
    none, the game for one other game, the number of games for several."""
    atari = sorted(games - {"cartpole"})
    what = "Atari " + atari[0] if len(atari) == 1 else f"Atari, {len(atari)} games" if atari else ""
    if "cartpole" in games:
        what = f"{what} and CartPole" if what else "CartPole"
    return f"DQN on {what}: results" if what and what != "Atari breakout" else DEFAULT_TITLE


def write_report(
    results_root: Path,
    runs_root: Path | None,
    experiments: list[str] | None,
    title: str = DEFAULT_TITLE,
    partial_runs: list[dict[str, Any]] | None = None,
    not_evaluated: list[str] | None = None,
) -> Path:
    """Write ``RESULTS/report/index.html`` (whole, by a rename) and return its path.

    ``experiments`` empty or None: every experiment in RESULTS/summary. Raises LookupError (a
    user's mistake; nothing written) when the summary holds none, or not one of them.
    ``partial_runs``: the runs a publication holds unfinished (None: as its mark says).
    ``not_evaluated``: the cells of the page's sweep with nothing evaluated yet, named first."""
    results_root = Path(results_root)
    summary = tables.read(results_root, "summary")
    known = sorted(set(summary["experiment"].to_pylist())) if summary.num_rows else []
    if not known:
        raise LookupError(f"no evaluated checkpoints under {results_root}/summary (run make analyze first)")
    experiments = list(dict.fromkeys(experiments or known))
    missing = [e for e in experiments if e not in known]
    if missing:
        raise LookupError(
            f"not in {results_root}/summary: {', '.join(missing)}; evaluated there: {', '.join(known)}"
        )
    played = {g for e, g in zip(summary["experiment"].to_pylist(), summary["game"].to_pylist(), strict=True)
              if e in experiments}  # fmt: skip
    if title == DEFAULT_TITLE:
        title = page_title(played)
    compare = _compare_tables(results_root / "compare")
    games = _games_section(results_root, compare, experiments)
    # shown in the section across games, or not of this page's experiments: never elsewhere
    compare = {name: t for name, t in compare.items() if name not in GAMES_TABLES}
    games_plots = set(games.plots) if games is not None else set()
    if games is None and (results_root / "plots").is_dir():
        games_plots = {f"plots/{p.name}" for p in (results_root / "plots").glob("profile-games-*.png")}
    groups = _groups(runs_root, experiments)
    body = [
        f"<h1>{_e(title)}</h1>",
        _meta(runs_root, summary, experiments),
        _partial_banner(results_root, partial_runs),
        _waiting_banner(not_evaluated or []),
        _nav(groups, [] if games is None else games.agents),
    ]
    shown: dict[str, set[int]] = {}
    for group, members in groups.items():
        body.append(_group_section(group, members, compare, shown, summary, results_root, runs_root))
    if games is not None:
        body.append(games.html)
    body.append(_across_section(results_root, compare, shown, experiments, games_plots))
    page = (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>{_e(title)}</title>\n<style>{CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )
    out = results_root / REPORT_DIR / PAGE
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".tmp-{os.getpid()}-{PAGE}")
    tmp.write_text(page, encoding="utf-8")
    tmp.replace(out)
    return out


# ----------------------------------------------------------------------------- what is read


def _compare_tables(folder: Path) -> dict[str, pa.Table]:
    """Every ``RESULTS/compare/*.parquet`` that reads, by its name (``by-lives``, ``improvement``)."""
    out = {}
    for path in sorted(folder.glob("*.parquet")) if folder.is_dir() else []:
        if path.name.startswith((".", "_")):
            continue
        try:
            out[path.stem] = pq.read_table(path)
        except (OSError, pa.ArrowException):  # torn or not Parquet: left out, the rest shown
            continue
    return out


def _groups(runs_root: Path | None, experiments: list[str]) -> dict[str, list[str]]:
    """sweep -> its experiments (in the given order), from the run folders' ``variant.json``;
    the rest under :data:`OTHERS`, last."""
    sweep_of: dict[str, str] = {}
    if runs_root is not None:
        for exp in experiments:
            for run in find_runs(runs_root, exp):
                name = (read_variant(run) or {}).get("sweep")
                if isinstance(name, str) and name:
                    sweep_of[exp] = name
                    break
    out: dict[str, list[str]] = {}
    for name in sorted(set(sweep_of.values())):
        kind = "Search" if runs_root is not None and (runs_root / name / "search.json").exists() else "Sweep"
        out[f"{kind} {name}"] = [e for e in experiments if sweep_of.get(e) == name]
    rest = [e for e in experiments if e not in sweep_of]
    if rest:
        out[OTHERS] = rest
    return out


def media_of(results_root: Path, exp: str) -> _Media:
    """What RESULTS holds of ``exp``: its learning curves, Q-value plots, each seed's best video."""
    media = _Media()
    plots = results_root / "plots"
    names = sorted(p.name for p in plots.glob("*.png")) if plots.is_dir() else []
    x = re.escape(exp)
    media.curves = [f"plots/{n}" for n in names if re.fullmatch(rf"learning-curve-{x}-by-[a-z]+\.png", n)]
    media.q_values = [f"plots/{n}" for n in names if re.fullmatch(rf"q-values-{x}-seed-\d+-step-\d+\.png", n)]
    # each run's best episode: publish's videos/best-<exp>-seed-<n>-step-<s>-reward-<r>.mp4, or
    # make videos' videos/<exp>/seed-<n>/step-<s>-best-episode-<e>-reward-<r>.mp4 (the best of them)
    best: dict[int, tuple[float, int, str]] = {}
    videos = results_root / "videos"
    found = []
    for p in sorted(videos.glob("*.mp4")) if videos.is_dir() else []:
        m = re.fullmatch(rf"best-{x}-seed-(\d+)-step-(\d+)-reward-(-?\d+)\.mp4", p.name)
        if m:
            found.append((int(m[1]), float(m[3]), int(m[2]), f"videos/{p.name}"))
    for p in sorted((videos / exp).glob("seed-*/*.mp4")) if (videos / exp).is_dir() else []:
        m = re.fullmatch(r"step-(\d+)-best-episode-\d+-reward-(-?\d+)\.mp4", p.name)
        s = re.fullmatch(r"seed-(\d+)", p.parent.name)
        if m and s:
            found.append((int(s[1]), float(m[2]), int(m[1]), f"videos/{exp}/{p.parent.name}/{p.name}"))
    for seed, reward, step, rel in found:
        if seed not in best or (reward, step) > best[seed][:2]:
            best[seed] = (reward, step, rel)
    media.videos = [best[s][2] for s in sorted(best)]
    media.best = max(best.values())[2] if best else None
    return media


# ----------------------------------------------------------------------------- HTML pieces


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def _href(rel: str) -> str:
    """A file under RESULTS as seen from RESULTS/report/index.html, URL-quoted, HTML-escaped."""
    return _e("../" + "/".join(quote(part) for part in rel.split("/")))


def _anchor(text: str) -> str:
    return "s-" + re.sub(r"[^A-Za-z0-9_.-]", "_", text)


def _shown(value: object, column: str) -> str:
    """The fixed format of a cell: floats with 2 decimals (a whole budget as an integer),
    integers with thousands separators."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if math.isnan(value):  # summary's human-normalised mean of a game with no reference scores
            return "–"
        if column == "budget" and math.isfinite(value) and value.is_integer():
            return f"{int(value):,}"
        return f"{value:,.2f}"
    return str(value)


def _budget_texts(data: list[dict]) -> dict[str, dict[float, str]]:
    """The labels of a compare table's budgets, by budget kind (rows with ``budget_by``), as
    make compare writes them: one label per budget, never two budgets under one label."""
    kinds: dict[str, list[float]] = {}
    for r in data:
        if isinstance(r.get("budget_by"), str) and isinstance(r.get("budget"), float):
            kinds.setdefault(r["budget_by"], []).append(r["budget"])
    return {by: budget_labels(values, by) for by, values in kinds.items()}


def _raw(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # the shortest text that reads back as the same float
    if isinstance(value, bytes):
        return value.hex()
    return str(value)


def _cell(i: int, column: str, value: object) -> str:
    """The attributes that tie a shown number to row ``i``, ``column`` of its table."""
    attrs = (
        f' data-row="{i}" data-column="{_e(column)}" data-value="{_e("" if value is None else _raw(value))}"'
    )
    return attrs + (' data-null="true"' if value is None else "")


def _table(
    name: str,
    table: pa.Table,
    rows: list[int] | None = None,
    css: dict[str, str] | None = None,
    labels: dict[str, str] | None = None,
) -> str:
    """``table`` (the rows of index ``rows``; None: all) as an HTML table: ``data-table`` names
    it; each cell has ``data-row`` (the row's index in the table as read), ``data-column`` and
    ``data-value`` (its raw value; ``data-null`` where null)."""
    columns = table.column_names
    data = table.to_pylist()
    texts = _budget_texts(data)
    picked = range(len(data)) if rows is None else rows
    head = "".join(f'<th title="{_e(c)}">{_e((labels or {}).get(c, c))}</th>' for c in columns)
    lines = [f'<table class="data" data-table="{_e(name)}">', f"<thead><tr>{head}</tr></thead>", "<tbody>"]
    for i in picked:
        cells = []
        for c in columns:
            v = data[i][c]
            klass = "text" if isinstance(v, str) else ""
            if css and c in css:
                klass += f" {css[c]}{_e(re.sub(r'[^a-z]+', '-', str(v).lower()).split('-')[0])}"
            attrs = f' class="{klass.strip()}"' if klass.strip() else ""
            text = texts.get(data[i].get("budget_by"), {}).get(v) if c == "budget" else None
            cells.append(f"<td{attrs}{_cell(i, c, v)}>{_e(text or _shown(v, c))}</td>")
        lines.append("<tr>" + "".join(cells) + "</tr>")
    lines.append("</tbody></table>")
    return "\n".join(lines)


def _budget_order(name: str, several_games: bool = False) -> tuple[int, str]:
    """Budget kinds in make compare's order of default: training lives first for one game (the
    paper's), agent steps first across games (a life is another thing in each game)."""
    order = ["by-steps", "by-lives", "by-hours"] if several_games else ["by-lives", "by-steps", "by-hours"]
    return (order.index(name) if name in order else len(order), name)


def _games(summary: pa.Table, experiments: list[str]) -> set[str]:
    mine = set(experiments)
    rows = zip(summary["experiment"].to_pylist(), summary["game"].to_pylist(), strict=True)
    return {g for e, g in rows if e in mine}


def _several_games(summary: pa.Table, experiments: list[str]) -> bool:
    return len(_games(summary, experiments)) > 1


def _matched(name: str, table: pa.Table, rows: list[int], experiments: list[str], by: str) -> str:
    """A matched-budget table as ``make compare`` prints it: a row per budget, a column per
    experiment; a cell holds the IQM over seeds [95% CI] where the table has it and the mean
    [95% CI], one decimal, every number tied to its Parquet row and column."""
    data = table.to_pylist()
    wanted = [i for i in rows if {"budget", "experiment", "reward_mean"} <= data[i].keys()]
    shown_exps = [e for e in experiments if any(data[i]["experiment"] == e for i in wanted)]
    head = f"<th>{_e(UNITS.get(by, by))}</th>" + "".join(f"<th>{_e(e)}</th>" for e in shown_exps)
    lines = [f'<table class="data" data-table="{_e(name)}">', f"<thead><tr>{head}</tr></thead>", "<tbody>"]
    texts = _budget_texts(data).get(by, {})
    for budget in sorted({data[i]["budget"] for i in wanted}):
        at = {data[i]["experiment"]: i for i in wanted if data[i]["budget"] == budget}
        first = min(at.values())
        label = texts.get(budget) or _budget_text(budget, by)
        cells = [f"<th{_cell(first, 'budget', budget)}>{_e(label)}</th>"]
        for exp in shown_exps:
            if exp not in at:  # why, where it has a checkpoint within the budget (make compare's words)
                mine = [data[i]["budget"] for i in wanted if data[i]["experiment"] == exp]
                cells.append(f"<td>{_e(absent_note(mine, budget, by, texts))}</td>")
                continue
            i, r = at[exp], data[at[exp]]
            parts = []
            if r.get("iqm") is not None and r.get("n_seeds", 1) >= 2:
                parts.append("IQM " + _with_ci(i, r, "iqm", "iqm_ci_low", "iqm_ci_high"))
            mean = _with_ci(i, r, "reward_mean", "ci_low", "ci_high")
            parts.append(f"mean {mean}" if parts else mean)
            seeds = r.get("n_seeds")
            note = (
                ""
                if seeds is None
                else f' <span class="ci">({_e(seeds)} seed{"s" if seeds != 1 else ""})</span>'
            )
            cells.append(f"<td>{'; '.join(parts)}{note}</td>")
        lines.append("<tr>" + "".join(cells) + "</tr>")
    lines.append("</tbody></table>")
    bases = sorted({f"{data[i]['experiment']}: {data[i]['basis']}" for i in wanted if data[i].get("basis")})
    if bases:
        what = "IQM and mean" if any(data[i].get("iqm") is not None for i in wanted) else "mean"
        lines.append(
            f'<p class="note">Cells: the {what} over seeds of each seed&#x27;s mean evaluation reward '
            f"[95% bootstrap CI]; the CI of the mean is over {_e('; '.join(bases))}.</p>"
        )
    return "\n".join(lines)


def _with_ci(i: int, r: dict, value: str, low: str, high: str) -> str:
    """``12.3 [10.1, 14.0]``, each number a span tied to row ``i`` (no brackets without a CI)."""
    text = f"<span{_cell(i, value, r[value])}>{_e(_one(r[value]))}</span>"
    if r.get(low) is not None and r.get(high) is not None:
        text += (
            f' <span class="ci">[<span{_cell(i, low, r[low])}>{_e(_one(r[low]))}</span>, '
            f"<span{_cell(i, high, r[high])}>{_e(_one(r[high]))}</span>]</span>"
        )
    return text


def _improvement(
    name: str, table: pa.Table, rows: list[int], experiments: list[str], several_games: bool = False
) -> str:
    """The probability of improvement of each row's experiment over each column's, at the
    largest budget of each budget kind where the rows have pairs (every row: below)."""
    data = table.to_pylist()
    need = {"budget_by", "budget", "experiment_x", "experiment_y", "probability_of_improvement"}
    wanted = [i for i in rows if need <= data[i].keys()]
    out = []
    texts = _budget_texts(data)
    for by in sorted(
        {data[i]["budget_by"] for i in wanted}, key=lambda b: _budget_order(f"by-{b}", several_games)
    ):
        mine = [i for i in wanted if data[i]["budget_by"] == by]
        top = max(data[i]["budget"] for i in mine)
        at = {(data[i]["experiment_x"], data[i]["experiment_y"]): i for i in mine if data[i]["budget"] == top}
        exps = [e for e in experiments if any(e in pair for pair in at)]
        label = texts.get(by, {}).get(top) or _budget_text(top, by)
        out.append(f'<p class="note">P(row &gt; column) at {_e(label)} {_e(UNITS.get(by, by))}:</p>')
        head = "<th>X \\ Y</th>" + "".join(f"<th>{_e(e)}</th>" for e in exps)
        lines = [
            f'<table class="data" data-table="{_e(name)}">',
            f"<thead><tr>{head}</tr></thead>",
            "<tbody>",
        ]
        for x in exps:
            cells = [f'<th class="text">{_e(x)}</th>']
            for y in exps:
                i = at.get((x, y))
                if i is None:
                    cells.append("<td>-</td>")
                    continue
                r = data[i]
                shown = _with_ci(i, r, "probability_of_improvement", "ci_low", "ci_high")
                seeds = (r.get("n_seeds_x"), r.get("n_seeds_y"))
                if 1 in seeds:  # one run against one run: no interval, and labelled so
                    shown += f' <span class="note">({_e(seeds[0])} vs {_e(seeds[1])} seed, no CI)</span>'
                cells.append(f"<td>{shown}</td>")
            lines.append("<tr>" + "".join(cells) + "</tr>")
        lines.append("</tbody></table>")
        out += lines
    return "\n".join(out)


def _left_out(table: pa.Table) -> str:
    """What make compare left out of the improvement table (its one line, in the table's
    metadata: the pairs not asked for, those with a single seed on a side), or ""."""
    note = (table.schema.metadata or {}).get(b"left_out")
    return f'<p class="note">{_e(note.decode())}</p>' if note else ""


def _one(value: object) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:,.2f}" if abs(value) <= 1 else f"{value:,.1f}"


# the columns that name a row's experiments: a row belongs to a section when all of them do
KEYS = (("experiment",), ("variant",), ("experiment_x", "experiment_y"))


def _rows_of(table: pa.Table, experiments: list[str]) -> list[int] | None:
    """The rows of ``experiments`` (by an ``experiment`` or ``variant`` column, or both of an
    improvement table's ``experiment_x`` and ``experiment_y``); None when the table has none
    of these (it is no experiment's: shown whole, across experiments)."""
    for keys in KEYS:
        if set(keys) <= set(table.column_names):
            columns = [table[k].to_pylist() for k in keys]
            return [i for i, vs in enumerate(zip(*columns, strict=True)) if all(v in experiments for v in vs)]
    return None


def _meta(runs_root: Path | None, summary: pa.Table, experiments: list[str]) -> str:
    """When, what from, under which protocol; no absolute paths (a publication is built aside
    and renamed, and a page is read on other machines)."""
    protocols: dict[str, set[int]] = {}
    for r in summary.select(["protocol_id", "n_episodes"]).to_pylist():
        protocols.setdefault(r["protocol_id"], set()).add(r["n_episodes"])
    shown = "; ".join(
        f"{pid} ({', '.join(str(n) for n in sorted(ns))} episodes per checkpoint)"
        for pid, ns in sorted(protocols.items())
    )
    runs = "no run folders given (no run status)" if runs_root is None else "run status from the run folders"
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    return (
        f'<p class="meta">Written {_e(when)}: {len(experiments)} experiments; {_e(runs)}. '
        f"Evaluation protocol: {_e(shown)}. Tables from RESULTS/compare/*.parquet, figures from "
        "RESULTS/plots, videos from RESULTS/videos.</p>"
    )


def _nav(groups: dict[str, list[str]], agents: list[str] | None = None) -> str:
    items = []
    for group, members in groups.items():
        items.append(f'<li><a href="#{_e(_anchor(group))}"><b>{_e(group)}</b></a></li>')
        items += [f'<li>&nbsp;&nbsp;<a href="#{_e(_anchor("exp-" + m))}">{_e(m)}</a></li>' for m in members]
    if agents:
        items.append(f'<li><a href="#{_anchor("games")}"><b>Across games</b></a></li>')
        items += [f'<li>&nbsp;&nbsp;<a href="#{_e(_anchor("agent-" + a))}">{_e(a)}</a></li>' for a in agents]
    items.append(f'<li><a href="#{_anchor("across")}"><b>Across experiments</b></a></li>')
    return "<nav><ul>" + "".join(items) + "</ul></nav>"


def _group_section(
    group: str,
    members: list[str],
    compare: dict[str, pa.Table],
    shown: dict[str, set[int]],
    summary: pa.Table,
    results_root: Path,
    runs_root: Path | None,
) -> str:
    """A sweep's (or the other experiments') tables, then each experiment; the rows of each
    compare table put here are added to ``shown``."""
    out = [f'<section class="group" id="{_e(_anchor(group))}">', f"<h2>{_e(group)}</h2>"]
    if group.startswith("Search ") and runs_root is not None:
        out.append(_search_section(group.removeprefix("Search "), summary, results_root, runs_root))
    keyed = {n: rows for n, t in compare.items() if (rows := _rows_of(t, members))}
    for name, rows in keyed.items():
        shown.setdefault(name, set()).update(rows)
    several = _several_games(summary, members)
    budgets = sorted((n for n in keyed if n.startswith("by-")), key=lambda n: _budget_order(n, several))
    for n, name in enumerate(budgets):
        by = name.removeprefix("by-")
        heading = f"Evaluation reward at matched budgets (by {_e(by)})"
        # the first budget kind (make compare's default BY) open, the others one click away
        out.append(
            f"<h4>{heading}</h4>" if n == 0 else f'<details class="budget"><summary>{heading}</summary>'
        )
        columns = compare[name]["experiment"].to_pylist()  # a matched table: a row per budget and experiment
        shown_games = _games(summary, [columns[i] for i in keyed[name]])
        if by == "lives" and len(shown_games) > 1:  # the games of this table's own columns
            out.append(f'<p class="note">{_e(lives_across_games(shown_games))}</p>')
        out.append(_matched(name, compare[name], keyed[name], members, by))
        out.append(_details(name, compare[name], keyed[name]))
        if n:
            out.append("</details>")
    if not any(n.startswith("by-") for n in compare):
        out.append(
            '<p class="note">No matched-budget tables (RESULTS/compare/by-*.parquet): run make compare.</p>'
        )
    if "improvement" in keyed:
        out.append("<h4>Probability of improvement</h4>")
        out.append(
            _improvement("improvement", compare["improvement"], keyed["improvement"], members, several)
        )
        out.append(_details("improvement", compare["improvement"], keyed["improvement"]))
        out.append(_left_out(compare["improvement"]))
    for name in sorted(n for n in keyed if not n.startswith("by-") and n != "improvement"):
        out.append(f"<h4>{_e(name)}</h4>")
        out.append(_table(name, compare[name], keyed[name]))
    for exp in members:
        out.append(_experiment_section(exp, summary, results_root, runs_root))
    out.append("</section>")
    return "\n".join(out)


def _search_section(name: str, summary: pa.Table, results_root: Path, runs_root: Path) -> str:
    """A search: its trials (values, state, the score at each rung, the steps spent, why it
    stopped), the best configuration, the steps spent against a full grid, and the trials'
    learning curves with the pruned ones marked where they stopped."""
    folder = search.folder_of(runs_root, name)
    try:
        cfg = search.read_config(folder)
    except SpecError as e:
        cfg, why = None, str(e)
    else:
        why = "missing"
    if cfg is None:
        where = _e(folder / "search.json")
        return f'<p class="note">{where} does not read ({_e(why)}): no search record.</p>'
    trials, backend = search.all_trials(folder), search.Runs(runs_root)
    out = [
        f'<p class="meta">{len(trials)} of {cfg.trials} trials of <code>{_e(cfg.experiment)}</code>, '
        f"sampler {_e(cfg.sampler)}, pruner {_e(cfg.pruner)}, rungs "
        f"{_e(', '.join(f'{r:,}' for r in cfg.rungs))} agent steps, seeds "
        f"{_e(','.join(map(str, cfg.seeds)))}: "
        "the objective is the evaluated mean reward at a rung, averaged over the seeds.</p>"
    ]
    head = ["trial", "values", "state", *(f"at {r:,}" for r in cfg.rungs), "agent steps", "why it stopped"]
    rows, spent = [], 0
    for t in trials:
        # a publication's record says what each trial trained (its runs may be left out)
        steps = t["steps_trained"] if isinstance(t.get("steps_trained"), int) else backend.steps(cfg, t)
        spent += steps
        scores = t.get("scores") or {}
        cells = [
            str(t["number"]), f"<code>{_e(search.values_label(t))}</code>", _e(t["state"]),
            *(_e(f"{scores[str(r)]:.4g}") if str(r) in scores else "-" for r in cfg.rungs),
            f"{steps:,}",
            _e(t.get("reason", "") if t["state"] in ("pruned", "failed") or "duplicate_of" in t else ""),
        ]  # fmt: skip
        rows.append("<tr>" + "".join(f"<td>{x}</td>" for x in cells) + "</tr>")
    out.append(
        '<table class="search"><thead><tr>'
        + "".join(f"<th>{_e(h)}</th>" for h in head)
        + "</tr></thead><tbody>"
        + "".join(rows)
        + "</tbody></table>"
    )
    best = search.best_trial(cfg, trials)
    if best is not None:
        t, k, score = best
        out.append(
            f'<p class="best">Best configuration: trial {t["number"]}, '
            f"<code>{_e(search.values_text(t))}</code>, "
            f"{score:.4g} at {cfg.rungs[k]:,} steps"
            + ("" if k == len(cfg.rungs) - 1 else " (no trial has reached the last rung yet)")
            + ".</p>"
        )
    full, what = search.full_steps(cfg)
    share = f" ({100 * spent / full:.0f}%)" if full else ""
    out.append(f"<p>Agent steps spent: {spent:,}{share}, against {full:,} for {_e(what)}.</p>")
    if not trials:
        out.append('<p class="note">No trial sampled yet.</p>')
    elif best is None:
        out.append('<p class="note">No trial scored at a rung yet.</p>')
    mine = summary.filter(pc.is_in(summary["experiment"], pa.array([t["variant"] for t in trials])))
    curves = {f"t{t['number']}": (*_trial_curve(mine, runs_root, t["variant"]), t["state"]) for t in trials}
    if any(steps for steps, _, _ in curves.values()):
        rel = f"plots/search-{name}.png"
        plots.search_plot(curves, cfg.rungs, f"{name}: each trial's evaluation reward", results_root / rel)
        out.append("<h4>Learning curves of the trials (x: pruned there)</h4>")
        out.append(_gallery([rel]))
    return "\n".join(out)


def _trial_curve(summary: pa.Table, runs_root: Path, variant: str) -> tuple[list[int], list[float]]:
    """A trial's evaluated mean reward at each checkpoint, averaged over its seeds, under its
    runs' own protocol (the evaluation that follows training; a one-off make analyze of other
    episodes is not the search's)."""
    rows = summary.filter(pc.equal(summary["experiment"], variant)).to_pylist()
    own: dict[int, str] = {}
    for seed in {r["seed"] for r in rows}:
        with contextlib.suppress(OSError, ValueError):
            own[seed] = follow.own_protocol_id(RunFolder.of(runs_root, variant, seed))
    by_step: dict[int, list[float]] = {}
    for r in rows:
        if own.get(r["seed"], r["protocol_id"]) == r["protocol_id"]:
            by_step.setdefault(int(r["checkpoint_step"]), []).append(float(r["reward_mean"]))
    steps = sorted(by_step)
    return steps, [sum(by_step[x]) / len(by_step[x]) for x in steps]


def _details(name: str, table: pa.Table, rows: list[int]) -> str:
    return (
        f"<details><summary>every column of compare/{_e(name)}.parquet ({len(rows)} rows)</summary>\n"
        + _table(name, table, rows)
        + "\n</details>"
    )


def _experiment_section(exp: str, summary: pa.Table, results_root: Path, runs_root: Path | None) -> str:
    out = [f'<section class="experiment" id="{_e(_anchor("exp-" + exp))}">', f"<h3>{_e(exp)}</h3>"]
    if runs_root is not None:  # a sweep's cell: its values, which a name made of a digest hides
        values = cell_values(runs_root, exp)
        if values != "-":
            out.append(f'<p class="meta cell">cell: <code>{_e(values)}</code></p>')
    out.append("<h4>Runs</h4>")
    out.append(_status(exp, runs_root))
    out.append("<h4>Evaluated checkpoints (newest of each seed)</h4>")
    out.append(_evaluated(exp, summary))
    media = media_of(results_root, exp)
    if media.curves or media.q_values:
        out.append("<h4>Learning curves and Q-values</h4>")
        out.append(_gallery([*media.curves, *media.q_values]))
    else:
        out.append('<p class="note">No plots in RESULTS/plots for this experiment.</p>')
    if media.videos:
        out.append("<h4>Best episode of each run</h4>")
        out.append(_videos(media.videos))
    else:
        out.append('<p class="note">No videos in RESULTS/videos for this experiment (make videos).</p>')
    out.append("</section>")
    return "\n".join(out)


def _status(exp: str, runs_root: Path | None) -> str:
    if runs_root is None:
        return '<p class="note">Run folders not given (RUNS): no training status.</p>'
    runs = find_runs(runs_root, exp)
    if not runs:
        return f'<p class="note">No run folders of {_e(exp)} under RUNS.</p>'
    rows, errors = [], []
    with squeue_snapshot():
        for run in runs:
            s = run_status(run)
            if s is None:
                continue
            published = not any((run.root / name).exists() for name in SUBMITTED_FILES)
            state = PUBLISHED_WEIGHTS if published and s.state != "unreadable" else s.state
            row = {"seed": s.seed, "state": state, "total_steps": s.total_steps}
            if published:  # weights exported by make publish: its training.json, when it wrote one
                trained = _training(run.root) if s.state != "unreadable" else None
                if trained is None and (run.root / "training.json").exists():
                    row["state"] = "published weights (training.json unreadable: state unknown)"
                if trained is not None:
                    complete = trained["complete"]
                    row["state"] = PUBLISHED_WEIGHTS if complete else f"partial ({trained['state']})"
                    row["total_steps"] = trained["target_steps"]
                    row["newest_checkpoint"] = trained["newest_checkpoint_step"]
                    row["not_evaluated"] = len(trained["not_evaluated_steps"])
                    if not complete:
                        why = why_partial(trained)
                        errors.append(f"seed {s.seed}: published before it finished: {why}")
                row["exported_checkpoint"] = s.newest_checkpoint
            else:
                row |= {
                    "step": s.step,
                    "newest_checkpoint": s.newest_checkpoint,
                    "attempts": s.attempts,
                    "job": s.job_id,
                    "eval_mean": s.eval_mean,
                    "eval_step": s.eval_step,
                }
            rows.append(row)
            if s.error:
                errors.append(f"seed {s.seed}: {s.state}: {s.error}")
    columns = list(dict.fromkeys(k for r in rows for k in r))  # published and trained runs may mix
    table = pa.Table.from_pylist([{k: r.get(k) for k in columns} for r in rows]) if rows else None
    out = [_table(f"status-{exp}", table, css={"state": "state-"})] if table is not None else []
    out += [f'<p class="note">{_e(line)}</p>' for line in errors]
    return "\n".join(out) or '<p class="note">No readable run folders.</p>'


def _training(run_root: Path) -> TrainingRecord | None:
    """A published run's ``training.json`` (how far it had trained when published), or None."""
    return read_record(run_root / TRAINING)


def _partial_banner(results_root: Path, partial: list[dict[str, Any]] | None) -> str:
    """A publication holding runs that had not finished: said first, in words, never hidden."""
    if partial is None:
        try:
            marker = json.loads((results_root / PUBLICATION_MARKER).read_text())
        except (OSError, ValueError):
            marker = None
        entries = marker.get("partial") if isinstance(marker, dict) else None
        partial = [e for e in entries if isinstance(e, dict)] if isinstance(entries, list) else []
    if not partial:
        return ""
    items = "".join(
        f"<li>{_e(e.get('experiment'))} seed {_e(e.get('seed'))}: {_e(e.get('why'))}</li>" for e in partial
    )
    return (
        f'<div class="partial" data-partial="{len(partial)}"><b>Partial publication:</b> {len(partial)} '
        "run(s) had not finished training or evaluation when this was published (make publish "
        f"PARTIAL=1); their numbers are not final.<ul>{items}</ul></div>"
    )


def _waiting_banner(cells: list[str]) -> str:
    """A sweep in training: its cells with nothing evaluated are not on the page (no table or
    aggregate has them yet), and the page says which, so a game missing is never missed."""
    if not cells:
        return ""
    return (
        f'<div class="partial" data-waiting="{len(cells)}"><b>Not on this page yet:</b> '
        f"{_e(', '.join(cells))}: nothing of {'it' if len(cells) == 1 else 'them'} evaluated yet "
        "(queued or training); every table and aggregate here is without them.</div>"
    )


def _evaluated(exp: str, summary: pa.Table) -> str:
    """The newest evaluated checkpoint of each seed (of each protocol), from RESULTS/summary."""
    rows = [r for r in summary.to_pylist() if r["experiment"] == exp]
    newest: dict[tuple[int, str], dict] = {}
    count: dict[tuple[int, str], int] = {}
    for r in rows:
        key = (r["seed"], r["protocol_id"])
        count[key] = count.get(key, 0) + 1
        if key not in newest or r["checkpoint_step"] > newest[key]["checkpoint_step"]:
            newest[key] = r
    cols = ["protocol_id", "checkpoint_step", "training_lives", "n_episodes", "reward_mean",
            "reward_mean_ci_low", "reward_mean_ci_high", "reward_iqm", "human_normalized_mean"]  # fmt: skip
    if len({k[1] for k in newest}) == 1:  # one protocol: the header names it
        cols.remove("protocol_id")
    picked = [{"seed": k[0], "evaluated_checkpoints": count[k]} | {c: newest[k][c] for c in cols}
              for k in sorted(newest)]  # fmt: skip
    return _table(f"evaluated-{exp}", pa.Table.from_pylist(picked), labels=SHORT)


def _figures(paths: list[str], media: str, captions: list[str] | None = None) -> str:
    """A gallery of ``media`` (``{src}``/``{alt}`` filled per file), each with its file name
    (after its caption, where ``captions`` gives one)."""
    items = [
        f"<figure>{media.format(src=_href(p), alt=_e(Path(p).name))}"
        f"<figcaption>{_e(f'{c}: ' if c else '')}{_e(Path(p).name)}</figcaption></figure>"
        for p, c in zip(paths, captions or [""] * len(paths), strict=True)
    ]
    return '<div class="gallery">' + "".join(items) + "</div>"


def _gallery(paths: list[str]) -> str:
    return _figures(paths, '<a href="{src}"><img src="{src}" alt="{alt}"></a>')


def _videos(paths: list[str], captions: list[str] | None = None) -> str:
    return _figures(paths, '<video controls muted preload="auto" playsinline src="{src}"></video>', captions)


def _across_section(
    results_root: Path,
    compare: dict[str, pa.Table],
    shown: dict[str, set[int]],
    experiments: list[str],
    skip: set[str] | None = None,
) -> str:
    """The tables that are no one experiment's (against the literature, ...), the rows of the
    report's experiments that no section showed (an improvement across two sweeps), and every
    plot that is not one experiment's curves or Q-values (comparisons, aggregates, profiles) nor
    in ``skip`` (shown across games)."""
    out = [f'<section class="group" id="{_anchor("across")}">', "<h2>Across experiments</h2>"]
    if "improvement" in compare and not shown.get("improvement"):  # no section listed a pair
        out.append(f"<h4>Probability of improvement</h4>{_left_out(compare['improvement'])}")
    for name, table in compare.items():
        rows = _rows_of(table, experiments)
        if rows is None:  # keyed by no experiment: shown whole
            out.append(f"<h4>{_e(TITLES.get(name, name))}</h4>")
            out.append(_table(name, table))
        elif left := [i for i in rows if i not in shown.get(name, set())]:
            out.append(f"<h4>{_e(name)} (across sweeps)</h4>")
            out.append(_details(name, table, left))
    plots = results_root / "plots"
    names = sorted(p.name for p in plots.glob("*.png")) if plots.is_dir() else []
    others = [f"plots/{n}" for n in names if not n.startswith(("learning-curve-", "q-values-", "."))]
    others = [p for p in others if p not in (skip or set()) and _of_the_page(Path(p).name, experiments)]
    if others:
        out.append("<h4>Comparison plots</h4>")
        out.append(_gallery(others))
    out.append("</section>")
    return "\n".join(out)


_PLOT_NAME = re.compile(  # compare's plots: their experiments, as the file name lists them
    r"(?:compare|aggregate)-(?P<a>.+)-by-[a-z]+\.png|profile-(?P<b>.+)-at-[0-9.]+-[a-z]+\.png"
)


def _of_the_page(name: str, experiments: list[str]) -> bool:
    """Whether a comparison plot is of the page's experiments, as its name says them (``a-vs-b``):
    one of another set is an older compare's, not this page's. A name that lists them by a
    digest (``7-experiments-<hex>``) cannot say: it is shown."""
    found = _PLOT_NAME.fullmatch(name)
    if found is None:  # not one of them (the profile over games: its own section)
        return True
    listed = found["a"] or found["b"]
    if re.fullmatch(r"[0-9]+-experiments-[0-9a-f]{10}", listed):
        return True
    return set(listed.split("-vs-")) <= set(experiments)


# ----------------------------------------------------------------------------- across games


@dataclass
class _Games:
    """The "Across games" section: its HTML, its agents (for the contents) and the plots it shows."""

    html: str
    agents: list[str]
    plots: set[str]


def _games_section(results_root: Path, compare: dict[str, pa.Table], experiments: list[str]) -> _Games | None:
    """A section per multi-game agent of ``experiments`` (compare/games.parquet's rows of them):
    its aggregates over games at its newest budget with their CIs, its per-game table there, the
    profile over games (the agents' own section where there is one agent, else above them) and
    the best episode of each game; every budget's rows, every column, one click away. None
    where the page has no multi-game agent."""
    games = compare.get("games")
    need = {"budget_steps", "agent", "game", "experiment"}
    if games is None or not need <= set(games.column_names):
        return None
    rows = _rows_of(games, experiments) or []
    if not rows:
        return None
    data = games.to_pylist()
    played: dict[str, set[str]] = {}
    for i in rows:
        played.setdefault(data[i]["agent"], set()).add(data[i]["game"])
    agents = [a for a, g in played.items() if len(g) >= 2]  # of this page's experiments
    rows = [i for i in rows if data[i]["agent"] in agents]
    if not agents:
        return None
    folder = results_root / "plots"
    names = sorted(p.name for p in folder.glob("profile-games-*.png")) if folder.is_dir() else []
    profiles = [f"plots/{n}" for n in names]
    out = [
        f'<section class="group" id="{_anchor("games")}">',
        "<h2>Across games</h2>",
        '<p class="note">An agent is an experiment without its game label (a sweep over env.game names '
        "each cell &lt;experiment&gt;.&lt;game&gt;). Its scores are human-normalised, (score &minus; random) "
        "/ (human &minus; random), and aggregated over games x seeds (rliable&#x27;s IQM, median, mean and "
        "optimality gap) with 95% stratified bootstrap CIs, seeds resampled within each game. Budgets are "
        "agent steps: each seed&#x27;s newest evaluated checkpoint within the budget.</p>",
    ]
    pairs = compare.get("agents-improvement")
    if len(agents) > 1:
        if pairs is not None and {"budget_steps", "agent_x", "agent_y"} <= set(pairs.column_names):
            out.append(_agent_pairs(pairs, agents))
        if profiles:
            out.append("<h4>Performance profile over games</h4>")
            out.append(_gallery(profiles))
    aggregate = compare.get("aggregate")
    for agent in agents:
        mine = [i for i in rows if data[i]["agent"] == agent]
        own = profiles if len(agents) == 1 else []
        out.append(_agent_section(results_root, agent, games, mine, aggregate, own))
    out.append("</section>")
    return _Games("\n".join(out), agents, set(profiles))


def _newest_first(data: list[dict], rows: list[int]) -> list[int]:
    return sorted(rows, key=lambda i: -data[i]["budget_steps"])


def _td(i: int, column: str, value: object) -> str:
    """A cell as :func:`_table` writes it (text left, numbers in the page's fixed format)."""
    klass = ' class="text"' if isinstance(value, str) else ""
    return f"<td{klass}{_cell(i, column, value)}>{_e(_shown(value, column))}</td>"


def _agent_section(
    results_root: Path,
    agent: str,
    games: pa.Table,
    rows: list[int],
    aggregate: pa.Table | None,
    profiles: list[str],
) -> str:
    data = games.to_pylist()
    member = {data[i]["game"]: data[i]["experiment"] for i in rows}
    listed = ", ".join(f"{g} ({member[g]})" for g in sorted(member))
    out = [
        f'<section class="experiment" id="{_e(_anchor("agent-" + agent))}">',
        f"<h3>{_e(agent)}</h3>",
        f'<p class="note">{len(member)} games: {_e(listed)}.</p>',
    ]
    unscored = sorted(g for g in member if reference_scores.reference(g) is None)
    if unscored:
        out.append(
            f'<p class="note">Left out of the human-normalised scores and the aggregates (no random '
            f"and human reference scores): {_e(', '.join(unscored))}.</p>"
        )
    need = {"budget_steps", "agent", "over", *AGGREGATE_STATISTICS}
    agg = aggregate.to_pylist() if aggregate is not None and need <= set(aggregate.column_names) else []
    mine = _newest_first(agg, [i for i, r in enumerate(agg) if r["agent"] == agent])
    rows = _newest_first(data, rows)
    top = data[rows[0]]["budget_steps"]
    if aggregate is not None and mine:
        top = agg[mine[0]]["budget_steps"]
        out.append(f"<h4>Human-normalised score over games at {top:,} agent steps</h4>")
        there = [i for i in mine if agg[i]["budget_steps"] == top]
        out.append(_aggregate_table(aggregate, there))
        out.append(
            '<p class="note">Each statistic over games x seeds [95% stratified bootstrap CI; none where '
            "no game has 2 seeds]; optimality gap: lower is better. over: own = every game of the agent "
            "with a seed trained that far, shared = the games every agent compared has.</p>"
        )
        own = next((agg[i] for i in there if agg[i]["over"] == "own"), None)
        aggregated = set(own["games"].split(",")) if own else set(member)
        later = sorted(set(member) - aggregated - set(unscored))
        if later:  # a sweep still training: the aggregate is of fewer games than the agent has
            out.append(
                f'<p class="note">Not in the aggregate at {top:,} agent steps (no seed of theirs trained '
                f"that far yet): {_e(', '.join(later))}.</p>"
            )
        out.append(_details("aggregate", aggregate, mine))
    else:
        note = "No aggregate over games (RESULTS/compare/aggregate.parquet): run make compare."
        out.append(f'<p class="note">{note}</p>')
    at_top = [i for i in rows if data[i]["budget_steps"] == top]
    if not at_top:  # the aggregate's budget has no row here (tables of two compares): the newest
        top = data[rows[0]]["budget_steps"]
        at_top = [i for i in rows if data[i]["budget_steps"] == top]
    out.append(f"<h4>Per game at {top:,} agent steps</h4>")
    out.append(_games_table(games, at_top))
    newest = {}
    for i in rows:  # newest first: each game's first row is its newest budget
        newest.setdefault(data[i]["game"], data[i]["budget_steps"])
    missing = [g for g in sorted(member) if g not in {data[i]["game"] for i in at_top}]
    if missing:
        short = ", ".join(f"{g} (newest {newest[g]:,})" for g in missing)
        out.append(f'<p class="note">Not at {top:,} agent steps: {_e(short)}; every budget below.</p>')
    later = sorted({data[i]["budget_steps"] for i in rows if data[i]["budget_steps"] > top})
    if later:
        reached = ", ".join(
            f"{b:,} ({', '.join(sorted(data[i]['game'] for i in rows if data[i]['budget_steps'] == b))})"
            for b in later
        )
        out.append(
            f'<p class="note">Budgets not every game has reached yet: {_e(reached)}; every budget below.</p>'
        )
    out.append(
        '<p class="note">Raw: the IQM and mean over seeds of each seed&#x27;s mean evaluation reward, in '
        "the game&#x27;s own points; human-normalised with the random and human reference scores beside "
        "them; Nature DQN: Mnih et al. 2015 at 50M agent steps (&ndash; where it has none); DER at "
        "100k (where the table has it): Data-Efficient Rainbow at 100k agent steps, van Hasselt et al. "
        "2019, evaluated with epsilon 0.001, for the Atari 100k games only.</p>"
    )
    out.append(_details("games", games, rows))
    if profiles:
        out.append("<h4>Performance profile over games</h4>")
        out.append(_gallery(profiles))
    best = {g: media_of(results_root, member[g]).best for g in sorted(member)}
    shown = {g: v for g, v in best.items() if v is not None}
    if shown:
        out.append("<h4>Best episode of each game</h4>")
        out.append(_videos(list(shown.values()), list(shown)))
    if len(shown) < len(best):
        without = ", ".join(g for g in best if g not in shown)
        out.append(f'<p class="note">No video in RESULTS/videos of {_e(without)} (make videos).</p>')
    out.append("</section>")
    return "\n".join(out)


def _aggregate_table(table: pa.Table, rows: list[int]) -> str:
    """compare/aggregate.parquet's ``rows``: each statistic with its CI, numbers as the
    matched-budget tables show them."""
    data = table.to_pylist()
    head = "<th>over</th><th>games</th><th>runs</th>" + "".join(
        f"<th>{_e(label)}</th>" for label in AGGREGATE_STATISTICS.values()
    )
    lines = ['<table class="data" data-table="aggregate">', f"<thead><tr>{head}</tr></thead>", "<tbody>"]
    for i in rows:
        r = data[i]
        cells = [_td(i, c, r.get(c)) for c in ("over", "games", "n_runs")]
        for name in AGGREGATE_STATISTICS:
            cells.append(f"<td>{_with_ci(i, r, name, f'{name}_ci_low', f'{name}_ci_high')}</td>")
        lines.append("<tr>" + "".join(cells) + "</tr>")
    lines.append("</tbody></table>")
    return "\n".join(lines)


def _games_table(table: pa.Table, rows: list[int]) -> str:
    """compare/games.parquet's ``rows``: a game per row, raw and human-normalised scores and
    the game's reference scores."""
    data = table.to_pylist()
    columns = [c for c in GAMES_COLUMNS if c in table.column_names]
    head = "<th>game</th><th>experiment</th>" + "".join(f"<th>{_e(GAMES_COLUMNS[c])}</th>" for c in columns)
    lines = ['<table class="data" data-table="games">', f"<thead><tr>{head}</tr></thead>", "<tbody>"]
    for i in sorted(rows, key=lambda i: data[i]["game"]):
        r = data[i]
        cells = [_td(i, "game", r["game"]), _td(i, "experiment", r["experiment"])]
        for c in columns:  # a number as the matched-budget tables show it (no CI here)
            number = isinstance(r[c], float)
            cells.append(
                f"<td>{_with_ci(i, r, c, f'{c}_ci_low', f'{c}_ci_high')}</td>" if number else _td(i, c, r[c])
            )
        lines.append("<tr>" + "".join(cells) + "</tr>")
    lines.append("</tbody></table>")
    return "\n".join(lines)


def _agent_pairs(table: pa.Table, agents: list[str]) -> str:
    """compare/agents-improvement.parquet's pairs of ``agents`` at their newest budget (every
    budget one click away)."""
    data = table.to_pylist()
    rows = _newest_first(data, [i for i, r in enumerate(data) if {r["agent_x"], r["agent_y"]} <= set(agents)])
    if not rows:
        return ""
    top = data[rows[0]]["budget_steps"]
    lines = [
        f"<h4>Probability of improvement at {top:,} agent steps (over the games both agents have)</h4>",
        '<table class="data" data-table="agents-improvement">',
        "<thead><tr><th>X</th><th>Y</th><th>games</th><th>P(X &gt; Y)</th></tr></thead>",
        "<tbody>",
    ]
    for i in (i for i in rows if data[i]["budget_steps"] == top):
        r = data[i]
        cells = [_td(i, c, r[c]) for c in ("agent_x", "agent_y", "games")]
        cells.append(f"<td>{_with_ci(i, r, 'probability_of_improvement', 'ci_low', 'ci_high')}</td>")
        lines.append("<tr>" + "".join(cells) + "</tr>")
    lines.append("</tbody></table>")
    lines.append(_details("agents-improvement", table, rows))
    return "\n".join(lines)
