"""Named experiments (``jobs/experiments/<name>.toml``) plus dotted overrides -> one spec.

Every way a user can get a spec wrong ends here, as a :class:`SpecError` whose message names
the field and what is allowed; nothing has been written or submitted yet when it is raised.
"""

from __future__ import annotations

import copy
import functools
import re
import shlex
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from dqn_core.spec import shown as _shown
from jobs.spec import NAME_MAX_CHARS, NAME_PATTERN, ExperimentSpec, off_the_games_step

EXPERIMENTS_DIR = Path(__file__).parent / "experiments"


class SpecError(Exception):
    """A user's mistake in an experiment name, a spec file or an override."""


def known_experiments() -> list[str]:
    return sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.toml"))


def parse_overrides(text: str | list[str] | None) -> list[str]:
    """``"a.b=1 c.d=x"`` (as the Makefile passes it) or a list -> ``["a.b=1", "c.d=x"]``."""
    if not text:
        return []
    if not isinstance(text, str):
        return list(text)
    try:
        return shlex.split(text)
    except ValueError as e:  # an unclosed quote, a trailing backslash
        raise SpecError(f"OVERRIDES={text!r}: {e} (quote values with spaces: a.b='x y')") from None


def load_experiment(
    name: str, seed: int | None = None, overrides: list[str] | None = None, variant: str | None = None
) -> ExperimentSpec:
    """The validated spec of experiment ``name`` with ``overrides`` applied, then ``seed``;
    named ``variant`` when a sweep made it (``jobs.sweep``), else ``name``."""
    if not isinstance(name, str) or len(name) > NAME_MAX_CHARS or not re.fullmatch(NAME_PATTERN, name):
        shown = name if isinstance(name, str) and len(name) <= 80 else f"{str(name)[:80]}..."
        raise SpecError(
            f"EXP={shown!r}: an experiment name is lower-case letters, digits, '.', '_' and '-' "
            f"(at most {NAME_MAX_CHARS}), never a path; known experiments: {', '.join(known_experiments())}"
        )
    data = copy.deepcopy(_experiment_file(name))
    data["name"] = name
    seen: list[str] = []
    for item in overrides or []:
        key = _apply_override(data, item)
        if key in seen:  # TOML refuses a key given twice; so do OVERRIDES (the last won silently)
            raise SpecError(f"override {key} is given twice in OVERRIDES; give each key once")
        inside = next((k for k in seen if overlap(k, key)), None)
        if inside is not None:  # as TOML refuses `a.b = 1` beside `a = {...}`, in either order
            raise SpecError(
                f"override {_shown(key)} overlaps {_shown(inside)}, given before in OVERRIDES: a table "
                "and a key inside it (TOML refuses both); give each key once, e.g. agent.learning_rate=0.1"
            )
        seen.append(key)
    if data["name"] != name:  # the name is the experiment's: it names the run folder and the rows
        raise SpecError(
            f"override name={_shown(data['name'])}: the name is the experiment's (EXP={name}); "
            "submit that experiment with EXP, or change the science with other OVERRIDES"
        )
    if seed is not None:
        data["seed"] = seed
    if variant is not None:
        data["name"] = variant
    spec = validate(data)
    # asked of what a user submits, not of every spec.json read back: a run folder of older code
    # with another budget stays readable (analysed, listed), only submitting it again is refused
    off = off_the_games_step("resources.budget_steps", spec.resources.budget_steps, spec.env.num_envs)
    if off:
        raise SpecError(f"invalid spec:\n  {off}")
    return spec


@functools.lru_cache(maxsize=64)
def _experiment_file(name: str) -> dict[str, Any]:
    """An experiment's TOML, parsed once per process (a sweep loads it for every run)."""
    path = EXPERIMENTS_DIR / f"{name}.toml"
    if not path.is_file():
        raise SpecError(f"unknown experiment {name!r}; known experiments: {', '.join(known_experiments())}")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: not valid TOML: {e}") from e


def validate(data: dict[str, Any]) -> ExperimentSpec:
    try:
        return ExperimentSpec.model_validate(data)
    except ValidationError as e:
        raise SpecError(format_validation_error(e)) from None


def _apply_override(data: dict[str, Any], item: str) -> str:
    """Set one ``dotted.path=value`` in ``data``; returns the dotted path."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise SpecError(
            f"override {item!r} is not of the form dotted.path=value (e.g. replay.capacity=100000)"
        )
    parts = key.split(".")
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise SpecError(f"override {key}: {'.'.join(parts[: i + 1])} is a value, not a section")
        node = child
    value, here = _parse_value(raw.strip()), node.get(parts[-1])
    if isinstance(value, dict) and isinstance(here, dict):
        _merge(here, value)  # agent={learning_rate=0.1} sets that key, as agent.learning_rate=0.1 does
    else:
        node[parts[-1]] = value
    return key


def _merge(into: dict[str, Any], table: dict[str, Any]) -> None:
    """An inline table's keys set one by one into a section (tables within tables merged
    too): it never drops the section's other fields, which are the experiment's."""
    for k, v in table.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v


def overlap(a: str, b: str) -> bool:
    """Two dotted keys set one field: equal, or one a table holding the other (``agent`` and
    ``agent.learning_rate``); compared as paths, so ``agent.gamma`` and ``agent.gamma_x`` do not."""
    pa, pb = [p.strip() for p in a.split(".")], [p.strip() for p in b.split(".")]
    n = min(len(pa), len(pb))
    return pa[:n] == pb[:n]


def _parse_value(raw: str) -> Any:
    """A TOML value (``100000``, ``1e-4``, ``true``, ``[64, 64]``, ``"x"``); else the raw string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def format_validation_error(error: ValidationError) -> str:
    """One line per problem: ``field.path: what is wrong (allowed: ...; got ...)``."""
    lines = []
    for err in error.errors():
        loc = ".".join(str(p) for p in err["loc"])
        if err["type"] == "extra_forbidden":
            allowed = _allowed_fields(err["loc"][:-1])
            lines.append(f"{loc}: unknown field; allowed here: {', '.join(allowed)}")
        elif err["type"] == "value_error":
            msg = str(err.get("ctx", {}).get("error", err["msg"]))
            lines.append(f"{loc + ': ' if loc else ''}{msg}")
        else:
            lines.append(f"{loc}: {err['msg']} (got {_shown(err.get('input'))})")
    return "invalid spec:\n  " + "\n  ".join(lines)


def _allowed_fields(loc: tuple[Any, ...]) -> list[str]:
    model: type[BaseModel] = ExperimentSpec
    for part in loc:
        annotation = model.model_fields[str(part)].annotation
        if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            return []
        model = annotation
    names = list(model.model_fields)
    return sorted(names, key=lambda n: n != "name")  # an experiment's name first, as in its file
