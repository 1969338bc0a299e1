"""Searches (issue 29): early-stopped hyperparameter search with Optuna, on plain SLURM or local
jobs, with no server and no controller to keep alive.

``make search EXP=cartpole SPACE="agent.learning_rate=log:1e-4..1e-2 replay.n_step=1,3" TRIALS=12``

- ``SPACE``: spec paths, each with a set of values (``key=v1,v2,...``, each value validated as
  ``OVERRIDES`` are) or a range (``key=lo..hi`` uniform, ``key=log:lo..hi`` log-uniform; an
  integer field gets integers). Both bounds are validated as ``OVERRIDES`` are.
- The study is Optuna's, kept in ``RUNS/<search>/journal.log`` (``JournalFileBackend``: one
  file on the shared file system, no database, no server). Optuna samples (``SAMPLER``: tpe,
  random, grid) and decides (``PRUNER``: sha, hyperband, median, none).
- Trials are variants (``RUNS/<search>.t<n>/seed-<s>/`` with ``variant.json``, as sweep cells),
  trained to a rung with ``resources.budget_steps`` and evaluated by the evaluation that follows
  training. The objective is the evaluated mean reward at the rung's checkpoint under the run's
  own protocol, averaged over the trial's seeds.
- :func:`decide` (under a flock in the search's folder) reads the scores that are in, reports
  them to the study, lets the pruner decide, and promotes (resubmits with the next rung's
  budget: the run trains on from its checkpoint) or prunes; then samples new trials up to
  ``TRIALS`` with at most ``MAX_RUNNING`` training. Each decision is written (atomically) to
  ``RUNS/<search>/decisions/`` before any of its effects, and every effect is idempotent, so a
  decision killed half-way is redone, never applied twice. It runs when an evaluation of a
  trial's run ends (``jobs.trial_evaluation``, which ``jobs.follow`` starts for a trial's run in
  place of the bare evaluation), so the search goes on by itself once ``make search`` returned;
  each time ``make search`` is run again (after a kill, a replaced machine); and, with
  ``WAIT=1``, in a polling loop of that process.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import itertools
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dqn_core.metrics import atomic_write_text
from dqn_core.run_folder import SEED_PREFIX, RunFolder, find_runs
from dqn_core.schedules import checkpoint_steps
from dqn_core.spec import shown
from jobs import follow, ledger
from jobs import submit as sub
from jobs.catalogue import SpecError, load_experiment, overlap, parse_overrides
from jobs.inputs import parse_max_running, parse_seeds, runs_root_of, seeds_text
from jobs.spec import NAME_MAX_CHARS, NAME_PATTERN, ExperimentSpec
from jobs.status import job_info, run_live_state, run_status, same_process, slurm_state, target_steps
from jobs.submit import newest_step
from jobs.sweep import _is_spec_path, _key_label, _split, _split_values, canonical_order

PRUNERS = ("sha", "hyperband", "median", "none")
SAMPLERS = ("tpe", "random", "grid")
DEFAULT_PRUNER, DEFAULT_SAMPLER = "sha", "tpe"
REDUCTION_FACTOR = 3  # successive halving and Hyperband keep the best third at each rung
MEDIAN_STARTUP_TRIALS = 2  # the median pruner judges once this many trials have completed
MAX_TRIALS = 10_000
SAMPLER_SEED = 0  # trial n is sampled with seed SAMPLER_SEED + n: a search is reproducible
SLURM_MAX_RUNNING = 4  # trials training at once on SLURM when MAX_RUNNING is not given
POLL_S = 5.0  # WAIT=1: how often the submitting process decides
PASSES = 3  # decision passes in one decide() while the trials keep changing
ENDING_WAIT_S = 120.0  # for an attempt at its budget to end before its promotion is submitted
ENDING_POLL_S = 2.0
# a run still ending after ENDING_WAIT_S: the evaluation that decided watches it this long more,
# and decides again once it has ended (its promotion would otherwise wait for another decision)
ENDING_WATCH_S = 1800.0
ENDING_WATCH_POLL_S = 10.0
CANCELLED_MARK = "cancelled"  # RUNS/<search>/cancelled: make cancel SWEEP=<search> stopped it
NOT_SEARCHED = {
    "name": "the name is the experiment's",
    "seed": "SEEDS gives the seeds",
    "resources.budget_steps": "the search sets each trial's budget (its rung)",
    "schedule.total_steps": "the rungs are read from it: give it in OVERRIDES",
    # the objective is the raw mean reward: across games it would rank games, not settings
    "env.game": "the trials are scored on raw rewards, which games do not share: one game per search "
    "(OVERRIDES=env.game=...; SWEEP=env.game=... compares games)",
}
FINAL_STATES = ("pruned", "complete", "failed")
RANGE = re.compile(r"(log:)?\s*([^\s.][^\s]*?)\s*\.\.\s*([^\s]+)")


@dataclass(frozen=True)
class Param:
    """One key of ``SPACE``: a set of values (texts as typed) or a range."""

    key: str
    values: tuple[str, ...] = ()
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    integer: bool = False

    @property
    def is_range(self) -> bool:
        return self.low is not None

    def text(self) -> str:
        if self.is_range:
            return f"{self.key}={'log:' if self.log else ''}{self.low}..{self.high}"
        return f"{self.key}={','.join(self.values)}"

    def record(self) -> dict[str, Any]:
        if self.is_range:
            return {"key": self.key, "low": self.low, "high": self.high, "log": self.log, "int": self.integer}
        return {"key": self.key, "values": list(self.values)}


def _read_number(spec: ExperimentSpec, key: str) -> Any:
    node: Any = spec.model_dump(mode="json")
    for part in key.split("."):
        node = node[part]
    return node


def parse_space(text: str, experiment: str, overrides: list[str]) -> list[Param]:
    """``SPACE`` -> its keys in canonical order (as a sweep's), every value and bound validated
    as ``OVERRIDES`` are. Raises SpecError with one message at the first problem."""
    cut = _split(text or "", " \t\n\r\f\v")
    if cut is None:
        raise SpecError(f'SPACE={shown(text)}: a quote is not closed (a value with commas: key="a,b",c)')
    items = [i for i in cut if i]
    if not items:
        raise SpecError(
            'SPACE is empty: give keys with values or ranges, e.g. SPACE="agent.learning_rate=log:1e-4..1e-2 '
            'replay.n_step=1,3"'
        )
    load_experiment(experiment, None, overrides)  # the experiment and OVERRIDES first: their own message
    given = [o.partition("=")[0].strip() for o in overrides]
    for key in ("resources.budget_steps", "seed"):  # each trial's own: a second one fails each trial
        inside = next((o for o in given if overlap(key, o)), None)
        if inside is not None:
            raise SpecError(f"OVERRIDES {shown(inside)}: not given to a search ({NOT_SEARCHED[key]})")
    params: dict[str, Param] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        if not sep or not key:
            raise SpecError(
                f"SPACE item {shown(item)} is not of the form dotted.path=v1,v2 or dotted.path=lo..hi"
            )
        if key in NOT_SEARCHED:
            raise SpecError(f"SPACE {key}: not searched ({NOT_SEARCHED[key]})")
        if not _is_spec_path(key):
            raise SpecError(
                f"SPACE {shown(key)}: not a field of the spec (a dotted path such as agent.learning_rate or "
                "replay.n_step; see README, The spec)"
            )
        if key in params:
            raise SpecError(f"SPACE {key}: the key is given twice; give it once")
        inside = next((o for o in given if overlap(key, o)), None)
        if inside is not None:
            also = "" if inside == key else f" (as {shown(inside)}: one holds the other)"
            raise SpecError(f"SPACE {key}: also given in OVERRIDES{also}; give it in one place")
        if not raw:
            raise SpecError(f"SPACE {key}: no values; expected {key}=v1,v2 or {key}=lo..hi")
        found = RANGE.fullmatch(raw)
        params[key] = (
            _range(key, raw, found, experiment, overrides)
            if found
            else _values(key, raw, experiment, overrides)
        )
    order = canonical_order(list(params))
    out = [params[k] for k in order]
    lows = [f"{p.key}={p.low if p.is_range else p.values[0]}" for p in out]
    highs = [f"{p.key}={p.high if p.is_range else p.values[-1]}" for p in out]
    for corner, what in ((lows, "the lowest"), (highs, "the highest")):
        try:
            load_experiment(experiment, None, [*overrides, *corner])
        except SpecError as e:
            raise SpecError(f"SPACE at {what} values ({' '.join(corner)}): {e}") from None
    return out


def _values(key: str, raw: str, experiment: str, overrides: list[str]) -> Param:
    values = _split_values(key, raw)
    if len(values) < 2:
        raise SpecError(
            f"SPACE {key}={shown(raw)}: one value is no choice; give two or more (v1,v2), a range "
            f"(lo..hi), or put {key} in OVERRIDES"
        )
    if len(set(values)) != len(values):
        raise SpecError(f"SPACE {key}: a value is given twice ({shown(raw)})")
    read: dict[str, str] = {}
    for v in values:
        try:
            spec = load_experiment(experiment, None, [*overrides, f"{key}={v}"])
        except SpecError as e:
            raise SpecError(f"SPACE {key}={shown(v)}: {e}") from None
        as_read = json.dumps(_read_number(spec, key), sort_keys=True)
        if as_read in read:
            raise SpecError(
                f"SPACE {key}: the values {shown(read[as_read])} and {shown(v)} read as one ({as_read}); "
                "give each value once"
            )
        read[as_read] = v
    return Param(key, tuple(values))


def _range(key: str, raw: str, found: re.Match, experiment: str, overrides: list[str]) -> Param:
    import tomllib

    log, lo_text, hi_text = bool(found.group(1)), found.group(2), found.group(3)
    try:
        low, high = (tomllib.loads(f"v = {t}")["v"] for t in (lo_text, hi_text))
    except tomllib.TOMLDecodeError:
        low = high = None
    if any(isinstance(b, bool) or not isinstance(b, int | float) for b in (low, high)):
        raise SpecError(f"SPACE {key}={shown(raw)}: a range is two numbers, lo..hi (or log:lo..hi)")
    if low == high:
        raise SpecError(f"SPACE {key}={shown(raw)}: an empty range (low equals high); give lo..hi, lo < hi")
    if low > high:
        raise SpecError(f"SPACE {key}={shown(raw)}: the low {low} is above the high {high}; give lo..hi")
    if log and low <= 0:
        raise SpecError(
            f"SPACE {key}={shown(raw)}: a log range must lie above zero (it runs through or below zero: "
            f"low {low}); use a plain range lo..hi or a positive low"
        )
    read = []
    for text in (lo_text, hi_text):
        try:
            spec = load_experiment(experiment, None, [*overrides, f"{key}={text}"])
        except SpecError as e:
            raise SpecError(f"SPACE {key}={shown(raw)}: the bound {shown(text)}: {e}") from None
        read.append(_read_number(spec, key))
    if any(isinstance(b, bool) or not isinstance(b, int | float) for b in read):
        raise SpecError(
            f"SPACE {key}={shown(raw)}: a range needs a number field; give the values instead ({key}=a,b)"
        )
    # the field's type decides, not how the bounds were typed: 1.0..5.0 or 1e4..1e5 on an integer
    # field samples integers (the spec reads such bounds back as ints, a fraction it refuses)
    integer = all(isinstance(b, int) for b in read)
    low, high = (int(read[0]), int(read[1])) if integer else (float(low), float(high))
    return Param(key, (), low, high, log, integer)


def parse_trials(text: str | None) -> int:
    raw = "" if text is None else str(text).strip()
    digits = raw.lstrip("0")[:7]  # leading zeros are no more trials, and no huge int is parsed
    if not (raw.isascii() and raw.isdigit()) or not 1 <= int(digits or "0") <= MAX_TRIALS:
        raise SpecError(
            f"TRIALS={shown(raw)}: expected a whole number from 1 to {MAX_TRIALS} (the trials to sample)"
        )
    return int(raw)


def parse_choice(name: str, text: str | None, allowed: tuple[str, ...], default: str) -> str:
    value = (text or "").strip().lower() or default
    if value not in allowed:
        raise SpecError(f"{name}={shown(text)}: not one of {', '.join(allowed)} (default {default})")
    return value


def default_rungs(spec: ExperimentSpec) -> list[int]:
    """About a ninth, a third and all of ``schedule.total_steps`` (successive halving's
    factor 3), each at the checkpoint of the spec's schedule at or below it, never at or before
    ``schedule.learning_starts`` (where nothing was learnt): the first checkpoint after it instead."""
    s, c = spec.schedule, spec.checkpoint
    candidates = [
        x
        for x in checkpoint_steps(
            s.total_steps, c.dense_every_steps, c.dense_until_steps, c.sparse_every_steps
        )
        if x > s.learning_starts
    ] or [s.total_steps]
    rungs = []
    for target in (s.total_steps / REDUCTION_FACTOR**2, s.total_steps / REDUCTION_FACTOR, s.total_steps):
        below = [x for x in candidates if x <= target]
        rungs.append(below[-1] if below else candidates[0])
    return sorted(set(rungs))


def parse_rungs(text: str | None, spec: ExperimentSpec) -> list[int]:
    """``RUNGS="2500,12500,40000"`` (agent steps, increasing, after ``schedule.learning_starts``,
    at most ``schedule.total_steps``); empty: :func:`default_rungs`."""
    if not (text or "").strip():
        return default_rungs(spec)
    parts = [p.strip().replace("_", "") for p in str(text).replace(" ", ",").split(",") if p.strip()]
    if not parts or not all(p.isascii() and p.isdigit() and len(p) <= 12 for p in parts):
        raise SpecError(
            f"RUNGS={shown(text)}: expected agent steps separated by commas, e.g. RUNGS=5000,20000"
        )
    rungs = [int(p) for p in parts]
    s = spec.schedule
    if any(b <= a for a, b in itertools.pairwise(rungs)):
        raise SpecError(f"RUNGS={shown(text)}: the rungs must increase, each rung once")
    if rungs[0] <= s.learning_starts:
        raise SpecError(
            f"RUNGS={shown(text)}: the rung {rungs[0]} is not after schedule.learning_starts "
            f"({s.learning_starts}): nothing is learnt before it"
        )
    if rungs[-1] > s.total_steps:
        raise SpecError(
            f"RUNGS={shown(text)}: the rung {rungs[-1]} is beyond schedule.total_steps ({s.total_steps})"
        )
    n = spec.env.num_envs
    if off := [r for r in rungs if r % n]:  # a rung is a budget: it ends a step of all the games
        raise SpecError(
            f"RUNGS={shown(text)}: {', '.join(map(str, off))} not a multiple of env.num_envs ({n}): "
            f"the games step together, so a trial can stop only at every {n}th agent step"
        )
    return rungs


def search_name(experiment: str, keys: list[str]) -> str:
    """``cartpole`` over the learning rate and n -> ``cartpole.search-lr-n`` (as a sweep is named)."""
    labels = [_key_label(k) or k.replace(".", "-").replace("_", "-") for k in keys]
    name = f"{experiment}.search-{'-'.join(labels)}".lower()
    if len(name) <= NAME_MAX_CHARS - 6 and re.fullmatch(NAME_PATTERN, name):
        return name
    digest = hashlib.sha256("\n".join(keys).encode()).hexdigest()[:8]
    return f"{experiment[: NAME_MAX_CHARS - 22]}.search-{digest}"


def check_name(text: str) -> str:
    if len(text) > NAME_MAX_CHARS - 6 or not re.fullmatch(NAME_PATTERN, text):
        raise SpecError(
            f"NAME={shown(text)}: a search's name is lower-case letters, digits, '.', '_' and '-' "
            f"(at most {NAME_MAX_CHARS - 6}: its trials add .t<n>), never a path"
        )
    return text


def trial_variant(search: str, number: int) -> str:
    return f"{search}.t{number}"


@dataclass
class Config:
    """A search's own record (``RUNS/<search>/search.json``): what may not change (experiment,
    space, sampler, pruner, rungs, seeds, OVERRIDES) and what may (trials, max_running)."""

    search: str
    experiment: str
    space: list[Param]
    sampler: str
    pruner: str
    rungs: list[int]
    seeds: list[int]
    overrides: list[str]
    trials: int
    max_running: int
    results: str
    cluster: str

    FIXED = ("experiment", "space", "sampler", "pruner", "rungs", "seeds", "overrides")

    def record(self) -> dict[str, Any]:
        return {
            "search": self.search, "experiment": self.experiment, "space": [p.record() for p in self.space],
            "sampler": self.sampler, "pruner": self.pruner, "rungs": self.rungs, "seeds": self.seeds,
            "overrides": self.overrides, "trials": self.trials, "max_running": self.max_running,
            "results": self.results, "cluster": self.cluster,
        }  # fmt: skip

    @classmethod
    def from_record(cls, r: dict[str, Any]) -> Config:
        space = [
            Param(p["key"], (), p["low"], p["high"], p["log"], p["int"])
            if "low" in p
            else Param(p["key"], tuple(p["values"]))
            for p in r["space"]
        ]
        return cls(
            r["search"], r["experiment"], space, r["sampler"], r["pruner"], list(r["rungs"]),
            list(r["seeds"]),
            list(r["overrides"]), int(r["trials"]), int(r["max_running"]), r["results"], r["cluster"],
        )  # fmt: skip

    def grid_size(self) -> int | None:
        if any(p.is_range for p in self.space):
            return None
        return math.prod(len(p.values) for p in self.space)


def folder_of(runs_root: Path, search: str) -> Path:
    return Path(runs_root) / search


def read_config(folder: Path) -> Config | None:
    try:
        return Config.from_record(json.loads((folder / "search.json").read_text()))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SpecError(
            f"{folder / 'search.json'} is unreadable ({e}); restore it or choose another NAME"
        ) from None


def check_same(old: Config, new: Config) -> None:
    """An existing search is resumed (or extended with more TRIALS); any other change is refused."""
    a, b = old.record(), new.record()
    changed = [k for k in Config.FIXED if a[k] != b[k]]
    if changed:
        what = "; ".join(f"{k}: the search's {json.dumps(a[k])}, asked {json.dumps(b[k])}" for k in changed)
        raise SpecError(
            f"search {old.search} already exists with other settings ({what}); run it as it is"
            " (TRIALS may grow), or give the new one another NAME"
        )


# --- the study ---------------------------------------------------------------------------


def _optuna():
    import warnings

    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    return optuna


def journal_path(folder: Path) -> Path:
    return folder / "journal.log"


def make_pruner(cfg: Config):
    optuna = _optuna()
    n = len(cfg.rungs)
    if cfg.pruner == "sha":  # rung k is reported at step eta^k: Optuna's rung k is ours
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=1, reduction_factor=REDUCTION_FACTOR)
    if cfg.pruner == "hyperband":
        return optuna.pruners.HyperbandPruner(
            min_resource=1, max_resource=REDUCTION_FACTOR ** max(n - 1, 1), reduction_factor=REDUCTION_FACTOR
        )
    if cfg.pruner == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=MEDIAN_STARTUP_TRIALS, n_warmup_steps=0)
    return optuna.pruners.NopPruner()


def make_sampler(cfg: Config, number: int):
    optuna = _optuna()
    seed = SAMPLER_SEED + number
    if cfg.sampler == "grid":  # one seed for all: trial n takes point n of one shuffled order
        return optuna.samplers.GridSampler({p.key: list(p.values) for p in cfg.space}, seed=SAMPLER_SEED)
    if cfg.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    return optuna.samplers.TPESampler(seed=seed)


def load_study(folder: Path, cfg: Config, number: int = 0, storage=None):
    """The search's study (created on first use; loaded, writing nothing, after), its sampler
    seeded for trial ``number``."""
    optuna = _optuna()
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    if storage is None:
        storage = JournalStorage(JournalFileBackend(str(journal_path(folder))))
    given = {"sampler": make_sampler(cfg, number), "pruner": make_pruner(cfg)}
    try:
        return optuna.load_study(study_name=cfg.search, storage=storage, **given)
    except KeyError:  # not created yet
        return optuna.create_study(study_name=cfg.search, storage=storage, direction="maximize", **given)


def report_step(rung_index: int) -> int:
    """The step a rung's score is reported at: eta^k, so Optuna's successive-halving rung k
    (promotion at step min_resource * eta^k) is our rung k whatever its agent steps."""
    return REDUCTION_FACTOR**rung_index


def suggest(trial, cfg: Config) -> dict[str, str]:
    """The trial's value of each key, as override texts (a value of a set as typed)."""
    out = {}
    for p in cfg.space:
        if not p.is_range:
            out[p.key] = str(trial.suggest_categorical(p.key, list(p.values)))
        elif p.integer:
            out[p.key] = str(trial.suggest_int(p.key, int(p.low), int(p.high), log=p.log))
        else:
            out[p.key] = repr(float(trial.suggest_float(p.key, float(p.low), float(p.high), log=p.log)))
    return out


def prune_decision(study, cfg: Config, number: int, rung_index: int, score: float) -> tuple[bool, dict]:
    """Ask the pruner, on a replica of the study (in memory) holding this score, whether trial
    ``number`` stops at rung ``rung_index``; returns (prune, the system attributes the pruner
    set on it), which the caller records before applying any of it: the pruner's own writes
    (successive halving marks the rung it judged) never reach the journal half-done."""
    optuna = _optuna()
    replica = optuna.create_study(
        study_name=study.study_name, storage=optuna.storages.InMemoryStorage(), direction="maximize"
    )
    trials = study.get_trials(deepcopy=True)
    for t in trials:
        if t.number == number:
            t.intermediate_values = {**t.intermediate_values, report_step(rung_index): score}
    replica.add_trials(trials)
    mine = next(t for t in replica.get_trials(deepcopy=False) if t.number == number)
    before = dict(mine.system_attrs)
    prune = bool(make_pruner(cfg).prune(replica, replica._storage.get_trial(mine._trial_id)))
    after = replica._storage.get_trial(mine._trial_id).system_attrs
    return prune, {k: v for k, v in after.items() if before.get(k) != v}


# --- records -----------------------------------------------------------------------------


def trials_dir(folder: Path) -> Path:
    return folder / "trials"


def decisions_dir(folder: Path) -> Path:
    return folder / "decisions"


def read_trial(folder: Path, number: int) -> dict[str, Any] | None:
    """Trial ``number``'s record, or None where it is missing, torn or not a trial's record."""
    try:
        record = json.loads((trials_dir(folder) / f"{number}.json").read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("number") == number else None


def write_trial(folder: Path, record: dict[str, Any]) -> None:
    trials_dir(folder).mkdir(parents=True, exist_ok=True)
    atomic_write_text(trials_dir(folder) / f"{record['number']}.json", json.dumps(record, indent=1) + "\n")


def all_trials(folder: Path) -> list[dict[str, Any]]:
    out = []
    for path in trials_dir(folder).glob("*.json"):
        if path.stem.isdigit():
            record = read_trial(folder, int(path.stem))
            if record is not None:
                out.append(record)
    return sorted(out, key=lambda r: r["number"])


def decision_path(folder: Path, number: int, rung_index: int) -> Path:
    return decisions_dir(folder) / f"{number}-rung{rung_index}.json"


@contextlib.contextmanager
def decide_lock(folder: Path) -> Iterator[None]:
    """``RUNS/<search>/.decide.lock``: one decision at a time for the whole search."""
    folder.mkdir(parents=True, exist_ok=True)
    fd = _open_decide_lock(folder)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _open_decide_lock(folder: Path) -> int:
    return os.open(folder / ".decide.lock", os.O_RDWR | os.O_CREAT, 0o644)


def decide_once_ended(folder: Path, backend: Runs, say: Callable[[str], None] = print) -> bool:
    """Decide again once the runs a pass waited for in vain have ended. A run at its rung still
    ending after ENDING_WAIT_S (a slow teardown: SLURM's epilog, a large replay written out)
    leaves its trial's promotion unsubmitted, and where no other evaluation comes to decide,
    to nobody (status: "stalled"). The evaluation that decided watches those runs, up to
    ENDING_WATCH_S, while the search is not cancelled; returns whether it decided again."""
    pending = dict(backend.waited)
    deadline = time.monotonic() + ENDING_WATCH_S
    while pending:
        if (folder / CANCELLED_MARK).exists() or time.monotonic() > deadline:
            return False
        time.sleep(ENDING_WATCH_POLL_S)
        pending = {k: run for k, run in pending.items() if run_live_state(run, job_info(run)) is not None}
    backend.waited.clear()
    decide(folder, backend, say)
    return True


def wait_for_decision(folder: Path, say: Callable[[str], None] = print) -> None:
    """Return once no decision pass runs on the search in ``folder``: a cancel, once it has
    marked the search, waits for a pass already past its check of the mark, so that what that
    pass submits is on disk (run folders, ``sweep.json``) when the cancel lists the runs."""
    fd = _open_decide_lock(folder)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            say(f"{folder}: waiting for the decision under way to end, to cancel what it submits")
            fcntl.flock(fd, fcntl.LOCK_EX)
    finally:
        os.close(fd)


# --- what the runs say, and what trains them ----------------------------------------------


class Backend:
    """What :func:`decide` needs of the trials' runs; :class:`Runs` is the real one (run folders,
    jobs, RESULTS), the tests give hand-made scores."""

    def progress(self, cfg: Config, trial: dict, rung: int) -> tuple[str, str]:
        """('training' | 'at_rung' | 'failed', why) of the trial's runs towards ``rung`` steps."""
        raise NotImplementedError

    def score(self, cfg: Config, trial: dict, rung: int) -> float | None:
        """The evaluated mean reward at ``rung`` averaged over the seeds; None until all are in."""
        raise NotImplementedError

    def train(self, cfg: Config, trial: dict, rung: int) -> list[str]:
        """Submit the trial's runs not at ``rung`` and not queued or running; what was submitted."""
        raise NotImplementedError

    def evaluate(self, cfg: Config, trial: dict, rung: int) -> list[str]:
        """Restart an evaluation lost with everything (kill -9, a replaced machine); what started."""
        return []

    def check(self, cfg: Config, trial: dict) -> str | None:
        """Why the trial's spec is refused (a cross-field rule the sampled values break), or None."""
        return None


class Runs(Backend):
    """The trials' run folders and jobs. ``automatic``: a decision made by an evaluation as it
    ends, which leaves alone what a user cancelled (a run whose newest submission was
    cancelled, a search ``make cancel SWEEP=`` stopped): only ``make search`` again resumes it."""

    def __init__(self, runs_root: Path, automatic: bool = False):
        self.runs_root = Path(runs_root)
        self.automatic = automatic
        # runs waited for once to end (ENDING_WAIT_S), not again in this process: decide_once_ended
        self.waited: dict[Path, RunFolder] = {}

    def specs(self, cfg: Config, trial: dict, rung: int) -> list[ExperimentSpec]:
        out = []
        for seed in cfg.seeds:
            items = [*cfg.overrides, *trial["overrides"]]
            spec = load_experiment(cfg.experiment, seed, items, variant=trial["variant"])
            if rung < spec.schedule.total_steps:  # the last rung at the end: no budget, it finishes
                spec = load_experiment(
                    cfg.experiment, seed, [*items, f"resources.budget_steps={rung}"], variant=trial["variant"]
                )
            out.append(spec)
        return out

    def check(self, cfg: Config, trial: dict) -> str | None:
        try:
            self.specs(cfg, trial, cfg.rungs[0])
        except SpecError as e:
            return str(e)
        return None

    def _runs(self, cfg: Config, trial: dict) -> list[RunFolder]:
        return [RunFolder.of(self.runs_root, trial["variant"], s) for s in cfg.seeds]

    def progress(self, cfg: Config, trial: dict, rung: int) -> tuple[str, str]:

        at = 0
        for run in self._runs(cfg, trial):
            if newest_step(run) >= rung:
                at += 1
                continue
            status = run_status(run)
            if status is not None and status.state == "failed":
                return "failed", f"seed {run.seed} failed: {status.error or 'see make status'}"
        return (
            ("at_rung", "")
            if at == len(cfg.seeds)
            else ("training", f"{at} of {len(cfg.seeds)} seeds at the rung")
        )

    def score(self, cfg: Config, trial: dict, rung: int) -> float | None:
        import pyarrow.parquet as pq

        means = []
        for run in self._runs(cfg, trial):
            record = follow.record_of(run)
            if record is None:
                return None
            path = (
                Path(record["results"]) / "summary" / f"experiment={run.experiment}" / f"seed={run.seed}"
                / f"ckpt-{rung:010d}-{follow.own_protocol_id(run)}.parquet"
            )  # fmt: skip
            try:
                means.append(float(pq.read_table(path, columns=["reward_mean"]).column(0)[0].as_py()))
            except Exception:
                return None  # not evaluated yet (tables appear whole: absent, never half)
        return sum(means) / len(means)

    def cancelled(self, cfg: Config) -> bool:
        """``make cancel SWEEP=<search>`` marked it, maybe during this pass: the pass submits
        and waits for nothing more (the cancel waits for it; make search again resubmits what
        the pass left, as it does for a run stopped or killed)."""
        return (folder_of(self.runs_root, cfg.search) / CANCELLED_MARK).exists()

    def train(self, cfg: Config, trial: dict, rung: int) -> list[str]:

        todo_specs, todo_runs = [], []
        for spec in self.specs(cfg, trial, rung):
            if self.cancelled(cfg):
                return []
            run = RunFolder.of(self.runs_root, spec.name, spec.seed)
            if self._live(run, cfg):
                continue  # queued or training: it goes on
            if self.automatic and ledger.cancelled(ledger.read(run.ledger)):
                continue  # make cancel stopped it: make search again resumes it, nothing else
            if run.spec_path.exists() and sub.newest_step(run) >= rung:
                continue
            run, finished = sub.check_run_folder(spec, self.runs_root)
            if finished:
                continue
            todo_specs.append(spec)
            todo_runs.append(run)
        if not todo_specs or self.cancelled(cfg):
            return []
        record = variant_record(cfg, trial)
        slots = cfg.max_running * len(cfg.seeds) if cfg.cluster == "local" else None
        submitted = sub.submit(
            todo_specs, todo_runs, self.runs_root, cfg.cluster, max_running=slots, array_name=cfg.search,
            records=[record] * len(todo_specs), results_root=Path(cfg.results), follow=True,
        )  # fmt: skip
        return [f"seed {s.spec.seed} as {cfg.cluster} job {s.job.job_id}" for s in submitted]

    def _live(self, run: RunFolder, cfg: Config) -> bool:
        """Whether the run's attempt is queued or training. One alive at the steps it was asked
        for is ending (its last checkpoint written, the evaluation that decided this started
        from it): waited for, up to ``ENDING_WAIT_S``, so that a promotion's submission is not
        skipped as "still running" and left to nobody."""
        deadline = time.monotonic() + (0.0 if run.root in self.waited else ENDING_WAIT_S)
        while run_live_state(run, job_info(run)) is not None:
            if newest_step(run) < _asked_steps(run):
                return True
            if self.cancelled(cfg):
                return True  # nothing more is submitted: no wait, and nothing to watch
            if time.monotonic() > deadline:
                self.waited[run.root] = run
                return True
            time.sleep(ENDING_POLL_S)
        return False

    def evaluate(self, cfg: Config, trial: dict, rung: int) -> list[str]:

        out = []
        for spec, run in zip(self.specs(cfg, trial, rung), self._runs(cfg, trial), strict=True):
            if self.cancelled(cfg):
                break
            record = follow.record_of(run)
            if record is None or run_live_state(run, job_info(run)) is not None:
                continue
            if rung not in follow.waiting(run, record["results"], spec.evaluation):
                continue
            if _evaluation_running(run):
                continue
            started = follow.start(spec, run, str(self.runs_root), cfg.cluster)
            if started:
                out.append(f"seed {run.seed}: evaluation started ({started})")
        return out

    def alive(self, cfg: Config, trial: dict) -> bool:
        """Whether anything of the trial runs: a run's job, or an evaluation of one."""
        return any(
            run_live_state(run, job_info(run)) is not None or _evaluation_running(run)
            for run in self._runs(cfg, trial)
        )

    def steps(self, cfg: Config, trial: dict) -> int:

        return sum(newest_step(r) for r in self._runs(cfg, trial) if r.root.exists())


def _asked_steps(run: RunFolder) -> int:
    """The steps the run's current spec asks for: its budget, else its schedule's total."""
    try:
        spec = json.loads(run.spec_path.read_text())
        total = int(spec["schedule"]["total_steps"])
    except (OSError, ValueError, KeyError, TypeError):
        return 2**62  # unreadable: never taken for ending
    return target_steps(spec, total)


def _evaluation_running(run: RunFolder) -> bool:
    """Whether an evaluation of the run holds (or waits for) its lock, or was started and lives."""
    if _held(run.evaluation_lock_path) or _held(run.evaluation_wait_lock_path):
        return True

    try:
        last = json.loads(follow.started_path(run).read_text().splitlines()[-1])
    except (OSError, ValueError, IndexError):
        return False
    if last.get("cluster") == "local":
        return same_process(last.get("pid"), last.get("start_ticks"))
    return slurm_state(str(last.get("job_id")))[1] is not None


def variant_record(cfg: Config, trial: dict) -> dict[str, Any]:
    """The trial's ``variant.json``: as a sweep cell's (so ``make status`` lists the search with
    its sweeps, and ``make submit EXP=<trial>`` resubmits it), plus the search and the trial."""
    return {
        "experiment": cfg.experiment, "variant": trial["variant"], "cell": list(trial["overrides"]),
        "overrides": list(cfg.overrides), "sweep": cfg.search, "search": cfg.search, "trial": trial["number"],
    }  # fmt: skip


def write_grid(folder: Path, cfg: Config, variants: list[str]) -> None:
    """``RUNS/<search>/sweep.json``: the search's trials as a sweep's cells, for ``make status``."""
    grid = {
        "sweep": cfg.search, "experiment": cfg.experiment, "search": True,
        "keys": [p.key for p in cfg.space], "values": [p.text().partition("=")[2] for p in cfg.space],
        "cells": variants,
    }  # fmt: skip
    atomic_write_text(folder / "sweep.json", json.dumps(grid, indent=2) + "\n")


# --- the decision ------------------------------------------------------------------------


def decide(folder: Path, backend: Backend, say: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """One decision pass over the search in ``folder`` under its lock: each training trial's rung
    checked, scores reported, promoted or pruned; trials sampled up to ``TRIALS`` with at most
    ``MAX_RUNNING`` training. Idempotent: a pass repeated applies nothing twice. Returns the trials."""
    with decide_lock(folder):
        cfg = read_config(folder)
        if cfg is None:
            raise SpecError(f"{folder}: no search.json (not a search)")
        if getattr(backend, "automatic", False) and (folder / CANCELLED_MARK).exists():
            say(f"search {cfg.search} was cancelled (make cancel): make search again resumes it")
            return all_trials(folder)
        # a pass again where a promoted trial's runs needed no submission (already at its
        # next rung or training: a decision killed after submitting), so it is decided now
        # and not left waiting for an evaluation that has already been
        for _ in range(PASSES):
            trials, again = _decide(folder, cfg, backend, say)
            if not again:
                break
        return trials


def _decide(
    folder: Path, cfg: Config, backend: Backend, say: Callable[[str], None]
) -> tuple[list[dict[str, Any]], bool]:
    optuna = _optuna()
    TrialState = optuna.trial.TrialState
    study = load_study(folder, cfg)
    decisions_dir(folder).mkdir(parents=True, exist_ok=True)
    records = {r["number"]: r for r in all_trials(folder)}
    # a trial asked of the study but whose record a kill prevented: adopted, its values completed
    for t in study.get_trials(deepcopy=False):
        if t.number not in records and t.state == TrialState.RUNNING:
            records[t.number] = _new_record(folder, cfg, study, t, backend, say)
    for number in sorted(records):
        trial = records[number]
        if trial["state"] in FINAL_STATES:
            _settle(study, trial)  # a final state recorded but not told: told now
            continue
        if trial.get("duplicate_of") is not None:
            _mirror(folder, cfg, study, trial, records, say)
            continue
        k = trial["rung"]
        if trial["state"] == "promoted":
            continue  # waits for a slot below
        state, why = backend.progress(cfg, trial, cfg.rungs[k])
        if state == "failed":
            _finish(folder, study, trial, "failed", why, say)
            continue
        if state == "training":
            if trial["state"] != "training":
                trial["state"] = "training"
                write_trial(folder, trial)
            for line in backend.train(cfg, trial, cfg.rungs[k]):  # a run stopped or killed: resumed
                say(f"trial {number}: resubmitted {line}")
            continue
        score = backend.score(cfg, trial, cfg.rungs[k])
        if score is None:
            if trial["state"] != "evaluating":
                trial["state"] = "evaluating"
                write_trial(folder, trial)
            for line in backend.evaluate(cfg, trial, cfg.rungs[k]):
                say(f"trial {number}: {line}")
            continue
        decision = _decision(folder, cfg, study, trial, k, score)
        _apply(folder, cfg, study, trial, decision, say)
    again = _fill(folder, cfg, study, records, backend, say)

    # the grid's cells are trials with runs: one failed before training (its spec refused) has
    # none, and a cell without runs is a problem that every SWEEP= command names
    def has_runs(r: dict) -> bool:
        if r.get("duplicate_of") is not None:
            return False
        return r["state"] != "failed" or bool(find_runs(folder.parent, r["variant"]))

    trained = [r["variant"] for _, r in sorted(records.items()) if has_runs(r)]
    write_grid(folder, cfg, trained)
    return [records[n] for n in sorted(records)], again


def _decision(folder: Path, cfg: Config, study, trial: dict, k: int, score: float) -> dict[str, Any]:
    """The decision at rung ``k``: read if made before, else made and written (atomically)
    before any of its effects."""
    path = decision_path(folder, trial["number"], k)
    with contextlib.suppress(OSError, ValueError):
        return json.loads(path.read_text())
    last = k == len(cfg.rungs) - 1
    attrs: dict[str, Any] = {}
    if last:
        what, reason = "complete", f"reached the last rung ({cfg.rungs[k]} steps)"
    else:
        prune, attrs = prune_decision(study, cfg, trial["number"], k, score)
        what = "prune" if prune else "promote"
        best = max([score, *(float(v) for v in trial.get("scores", {}).values())])
        reason = _reason(cfg, prune, k, score, best)
    decision = {
        "trial": trial["number"], "rung": k, "steps": cfg.rungs[k], "score": score, "decision": what,
        "reason": reason, "system_attrs": attrs, "time": time.time(),
    }  # fmt: skip
    atomic_write_text(path, json.dumps(decision, indent=1) + "\n")
    return decision


def _reason(cfg: Config, prune: bool, k: int, score: float, best: float | None = None) -> str:
    at = f"at rung {k} ({cfg.rungs[k]} steps) with {score:.4g}"
    if cfg.pruner == "median" and best is not None and best != score:
        at += f" (its best so far {best:.4g})"
    if cfg.pruner == "none":
        return f"promoted {at}: no pruner"
    rule = {
        "sha": f"successive halving keeps the best 1/{REDUCTION_FACTOR} of the trials scored at this rung",
        "hyperband": f"Hyperband: its bracket's successive halving keeps the best 1/{REDUCTION_FACTOR}",
        "median": "the median pruner stops a trial whose best score so far is below the median of the "
        "completed trials at this rung",
    }[cfg.pruner]
    return f"{'pruned' if prune else 'promoted'} {at}: {rule}"


def _apply(folder: Path, cfg: Config, study, trial: dict, decision: dict, say: Callable[[str], None]) -> None:
    """The decision's effects, each idempotent: the score and the pruner's marks into the study,
    the trial's state into its record, the promotion's state (trained on when a slot frees)."""
    optuna = _optuna()
    k, score = decision["rung"], decision["score"]
    frozen = _frozen(study, trial["number"])
    if frozen.state == optuna.trial.TrialState.RUNNING:
        study._storage.set_trial_intermediate_value(frozen._trial_id, report_step(k), score)
        for key, value in decision["system_attrs"].items():
            study._storage.set_trial_system_attr(frozen._trial_id, key, value)
    trial.setdefault("scores", {})[str(cfg.rungs[k])] = score
    if decision["decision"] == "promote":
        trial.update(state="promoted", rung=k + 1, reason=decision["reason"])
        write_trial(folder, trial)
        say(f"trial {trial['number']} {values_text(trial)}: {decision['reason']}")
    else:
        final = "pruned" if decision["decision"] == "prune" else "complete"
        _finish(folder, study, trial, final, decision["reason"], say, score)


def _finish(folder, study, trial: dict, state: str, reason: str, say, score: float | None = None) -> None:
    trial.update(state=state, reason=reason)
    if score is not None:
        trial["value"] = score
    write_trial(folder, trial)
    _settle(study, trial)
    say(f"trial {trial['number']} {values_text(trial)}: {state}: {reason}")


def _frozen(study, number: int):
    """Trial ``number`` as the study holds it, or None when it was never asked."""
    return next((t for t in study.get_trials(deepcopy=False) if t.number == number), None)


def _settle(study, trial: dict) -> None:
    """Tell the study a final state the record holds, if it has not been told (a kill between)."""
    optuna = _optuna()
    TrialState = optuna.trial.TrialState
    frozen = _frozen(study, trial["number"])
    if frozen is None or frozen.state != TrialState.RUNNING:
        return
    try:
        if trial["state"] == "pruned":
            study.tell(trial["number"], state=TrialState.PRUNED)
        elif trial["state"] == "complete":
            study.tell(trial["number"], trial["value"])
        elif trial["state"] == "failed":
            study.tell(trial["number"], state=TrialState.FAIL)
    except RuntimeError as e:
        # the grid sampler's after_trial calls study.stop() once its grid is used up, which
        # raises outside study.optimize; the state is stored before it
        if "Study.stop" not in str(e):
            raise


def _new_record(folder: Path, cfg: Config, study, frozen, backend: Backend, say) -> dict[str, Any]:
    """The record of trial ``frozen`` (asked of the study): its values (completed where a kill
    left them half-suggested), its variant, state ``promoted`` at rung 0 (to be trained when a
    slot frees). A sampled spec the spec's rules refuse (a cross-field rule) fails the trial."""
    optuna = _optuna()
    sampling = load_study(folder, cfg, frozen.number, study._storage)
    values = suggest(optuna.trial.Trial(sampling, frozen._trial_id), cfg)
    trial = {
        "number": frozen.number, "variant": trial_variant(cfg.search, frozen.number), "values": values,
        "overrides": [f"{k}={v}" for k, v in values.items()], "state": "promoted", "rung": 0, "scores": {},
        "reason": "sampled",
    }  # fmt: skip
    original = _same_values(folder, trial)
    if original is not None:  # never trained twice: it takes the earlier trial's result
        trial.update(state="duplicate", duplicate_of=original, reason=f"the values of trial {original}")
    write_trial(folder, trial)
    if original is not None:
        say(f"trial {trial['number']} {values_text(trial)}: trial {original}'s values, whose result it takes")
        return trial
    refused = backend.check(cfg, trial)
    if refused:
        _finish(folder, study, trial, "failed", f"its spec is refused: {refused}", say)
    return trial


def _same_values(folder: Path, trial: dict) -> int | None:
    """The earlier trial (itself no duplicate) sampled at the same values: TPE samples a point
    of a small set space again. Its result is this one's (Optuna's FAQ answer to repeated
    parameters), so a point is never trained twice. None when the values are new."""
    for other in all_trials(folder):
        if (
            other["number"] < trial["number"]
            and other["values"] == trial["values"]
            and other.get("duplicate_of") is None
        ):
            return other["number"]
    return None


def _mirror(folder: Path, cfg: Config, study, trial: dict, records: dict, say) -> None:
    """A duplicate (:func:`_same_values`) takes its original's final state, scores and value
    once the original has one: its rung scores as intermediate values (so TPE ranks it as the
    original), none of the pruner's marks (successive halving does not count a point twice).
    A failure is taken too: the same values and seeds would fail the same way (a run fails
    only once its capped retries are spent); ``make submit EXP=<trial>`` retrains one by hand."""
    number = trial["duplicate_of"]
    original = records.get(number)
    if original is None or original["state"] not in FINAL_STATES:
        return  # waits, holding no training slot
    optuna = _optuna()
    frozen = _frozen(study, trial["number"])
    if frozen.state == optuna.trial.TrialState.RUNNING:
        for steps, score in original.get("scores", {}).items():
            if int(steps) in cfg.rungs:
                k = cfg.rungs.index(int(steps))
                study._storage.set_trial_intermediate_value(frozen._trial_id, report_step(k), score)
    trial.update(scores=dict(original.get("scores", {})), rung=original["rung"])
    why = f"the values of trial {number}, whose result it takes ({original['reason']})"
    _finish(folder, study, trial, original["state"], why, say, original.get("value"))


def _fill(folder: Path, cfg: Config, study, records: dict, backend: Backend, say) -> bool:
    """Train promoted trials, then new ones, while fewer than ``max_running`` train (or wait
    for the evaluation of their rung: the decision comes before more compute is committed).
    True when a promoted trial's runs needed no submission (the pass is worth repeating)."""

    def training() -> int:  # a trial holds its slot from its submission until its rung is decided
        return sum(1 for r in records.values() if r["state"] in ("training", "evaluating"))

    again = False
    for number in sorted(records):
        trial = records[number]
        if trial["state"] != "promoted":
            continue
        if training() >= cfg.max_running:
            return again
        again |= not _train(folder, cfg, trial, backend, say)
    while training() < cfg.max_running and len(study.get_trials(deepcopy=False)) < cfg.trials:
        number = len(study.get_trials(deepcopy=False))
        sampling = load_study(folder, cfg, number)
        frozen = sampling.ask()
        trial = _new_record(
            folder, cfg, sampling, sampling._storage.get_trial(frozen._trial_id), backend, say
        )
        records[trial["number"]] = trial
        if trial.get("duplicate_of") is not None:
            _mirror(folder, cfg, study, trial, records, say)  # at once where the original is final
        if trial["state"] == "promoted":
            _train(folder, cfg, trial, backend, say)
    return again


def _train(folder: Path, cfg: Config, trial: dict, backend: Backend, say) -> list[str]:
    """Submit the trial's runs to its rung; what was submitted (none: already there, or going)."""
    k = trial["rung"]
    done = backend.train(cfg, trial, cfg.rungs[k])
    trial["state"] = "training"
    write_trial(folder, trial)
    what = "sampled" if k == 0 else "promoted"
    say(
        f"trial {trial['number']} {values_text(trial)} ({what}): training to rung {k} ({cfg.rungs[k]} steps)"
        + (f": {', '.join(done)}" if done else "")
    )
    return done


def values_text(trial: dict) -> str:
    """The trial's sampled values as ``key=value`` items."""
    return " ".join(f"{k}={v}" for k, v in trial["values"].items())


def values_label(trial: dict) -> str:
    """:func:`values_text`, and the trial whose result it took where it is a duplicate."""
    same = trial.get("duplicate_of")
    return values_text(trial) + ("" if same is None else f" (trial {same}'s values: its result, not trained)")


def finished(folder: Path, cfg: Config) -> bool:
    trials = all_trials(folder)
    return len(trials) >= cfg.trials and all(t["state"] in FINAL_STATES for t in trials)


# --- status ------------------------------------------------------------------------------


def status_lines(runs_root: Path, name: str, backend: Runs | None = None) -> list[str]:
    """``make status SEARCH=<name>``: a line per trial, the best trial, the steps spent against
    a full grid (or the same trials unpruned) to the last rung."""
    folder = folder_of(runs_root, name)
    cfg = read_config(folder)
    if cfg is None:
        known = sorted(p.parent.name for p in Path(runs_root).glob("*/search.json"))
        raise SpecError(
            f"SEARCH={shown(name)}: no search of that name under {runs_root} "
            f"(searches: {', '.join(known) or 'none'})"
        )
    backend = backend or Runs(Path(runs_root))
    trials = all_trials(folder)
    header = ["trial", "state", "rung", *(f"@{r}" for r in cfg.rungs), "steps", "values"]
    rows, spent = [], 0
    for t in trials:
        steps = backend.steps(cfg, t)
        spent += steps
        scores = [f"{t['scores'][str(r)]:.4g}" if str(r) in t.get("scores", {}) else "-" for r in cfg.rungs]
        rung = f"{t['rung']} ({cfg.rungs[min(t['rung'], len(cfg.rungs) - 1)]})"
        rows.append([str(t["number"]), t["state"], rung, *scores, f"{steps:,}", values_label(t)])
    widths = [max(len(x) for x in col) for col in zip(header, *rows, strict=True)]
    fmt = lambda r: "  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)).rstrip()  # noqa: E731
    out = [
        f"search {cfg.search}: {cfg.experiment}, {len(trials)} of {cfg.trials} trials, "
        f"sampler {cfg.sampler}, "
        f"pruner {cfg.pruner}, rungs {', '.join(f'{r:,}' for r in cfg.rungs)} steps, seeds "
        f"{','.join(map(str, cfg.seeds))}, at most {cfg.max_running} training",
        fmt(header),
        *map(fmt, rows),
    ]
    best = best_trial(cfg, trials)
    if best is not None:
        t, k, score = best
        out.append(
            f"best: trial {t['number']} ({values_text(t)}): {score:.4g} at rung {k} ({cfg.rungs[k]:,} steps)"
        )
    else:
        out.append("best: none scored yet")
    full, what = full_steps(cfg)
    share = f" ({100 * spent / full:.0f}%)" if full else ""
    out.append(f"agent steps: {spent:,} spent{share}, against {full:,} for {what}")
    out.append(f"next: {_next(folder, cfg, trials, backend)}; journal {journal_path(folder)}")
    return out


def _next(folder: Path, cfg: Config, trials: list[dict], backend: Runs) -> str:
    """What the search does next: finished, cancelled, going on by itself, or stalled (no trial
    has a job or an evaluation that would decide it: killed, or an evaluation that failed)."""
    if finished(folder, cfg):
        return "finished"
    again = "the same make search again resumes it"
    if (folder / CANCELLED_MARK).exists():
        return f"cancelled (make cancel): {again}"
    waiting = [t for t in trials if t["state"] not in FINAL_STATES]
    if _lock_held(folder) or any(backend.alive(cfg, t) for t in waiting):
        return f"it goes on by itself (a decision follows each evaluation of a trial); after a kill, {again}"
    which = ", ".join(str(t["number"]) for t in waiting) or "none yet"
    return f"stalled: nothing runs that would decide it (trials waiting: {which}); {again}"


def _lock_held(folder: Path) -> bool:
    """Whether a decision pass holds the search's lock now."""
    return _held(folder / ".decide.lock")


def _held(path: Path) -> bool:
    """Whether a process holds (or waits for) the flock ``path``."""
    if not path.exists():
        return False
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def full_steps(cfg: Config) -> tuple[int, str]:
    """The agent steps of the search without pruning, and what that is: the full grid to the
    last rung (a space of value sets), else the same trials to the last rung, none pruned."""
    cells = cfg.grid_size()
    full = (cells if cells is not None else cfg.trials) * len(cfg.seeds) * cfg.rungs[-1]
    what = (
        f"the full grid ({cells} cells x {seeds_text(len(cfg.seeds))} to {cfg.rungs[-1]:,} steps)"
        if cells is not None
        else f"{cfg.trials} trials x {seeds_text(len(cfg.seeds))} to {cfg.rungs[-1]:,} steps, none pruned"
    )
    return full, what


def best_trial(cfg: Config, trials: list[dict]) -> tuple[dict, int, float] | None:
    """The best score at the deepest rung any trial was scored at."""
    for k in reversed(range(len(cfg.rungs))):
        scored = [
            (t, t["scores"][str(cfg.rungs[k])]) for t in trials if str(cfg.rungs[k]) in t.get("scores", {})
        ]
        if scored:
            t, score = max(scored, key=lambda x: (x[1], -x[0]["number"]))
            return t, k, score
    return None


# --- the command -------------------------------------------------------------------------


def configure(args) -> tuple[Config, Path]:
    """Every input of ``make search`` validated, nothing written: (the config, the run root)."""

    if not args.exp:
        raise SpecError("EXP is required: make search EXP=<experiment> SPACE='key=a,b' TRIALS=N")
    cluster = sub.resolve_cluster(args.cluster)
    if cluster == "debug":
        raise SpecError("CLUSTER=debug: a search's trials are jobs that run on their own; use local or slurm")
    overrides = parse_overrides(args.overrides)
    space = parse_space(args.space, args.exp, overrides)
    trials = parse_trials(args.trials)
    pruner = parse_choice("PRUNER", args.pruner, PRUNERS, DEFAULT_PRUNER)
    sampler = parse_choice("SAMPLER", args.sampler, SAMPLERS, DEFAULT_SAMPLER)
    ranges = [p.key for p in space if p.is_range]
    if sampler == "grid" and ranges:
        raise SpecError(
            f"SAMPLER=grid: {', '.join(ranges)} is a range; a grid needs a set of values for every key"
        )
    if sampler == "grid":
        cells = math.prod(len(p.values) for p in space)
        if trials > cells:
            raise SpecError(
                f"TRIALS={trials} with SAMPLER=grid: the grid has {cells} points; give TRIALS={cells}"
            )
    seeds_in = list(parse_seeds(args.seeds)) if args.seeds else [None]
    base = load_experiment(args.exp, seeds_in[0], overrides)
    seeds = [base.seed] if seeds_in == [None] else [int(s) for s in seeds_in if s is not None]
    rungs = parse_rungs(args.rungs, base)
    max_running = parse_max_running(args.max_running)
    if max_running is None:
        max_running = max(1, sub.local_slots(base) // len(seeds)) if cluster == "local" else SLURM_MAX_RUNNING
    name = check_name(args.name) if args.name else search_name(args.exp, [p.key for p in space])
    runs_root = runs_root_of(args.runs, writable=True)
    results_root = runs_root_of(args.results, writable=True, name="RESULTS", example="results")
    cfg = Config(
        name, args.exp, space, sampler, pruner, rungs, seeds, overrides, trials, max_running,
        str(results_root.resolve()), cluster,
    )  # fmt: skip
    _refuse_foreign_folder(folder_of(runs_root, name), name)
    old = read_config(folder_of(runs_root, name))
    if old is not None:
        check_same(old, cfg)
        if old.results != cfg.results:
            print(
                f"note: RESULTS={cfg.results} ignored: search {name} keeps its results in {old.results} "
                "(the trials' tables never split over two roots)",
                file=sys.stderr,
            )
        cfg.results = old.results  # the trials' tables never split over two roots
    return cfg, runs_root


def _refuse_foreign_folder(folder: Path, name: str) -> None:
    """A search writes ``search.json`` and ``sweep.json`` into ``RUNS/<NAME>``: never into a
    sweep's folder (its grid would be replaced) or an experiment's (its runs read as a search)."""
    if (folder / "search.json").exists():
        return  # this search's own folder (resumed; a torn record is named later)
    if (folder / "sweep.json").is_file():
        held = "a sweep's grid (sweep.json)"
    elif any(p.is_dir() and p.name.startswith(SEED_PREFIX) for p in _children(folder)):
        held = f"the runs of experiment {name!r} (seed-<n> folders)"
    else:
        return
    raise SpecError(f"NAME={name}: {folder} already holds {held}; give the search another NAME")


def _children(folder: Path) -> list[Path]:
    try:
        return list(folder.iterdir())
    except OSError:  # not there (a new search) or not a folder
        return []


def cmd_search(args) -> int:
    cfg, runs_root = configure(args)
    folder = folder_of(runs_root, cfg.search)
    with decide_lock(folder):
        old = read_config(folder)
        atomic_write_text(folder / "search.json", json.dumps(cfg.record(), indent=2) + "\n")
        (folder / CANCELLED_MARK).unlink(missing_ok=True)  # make search again: resumed
    print(f"search {cfg.search}{' (resumed)' if old else ''}: {cfg.trials} trials of {cfg.experiment}, rungs "
          f"{', '.join(f'{r:,}' for r in cfg.rungs)} steps, sampler {cfg.sampler}, pruner {cfg.pruner}, "
          f"at most {cfg.max_running} training")  # fmt: skip
    backend = Runs(runs_root)
    decide(folder, backend)
    runs_arg = "" if str(runs_root) == "runs" else f" RUNS={runs_root}"
    print(f"  status: make status SEARCH={cfg.search}{runs_arg}")
    print(
        "  go on:  by itself (a decision follows each evaluation of a trial); after a kill or on a new "
        f"machine, the same make search again resumes it; journal {journal_path(folder)}"
    )
    if not args.wait:
        return 0
    # the polls decide as a trial's evaluation does: what a user cancels while this waits
    # stays cancelled (this make search resumed only what was cancelled before it)
    backend = Runs(runs_root, automatic=True)
    stalled = 0
    while not finished(folder, cfg):
        time.sleep(POLL_S)
        if (folder / CANCELLED_MARK).exists():
            print(
                f"search {cfg.search} was cancelled (make cancel) while this waited: make search again "
                "resumes it",
                file=sys.stderr,
            )
            return 1
        decide(folder, backend)
        # nothing left that would decide it (a trial's run cancelled by hand, a kill): waiting
        # would never end; seen twice, a poll apart, so a job between two states is not taken for it
        what = _next(folder, cfg, all_trials(folder), backend)
        stalled = stalled + 1 if what.startswith("stalled") else 0
        if stalled == 2:
            print(f"search {cfg.search} {what}", file=sys.stderr)
            return 1
    print("\n".join(status_lines(runs_root, cfg.search, backend)))
    failed = [t["number"] for t in all_trials(folder) if t["state"] == "failed"]
    if failed:
        print(
            f"search {cfg.search}: trials {', '.join(map(str, failed))} failed (make status SEARCH=...)",
            file=sys.stderr,
        )
    return 1 if failed else 0


def cmd_status(args) -> int:
    print("\n".join(status_lines(Path(args.runs), args.search)))
    return 0
