"""The training budgets results are matched at, and how a budget is written, once for the
tables, the plots' names and titles and the report page (so the same budget reads the same)."""

from __future__ import annotations

import math
from collections.abc import Iterable

BUDGETS = {  # the summary column a budget kind reads, and its scale
    "steps": ("checkpoint_step", 1.0),
    "lives": ("training_lives", 1.0),
    "hours": ("train_wall_s", 1 / 3600),
}
UNITS = {"steps": "agent steps", "lives": "training lives", "hours": "training hours"}


def label(budget: float, by: str, thousands: str = ",", extra_decimals: int = 0) -> str:
    """Steps and lives whole; hours with 2 decimals from one hour up and 3 significant digits
    below it, so the checkpoints of a short run (seconds apart) keep distinct labels and file
    names (at 2 decimals they all read 0.00 or 0.01); ``extra_decimals`` more where a table's
    budgets need them (:func:`labels`)."""
    if not math.isfinite(budget):
        return str(budget)
    if by != "hours":
        return f"{int(budget):{thousands}}" if thousands else str(int(budget))
    shown = float(f"{budget:.3g}")  # the digits it keeps decide how many: 0.9996 is 1.00, not 1.000
    decimals = 2 if shown >= 1 or shown <= 0 else 2 - math.floor(math.log10(shown))
    decimals += extra_decimals
    return f"{budget:{thousands}.{decimals}f}" if thousands else f"{budget:.{decimals}f}"


def labels(values: Iterable[float], by: str, thousands: str = ",") -> dict[float, str]:
    """The labels of one table's budgets: :func:`label`'s, with as many more decimals (up to 4)
    as keep two budgets from reading the same (two seeds' checkpoints can be 0.2 s apart)."""
    distinct = sorted(set(values))
    for extra in range(5):
        out = {v: label(v, by, thousands, extra) for v in distinct}
        if len(set(out.values())) == len(distinct):
            break
    return out


def grid(values: Iterable[float]) -> list[float]:
    """The matched budgets of these checkpoint budgets (every one of them, in order): values
    within a relative 1e-9 are one budget."""
    out: list[float] = []
    for b in sorted(values):
        if not out or b > out[-1] * (1 + 1e-9):
            out.append(b)
    return out


def newest_within(seed_rows: list[dict], by: str, budget: float) -> dict | None:
    """A seed's result at ``budget``: its newest checkpoint row within it, or None where the seed
    has not been trained that far (its newest checkpoint is not carried forward). Two
    checkpoints may share a budget (no life lost between them): the newer one counts."""
    column, scale = BUDGETS[by]
    if max(r[column] for r in seed_rows) * scale < budget * (1 - 1e-9):
        return None
    within = [r for r in seed_rows if r[column] * scale <= budget * (1 + 1e-9)]
    return max(within, key=lambda r: (r[column], r["checkpoint_step"])) if within else None


def lives_across_games(games: Iterable[str]) -> str:
    """Why a table by training lives does not line up several games ('' for one game): a life
    is another thing in each, and a training "life" of a game without lives is a whole game."""
    from dqn_core.games import game

    names = sorted(set(games))
    if len(names) <= 1:
        return ""
    without = []
    for name in names:
        try:
            if not game(name).has_lives:
                without.append(name)
        except (ValueError, RuntimeError):  # not a game of the installed ALE: nothing to say of it
            continue
    text = f"Training lives across {len(names)} games ({', '.join(names)}): a life is another thing in each"
    if without:
        text += f", and in {', '.join(without)} (no lives) a training life is a whole game"
    return f"{text}. Budgets of agent steps line the games up (BY=steps)."
