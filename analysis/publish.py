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
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq

from analysis import plots, tables
from analysis.analyze import runs_of
from analysis.compare import BUDGETS, compare
from analysis.protocol import Protocol
from analysis.videos import best_and_median, q_values_for_checkpoint, render_episode
from dqn_core import checkpoint as ck
from dqn_core.envs import ACTION_NAMES
from dqn_core.run_folder import RunFolder
from jobs.spec import ExperimentSpec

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


def _evaluated(results: Path, table: str, spec: ExperimentSpec, protocol: Protocol) -> list[Path]:
    part = tables.partition_dir(results, table, spec.name, spec.seed)
    return sorted(part.glob(f"ckpt-*-{protocol.protocol_id}.parquet"))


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

    summary = pq.read_table(summaries)
    rows = summary.to_pylist()
    newest = max(r["checkpoint_step"] for r in rows)
    best = max(rows, key=lambda r: (r["reward_mean"], r["checkpoint_step"]))["checkpoint_step"]

    # the newest evaluated weights, as the checkpoint the summary rows name (same sha256)
    ckpt = ck.verify(run.checkpoint_dir(newest))
    published_run = RunFolder.of(out_root / "runs", spec.name, spec.seed)
    exported = ck.export_weights(ckpt, published_run.checkpoint_dir(newest))
    _copy(run.spec_path, published_run.spec_path, out)
    out.files.append(exported.path)

    if spec.env.observation in ACTION_NAMES:  # Atari runs: the best episode, seen and its Q-values
        row = best_and_median(results, spec, best, protocol)["best"]
        name = f"best-{spec.name}-seed-{spec.seed}-step-{best:010d}-reward-{row['reward']:.0f}.mp4"
        out.files.append(render_episode(spec, protocol, row, out_root / "videos" / name))
        weights = ck.load_torch(ck.verify(run.checkpoint_dir(best)), "model")
        out.files.append(q_values_for_checkpoint(results, spec, best, protocol, weights, out_root / "plots"))


def publish(
    runs_root: Path, results: Path, experiments: list[str], out_root: Path, protocol: Protocol
) -> Published:
    """Publish every run of ``experiments`` found under ``runs_root`` and evaluated in
    ``results``; raises LookupError (a user's mistake) when one has no runs or no evaluations."""
    out = Published(out_root)
    for experiment in experiments:
        runs = runs_of(runs_root, experiment, None)
        if not runs:
            raise LookupError(f"no runs of {experiment!r} under {runs_root}")
        for run in runs:
            publish_run(run, results, out_root, protocol, out)
    summary = tables.read(out_root, "summary")
    for experiment in experiments:
        mine = summary.filter(pc.equal(summary["experiment"], experiment))
        out.files += plots.learning_curves(mine, experiment, out_root / "plots")
    for by in BUDGETS:
        compare(out_root, experiments, by)
    for by in plots.X_AXES:
        out.files.append(plots.comparison_curves(summary, experiments, by, out_root / "plots"))
    out.files += sorted((out_root / "compare").glob("*"))
    return out
