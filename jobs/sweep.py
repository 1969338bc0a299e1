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
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from dqn_core.metrics import atomic_write_text
from dqn_core.run_folder import RunFolder, find_runs, sweep_record_path
from dqn_core.spec import shown
from jobs.catalogue import EXPERIMENTS_DIR, SpecError, load_experiment, overlap
from jobs.spec import NAME_MAX_CHARS, NAME_PATTERN, ExperimentSpec
from jobs.specdiff import RESUBMIT_MAY_CHANGE, differing, value_at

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
    "env.game": "",  # a cell of a sweep over games is named by its game: image-50k-buffer.pong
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
# a string value labelled as it is: one word, never starting with '-' (the label's own joint:
# `resources-account-x` is x's label) nor holding a '.' (the joint between labels)
PLAIN_WORD = r"[a-z0-9][a-z0-9_-]*"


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


def _split(text: str, at: str) -> list[str] | None:
    """``text`` cut at each character of ``at`` outside quotes, brackets and braces, the quotes
    kept (so ``"a,b"`` reaches the value splitter, and the spec reads it, still quoted); inside
    double quotes a backslash escapes the next character, as in TOML. None: a quote is not
    closed."""
    parts, depth, quote, start, escaped = [], 0, "", 0, False
    for i, ch in enumerate(text):
        if escaped:
            escaped = False
        elif quote:
            escaped = ch == "\\" and quote == '"'
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch in at and depth <= 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return None if quote else parts


def _split_values(key: str, text: str) -> list[str]:
    """``1e-3,2.5e-4`` -> two values; commas inside brackets, braces or quotes stay (a list
    value ``[64,64],[128,128]`` is two values, ``"a,b","c"`` two strings)."""
    values = [v.strip() for v in _split(text, ",") or [text]]
    if any(not v for v in values):
        raise SpecError(f"SWEEP {key}={shown(text)}: an empty value; expected values separated by commas")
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
    cut = _split(text, " \t\n\r\f\v")
    if cut is None:
        raise SpecError(f'SWEEP={shown(text)}: a quote is not closed (a value with commas: key="a,b",c)')
    items = [item for item in cut if item]
    if not items:
        raise SpecError('SWEEP is empty: give key=v1,v2 pairs, e.g. SWEEP="agent.learning_rate=1e-3,2.5e-4"')
    out: list[tuple[str, list[str]]] = []
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise SpecError(f"SWEEP item {shown(item)} is not of the form dotted.path=v1,v2")
        if key in NOT_SWEPT:
            raise SpecError(f"SWEEP {key}: not swept ({NOT_SWEPT[key]})")
        if not _is_spec_path(key):  # from here on the key is a field's path: shown as it is
            raise SpecError(
                f"SWEEP {shown(key)}: not a field of the spec (a dotted path such as agent.learning_rate or "
                "replay.n_step; see docs/spec.md)"
            )
        if any(k == key for k, _ in out):
            raise SpecError(f"SWEEP {key}: the key is given twice; list all its values once: {key}=a,b")
        if not raw.strip():
            raise SpecError(f"SWEEP {key}: no values; expected {key}=v1,v2")
        values = _split_values(key, raw)
        if len(set(values)) != len(values):
            raise SpecError(f"SWEEP {key}: a value is given twice ({shown(raw)})")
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
    elif isinstance(value, list | tuple) and all(type(v) is int for v in value):
        text = "x".join(str(v) for v in value)
    elif isinstance(value, int):
        text = str(value)
    elif isinstance(value, str) and re.fullmatch(PLAIN_WORD, value):
        text = value
    else:  # no label reads back as it ('-x' would be 'x''s label-x): no name, so a digest name
        return repr(value)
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


def _fits(name: str) -> bool:
    return len(name) <= NAME_MAX_CHARS and bool(re.fullmatch(NAME_PATTERN, name))


def _digest(cell: list[tuple[str, Any]]) -> str:
    text = json.dumps([[k, v] for k, v in cell], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def plain_variant_name(experiment: str, cell: list[tuple[str, Any]]) -> str:
    """The readable name, or ``<experiment>.<digest>`` where that would break the name rules
    (every cell's name before game cells kept their game: :func:`variant_name`)."""
    name = ".".join([experiment, *(_label(k, v) for k, v in cell)])
    return name if _fits(name) else f"{experiment[: NAME_MAX_CHARS - 11]}.{_digest(cell)}"


def variant_name(experiment: str, cell: list[tuple[str, Any]], longest_game: int = 0) -> str:
    """:func:`plain_variant_name`, except that a cell of a sweep over games always ends in its
    game, ``<agent>.<game>``: the analysis across games finds the agent by that ending, so the
    agent part is the same for every game of the sweep (``longest_game``: the length of its
    longest game's name), readable where that leaves room for the longest, else
    ``<experiment>.<digest of the experiment and the other keys>`` (a digest of the whole cell,
    as before, split one agent into one agent per game, and nothing said why)."""
    game = dict(cell).get("env.game")
    if not (isinstance(game, str) and re.fullmatch(PLAIN_WORD, game)):
        return plain_variant_name(experiment, cell)
    room = max(longest_game, len(game)) + 1
    rest = [(k, v) for k, v in cell if k != "env.game"]
    agent = ".".join([experiment, *(_label(k, v) for k, v in rest)])
    if not _fits(agent) or len(agent) + room > NAME_MAX_CHARS:
        agent = f"{experiment[: NAME_MAX_CHARS - 11 - room]}.{_digest([('experiment', experiment), *rest])}"
    return f"{agent}.{game}"


def sweep_name(experiment: str, keys: list[str]) -> str:
    """``image-50k-buffer`` over the learning rate and n -> ``image-50k-buffer.sweep-lr-n``:
    values added later keep the sweep (and add cells to it)."""
    labels = [_key_label(k) or k.replace(".", "-").replace("_", "-") for k in keys]
    name = f"{experiment}.sweep-{'-'.join(labels)}".lower()
    if len(name) <= NAME_MAX_CHARS and re.fullmatch(NAME_PATTERN, name):
        return name
    digest = hashlib.sha256("\n".join(keys).encode()).hexdigest()[:8]
    return f"{experiment[: NAME_MAX_CHARS - 15]}.sweep-{digest}"


def canonical_order(keys: list[str]) -> list[str]:
    """The keys as a sweep's name and its cells' names list them: sorted by path, ``env.game``
    last (its label is empty: a cell of a sweep over games ends in its game, ``<agent>.<game>``,
    which is how the analysis across games finds the agent)."""
    return sorted(keys, key=lambda k: (k == "env.game", k))


def key_order(experiment: str, keys: list[str], runs_root: Path | None) -> list[str]:
    """Which order of ``keys`` names the sweep: one grid is one sweep however its keys are typed.
    A sweep already under ``runs_root`` keeps its name (sweeps made before the canonical order
    were named in typed order): the typed order where ``RUNS/<that name>/`` exists, else the
    canonical order where its folder exists, else the order of a ``sweep.json`` of this
    experiment over the same keys (typed another way before); otherwise :func:`canonical_order`."""
    canonical = canonical_order(keys)
    if runs_root is None:
        return canonical
    if keys != canonical and sweep_exists(runs_root, sweep_name(experiment, keys)):
        return keys  # named in typed order before the canonical order
    if sweep_exists(runs_root, sweep_name(experiment, canonical)):
        return canonical
    for path in sorted(Path(runs_root).glob("*/sweep.json")):  # the grid typed in another order
        try:
            grid = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        old = grid.get("keys") if isinstance(grid, dict) else None
        if (
            isinstance(old, list)
            and all(isinstance(k, str) for k in old)
            and grid.get("experiment") == experiment
            and sorted(old) == sorted(keys)
            and path.parent.name == sweep_name(experiment, old)
        ):
            return old
    return canonical


def sweep_exists(runs_root: Path, name: str) -> bool:
    """Whether ``RUNS/<name>/`` (a sweep's own folder: its ``sweep.json``, its array's logs)
    exists; a name that is no name (a hand-edited record's) never does."""
    ok = isinstance(name, str) and len(name) <= NAME_MAX_CHARS and re.fullmatch(NAME_PATTERN, name)
    return bool(ok) and sweep_record_path(runs_root, name).parent.is_dir()


def expand(experiment: str, text: str, overrides: list[str], runs_root: Path | None = None) -> Sweep:
    """The sweep's cells, each validated as its spec would be (on seed 0; SEEDS are checked
    apart). Raises SpecError naming the key and the value at the first bad cell. The keys go
    in one order however they are typed (:func:`key_order`; ``runs_root``: where a sweep named
    in typed order may already be)."""
    grid = parse(text)
    typed = dict(grid)
    grid = [(k, typed[k]) for k in key_order(experiment, [k for k, _ in grid], runs_root)]
    given = [o.partition("=")[0].strip() for o in overrides]
    # compared as paths: OVERRIDES agent={...} holds agent.learning_rate, which a cell would set
    both = [(k, o) for k, _ in grid for o in given if overlap(k, o)]
    if both:
        key, other = both[0]
        inside = "" if other == key else f" (as {shown(other)}: one holds the other)"
        raise SpecError(f"SWEEP {key}: also given in OVERRIDES{inside}; give it in one place")
    count = 1
    for _, values in grid:
        count *= len(values)
    if count > MAX_CELLS:
        raise SpecError(f"SWEEP: {count} cells, more than {MAX_CELLS}")
    keys = [k for k, _ in grid]
    load_experiment(experiment, None, overrides)  # the experiment itself first: its own message
    cells, names, built = [], {}, []
    for combo in itertools.product(*(values for _, values in grid)):
        items = [f"{k}={v}" for k, v in zip(keys, combo, strict=True)]
        try:
            spec = load_experiment(experiment, None, [*overrides, *items])
        except SpecError as e:
            raise SpecError(f"SWEEP cell {_cell_text(keys, combo)}: {e}") from None
        built.append((combo, items, [_at(spec, k) for k in keys]))
    games = [r[keys.index("env.game")] for _, _, r in built] if "env.game" in keys else []
    longest = max((len(g) for g in games if isinstance(g, str)), default=0)
    for combo, items, read in built:
        named = list(zip(keys, read, strict=True))
        name, before = variant_name(experiment, named, longest), plain_variant_name(experiment, named)
        if name != before and runs_root is not None and find_runs(runs_root, before):
            name = before  # a cell submitted under its earlier name keeps its runs
        if name in names:
            raise SpecError(_same_values(keys, names[name], (combo, read), name))
        names[name] = (combo, read)
        cells.append(Cell(name, tuple(items)))
    return Sweep(
        experiment, sweep_name(experiment, keys), tuple(keys), tuple(tuple(v) for _, v in grid), tuple(cells)
    )


def _cell_text(keys: list[str], combo: tuple[str, ...]) -> str:
    """A cell as a message shows it: each key (a field's path) and its value as typed, through
    ``shown`` (quoted, cut, no control character echoed)."""
    return " ".join(f"{k}={shown(v)}" for k, v in zip(keys, combo, strict=True))


def _same_values(keys: list[str], a: tuple[tuple, list], b: tuple[tuple, list], name: str) -> str:
    """Two cells with one name: every key's values read as one (labels are distinct for
    distinct values), so name the key whose typed values differ and what both read as."""
    (typed_a, read_a), (typed_b, read_b) = a, b
    if read_a != read_b:  # never: a label reads back as its value
        raise RuntimeError(f"variant {name}: two cells of distinct values share the name")
    i = next(i for i, (x, y) in enumerate(zip(typed_a, typed_b, strict=True)) if x != y)
    return (
        f"SWEEP {keys[i]}: the values {shown(typed_a[i])} and {shown(typed_b[i])} read as one "
        f"({shown(read_a[i])}): cells {_cell_text(keys, typed_a)} and {_cell_text(keys, typed_b)} are "
        f"the same variant {name}; give each value once"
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


def variant_of(runs_root: Path, name: str) -> dict[str, Any] | None:
    """The ``variant.json`` of variant ``name`` (``RUNS/<name>/seed-*/``: its experiment, cell
    and OVERRIDES) when ``name`` is no experiment of the catalogue but a sweep's cell, so a
    variant is submitted by its name as an experiment is; None where ``name`` is an experiment,
    no name, or has no run folder (the catalogue then names it unknown). A variant whose run
    folders hold no readable record is refused, naming them."""
    if not isinstance(name, str) or len(name) > NAME_MAX_CHARS or not re.fullmatch(NAME_PATTERN, name):
        return None
    if (EXPERIMENTS_DIR / f"{name}.toml").is_file():
        return None
    runs = find_runs(runs_root, name)
    for run in runs:
        record = read_record(run)
        if (
            record is not None
            and record.get("variant", name) == name
            and isinstance(record.get("experiment"), str)
            and all(isinstance(x, list) and all(isinstance(i, str) for i in x)
                    for x in (record.get("cell"), record.get("overrides")))
        ):  # fmt: skip
            return {**record, "variant": name, "_path": str(run.variant_path)}
    if runs:
        raise SpecError(
            f"EXP={name}: no experiment of that name, and no run folder under {runs_root}/{name}/ holds a "
            f"readable variant.json (its experiment, cell and OVERRIDES; {runs[0].variant_path}); submit "
            "its sweep again (the same make submit with SWEEP) to write it anew"
        )
    return None


def variant_specs(
    record: dict[str, Any], overrides: list[str], seeds: list[int | None]
) -> tuple[list[ExperimentSpec], list[dict[str, Any]]]:
    """A variant resubmitted by its name: each seed's spec (its experiment, its recorded
    OVERRIDES, then its cell) with ``overrides`` in place of the recorded OVERRIDES they name,
    and each run folder's ``variant.json`` to write. ``overrides`` may change only what a
    resubmit may (``resources.*``, ``fault.*``, ``evaluation.*``): the science is the
    variant's, refused otherwise (naming each field)."""
    name, experiment = record["variant"], record["experiment"]
    cell, recorded = list(record["cell"]), list(record["overrides"])
    given = [o.partition("=")[0].strip() for o in overrides]

    def untouched(items: list[str]) -> list[str]:
        return [i for i in items if not any(overlap(i.partition("=")[0].strip(), g) for g in given)]

    out = []
    for seed in seeds:
        try:
            base = load_experiment(experiment, seed, [*recorded, *cell], variant=name)
        except SpecError as e:
            raise SpecError(f"variant {name} as {record['_path']} records it: {e}") from None
        asked = [*untouched(recorded), *overrides, *untouched(cell)]
        spec = load_experiment(experiment, seed, asked, variant=name)
        was = base.model_dump(mode="json", exclude=set(RESUBMIT_MAY_CHANGE))
        now = spec.model_dump(mode="json", exclude=set(RESUBMIT_MAY_CHANGE))
        changed = sorted(differing(was, now))
        if changed:
            text = lambda v: json.dumps(v, separators=(",", ":"))  # noqa: E731
            fields = ", ".join(
                f"{k}: the variant's {text(value_at(was, k))}, asked {text(value_at(now, k))}"
                for k in changed
            )
            raise SpecError(
                f"OVERRIDES change the science of variant {name} ({fields}); a variant's run is its "
                f"experiment ({experiment}) and its cell ({' '.join(cell)}), and OVERRIDES beside it may "
                f"change only {', '.join(f'{k}.*' for k in RESUBMIT_MAY_CHANGE)}: for other science "
                f"submit EXP={experiment} with those OVERRIDES, or a sweep"
            )
        out.append(spec)
    written = {k: v for k, v in record.items() if not k.startswith("_")}
    written["overrides"] = [*untouched(recorded), *overrides]
    return out, [written] * len(out)


def cell_items(runs_root: Path, variant: str) -> list[str]:
    """A variant's cell, ``key=value`` items as its ``variant.json`` records them ([]: none reads)."""
    for run in find_runs(runs_root, variant):
        record = read_record(run)
        cell = record.get("cell") if record else None
        if isinstance(cell, list) and cell and all(isinstance(c, str) for c in cell):
            return cell
    return []


def cell_values(runs_root: Path, variant: str) -> str:
    """A variant's cell as its ``variant.json`` records it (``agent.learning_rate=1e-3
    replay.n_step=3``): what a name made of a digest does not show; '-' where none reads."""
    items = cell_items(runs_root, variant)
    return shown_cell(items) if items else "-"


def shown_cell(cell: list[str]) -> str:
    """A cell's overrides as a table shows them: each value cut and quoted as messages show them
    where it is not plain (no control character reaches a terminal or a page)."""
    out = []
    for item in cell:
        key, _, value = item.partition("=")
        plain = re.fullmatch(r"[A-Za-z0-9_.+\-\[\],]{1,80}", value)
        out.append(f"{key}={value if plain else shown(value)}")
    return " ".join(out)
