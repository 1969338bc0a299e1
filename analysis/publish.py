"""Gather what a reproduction publishes into one folder that is itself a RESULTS root.

From evaluated runs: the summary Parquet (the episodes too while they stay small), the compare
tables by lives and by steps, the learning and comparison curves, the Q-value plot and the MP4
of the best episode of each run's best checkpoint, and each run's newest evaluated weights as a
checkpoint folder under ``runs/`` (so ``make analyze RUNS=<out>/runs RESULTS=<out>`` or one's
own loop can re-evaluate them). Nothing is evaluated here: what is copied is what
``make analyze`` measured.

A run is published finished or not at all: one still training, stopped short of its target,
failed, or with a committed checkpoint not yet evaluated is refused (``PARTIAL=1`` publishes it
labelled as partial), and each published run's ``training.json`` says how far it had trained.
Experiments of an earlier publication whose run folders are gone can be kept (``KEEP``).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from analysis import plots, science, tables
from analysis.analyze import UnreadableSpec, evaluable, runs_of, spec_of
from analysis.compare import BUDGETS, PairsAcrossGames, compare, raw_groups, refuse_pairs_across_games
from analysis.protocol import Protocol, row_game
from analysis.publication import (
    EXPORTED_UNRECORDED,
    MARKER,
    TRAINING,
    TrainingRecord,
    read_record,
    why_partial,
)
from analysis.report import SUBMITTED_FILES, media_of, write_report
from analysis.videos import best_and_median, q_values_for_checkpoint, render_episode
from dqn_core import checkpoint as ck
from dqn_core.run_folder import RunFolder
from jobs.spec import NAME_MAX_CHARS, NAME_PATTERN, ExperimentSpec
from jobs.status import COMPLETE_STATES, process_start_ticks, run_status

log = logging.getLogger(__name__)
EPISODES_MAX_BYTES = 5 * 2**20  # per run: the episodes (with their actions) above this stay out


@dataclass
class Published:
    root: Path
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _copy(src: Path, dest: Path, out: Published) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".tmp-{dest.name}")
    shutil.copyfile(src, tmp)
    tmp.replace(dest)
    out.files.append(dest)


def _copy_table(
    src: Path, dest: Path, table: str, spec: Callable[[], ExperimentSpec], out: Published
) -> None:
    """Copy one table file into the publication in today's schema (``tables.in_current_schema``):
    one written before a column existed gets it from the run's spec (``spec()``: its science's
    digest, its game), every value kept; one in it already is copied byte for byte."""
    rows = pq.read_table(src)
    if rows.schema.remove_metadata().equals(tables.schema_of(table)):
        _copy(src, dest, out)
        return
    run_spec = spec()
    filled = {"spec_digest": run_spec.science_digest(), "game": row_game(run_spec)}
    current = tables.in_current_schema(rows, table, filled, run_spec.science())
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".tmp-{dest.name}")
    pq.write_table(current, tmp, compression="zstd")
    tmp.replace(dest)
    out.files.append(dest)


def _evaluated(results: Path, table: str, spec: ExperimentSpec, protocol: Protocol) -> list[Path]:
    """The run's table files under ``protocol`` that read as Parquet; an unreadable one (0
    bytes, torn, not Parquet) is named in a warning and left out of the publication."""
    part = tables.partition_dir(results, table, spec.name, spec.seed)
    readable = []
    for path in sorted(part.glob(f"ckpt-*-{protocol.protocol_id}.parquet")):
        try:
            pq.read_metadata(path)
        except (OSError, pa.ArrowException) as e:
            log.warning("%s is unreadable (%s): left out", path, e)
            continue
        readable.append(path)
    return readable


def _verified_as_measured(run: RunFolder, step: int, sha256: str) -> ck.Checkpoint | None:
    """The checkpoint at ``step`` if it verifies and holds the weights the rows measured."""
    try:
        c = ck.verify(run.checkpoint_dir(step))
    except ck.CheckpointError:
        return None
    return c if c.manifest["files"]["model.pt"]["sha256"] == sha256 else None


def _exported(run: RunFolder) -> bool:
    """A run folder that make publish exported (weights and spec), never submitted."""
    return not any((run.root / name).exists() for name in SUBMITTED_FILES)


def training_record(run: RunFolder, spec: ExperimentSpec, rows: list[dict[str, Any]]) -> TrainingRecord:
    """How far ``run`` had trained, and which of its committed checkpoints have no row in
    ``rows`` (its summary rows under the protocol being published) with their own weights: a
    row of an older checkpoint at the same step (a run resumed from before it) does not count.
    A run exported by an earlier publish carries the record it was published with."""
    now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    if _exported(run):
        carried = read_record(run.root / TRAINING)
        if carried is not None:
            return carried
    s = run_status(run)
    evaluated = {(r["checkpoint_step"], r["checkpoint_sha256"]) for r in rows}
    committed, missing, unevaluable = 0, [], []
    newest = 0
    for d in ck.committed_dirs(run.checkpoints):
        step = ck.step_of_name(d)
        if step is None:
            continue
        committed += 1
        c, _ = evaluable(spec, d)
        if c is None:
            unevaluable.append(step)
            continue
        newest = max(newest, step)
        if (step, c.manifest["files"]["model.pt"]["sha256"]) not in evaluated:
            missing.append(step)
    if s is None or _exported(run):
        state, target = EXPORTED_UNRECORDED, 0
        error = None
    else:
        state, target, error = s.state, s.total_steps, s.error
        if state == "stopped" and newest >= target:  # at its budget, the ledger's last word a kill
            state = "budget"
    return {
        "state": state,
        "newest_checkpoint_step": newest,
        "target_steps": target,
        "checkpoints_committed": committed,
        "not_evaluated_steps": sorted(missing),
        "unevaluable_steps": sorted(unevaluable),
        "error": error,
        "complete": state in COMPLETE_STATES and newest >= target > 0 and not missing and bool(rows),
        "published_at": now,
    }


@dataclass
class _Planned:
    """One run to publish, read once: what it is, its rows, how far it trained."""

    run: RunFolder
    spec: ExperimentSpec
    summaries: list[Path]
    rows: list[dict[str, Any]]
    record: TrainingRecord


def publish_run(planned: _Planned, results: Path, build: Path, protocol: Protocol, out: Published) -> None:
    """Copy one run's rows into the publication being built in ``build``, export its newest
    evaluated weights with its spec (and variant) and training record, and render its best
    episode and Q-values (Atari runs)."""
    run, spec, summaries, rows, record = (
        planned.run, planned.spec, planned.summaries, planned.rows, planned.record,
    )  # fmt: skip
    for src in summaries:
        dest = tables.partition_dir(build, "summary", spec.name, spec.seed) / src.name
        _copy_table(src, dest, "summary", lambda: spec, out)
    # the newest and the best evaluated checkpoints that still hold the measured weights
    held = {
        r["checkpoint_step"]: c
        for r in rows
        if (c := _verified_as_measured(run, r["checkpoint_step"], r["checkpoint_sha256"]))
    }
    if not held:
        raise LookupError(
            f"{spec.name} seed {spec.seed}: no evaluated checkpoint under {run.checkpoints} still "
            "verifies with the weights it was evaluated with"
        )
    newest = max(held)
    best_row = max(
        (r for r in rows if r["checkpoint_step"] in held),
        key=lambda r: (r["reward_mean"], r["checkpoint_step"]),
    )
    best = best_row["checkpoint_step"]
    _publish_episodes(results, build, spec, protocol, {newest, best}, out)

    if record["complete"] and newest != record["newest_checkpoint_step"]:  # changed since it was read
        raise LookupError(
            f"{spec.name} seed {spec.seed}: its newest checkpoint changed while publishing "
            f"({record['newest_checkpoint_step']:,} read, {newest:,} now verifies); publish again"
        )
    published_run = RunFolder.of(build / "runs", spec.name, spec.seed)
    exported = ck.export_weights(held[newest], published_run.checkpoint_dir(newest))
    _copy(run.spec_path, published_run.spec_path, out)
    if run.variant_path.is_file():  # a sweep's variant: the page groups the sweep by it
        _copy(run.variant_path, published_run.variant_path, out)
    (published_run.root / TRAINING).write_text(json.dumps(record, indent=1) + "\n")
    out.files += [exported.path, published_run.root / TRAINING]

    if spec.env.observation in ("image", "ram"):  # Atari runs: the best episode, seen and its Q-values
        row = best_and_median(results, spec, best, protocol)["best"]
        name = f"best-{spec.name}-seed-{spec.seed}-step-{best:010d}-reward-{row['reward']:.0f}.mp4"
        out.files.append(render_episode(spec, protocol, row, build / "videos" / name))
        weights = ck.load_torch(held[best], "model")
        out.files.append(q_values_for_checkpoint(results, spec, best, protocol, weights, build / "plots"))


def _publish_episodes(
    results: Path, build: Path, spec: ExperimentSpec, protocol: Protocol, kept: set[int], out: Published
) -> None:
    """The run's episode rows: all of them up to ``EPISODES_MAX_BYTES``; above it those of the
    ``kept`` checkpoints alone (the exported weights', the video's: they re-evaluate and replay
    from the publication itself), the others named as left out."""
    episodes = _evaluated(results, "episodes", spec, protocol)
    size = sum(p.stat().st_size for p in episodes)
    names = {tables.file_name(step, protocol.protocol_id) for step in kept}
    chosen = episodes if size <= EPISODES_MAX_BYTES else [p for p in episodes if p.name in names]
    for src in chosen:
        dest = tables.partition_dir(build, "episodes", spec.name, spec.seed) / src.name
        _copy_table(src, dest, "episodes", lambda: spec, out)
    if len(chosen) < len(episodes):
        steps = ", ".join(f"{s:,}" for s in sorted(kept))
        out.notes.append(
            f"{spec.name} seed {spec.seed}: episodes ({size / 2**20:.1f} MiB, over the "
            f"{EPISODES_MAX_BYTES // 2**20} MiB a run may add) of steps {steps} kept, "
            f"{len(episodes) - len(chosen)} other checkpoints' left out (their summary rows are kept)"
        )


def publish(
    runs_root: Path,
    results: Path,
    experiments: list[str],
    out_root: Path,
    protocol: Protocol,
    stat: str = "iqm",
    partial: bool = False,
    keep: list[str] | None = None,
    drop: list[str] | None = None,
    pairs: list[tuple[str, str]] | None = None,
) -> Published:
    """Publish every run of ``experiments`` found under ``runs_root`` and evaluated in
    ``results`` into ``out_root``, built aside and swapped in whole: nothing of an earlier
    publication stays but the experiments ``keep`` names (``["all"]``: every one), and one of
    its experiments neither published again, kept nor named in ``drop`` refuses the publish
    (it may be the only copy left). A run is refused unless it is finished (or at its budget)
    with every committed checkpoint evaluated, or ``partial`` (then it is labelled). Raises
    LookupError (a user's mistake; nothing written) when one has no runs or no evaluations,
    or is refused."""
    runs_root, out_root = runs_root.resolve(), out_root.resolve()
    exported = out_root / "runs"
    if exported == runs_root or runs_root in exported.parents or exported in runs_root.parents:
        raise LookupError(f"PUBLISHED={out_root} would put its runs/ in or over RUNS={runs_root}")
    refuse_foreign_target(out_root, runs_root, results.resolve())
    if pairs:  # before anything is copied: compare would refuse them in the build
        summary = tables.read(results, "summary", protocol.protocol_id)
        rows = zip(summary["experiment"].to_pylist(), summary["game"].to_pylist(), strict=True)
        try:
            refuse_pairs_across_games(dict(rows), pairs)
        except PairsAcrossGames as e:
            raise LookupError(f"{e}; nothing was touched") from None
    out_root.parent.mkdir(parents=True, exist_ok=True)
    # one publish beside another at a time (the folder holding PUBLISHED, locked, writes nothing):
    # two would build aside and swap over each other
    fd = os.open(out_root.parent, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise LookupError(
                f"another make publish beside PUBLISHED={out_root} is running; try again after it"
            ) from None
        except OSError as e:  # a file system without locks (some NFS): go on, unguarded
            log.warning(
                "cannot lock %s (%s): two publishes at once would not be kept apart", out_root.parent, e
            )
        orphans = sorted(out_root.parent.glob(f".old-{out_root.name}-*"))
        if orphans and not out_root.exists():
            raise LookupError(
                f"PUBLISHED={out_root} is missing and {orphans[0]} holds the publication a killed publish "
                f"moved aside: rename it back to {out_root.name} (or remove it), then publish again"
            )
        if orphans:  # killed after its swap, while it removed the earlier publication
            raise LookupError(
                f"{orphans[0]} beside PUBLISHED={out_root} holds the earlier publication that a killed "
                f"publish had replaced with {out_root.name} and was removing (it may be part of it): keep "
                f"one of the two, removing {orphans[0].name} (rm -r) or putting it back in place of "
                f"{out_root.name}, then publish again; nothing was touched"
            )
        earlier = _earlier(out_root)
        kept = kept_experiments(out_root, earlier, experiments, keep or [], drop or [], protocol)
        plan, left_out = _plan(runs_root, results, experiments, protocol, partial)
        published = list(dict.fromkeys(p.spec.name for p in plan))
        there = _experiments_of(earlier)
        emptied = [e for e in experiments if e in there and e not in published and e not in (drop or [])]
        if emptied:
            raise LookupError(
                f"nothing of {', '.join(emptied)} is evaluated now, and the publication at {out_root} holds "
                "it: publishing would delete it. KEEP keeps it as it is (and leave it out of EXPS), "
                "DROP deletes it; nothing was touched"
            )
        partial_runs = [
            {"experiment": p.spec.name, "seed": p.spec.seed, "why": why_partial(p.record)}
            for p in plan
            if not p.record["complete"]
        ]
        partial_runs += left_out
        partial_runs += [e for e in _partial_entries(earlier) if e["experiment"] in kept]
        order = publication_order(there, published, kept)
        unknown = sorted({e for pair in pairs or [] for e in pair} - set(order))
        if unknown:
            raise LookupError(
                f"PAIRS names {', '.join(unknown)}, not in this publication ({', '.join(order)}); nothing "
                "was touched"
            )
        if not partial:
            refuse_unfinished_searches(runs_root, [p.run for p in plan])
        cleaned = clean_dead_builds(out_root)
        done = _build_and_swap(
            plan, results, published, kept, order, out_root, protocol, stat, partial_runs, left_out, pairs,
            runs_root,
        )  # fmt: skip
        done.notes += cleaned
        return done
    finally:
        os.close(fd)  # and with it the lock


def publication_order(there: list[str], published: list[str], kept: list[str]) -> list[str]:
    """The experiments of a publication in the order its tables take: the earlier one's that
    stay (kept or published again) in its order, then the new ones (each once): a sweep
    published beside earlier experiments comes after them, so the earlier tables' columns keep
    their order (the budgets are every experiment's checkpoints, whatever the order)."""
    staying = [e for e in dict.fromkeys(there) if e in kept or e in published]
    return staying + [e for e in dict.fromkeys(published + kept) if e not in staying]


def _build_and_swap(
    plan: list[_Planned],
    results: Path,
    published: list[str],
    kept: list[str],
    order: list[str],
    out_root: Path,
    protocol: Protocol,
    stat: str,
    partial_runs: list[dict[str, Any]],
    left_out: list[dict[str, Any]],
    pairs: list[tuple[str, str]] | None = None,
    runs_root: Path | None = None,
) -> Published:
    build = out_root.with_name(f".tmp-{out_root.name}-{os.getpid()}")
    old = out_root.with_name(f".old-{out_root.name}-{os.getpid()}")
    shutil.rmtree(build, ignore_errors=True)
    try:
        build.mkdir()
        builder = {"pid": os.getpid(), "start_ticks": process_start_ticks(os.getpid())}
        (build / BUILDER).write_text(json.dumps(builder) + "\n")  # whose build: clean_dead_builds
        out = _publish_into(
            plan, results, published, kept, order, out_root, build, protocol, stat, partial_runs, pairs,
            runs_root,
        )  # fmt: skip
        out.notes += [f"{e['experiment']} seed {e['seed']}: {e['why']}" for e in left_out]
        marker = {
            "kind": "publication",
            "experiments": order,
            "protocol_id": protocol.protocol_id,
            "partial": partial_runs,  # runs published before they finished (PARTIAL=1), and why
            "kept": kept,
        }
        if pairs is not None:  # PAIRS, which make report over the publication lists again
            marker["pairs"] = [list(p) for p in pairs]
        (build / MARKER).write_text(json.dumps(marker, indent=1) + "\n")
        (build / BUILDER).unlink()
        if out_root.exists():
            out_root.rename(old)
        build.rename(out_root)
    except BaseException:
        if old.exists() and not out_root.exists():
            old.rename(out_root)  # the earlier publication back in its place
        shutil.rmtree(build, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
    out.root = out_root
    out.files = [out_root / f.relative_to(build) for f in out.files]
    return out


BUILDER = ".builder.json"  # in a publication being built: the PID and start time building it


def clean_dead_builds(out_root: Path) -> list[str]:
    """Remove the build folders (``.tmp-<name>-<pid>`` beside ``out_root``) of publishes that
    died (``kill -9``) before their swap: those whose process is gone, or whose PID now names
    another process (its start time is not the one the build recorded). One whose process
    still runs is left, with a warning. Returns a note for each one removed."""
    notes = []
    for tmp in sorted(out_root.parent.glob(f".tmp-{out_root.name}-*")):
        pid = tmp.name.removeprefix(f".tmp-{out_root.name}-")
        if not (pid.isascii() and pid.isdigit()) or not tmp.is_dir() or int(pid) == os.getpid():
            continue  # another PUBLISHED's (``<name>-x``), or not a build folder
        try:
            recorded = json.loads((tmp / BUILDER).read_text()).get("start_ticks")
        except (OSError, ValueError, AttributeError):
            recorded = None  # killed before it wrote its record (or built before records)
        ticks = process_start_ticks(int(pid))
        if ticks is not None and recorded in (None, ticks):
            log.warning("%s: the publish building it (pid %s) still runs; left as it is", tmp, pid)
            continue
        shutil.rmtree(tmp)
        notes.append(f"removed {tmp.name}, the build folder of a publish that died (pid {pid})")
    return notes


def refuse_foreign_target(out_root: Path, runs_root: Path, results: Path) -> None:
    """LookupError unless ``out_root`` is absent, an empty folder, or a publication of ours
    (it holds :data:`MARKER`) with neither RUNS nor RESULTS inside it: publish replaces the
    folder whole, so anything else in it would be deleted."""
    for name, root in (("RUNS", runs_root), ("RESULTS", results)):
        if root == out_root or out_root in root.parents:
            raise LookupError(
                f"PUBLISHED={out_root} contains {name}={root}: publishing replaces that folder whole; "
                "choose a PUBLISHED outside it (default results/published)"
            )
    if not out_root.exists() and not out_root.is_symlink():
        return
    if not out_root.is_dir() or out_root.is_symlink():
        raise LookupError(f"PUBLISHED={out_root} is not a folder (a file or a link): nothing touched")
    if (out_root / MARKER).is_file() or not any(out_root.iterdir()):
        return
    raise LookupError(
        f"PUBLISHED={out_root} holds files that make publish did not write (no {MARKER}); publishing "
        "replaces the folder whole, so it is refused and nothing was touched: name a new or empty "
        "folder, or an earlier publication"
    )


def _plan(
    runs_root: Path, results: Path, experiments: list[str], protocol: Protocol, partial: bool
) -> tuple[list[_Planned], list[dict[str, Any]]]:
    """Every run to publish, read once and checked before anything is built: all of them
    complete, or ``partial``; then a run with nothing evaluated (or an unreadable spec) is left
    out, and the second list names each (an experiment with none left is not published)."""
    plan: list[_Planned] = []
    refused: list[str] = []
    left_out: list[dict[str, Any]] = []
    for experiment in experiments:
        runs = runs_of(runs_root, experiment, None)
        if not runs:
            raise LookupError(f"no runs of {experiment!r} under {runs_root}")
        for run in runs:
            try:
                spec = spec_of(run)
            except UnreadableSpec as e:
                refused.append(str(e))
                left_out.append({"experiment": experiment, "seed": run.seed, "why": f"left out: {e}"})
                continue
            summaries = _evaluated(results, "summary", spec, protocol)
            rows = pq.read_table(summaries).to_pylist() if summaries else []
            record = training_record(run, spec, rows)
            if not rows:
                why = why_partial(record, evaluated_any=False)
                refused.append(f"{spec.name} seed {spec.seed}: {why}")
                left_out.append({"experiment": spec.name, "seed": spec.seed, "why": f"left out: {why}"})
                continue
            if not record["complete"]:
                refused.append(f"{spec.name} seed {spec.seed}: {why_partial(record)}")
            plan.append(_Planned(run, spec, summaries, rows, record))
    if refused and not partial:
        raise LookupError(
            f"{len(refused)} run(s) not finished or not fully evaluated, so nothing was published "
            "(let training and its evaluation finish: make status; or PARTIAL=1 publishes them "
            "labelled partial): " + "; ".join(refused)
        )
    if not plan:
        raise LookupError(
            f"nothing evaluated under {results} for {', '.join(experiments)}; run make analyze first"
        )
    return plan, left_out


def _earlier(out_root: Path) -> dict[str, Any]:
    """The mark of the publication at ``out_root`` ({} when there is none). LookupError when
    it is there but unreadable: what the publication holds is then unknown, so nothing in it
    may be replaced."""
    path = out_root / MARKER
    if not path.exists():
        return {}
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        value = e
    if not isinstance(value, dict):
        raise LookupError(
            f"{path} is unreadable or not a publication's mark, so what the folder holds is unknown and "
            "nothing was touched: restore it, or publish into a new folder"
        )
    return value


def _experiments_of(marker: dict[str, Any]) -> list[str]:
    """The experiments a publication's mark lists (none when it lists none, or not as names)."""
    listed = marker.get("experiments")
    return [e for e in listed if isinstance(e, str)] if isinstance(listed, list) else []


def _partial_entries(marker: dict[str, Any]) -> list[dict[str, Any]]:
    entries = marker.get("partial")
    if not isinstance(entries, list):
        return []
    return [e for e in entries if isinstance(e, dict) and isinstance(e.get("experiment"), str)]


def kept_experiments(
    out_root: Path,
    earlier: dict[str, Any],
    experiments: list[str],
    keep: list[str],
    drop: list[str],
    protocol: Protocol,
) -> list[str]:
    """The experiments of the earlier publication (``earlier``, its mark) that ``keep`` names
    (``all``: every one not published again now), checked: LookupError when one is not in it,
    is also published from RUNS, or was evaluated under another protocol (its rows would not
    compare), and when one of it would be lost unnamed (neither published, kept nor dropped)."""
    there = _experiments_of(earlier)
    for name, names in (("KEEP", keep), ("DROP", drop)):
        unknown = [e for e in names if e != "all" and e not in there]
        if unknown:
            raise LookupError(
                f"{name}: not in the publication at {out_root}: {', '.join(unknown)}; "
                f"it holds: {', '.join(there) or 'nothing (no earlier publication)'}"
            )
        both = [e for e in names if e in experiments]
        if both:
            raise LookupError(f"{name}: {', '.join(both)} also published now from RUNS: name each once")
    both = [e for e in keep if e in drop]
    if both:
        raise LookupError(f"KEEP and DROP both name {', '.join(both)}")
    if keep == ["all"]:
        kept = [e for e in there if e not in experiments and e not in drop]
    else:
        kept = list(dict.fromkeys(keep))
    lost = [e for e in there if e not in experiments and e not in kept and e not in drop]
    if lost and drop != ["all"]:
        raise LookupError(
            f"the publication at {out_root} holds {', '.join(lost)}, not named now: publishing replaces "
            "the folder whole, so they would be deleted (their run folders may be gone). KEEP=all keeps "
            "them as they are; DROP='...' (or DROP=all) deletes them. Nothing was touched"
        )
    if kept and earlier.get("protocol_id") != protocol.protocol_id:
        raise LookupError(
            f"KEEP: the publication at {out_root} was evaluated under protocol {earlier.get('protocol_id')}, "
            f"this one under {protocol.protocol_id} (EPISODES, MAX_EPISODE_STEPS): its rows would not compare"
        )
    return kept


def _carry(earlier: Path, build: Path, experiment: str, out: Published) -> None:
    """Copy one experiment of an earlier publication into the one being built, unchanged: its
    summary and episode rows, its exported runs, its learning curves, Q-value plots and each
    run's best-episode video (what the page shows of it)."""
    rel = f"runs/{experiment}"
    if (earlier / rel).is_dir():
        # .verified.json: status's cache of one folder's file signatures, stale in a copy
        skip = shutil.ignore_patterns(".verified.json", ".tmp-*")
        shutil.copytree(earlier / rel, build / rel, copy_function=shutil.copyfile, ignore=skip)
        out.files += [p for p in (build / rel).rglob("*") if p.is_file()]
    for table in ("summary", "episodes"):  # its rows, in today's schema (tables.in_current_schema)
        for src in _table_files(earlier, table, experiment):
            dest = build / src.relative_to(earlier)
            if src.suffix != ".parquet" or src.name.startswith("."):
                _copy(src, dest, out)  # set aside (.stale-*): no reader takes it
                continue
            _copy_table(src, dest, table, lambda src=src: _spec_of_row_file(earlier, src), out)
    media = media_of(earlier, experiment)
    for rel in [*media.curves, *media.q_values, *media.videos]:
        _copy(earlier / rel, build / rel, out)
    out.notes.append(f"{experiment}: kept from the earlier publication as it was")


SEARCH_RECORD = ("search.json", "sweep.json", "journal.log", "trials", "decisions")


def searches_of(runs: list[RunFolder]) -> list[str]:
    """The searches ``runs`` are trials of (their ``variant.json`` names one; a name that is
    not a valid one, such as a path, is no search)."""
    names = set()
    for run in runs:
        try:
            name = json.loads(run.variant_path.read_text()).get("search")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(name, str) and re.fullmatch(NAME_PATTERN, name) and len(name) <= NAME_MAX_CHARS:
            names.add(name)
    return sorted(names)


def _search_config(runs_root: Path, name: str):
    from jobs import search
    from jobs.catalogue import SpecError

    folder = search.folder_of(runs_root, name)
    try:
        return folder, search.read_config(folder)
    except SpecError as e:
        raise LookupError(f"search {name}: {e}; nothing was touched") from None


def refuse_unfinished_searches(runs_root: Path, runs: list[RunFolder]) -> None:
    """A search is published decided or not at all (``PARTIAL=1`` publishes it as it stands):
    its best configuration is the best of every trial only once each trial is decided."""
    from jobs import search

    for name in searches_of(runs):
        folder, cfg = _search_config(runs_root, name)
        if cfg is not None and not search.finished(folder, cfg):
            decided = sum(t["state"] in search.FINAL_STATES for t in search.all_trials(folder))
            raise LookupError(
                f"search {name} is not finished ({decided} of {cfg.trials} trials decided): its trials "
                f"publish once it is (make status SEARCH={name}), or PARTIAL=1 publishes it as it stands; "
                "nothing was touched"
            )


def _carry_searches(
    build: Path, runs_root: Path | None, earlier: Path, planned: list[str], out: Published
) -> None:
    """The record of each search a published run is a trial of (its search.json, trials,
    decisions and Optuna journal) into the publication's ``runs/``: from the run root for a
    search whose runs are published now (refused there unless finished), from the earlier
    publication for one only kept (as it was published). Each trial's record gets the agent
    steps its runs trained (``steps_trained``, read in the run root), so the page over the
    publication says what was spent, trials published or not."""
    from jobs import search

    published = [RunFolder(p.parent) for p in (build / "runs").glob("*/seed-*/variant.json")]
    for name in searches_of(published):
        root = runs_root if name in planned and runs_root is not None else earlier / "runs"
        source = root / name
        if not (source / "search.json").is_file():
            out.notes.append(f"search {name}: no record under {root}: its section is left out")
            continue
        dest = build / "runs" / name
        for item in SEARCH_RECORD:
            src = source / item
            if src.is_dir():
                skip = shutil.ignore_patterns(".*")
                shutil.copytree(src, dest / item, copy_function=shutil.copyfile, ignore=skip)
                out.files += [p for p in (dest / item).rglob("*") if p.is_file()]
            elif src.is_file():
                _copy(src, dest / item, out)
        if root is not runs_root:
            continue  # kept: its steps as they were published
        _, cfg = _search_config(runs_root, name)
        backend = search.Runs(runs_root)
        for trial in search.all_trials(dest) if cfg is not None else []:
            trial["steps_trained"] = backend.steps(cfg, trial)
            search.write_trial(dest, trial)


def _table_files(root: Path, table: str, experiment: str) -> list[Path]:
    """The files of one experiment's partitions of ``table`` under ``root`` (not ``.tmp-*``)."""
    base = root / table / f"experiment={experiment}"
    found = base.rglob("*") if base.is_dir() else []
    return sorted(p for p in found if p.is_file() and not p.name.startswith(".tmp-"))


def _spec_of_row_file(root: Path, path: Path) -> ExperimentSpec:
    """The spec of the run a table file of the publication at ``root`` holds rows of: its
    exported run folder's ``spec.json`` (``runs/<experiment>/seed-<n>/``)."""
    seed_part, exp_part = path.parent.name, path.parent.parent.name
    experiment, seed = exp_part.removeprefix("experiment="), int(seed_part.removeprefix("seed="))
    run = RunFolder.of(root / "runs", experiment, seed)
    try:
        return spec_of(run)
    except UnreadableSpec as e:
        raise LookupError(
            f"{path} was written before the spec_digest and game columns, and its run's spec is not "
            f"there to fill them from: {e}"
        ) from None


def migrate_tables(root: Path) -> list[Path]:
    """Rewrite, in place, every table file of the publication at ``root`` that is not in
    today's schema (``tables.in_current_schema``, from its exported runs' ``spec.json``), as a
    publish now writes them; every value kept. Returns the files rewritten."""
    done = []
    for table in ("summary", "episodes"):
        for src in sorted((root / table).glob("experiment=*/seed=*/ckpt-*.parquet")):
            rows = pq.read_table(src)
            if rows.schema.remove_metadata().equals(tables.schema_of(table)):
                continue
            spec = _spec_of_row_file(root, src)
            filled = {"spec_digest": spec.science_digest(), "game": row_game(spec)}
            tmp = src.with_name(f".tmp-{src.name}")
            current = tables.in_current_schema(rows, table, filled, spec.science())
            pq.write_table(current, tmp, compression="zstd")
            tmp.replace(src)
            done.append(src)
    return done


def _publish_into(
    plan: list[_Planned],
    results: Path,
    published: list[str],
    kept: list[str],
    everything: list[str],
    earlier: Path,
    build: Path,
    protocol: Protocol,
    stat: str,
    partial_runs: list[dict[str, Any]],
    pairs: list[tuple[str, str]] | None = None,
    runs_root: Path | None = None,
) -> Published:
    """Build the publication in ``build``: the runs of ``plan``, the experiments ``kept`` from
    the one at ``earlier`` (and the record of each search their runs are trials of), then the
    tables, plots and page over ``everything`` (in that order)."""
    out = Published(build)
    for planned in plan:
        publish_run(planned, results, build, protocol, out)
        if not planned.record["complete"]:
            why = why_partial(planned.record)
            out.notes.append(f"{planned.spec.name} seed {planned.spec.seed}: published as PARTIAL: {why}")
    for experiment in kept:
        _carry(earlier, build, experiment, out)
    _carry_searches(build, runs_root, earlier, searches_of([p.run for p in plan]), out)
    summary = tables.read(build, "summary", protocol.protocol_id)
    science.refuse_mixed(summary, everything, build)
    for experiment in published:
        mine = summary.filter(pc.equal(summary["experiment"], experiment))
        out.files += plots.learning_curves(mine, experiment, build / "plots")
    for by in BUDGETS:
        compare(build, everything, by, protocol.protocol_id, stat=stat, pairs=pairs)
    listed = set(out.files)  # and compare's plots: aggregates, profiles, the profile over games
    out.files += sorted(p for p in (build / "plots").glob("*.png") if p not in listed)
    for group in raw_groups(summary, everything):  # a game's own: raw points of two share no axis
        for by in plots.X_AXES:
            out.files.append(plots.comparison_curves(summary, group, by, build / "plots"))
    out.files += sorted((build / "compare").glob("*"))
    out.files.append(write_report(build, build / "runs", everything, partial_runs=partial_runs))
    return out
