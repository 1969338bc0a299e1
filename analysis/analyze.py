"""Evaluate every checkpoint of a run that is not yet in the tables, under one protocol."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from analysis import tables
from analysis.evaluate import Episode, evaluate, load_network
from analysis.protocol import Protocol, row_game
from dqn_core import checkpoint as ck
from dqn_core.envs import ACTION_MAP
from dqn_core.machine import pick_device
from dqn_core.run_folder import RunFolder, find_runs
from jobs.spec import ExperimentSpec

log = logging.getLogger(__name__)


@dataclass
class AnalyzeReport:
    evaluated: int = 0
    skipped_done: int = 0
    skipped_bad: int = 0
    episodes: int = 0
    bad_runs: list[str] = field(default_factory=list)  # runs not analysed: why, naming the file
    # the checkpoint folders skipped as never evaluable (skipped_bad of them), and why
    unevaluable: dict[Path, str] = field(default_factory=dict)


class AnalysisInterrupted(KeyboardInterrupt):
    """A Ctrl-C during ``analyze``: its one line says what was evaluated and what still waits
    (what was written is whole: ``tables.write_once`` keeps no half of a table)."""

    def __init__(self, line: str, report: AnalyzeReport) -> None:
        super().__init__(line)
        self.line = line
        self.report = report


class UnreadableSpec(Exception):
    """A run folder's spec.json is empty, torn or no longer a valid spec."""


def runs_of(runs_root: Path, experiment: str, seed: int | None) -> list[RunFolder]:
    return find_runs(runs_root, experiment, seed)


def spec_of(run: RunFolder) -> ExperimentSpec:
    """The run's spec, or :class:`UnreadableSpec` naming its file (never a traceback)."""
    try:
        return ExperimentSpec.model_validate(json.loads(run.spec_path.read_text()))
    except (OSError, ValueError) as e:  # JSONDecodeError, UnicodeDecodeError, ValidationError
        why = " ".join(str(e).split())[:300]
        raise UnreadableSpec(f"{run.spec_path} is empty, torn or not a valid spec ({why})") from None


def evaluable(spec: ExperimentSpec, folder: Path) -> tuple[ck.Checkpoint | None, str]:
    """(the checkpoint, "") when analyze evaluates it, else (None, why it never will): it
    fails verification, or it is a RAM agent trained with the old actions (no LEFT)."""
    try:
        c = ck.verify(folder)
    except ck.CheckpointError as e:
        return None, f"fails verification ({e})"
    if spec.env.observation == "ram" and ck.load_state(c).get("action_map") != ACTION_MAP:
        return None, "trained with the old RAM actions (no LEFT)"
    return c, ""


def checkpoint_keys(spec: ExperimentSpec, c: ck.Checkpoint, protocol: Protocol) -> dict[str, object]:
    counters = ck.load_state(c)["counters"]
    return {
        "checkpoint_step": c.step,
        "checkpoint_frames": c.step * spec.env.frame_skip,
        "training_lives": int(counters["lives_lost"]),
        "train_wall_s": float(counters["train_wall_s"]),
        "checkpoint_sha256": c.manifest["files"]["model.pt"]["sha256"],
        "protocol_id": protocol.protocol_id,
        "spec_digest": spec.science_digest(),
        "game": row_game(spec),
    }


def episodes_table(
    keys: dict[str, object], episodes: list[Episode], protocol: Protocol, science: dict
) -> pa.Table:
    n = len(episodes)
    cols = {k: [v] * n for k, v in keys.items()}
    cols.update(
        episode=[e.episode for e in episodes],
        episode_seed=[e.episode_seed for e in episodes],
        reward=[e.reward for e in episodes],
        length_steps=[e.length_steps for e in episodes],
        terminated=[e.terminated for e in episodes],
        truncated=[e.truncated for e in episodes],
        actions=[np.asarray(e.actions, np.uint8).tobytes() for e in episodes],
    )
    return pa.table(cols, schema=tables.with_metadata(tables.EPISODES_SCHEMA, protocol, science))


def summary_table(keys: dict[str, object], episodes: pa.Table, protocol: Protocol, science: dict) -> pa.Table:
    stats = tables.summarize_rewards(
        episodes["reward"].to_numpy(),
        episodes["truncated"].to_numpy(),
        seed=int(keys["checkpoint_step"]),  # type: ignore[call-overload]
        game=str(keys["game"]),
    )
    row = {**keys, **stats}
    return pa.table(
        {k: [v] for k, v in row.items()},
        schema=tables.with_metadata(tables.SUMMARY_SCHEMA, protocol, science),
    )


def slots_usable(device: torch.device, workers: int) -> int:
    """The machine's evaluation slots one checkpoint's evaluation can use: a worker process per
    slot on the CPU; on CUDA one process plays every game, so more would sit idle."""
    return workers if device.type == "cpu" else 1


def analyze(
    runs_root: Path,
    results_root: Path,
    experiment: str,
    seed: int | None,
    protocol: Protocol,
    progress_bar: bool | None = None,
    workers: int | None = None,
    slot: Callable[[int], contextlib.AbstractContextManager[int | None]] | None = None,
) -> AnalyzeReport:
    """Evaluate each verified checkpoint that has no summary row under ``protocol`` yet, on
    ``workers`` processes (default: one per core this process may use; on CUDA, one). ``slot``:
    the context each checkpoint's evaluation runs in (the machine's evaluation slots, taken
    for that checkpoint only, at most as many as it can use: on CUDA one process plays every
    game), yielding the workers to use (None: ``workers``)."""
    report = AnalyzeReport()
    device = pick_device("auto")
    workers = workers or len(os.sched_getaffinity(0))
    usable = slots_usable(device, workers)  # the slots each checkpoint's evaluation asks for
    runs = runs_of(runs_root, experiment, seed)
    if not runs:
        raise FileNotFoundError(f"no runs of {experiment!r} under {runs_root}")
    bar_on = sys.stderr.isatty() if progress_bar is None else progress_bar
    waiting: list[int] = []  # the steps of the run under way not evaluated yet
    for i, run in enumerate(runs):
        try:
            _analyze_run(run, results_root, protocol, report, device, workers, usable, bar_on, slot, waiting)
        except KeyboardInterrupt:
            line = _interrupted_line(experiment, report, run, waiting, runs[i + 1 :])
            raise AnalysisInterrupted(line, report) from None
    return report


def _interrupted_line(
    experiment: str, report: AnalyzeReport, run: RunFolder, waiting: list[int], not_reached: list[RunFolder]
) -> str:
    if waiting and waiting[0] == _VERIFYING:  # stopped while it verified the seed's checkpoints
        left = [f"seed {run.seed}, whose checkpoints were being verified"]
    else:
        left = [f"seed {run.seed} at steps {', '.join(f'{s:,}' for s in waiting)}"] if waiting else []
    if not_reached:
        seeds = ", ".join(str(r.seed) for r in not_reached)
        left.append(f"seed{'s' if len(not_reached) > 1 else ''} {seeds} not looked at")
    return (
        f"interrupted: {experiment}: {report.evaluated} checkpoint{'' if report.evaluated == 1 else 's'} "
        "evaluated and written "
        f"({report.episodes} episodes); still waiting: {'; '.join(left) or 'nothing'} "
        "(make analyze again evaluates them; no half-written table is kept)"
    )


_VERIFYING = -1  # in ``waiting``: the run's checkpoints are being verified (hashed)


def _analyze_run(
    run: RunFolder,
    results_root: Path,
    protocol: Protocol,
    report: AnalyzeReport,
    device: torch.device,
    workers: int,
    usable: int,
    bar_on: bool,
    slot: Callable[[int], contextlib.AbstractContextManager[int | None]] | None,
    waiting: list[int],
) -> None:
    """One run's checkpoints into ``report``; ``waiting`` holds the steps not evaluated yet
    (``_VERIFYING`` while the checkpoints are verified: which wait is not known yet)."""
    waiting[:] = [_VERIFYING]
    try:
        spec = spec_of(run)
    except UnreadableSpec as e:  # the other runs are analysed; the caller names this one
        log.error("not analysed: %s", e)
        report.bad_runs.append(str(e))
        waiting.clear()
        return
    todo = []
    for d in sorted(ck.committed_dirs(run.checkpoints), key=lambda p: p.name):
        c, why = evaluable(spec, d)
        if c is None:
            log.warning("skipping %s: %s", d, why)
            report.skipped_bad += 1
            report.unevaluable[d] = why
            continue
        summary_path = tables.partition_dir(results_root, "summary", spec.name, spec.seed) / tables.file_name(
            c.step, protocol.protocol_id
        )
        episodes_path = tables.partition_dir(
            results_root, "episodes", spec.name, spec.seed
        ) / tables.file_name(c.step, protocol.protocol_id)
        sha = c.manifest["files"]["model.pt"]["sha256"]
        for path in (summary_path, episodes_path):
            _set_aside_if_stale(path, sha)
        if summary_path.exists():
            report.skipped_done += 1
            continue
        todo.append((c, summary_path, episodes_path))
    waiting[:] = [c.step for c, _, _ in todo]
    for n, (c, summary_path, episodes_path) in enumerate(todo, start=1):
        keys = checkpoint_keys(spec, c, protocol)
        if not episodes_path.exists():
            with slot(usable) if slot is not None else contextlib.nullcontext(None) as held:
                net, _ = load_network(spec, ck.load_torch(c, "model", device), device)
                episodes = _evaluate_with_progress(
                    spec,
                    net,
                    protocol,
                    device,
                    bar_on,
                    f"{spec.name} seed {spec.seed} step {c.step} ({n}/{len(todo)})",
                    held or workers,
                )
            tables.write_once(episodes_table(keys, episodes, protocol, spec.science()), episodes_path)
        ep_table = pq.read_table(episodes_path)
        tables.write_once(summary_table(keys, ep_table, protocol, spec.science()), summary_path)
        rewards = ep_table["reward"].to_numpy()
        log.info(
            "%s seed %d step %d: mean %.1f min %.1f max %.1f over %d episodes",
            spec.name,
            spec.seed,
            c.step,
            rewards.mean(),
            rewards.min(),
            rewards.max(),
            rewards.size,
        )
        report.evaluated += 1
        report.episodes += int(rewards.size)
        waiting.remove(c.step)


def _set_aside_if_stale(path: Path, checkpoint_sha256: str) -> None:
    """Rows of a checkpoint since rewritten at the same step (a resume from older weights)
    describe other weights: move them aside (``.stale-*`` is never read) to evaluate anew."""
    if not path.exists():
        return
    try:
        stored = set(pq.read_table(path, columns=["checkpoint_sha256"]).column(0).to_pylist())
    except (OSError, pa.ArrowException) as e:
        log.warning("%s is unreadable (%s): evaluating that checkpoint again", path, e)
        stored = set()
    if stored != {checkpoint_sha256}:
        aside = path.with_name(f".stale-{time.strftime('%Y%m%dT%H%M%S')}-{path.name}")
        os.replace(path, aside)
        log.warning("%s was of other weights at that step: moved aside to %s", path, aside.name)


def _evaluate_with_progress(
    spec, net, protocol, device, bar_on: bool, label: str, workers: int
) -> list[Episode]:
    if bar_on:
        from tqdm import tqdm

        with tqdm(total=protocol.episodes, desc=label, unit="ep") as bar:
            return evaluate(spec, net, protocol, device, on_episode=lambda e: bar.update(1), workers=workers)
    count = {"n": 0}

    def note(e: Episode) -> None:
        count["n"] += 1
        if count["n"] % max(1, protocol.episodes // 4) == 0:
            log.info("%s: %d/%d episodes", label, count["n"], protocol.episodes)

    return evaluate(spec, net, protocol, device, on_episode=note, workers=workers)
