"""Sweeps: a grid of overrides over one experiment, expanded into named variants.

``SWEEP="agent.learning_rate=1e-3,2.5e-4 replay.n_step=1,3"`` is the cartesian product of each
key's values. Each cell is a *variant*: the experiment with that cell's overrides, under a
deterministic name (``image-50k-buffer.lr2.5e-4.n3``; a short digest where the readable form
would break the name rules), so its run folders are ``RUNS/<variant>/seed-<n>/`` and every
command that takes an experiment takes a variant. Expansion only builds specs: they go through
the one submit path that single runs and seed arrays take (validation, run-folder checks, one
array). Every value of every cell is validated before anything is written or submitted.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
import shlex
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from dqn_core.metrics import atomic_write_text
from dqn_core.run_folder import RunFolder, sweep_record_path
from jobs.catalogue import SpecError, load_experiment
from jobs.spec import NAME_MAX_CHARS, NAME_PATTERN, ExperimentSpec

MAX_CELLS = 10_000
# short labels of the keys researchers sweep most; any other key is labelled by its last part
KEY_LABELS = {
    "agent.learning_rate": "lr",
    "agent.adam_eps": "eps",
    "agent.gamma": "gamma",
    "agent.double_dqn": "ddqn",
    "agent.dueling": "duel",
    "agent.noisy": "noisy",
    "agent.precision": "",
    "replay.n_step": "n",
    "replay.capacity": "buf",
    "replay.batch_size": "bs",
    "replay.prioritized": "per",
    "schedule.target_update_every": "tgt",
    "schedule.train_every": "every",
    "schedule.total_steps": "steps",
    "env.num_envs": "envs",
}
NOT_SWEPT = {"name": "the name is the experiment's", "seed": "SEEDS gives the seeds"}


@dataclass(frozen=True)
class Cell:
    """One point of the grid: its variant name and the overrides that make it."""

    name: str
    overrides: tuple[str, ...]  # key=value, in the sweep's key order


@dataclass(frozen=True)
class Sweep:
    experiment: str
    name: str  # the sweep's own name: the experiment and its keys' labels
    keys: tuple[str, ...]
    values: tuple[tuple[str, ...], ...]  # per key, the raw value texts
    cells: tuple[Cell, ...]

    def record(self, cell: Cell, overrides: list[str]) -> dict[str, Any]:
        """What a variant's run folder keeps of it (``variant.json``); the grid is the sweep's
        own record (``RUNS/<sweep>/sweep.json``)."""
        return {
            "experiment": self.experiment,
            "variant": cell.name,
            "cell": list(cell.overrides),
            "overrides": overrides,  # OVERRIDES given beside the sweep, the same for every cell
            "sweep": self.name,
        }

    def grid(self) -> dict[str, Any]:
        """The sweep's record: its experiment, keys and values, and its cells' names."""
        return {
            "sweep": self.name,
            "experiment": self.experiment,
            "keys": list(self.keys),
            "values": [list(v) for v in self.values],
            "cells": [c.name for c in self.cells],
        }


def _split_values(key: str, text: str) -> list[str]:
    """``1e-3,2.5e-4`` -> two values; commas inside brackets, braces or quotes stay (a list
    value ``[64,64],[128,128]`` is two values)."""
    values, depth, quote, start = [], 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            values.append(text[start:i].strip())
            start = i + 1
    values.append(text[start:].strip())
    if any(not v for v in values):
        raise SpecError(f"SWEEP {key}={text!r}: an empty value; expected values separated by commas")
    return values


def _is_spec_path(key: str) -> bool:
    model: type[BaseModel] = ExperimentSpec
    parts = key.split(".")
    for i, part in enumerate(parts):
        field = model.model_fields.get(part)
        if field is None:
            return False
        annotation = field.annotation
        if i < len(parts) - 1:
            if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
                return False
            model = annotation
        elif isinstance(annotation, type) and issubclass(annotation, BaseModel):
            return False  # a whole section, not a field
    return True


def parse(text: str) -> list[tuple[str, list[str]]]:
    """``SWEEP`` -> [(key, [value texts])], refusing a key twice, an empty list, a key that is
    not a field of the spec, and the name or the seed."""
    try:
        items = shlex.split(text)
    except ValueError as e:
        raise SpecError(f"SWEEP={text!r}: {e}") from None
    if not items:
        raise SpecError('SWEEP is empty: give key=v1,v2 pairs, e.g. SWEEP="agent.learning_rate=1e-3,2.5e-4"')
    out: list[tuple[str, list[str]]] = []
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise SpecError(f"SWEEP item {item!r} is not of the form dotted.path=v1,v2")
        if key in NOT_SWEPT:
            raise SpecError(f"SWEEP {key}: not swept ({NOT_SWEPT[key]})")
        if not _is_spec_path(key):
            raise SpecError(
                f"SWEEP {key}: not a field of the spec (a dotted path such as agent.learning_rate or "
                "replay.n_step; see README, The spec)"
            )
        if any(k == key for k, _ in out):
            raise SpecError(f"SWEEP {key}: the key is given twice; list all its values once: {key}=a,b")
        if not raw.strip():
            raise SpecError(f"SWEEP {key}: no values; expected {key}=v1,v2")
        values = _split_values(key, raw)
        if len(set(values)) != len(values):
            raise SpecError(f"SWEEP {key}: a value is given twice ({raw})")
        out.append((key, values))
    return out


def _key_label(key: str) -> str:
    """The usual keys' short labels; any other key is its whole path (``env.max_episode_steps``
    -> ``env-max-episode-steps``): two keys never share a label (``evaluation.max_episode_steps``
    is another field)."""
    return KEY_LABELS[key] if key in KEY_LABELS else key.replace(".", "-").replace("_", "-")


def _label(key: str, value: Any) -> str:
    """``agent.learning_rate``, 2.5e-4 -> ``lr2.5e-4``; true/false -> ``ddqn-on``/``ddqn-off``.
    Not lower-cased: a value with capitals (``Foo``) breaks the name rules and gets a digest
    name, so ``Foo`` and ``foo`` stay two cells."""
    label = _key_label(key)
    if isinstance(value, bool):
        text = "on" if value else "off"
    elif isinstance(value, float):
        text = _float_text(value)
    elif isinstance(value, list | tuple):
        text = "x".join(str(v) for v in value)
    else:
        text = str(value)
    if label and (text[:1].isalpha() or isinstance(value, bool)):
        label += "-"
    return f"{label}{text}"


def _float_text(value: float) -> str:
    """The shortest exact spelling (Python's repr), scientific below 0.01: 0.00025 -> 2.5e-4,
    0.001 -> 1e-3, 1.7e-05 -> 1.7e-5."""
    text = repr(value)
    if value == 0 or abs(value) >= 0.01 or not math.isfinite(value):
        return text
    sign, digits, exponent = Decimal(text).as_tuple()
    assert isinstance(exponent, int)
    while len(digits) > 1 and digits[-1] == 0:
        digits, exponent = digits[:-1], exponent + 1
    mantissa = str(digits[0]) + ("." + "".join(map(str, digits[1:])) if len(digits) > 1 else "")
    return f"{'-' if sign else ''}{mantissa}e{exponent + len(digits) - 1}"


def variant_name(experiment: str, cell: list[tuple[str, Any]]) -> str:
    """The readable name, or ``<experiment>.<digest>`` where that would break the name rules."""
    name = ".".join([experiment, *(_label(k, v) for k, v in cell)])
    if len(name) <= NAME_MAX_CHARS and re.fullmatch(NAME_PATTERN, name):
        return name
    text = json.dumps([[k, v] for k, v in cell], sort_keys=True, separators=(",", ":"))
    digest = hashlib.sha256(text.encode()).hexdigest()[:10]
    return f"{experiment[: NAME_MAX_CHARS - 11]}.{digest}"


def sweep_name(experiment: str, keys: list[str]) -> str:
    """``image-50k-buffer`` over the learning rate and n -> ``image-50k-buffer.sweep-lr-n``:
    values added later keep the sweep (and add cells to it)."""
    labels = [_key_label(k) or k.replace(".", "-").replace("_", "-") for k in keys]
    name = f"{experiment}.sweep-{'-'.join(labels)}".lower()
    if len(name) <= NAME_MAX_CHARS and re.fullmatch(NAME_PATTERN, name):
        return name
    digest = hashlib.sha256("\n".join(keys).encode()).hexdigest()[:8]
    return f"{experiment[: NAME_MAX_CHARS - 15]}.sweep-{digest}"


def expand(experiment: str, text: str, overrides: list[str]) -> Sweep:
    """The sweep's cells, each validated as its spec would be (on seed 0; SEEDS are checked
    apart). Raises SpecError naming the key and the value at the first bad cell."""
    grid = parse(text)
    given = {o.partition("=")[0].strip() for o in overrides}
    both = [k for k, _ in grid if k in given]
    if both:
        raise SpecError(f"SWEEP {both[0]}: also given in OVERRIDES; give it in one place")
    count = 1
    for _, values in grid:
        count *= len(values)
    if count > MAX_CELLS:
        raise SpecError(f"SWEEP: {count} cells, more than {MAX_CELLS}")
    keys = [k for k, _ in grid]
    load_experiment(experiment, None, overrides)  # the experiment itself first: its own message
    cells, names = [], {}
    for combo in itertools.product(*(values for _, values in grid)):
        items = [f"{k}={v}" for k, v in zip(keys, combo, strict=True)]
        try:
            spec = load_experiment(experiment, None, [*overrides, *items])
        except SpecError as e:
            raise SpecError(f"SWEEP cell {' '.join(items)}: {e}") from None
        name = variant_name(experiment, [(k, _at(spec, k)) for k in keys])
        if name in names:
            raise SpecError(
                f"SWEEP: cells {names[name]} and {' '.join(items)} are the same variant {name} "
                "(their values are equal once read)"
            )
        names[name] = " ".join(items)
        cells.append(Cell(name, tuple(items)))
    return Sweep(
        experiment, sweep_name(experiment, keys), tuple(keys), tuple(tuple(v) for _, v in grid), tuple(cells)
    )


def _at(spec: ExperimentSpec, dotted: str) -> Any:
    node: Any = spec.model_dump(mode="json")
    for part in dotted.split("."):
        node = node[part]
    return node


MAX_RUNS = 10_000  # cells x seeds of one submission: one array, a status table read in seconds


def specs(sweep: Sweep, overrides: list[str], seeds: list[int | None]) -> list[ExperimentSpec]:
    """Every (cell, seed) spec, named by its variant; cell-major, as the status lists them."""
    if len(sweep.cells) * len(seeds) > MAX_RUNS:
        raise SpecError(
            f"SWEEP x SEEDS: {len(sweep.cells)} cells x {len(seeds)} seeds = {len(sweep.cells) * len(seeds)} "
            f"runs, more than {MAX_RUNS} in one submission; submit it in parts (fewer values or SEEDS)"
        )
    out = []
    for cell in sweep.cells:
        for seed in seeds:
            out.append(
                load_experiment(sweep.experiment, seed, [*overrides, *cell.overrides], variant=cell.name)
            )
    return out


def write_record(run: RunFolder, record: dict[str, Any], fsync: bool = True) -> None:
    """``variant.json`` in a variant's run folder; a sweep that later gains values rewrites it
    with the grid it now belongs to."""
    atomic_write_text(run.variant_path, json.dumps(record, indent=2, sort_keys=True) + "\n", fsync=fsync)


def read_record(run: RunFolder) -> dict[str, Any] | None:
    """A run folder's ``variant.json``, or None (not a sweep's, or unreadable)."""
    try:
        record = json.loads(run.variant_path.read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def write_grid(runs_root: Path, sweep: Sweep) -> None:
    """``RUNS/<sweep>/sweep.json``: the grid as now submitted; cells submitted before under
    this sweep with values since dropped from the command stay listed (their runs are kept)."""
    path = sweep_record_path(runs_root, sweep.name)
    grid = sweep.grid()
    try:
        old = json.loads(path.read_text())
        earlier = [c for c in old.get("cells", []) if isinstance(c, str) and c not in grid["cells"]]
    except (OSError, ValueError, AttributeError):
        earlier = []
    grid["cells"] = [*earlier, *grid["cells"]]
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(grid, indent=2) + "\n")
