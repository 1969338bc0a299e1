"""Gather what a reproduction publishes into one folder that is itself a RESULTS root.

From evaluated runs: the summary Parquet (the episodes too while they stay small), the compare
tables by lives and by steps, the learning and comparison curves, the Q-value plot and the MP4
of the best episode of each run's best checkpoint, and each run's newest evaluated weights as a
checkpoint folder under ``runs/`` (so ``make analyze RUNS=<out>/runs RESULTS=<out>`` or one's
own loop can re-evaluate them). Nothing is evaluated here: what is copied is what
``make analyze`` measured.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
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


def publish_run(run: RunFolder, results: Path, out_root: Path, protocol: Protocol, out: Published) -> None:
    spec = ExperimentSpec.model_validate(json.loads(run.spec_path.read_text()))
    summaries = _evaluated(results, "summary", spec, protocol)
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
    rows = pq.read_table(summaries).to_pylist()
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
    out.files.append(exported.path)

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
) -> Published:
    """Publish every run of ``experiments`` found under ``runs_root`` and evaluated in
    ``results`` into ``out_root``, built aside and swapped in whole (nothing of an earlier
    publication stays: no other protocol's rows, no experiment left out this time). Raises
    LookupError (a user's mistake) when one has no runs or no evaluations."""
    runs_root, out_root = runs_root.resolve(), out_root.resolve()
    exported = out_root / "runs"
    if exported == runs_root or runs_root in exported.parents or exported in runs_root.parents:
        raise LookupError(f"PUBLISHED={out_root} would put its runs/ in or over RUNS={runs_root}")
    refuse_foreign_target(out_root, runs_root, results.resolve())
    build = out_root.with_name(f".tmp-{out_root.name}-{os.getpid()}")
    shutil.rmtree(build, ignore_errors=True)
    try:
        out = _publish_into(runs_root, results, experiments, build, protocol, stat)
        marker = {"kind": "publication", "experiments": experiments, "protocol_id": protocol.protocol_id}
        (build / MARKER).write_text(json.dumps(marker) + "\n")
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


def _publish_into(
    runs_root: Path, results: Path, experiments: list[str], out_root: Path, protocol: Protocol, stat: str
) -> Published:
    out = Published(out_root)
    for experiment in experiments:
        runs = runs_of(runs_root, experiment, None)
        if not runs:
            raise LookupError(f"no runs of {experiment!r} under {runs_root}")
        for run in runs:
            publish_run(run, results, out_root, protocol, out)
    summary = tables.read(out_root, "summary", protocol.protocol_id)
    science.refuse_mixed(summary, experiments, out_root)
    for experiment in experiments:
        mine = summary.filter(pc.equal(summary["experiment"], experiment))
        out.files += plots.learning_curves(mine, experiment, out_root / "plots")
    for by in BUDGETS:
        compare(out_root, experiments, by, protocol.protocol_id, stat=stat)
    for by in plots.X_AXES:
        out.files.append(plots.comparison_curves(summary, experiments, by, out_root / "plots"))
    out.files += sorted((out_root / "compare").glob("*"))
    from analysis.report import write_report  # the publication's one page: report/index.html

    out.files.append(write_report(out_root, out_root / "runs", experiments))
    return out
