"""Training metrics: TensorBoard event files (what CleanRL and SB3 users open) and a
machine-readable JSONL copy. Both are cut back to the resumed step on resume, so a requeued
run's curves show each step once."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any


def format_duration(seconds: float | None) -> str:
    """``1h05m`` / ``4m07s``; ``-`` when unknown, ``?`` when infinite (no speed yet)."""
    if seconds is None:
        return "-"
    if seconds == float("inf"):
        return "?"
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def atomic_write_text(path: Path, text: str, fsync: bool = True) -> None:
    """Replace ``path`` by rename from a temporary sibling: readers see old or new, never half.
    ``fsync=False``: the caller syncs once for many files (``os.sync()``) before it reports
    them written (a sweep's submit writes thousands)."""
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        if fsync:
            os.fsync(f.fileno())  # a crash after the rename must not leave an empty file
    os.replace(tmp, path)


class MetricsLog:
    """Appends ``{"kind": ..., "step": ..., ...}`` lines and mirrors scalars to TensorBoard."""

    def __init__(self, jsonl: Path, tensorboard_dir: Path, resume_step: int) -> None:
        jsonl.parent.mkdir(parents=True, exist_ok=True)
        if jsonl.exists() and resume_step == 0 and jsonl.stat().st_size:
            # a restart from nothing (no checkpoint survived): the old history is kept aside
            aside = jsonl.with_name(f"{jsonl.stem}.before-restart-{time.strftime('%Y%m%dT%H%M%S')}.jsonl")
            os.replace(jsonl, aside)
        elif jsonl.exists() and resume_step > 0:
            kept = [ln for ln in jsonl.read_text().splitlines() if _step_of(ln) <= resume_step]
            atomic_write_text(jsonl, "".join(ln + "\n" for ln in kept))
        self._file = open(jsonl, "a", buffering=1)  # noqa: SIM115  (closed in close())
        self._tb: Any = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step hides events at or after it: the resume step's own rows stay, as in the JSONL
            purge = resume_step + 1 if resume_step else None
            self._tb = SummaryWriter(str(tensorboard_dir), purge_step=purge)
        except ImportError:  # tensorboard is optional at run time; the JSONL copy always exists
            self._tb = None

    def write(self, kind: str, step: int, **values: float | int) -> None:
        self._file.write(json.dumps({"kind": kind, "step": step, **values}) + "\n")
        if self._tb is not None:
            for key, value in values.items():
                self._tb.add_scalar(f"{kind}/{key}", value, step)

    def flush(self) -> None:
        self._file.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


_UNREADABLE_STEP = 1 << 62  # beyond any step: a resume keeps lines up to its step, so this goes


def _step_of(line: str) -> int:
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return _UNREADABLE_STEP  # a torn last line from a kill: dropped on resume
