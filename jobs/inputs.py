"""The command line's own values read once, for every entry point (jobs, analysis, bench):
seeds, MAX_RUNNING and the run-root folders. Each mistake is one SpecError naming the variable."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from dqn_core.spec import shown
from jobs.catalogue import SpecError
from jobs.spec import SEED_MAX

MAX_SEEDS = 10_000  # one job array


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0..4]; ``"1,3,7"`` -> [1, 3, 7]; ranges and lists may mix. Each seed as
    :func:`parse_seed` reads one."""
    shown = _shown(text)
    seeds: list[int] = []
    for part in text.replace(" ", ",").split(","):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        low, high = _seed_number(lo), _seed_number(hi) if sep else _seed_number(lo)
        if low is None or high is None:
            raise SpecError(
                f"SEEDS={shown}: expected a range like 0-4 or a list like 0,2,5 of seeds from 0 to "
                f"{SEED_MAX} (plain digits: no sign, '_' or other scripts' digits)"
            )
        if not 0 <= high - low < MAX_SEEDS:
            raise SpecError(f"SEEDS={shown}: a range of 1 to {MAX_SEEDS} seeds, low-high")
        seeds.extend(range(low, high + 1))
        if len(seeds) > MAX_SEEDS:
            raise SpecError(f"SEEDS={shown}: more seeds than one job array's {MAX_SEEDS}")
    if not seeds or len(set(seeds)) != len(seeds):
        raise SpecError(f"SEEDS={shown}: expected distinct seeds, e.g. 0-4 or 0,2,5")
    return seeds


def seeds_text(n: int) -> str:
    """``n`` seeds as a message says it: "1 seed", never "1 seeds"."""
    return "1 seed" if n == 1 else f"{n} seeds"


def parse_seed(text: str) -> int:
    """``SEED``: plain ASCII digits, below 2^31 (``"²".isdigit()`` is true in Python, and
    ``int()`` takes ``+3``, ``0_0`` and other scripts' digits): the one reading of a seed, for
    ``SEED``, each seed of ``SEEDS`` and the analysis' ``SEED``."""
    seed = _seed_number(text)
    if seed is None:
        raise SpecError(
            f"SEED={_shown(text)}: expected an integer from 0 to {SEED_MAX} "
            "(plain digits: no sign, '_' or other scripts' digits)"
        )
    return seed


def _seed_number(text: str) -> int | None:
    if not (text.isascii() and text.isdigit()) or len(text) > len(str(SEED_MAX)) + 8:
        return None
    seed = int(text)
    return seed if seed <= SEED_MAX else None


def _shown(text: str) -> str:
    return shown(text)


def runs_root_of(text: str, writable: bool = False, name: str = "RUNS", example: str = "runs") -> Path:
    """``RUNS`` (or another folder variable, ``name``): a folder, or (``writable``, for submit) a
    path where one can be made. Whether it can is tried: the folder (and a probe in it) is
    created and what was created removed, so nothing is left behind (``os.access`` says yes to
    root on /proc, and a dangling symlink is no folder to make)."""
    if not text.strip():
        raise SpecError(f"{name} is empty: name the folder, e.g. {name}={example}")
    root = Path(text)
    if root.exists() and not root.is_dir():
        raise SpecError(f"{name}={_shown(text)} is a file, not a folder")
    if root.is_symlink() and not root.exists():
        target = _shown(os.readlink(root))
        raise SpecError(f"{name}={_shown(text)} is a symlink to {target}, which does not exist")
    created: list[Path] = []  # what the probe below makes, outermost first
    missing = root
    while not missing.exists() and not missing.is_symlink() and missing != missing.parent:
        created.insert(0, missing)
        missing = missing.parent
    if missing.exists() and not missing.is_dir():
        raise SpecError(f"{name}={_shown(text)}: {_shown(str(missing))} is a file, not a folder")
    if not writable:
        return root
    try:
        for tries_left in (2, 1, 0):  # another submit's probe may remove the folder meanwhile
            root.mkdir(parents=True, exist_ok=True)
            try:
                created.append(Path(tempfile.mkdtemp(prefix=".runs-probe-", dir=root)))
                break
            except FileNotFoundError:
                if not tries_left:
                    raise
    except OSError as e:
        raise SpecError(
            f"{name}={_shown(text)}: no folder can be made or written there "
            f"({e.strerror or e}{f': {e.filename}' if e.filename else ''})"
        ) from None
    finally:
        for path in reversed(created):
            with contextlib.suppress(OSError):
                path.rmdir()
    return root


def parse_max_running(text: str | None) -> int | None:
    """``MAX_RUNNING``: how many runs of one submission train at once (an array's ``%N``)."""
    if text in (None, ""):
        return None
    raw = str(text)
    if not (raw.isascii() and raw.isdigit()) or not 1 <= int(raw[:7]) <= 100_000:
        raise SpecError(f"MAX_RUNNING={_shown(raw)}: expected a whole number from 1 to 100000")
    return int(raw)
