"""The training budgets results are matched at, and how a budget is written, once for the
tables, the plots' names and titles and the report page (so the same budget reads the same)."""

from __future__ import annotations

import math

BUDGETS = {  # the summary column a budget kind reads, and its scale
    "steps": ("checkpoint_step", 1.0),
    "lives": ("training_lives", 1.0),
    "hours": ("train_wall_s", 1 / 3600),
}
UNITS = {"steps": "agent steps", "lives": "training lives", "hours": "training hours"}


def label(budget: float, by: str, thousands: str = ",") -> str:
    """Steps and lives whole; hours with 2 decimals from one hour up and 3 significant digits
    below it, so the checkpoints of a short run (seconds apart) keep distinct labels and file
    names (at 2 decimals they all read 0.00 or 0.01)."""
    if by != "hours":
        return f"{int(budget):{thousands}}" if thousands else str(int(budget))
    decimals = 2 if budget >= 1 or budget <= 0 else 2 - math.floor(math.log10(budget))
    return f"{budget:{thousands}.{decimals}f}" if thousands else f"{budget:.{decimals}f}"
