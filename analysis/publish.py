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

import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from analysis import plots, science, tables
from analysis.analyze import runs_of
from analysis.compare import BUDGETS, compare
from analysis.protocol import Protocol
from analysis.videos import best_and_median, q_values_for_checkpoint, render_episode
from dqn_core import checkpoint as ck
from dqn_core.envs import ACTION_NAMES
from dqn_core.run_folder import RunFolder
from jobs.spec import ExperimentSpec

log = logging.getLogger(__name__)
EPISODES_MAX_BYTES = 5 * 2**20  # per run: the episodes (with their actions) above this stay out
# Written into every publication: the mark that lets a later publish replace the folder. A folder
# without it is someone else's (run folders, tables, notes) and is never replaced.
MARKER = ".publication.json"
# In each published run folder: how far the run had trained, and what of it was evaluated, when
# it was published (the report's run table reads it).
TRAINING = "training.json"
COMPLETE_STATES = ("finished", "budget")  # jobs.status: trained to total_steps or to budget_steps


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


def training_record(run: RunFolder, evaluated_steps: set[int]) -> dict[str, object]:
    """How far ``run`` had trained and which of its committed checkpoints are not evaluated
    (``evaluated_steps``: those with summary rows under the protocol being published). A run
    exported by an earlier publish carries the record it was published with."""
    from jobs.status import run_status  # the run folder's truth, as make status reads it

    earlier = run.root / TRAINING
    if earlier.is_file() and not (run.root / "job.json").exists():
        try:
            record = json.loads(earlier.read_text())
        except (OSError, ValueError):
            record = None
        if isinstance(record, dict) and isinstance(record.get("complete"), bool):
            return record
    s = run_status(run)
    committed = {step for d in ck.committed_dirs(run.checkpoints) if (step := ck.step_of_name(d)) is not None}
    missing = sorted(committed - evaluated_steps)
    state = s.state if s is not None else "unreadable"
    return {
        "state": state,
        "trained_steps": (s.newest_checkpoint or 0) if s is not None else 0,
        "target_steps": s.total_steps if s is not None else 0,
        "checkpoints_committed": len(committed),
        "not_evaluated_steps": missing,
        "complete": state in COMPLETE_STATES and not missing,
        "published_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def why_partial(record: dict[str, object]) -> str:
    """One line: what makes a run's record partial."""
    parts = []
    if record.get("state") not in COMPLETE_STATES:
        parts.append(
            f"{record.get('state')}, {record.get('trained_steps'):,} of {record.get('target_steps'):,} steps"
        )
    missing = record.get("not_evaluated_steps") or []
    if missing:
        steps = ", ".join(f"{m:,}" for m in missing[:6]) + (" ..." if len(missing) > 6 else "")  # type: ignore[index]
        parts.append(f"checkpoint(s) {steps} not evaluated")
    return "; ".join(parts)


def _rows(run: RunFolder, results: Path, protocol: Protocol) -> tuple[ExperimentSpec, list[Path], list[dict]]:
    spec = ExperimentSpec.model_validate(json.loads(run.spec_path.read_text()))
    summaries = _evaluated(results, "summary", spec, protocol)
    return spec, summaries, pq.read_table(summaries).to_pylist() if summaries else []


def publish_run(
    run: RunFolder,
    results: Path,
    out_root: Path,
    protocol: Protocol,
    out: Published,
    record: dict[str, object],
) -> None:
    spec, summaries, rows = _rows(run, results, protocol)
    if not summaries:
        raise LookupError(
            f"{spec.name} seed {spec.seed}: nothing evaluated under {results} with this protocol; "
            "run make analyze first"
        )
    for src in summaries:
        _copy(src, tables.partition_dir(out_root, "summary", spec.name, spec.seed) / src.name, out)
    episodes = _evaluated(results, "episodes", spec, protocol)
    size = sum(p.stat().st_size for p in episodes)
    if size <= EPISODES_MAX_BYTES:
        for src in episodes:
            _copy(src, tables.partition_dir(out_root, "episodes", spec.name, spec.seed) / src.name, out)
    else:
        out.notes.append(f"{spec.name} seed {spec.seed}: episodes ({size / 2**20:.1f} MiB) left out")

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

    published_run = RunFolder.of(out_root / "runs", spec.name, spec.seed)
    exported = ck.export_weights(held[newest], published_run.checkpoint_dir(newest))
    _copy(run.spec_path, published_run.spec_path, out)
    if run.variant_path.is_file():  # a sweep's variant: the page groups the sweep by it
        _copy(run.variant_path, published_run.variant_path, out)
    (published_run.root / TRAINING).write_text(json.dumps(record, indent=1) + "\n")
    out.files += [exported.path, published_run.root / TRAINING]

    if spec.env.observation in ACTION_NAMES:  # Atari runs: the best episode, seen and its Q-values
        row = best_and_median(results, spec, best, protocol)["best"]
        name = f"best-{spec.name}-seed-{spec.seed}-step-{best:010d}-reward-{row['reward']:.0f}.mp4"
        out.files.append(render_episode(spec, protocol, row, out_root / "videos" / name))
        weights = ck.load_torch(held[best], "model")
        out.files.append(q_values_for_checkpoint(results, spec, best, protocol, weights, out_root / "plots"))


def publish(
    runs_root: Path,
    results: Path,
    experiments: list[str],
    out_root: Path,
    protocol: Protocol,
    stat: str = "iqm",
    partial: bool = False,
    keep: list[str] | None = None,
) -> Published:
    """Publish every run of ``experiments`` found under ``runs_root`` and evaluated in
    ``results`` into ``out_root``, built aside and swapped in whole (nothing of an earlier
    publication stays but the experiments named in ``keep``: no other protocol's rows, no
    experiment left out this time). A run that is not finished (or at its budget) with every
    committed checkpoint evaluated is refused unless ``partial``. Raises LookupError (a user's
    mistake; nothing written) when one has no runs or no evaluations, or is refused."""
    runs_root, out_root = runs_root.resolve(), out_root.resolve()
    exported = out_root / "runs"
    if exported == runs_root or runs_root in exported.parents or exported in runs_root.parents:
        raise LookupError(f"PUBLISHED={out_root} would put its runs/ in or over RUNS={runs_root}")
    refuse_foreign_target(out_root, runs_root, results.resolve())
    kept = kept_experiments(out_root, experiments, keep or [], protocol)
    plan, left_out = _plan(runs_root, results, experiments, protocol, partial)
    build = out_root.with_name(f".tmp-{out_root.name}-{os.getpid()}")
    shutil.rmtree(build, ignore_errors=True)
    partial_runs = [
        f"{run.experiment} seed {run.seed}: {why_partial(r)}" for run, r in plan if not r["complete"]
    ]
    partial_runs += left_out
    try:
        out = _publish_into(plan, results, experiments, kept, out_root, build, protocol, stat, partial_runs)
        out.notes += left_out
        marker = {
            "kind": "publication",
            "experiments": experiments + kept,
            "protocol_id": protocol.protocol_id,
            "partial": partial_runs,  # runs published before they finished (PARTIAL=1), and why
            "kept": kept,
        }
        (build / MARKER).write_text(json.dumps(marker, indent=1) + "\n")
        old = out_root.with_name(f".old-{out_root.name}-{os.getpid()}")
        if out_root.exists():
            out_root.rename(old)
        build.rename(out_root)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(build, ignore_errors=True)
        raise
    out.root = out_root
    out.files = [out_root / f.relative_to(build) for f in out.files]
    return out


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
) -> tuple[list[tuple[RunFolder, dict[str, object]]], list[str]]:
    """Every run to publish with its training record, checked before anything is built: all
    of them complete, or ``partial`` (then a run with nothing evaluated is left out: the
    second list names them)."""
    plan, refused = [], []
    left_out = []
    for experiment in experiments:
        runs = runs_of(runs_root, experiment, None)
        if not runs:
            raise LookupError(f"no runs of {experiment!r} under {runs_root}")
        for run in runs:
            spec, summaries, rows = _rows(run, results, protocol)
            if not summaries and not partial:
                raise LookupError(
                    f"{spec.name} seed {spec.seed}: nothing evaluated under {results} with this protocol; "
                    "run make analyze first"
                )
            record = training_record(run, {int(r["checkpoint_step"]) for r in rows})
            if not summaries:
                left_out.append(
                    f"{spec.name} seed {spec.seed}: {record['state']}, nothing evaluated: left out"
                )
                continue
            if not record["complete"]:
                refused.append(f"{spec.name} seed {spec.seed}: {why_partial(record)}")
            plan.append((run, record))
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


def kept_experiments(
    out_root: Path, experiments: list[str], keep: list[str], protocol: Protocol
) -> list[str]:
    """The experiments of the earlier publication at ``out_root`` that ``keep`` names (``all``:
    every one not published again now), checked: LookupError when there is no earlier
    publication, one is not in it or is also published from RUNS, or it was evaluated under
    another protocol (their rows would not compare)."""
    if not keep:
        return []
    try:
        earlier = json.loads((out_root / MARKER).read_text())
    except (OSError, ValueError):
        raise LookupError(f"KEEP needs an earlier publication at PUBLISHED={out_root} (none there)") from None
    there = [e for e in earlier.get("experiments", []) if isinstance(e, str)]
    if earlier.get("protocol_id") != protocol.protocol_id:
        raise LookupError(
            f"KEEP: the publication at {out_root} was evaluated under protocol {earlier.get('protocol_id')}, "
            f"this one under {protocol.protocol_id} (EPISODES, MAX_EPISODE_STEPS): its rows would not compare"
        )
    if keep == ["all"]:
        return [e for e in there if e not in experiments]
    unknown = [e for e in keep if e not in there]
    if unknown:
        raise LookupError(
            f"KEEP: not in the publication at {out_root}: {', '.join(unknown)}; "
            f"it holds: {', '.join(there) or 'none'}"
        )
    both = [e for e in keep if e in experiments]
    if both:
        raise LookupError(f"KEEP: {', '.join(both)} also published now from RUNS: name each once")
    return list(dict.fromkeys(keep))


def _carry(earlier: Path, build: Path, experiment: str, out: Published) -> None:
    """Copy one experiment of an earlier publication into the one being built, unchanged: its
    summary and episode rows, its exported runs, its learning curves, Q-value plots and videos."""
    from analysis.report import media_of

    for rel in (
        f"summary/experiment={experiment}",
        f"episodes/experiment={experiment}",
        f"runs/{experiment}",
    ):
        if (earlier / rel).is_dir():
            # .verified.json: status's cache of one folder's file signatures, stale in a copy
            skip = shutil.ignore_patterns(".verified.json", ".tmp-*")
            shutil.copytree(earlier / rel, build / rel, copy_function=shutil.copyfile, ignore=skip)
            out.files += [p for p in (build / rel).rglob("*") if p.is_file()]
    media = media_of(earlier, experiment)
    for rel in [*media.curves, *media.q_values, *media.videos]:
        _copy(earlier / rel, build / rel, out)
    out.notes.append(f"{experiment}: kept from the earlier publication as it was")


def _publish_into(
    plan: list[tuple[RunFolder, dict[str, object]]],
    results: Path,
    experiments: list[str],
    kept: list[str],
    earlier: Path,
    out_root: Path,
    protocol: Protocol,
    stat: str,
    partial_runs: list[str],
) -> Published:
    out = Published(out_root)
    for run, record in plan:
        publish_run(run, results, out_root, protocol, out, record)
        if not record["complete"]:
            out.notes.append(f"{run.experiment} seed {run.seed}: published as PARTIAL: {why_partial(record)}")
    for experiment in kept:
        _carry(earlier, out_root, experiment, out)
    everything = experiments + kept
    summary = tables.read(out_root, "summary", protocol.protocol_id)
    science.refuse_mixed(summary, everything, out_root)
    for experiment in experiments:
        mine = summary.filter(pc.equal(summary["experiment"], experiment))
        out.files += plots.learning_curves(mine, experiment, out_root / "plots")
    for by in BUDGETS:
        compare(out_root, everything, by, protocol.protocol_id, stat=stat)
    for by in plots.X_AXES:
        out.files.append(plots.comparison_curves(summary, everything, by, out_root / "plots"))
    out.files += sorted((out_root / "compare").glob("*"))
    from analysis.report import write_report  # the publication's one page: report/index.html

    out.files.append(write_report(out_root, out_root / "runs", everything, partial_runs=partial_runs))
    return out
