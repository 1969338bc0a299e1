"""Parquet tables: schemas, atomic writes, readers. Every Parquet column is named here.

Layout (hive-partitioned; ``experiment`` and ``seed`` come from the folder names)::

    RESULTS/episodes/experiment=<exp>/seed=<s>/ckpt-<10-digit step>-<protocol_id>.parquet
    RESULTS/summary/experiment=<exp>/seed=<s>/ckpt-<10-digit step>-<protocol_id>.parquet

A file appears by a hard link from a temporary name that no reader globs (``.tmp-*``, not
ending in ``.parquet``); the link fails when the file exists, so two analyses at once never
write a checkpoint's rows twice.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from analysis.protocol import Protocol, human_normalized

log = logging.getLogger(__name__)

KEY_FIELDS = [
    pa.field("checkpoint_step", pa.int64(), nullable=False),
    pa.field("checkpoint_frames", pa.int64(), nullable=False),
    pa.field("training_lives", pa.int64(), nullable=False),
    pa.field("train_wall_s", pa.float64(), nullable=False),
    pa.field("checkpoint_sha256", pa.string(), nullable=False),
    pa.field("protocol_id", pa.string(), nullable=False),
    # the digest of the science the run was trained under (TrainingSpec.science_digest): results
    # of different science are never pooled under one name; null in rows written before it
    pa.field("spec_digest", pa.string(), nullable=False),
    # the run's env.game (ALE ROM name; "cartpole" for the CartPole task): human_normalized_mean
    # uses its reference scores; null in files written before it (read as their experiment's game: _with_game)
    pa.field("game", pa.string(), nullable=False),
]
EPISODES_SCHEMA = pa.schema(
    [
        *KEY_FIELDS,
        pa.field("episode", pa.int32(), nullable=False),
        pa.field("episode_seed", pa.int64(), nullable=False),
        pa.field("reward", pa.float64(), nullable=False),
        pa.field("length_steps", pa.int32(), nullable=False),
        pa.field("terminated", pa.bool_(), nullable=False),
        pa.field("truncated", pa.bool_(), nullable=False),
        pa.field("actions", pa.binary(), nullable=False),  # uint8 per step: replays the episode
    ]
)
SUMMARY_SCHEMA = pa.schema(
    [
        *KEY_FIELDS,
        pa.field("n_episodes", pa.int32(), nullable=False),
        pa.field("reward_mean", pa.float64(), nullable=False),
        pa.field("reward_min", pa.float64(), nullable=False),
        pa.field("reward_max", pa.float64(), nullable=False),
        pa.field("reward_std", pa.float64(), nullable=False),
        pa.field("reward_median", pa.float64(), nullable=False),
        pa.field("reward_iqm", pa.float64(), nullable=False),
        pa.field("reward_mean_ci_low", pa.float64(), nullable=False),
        pa.field("reward_mean_ci_high", pa.float64(), nullable=False),
        pa.field("n_truncated", pa.int32(), nullable=False),
        pa.field("human_normalized_mean", pa.float64(), nullable=False),
    ]
)
PARTITIONING = ds.partitioning(pa.schema([("experiment", pa.string()), ("seed", pa.int32())]), flavor="hive")


# key columns added since the first tables, which publish fills in older files from the run's
# spec (spec_digest: its science's digest; game: its env.game), so that every file of a
# published table has the one schema (a reader of plain pyarrow or pandas takes the first file's)
FILLED_FROM_SPEC = ("spec_digest", "game")


def schema_of(table: str) -> pa.Schema:
    """The schema every file of ``table`` (``summary`` or ``episodes``) is written in."""
    return EPISODES_SCHEMA if table == "episodes" else SUMMARY_SCHEMA


def in_current_schema(
    t: pa.Table, table: str, filled: dict[str, str], science: dict | None = None
) -> pa.Table | None:
    """One file's rows ``t`` in today's schema of ``table`` (its columns, order and types), or
    None when they are in it already. Every value is kept; a column of
    :data:`FILLED_FROM_SPEC` that the file lacks, or holds nulls in, takes ``filled[column]``
    (from the run's spec). The file's metadata is kept, with ``science`` added where it has
    none. ValueError when a column is missing that no spec can fill."""
    schema = schema_of(table)
    if t.schema.remove_metadata().equals(schema):
        return None
    columns = []
    for f in schema:
        if f.name in t.column_names:
            column = t[f.name]
            if f.name in FILLED_FROM_SPEC and column.null_count:
                column = pc.fill_null(column, filled[f.name])
        elif f.name in FILLED_FROM_SPEC:
            column = pa.array([filled[f.name]] * t.num_rows, pa.string())
        else:
            raise ValueError(f"no {f.name} column: not a {table} table file of this project")
        columns.append(column.cast(f.type))
    meta = dict(t.schema.metadata or {})
    if science is not None and b"science" not in meta:
        meta[b"science"] = json.dumps(science, sort_keys=True).encode()
    return pa.Table.from_arrays(columns, schema=schema.with_metadata(meta))


def code_version() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            timeout=10,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


def with_metadata(schema: pa.Schema, protocol: Protocol, science: dict | None = None) -> pa.Schema:
    """``schema`` with the protocol, the code version and the run's science (the spec sections
    its ``spec_digest`` is the digest of: what names the fields two digests differ in)."""
    meta = {"protocol": protocol.to_json(), "code_version": code_version()}
    if science is not None:
        meta["science"] = json.dumps(science, sort_keys=True)
    return schema.with_metadata(meta)


def science_of_file(path: Path) -> dict | None:
    """The science stored in a table file's metadata (None: written before it was stored)."""
    meta = pq.read_schema(path).metadata or {}
    raw = meta.get(b"science")
    return None if raw is None else json.loads(raw)


def partition_dir(root: Path, table: str, experiment: str, seed: int) -> Path:
    return root / table / f"experiment={experiment}" / f"seed={seed}"


def file_name(step: int, protocol_id: str) -> str:
    return f"ckpt-{step:010d}-{protocol_id}.parquet"


def write_once(table: pa.Table, path: Path) -> bool:
    """Write ``table`` at ``path`` unless it exists; False when another writer got there first."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".tmp-{uuid.uuid4().hex}"
    try:
        pq.write_table(table, tmp, compression="zstd")
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        return True
    finally:
        tmp.unlink(missing_ok=True)


BOOTSTRAP_RESAMPLES = 2000


def bootstrap_mean_ci(values: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """95% percentile-bootstrap CI of the mean (fixed seed: the same values, the same CI)."""
    rng = np.random.default_rng(seed)
    boot = values[rng.integers(0, values.size, size=(BOOTSTRAP_RESAMPLES, values.size))].mean(axis=1)
    return float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def summarize_rewards(
    rewards: np.ndarray, truncated: np.ndarray, seed: int = 0, game: str = "breakout"
) -> dict[str, Any]:
    """Statistics of one checkpoint's episodes; the CI is a 95% bootstrap of the mean."""
    r = np.asarray(rewards, dtype=np.float64)
    ci_low, ci_high = bootstrap_mean_ci(r, seed)
    quarter = r.size // 4  # the interquartile mean: the middle half, sorted (never empty)
    middle = np.sort(r)[quarter : r.size - quarter]
    return {
        "n_episodes": int(r.size),
        "reward_mean": float(r.mean()),
        "reward_min": float(r.min()),
        "reward_max": float(r.max()),
        "reward_std": float(r.std(ddof=1)) if r.size > 1 else 0.0,
        "reward_median": float(np.median(r)),
        "reward_iqm": float(middle.mean()),
        "reward_mean_ci_low": ci_low,
        "reward_mean_ci_high": ci_high,
        "n_truncated": int(np.asarray(truncated).sum()),
        "human_normalized_mean": human_normalized(float(r.mean()), game),
    }


def read(root: Path, table: str, protocol_id: str | None = None) -> pa.Table:
    """A whole table with ``experiment`` and ``seed`` columns from the partition folders; with
    ``protocol_id``, only the rows measured under that protocol (a results root holds every
    protocol a checkpoint was ever evaluated under: never average across them)."""
    whole = _with_game(_read_all(root, table), root / table)
    if protocol_id is None or not whole.num_rows:
        return whole
    return whole.filter(pc.equal(whole["protocol_id"], protocol_id))


def _with_game(t: pa.Table, folder: Path | None = None) -> pa.Table:
    """Rows from files written before the ``game`` column: their experiment's game where its
    other rows name one (a CartPole run's later rows say ``cartpole``), else the one its files'
    stored science names (``cartpole`` for that task), else Breakout's, the only Atari game
    before the column; a filled row's ``human_normalized_mean`` is its game's (a CartPole row
    stored Breakout's scale: now none)."""
    i = t.schema.get_field_index("game")
    if i < 0 or not t["game"].null_count:
        return t
    experiments, games = t["experiment"].to_pylist(), t["game"].to_pylist()
    named: dict[str, set[str]] = {}
    for exp, game in zip(experiments, games, strict=True):
        if game is not None:
            named.setdefault(exp, set()).add(game)
    of: dict[str, str] = {}
    for exp in {e for e, g in zip(experiments, games, strict=True) if g is None}:
        found = named.get(exp, set())
        of[exp] = next(iter(found)) if len(found) == 1 else _stored_game(folder, exp) or "breakout"
    filled = [game if game is not None else of[exp] for exp, game in zip(experiments, games, strict=True)]
    t = t.set_column(i, t.schema.field(i), pa.array(filled, pa.string()))
    j = t.schema.get_field_index("human_normalized_mean")
    if j >= 0 and "reward_mean" in t.column_names:
        values = [
            human_normalized(mean, game) if was is None else hn
            for was, game, mean, hn in zip(
                games,
                filled,
                t["reward_mean"].to_pylist(),
                t["human_normalized_mean"].to_pylist(),
                strict=True,
            )
        ]
        t = t.set_column(j, t.schema.field(j), pa.array(values, t.schema.field(j).type))
    return t


def _stored_game(folder: Path | None, experiment: str) -> str | None:
    """The game the science stored in an experiment's files names (None: none stores it)."""
    if folder is None:
        return None
    for path in sorted(folder.glob(f"experiment={experiment}/seed=*/*.parquet")):
        try:
            stored = science_of_file(path)
        except (OSError, ValueError, pa.ArrowException):
            continue
        if stored is None:  # written before science was stored: another file may have it
            continue
        env = stored.get("env", {})
        if env.get("observation") == "cartpole":
            return "cartpole"
        return env["game"] if isinstance(env.get("game"), str) else None  # one file's science is the run's
    return None


def _read_all(root: Path, table: str) -> pa.Table:
    path = root / table
    if not path.is_dir() or not any(path.rglob("*.parquet")):
        schema = EPISODES_SCHEMA if table == "episodes" else SUMMARY_SCHEMA
        return (
            pa.table({f.name: pa.array([], f.type) for f in schema})
            .append_column("experiment", pa.array([], pa.string()))
            .append_column("seed", pa.array([], pa.int32()))
        )
    # the full schema, read-side: a file written before a column existed (spec_digest) gives
    # nulls there, and no first file decides which columns the others keep
    schema = read_schema(table)
    try:
        return ds.dataset(
            path, format="parquet", partitioning=PARTITIONING, exclude_invalid_files=False, schema=schema
        ).to_table()
    except (OSError, pa.ArrowException):  # some file is unreadable: read the others, name it
        pass
    parts = []
    for f in _table_files(path):
        try:
            parts.append(
                ds.dataset(
                    [str(f)],
                    format="parquet",
                    partitioning=PARTITIONING,
                    partition_base_dir=str(path),
                    schema=schema,
                ).to_table()
            )
        except (OSError, pa.ArrowException) as e:
            why = " ".join(str(e).split())[:200]
            log.warning("skipping %s: not a readable %s table file (%s)", f, table, why)
    return pa.concat_tables(parts) if parts else schema.empty_table()


def _table_files(path: Path) -> list[Path]:
    """The files a dataset of ``path`` takes: all of them but names starting with '.' or '_'
    (``.tmp-*``, ``.stale-*``), as pyarrow's discovery skips them."""
    return sorted(
        f
        for f in path.rglob("*")
        if f.is_file() and not any(part.startswith((".", "_")) for part in f.relative_to(path).parts)
    )


def read_schema(table: str) -> pa.Schema:
    """What a reader gets: every column nullable (older files lack newer ones), plus the
    partition columns."""
    schema = EPISODES_SCHEMA if table == "episodes" else SUMMARY_SCHEMA
    fields = [f.with_nullable(True) for f in schema]
    return pa.schema([*fields, pa.field("experiment", pa.string()), pa.field("seed", pa.int32())])
