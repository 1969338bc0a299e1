"""The attempt ledger: one JSON line when an attempt starts and one when it ends.

An attempt with a start and no end was killed without warning (node failure, ``kill -9``,
an out-of-memory kill); the next attempt's start line shows it was resumed.
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CAUSES = ("finished", "already_finished", "preempted", "timeout", "crash", "failed")


def _append(path: Path, record: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line torn by a kill
    return records


@dataclass(frozen=True)
class Summary:
    attempts: int
    by_cause: dict[str, int]
    lost: int  # started, never ended
    last: dict[str, Any] | None

    @property
    def crashes(self) -> int:
        return self.by_cause.get("crash", 0)


def summarize(records: list[dict[str, Any]]) -> Summary:
    starts = [r for r in records if r.get("event") == "start"]
    end_records = [r for r in records if r.get("event") == "end"]
    ends = {r["attempt"] for r in end_records}
    by_cause: dict[str, int] = {}
    for r in end_records:
        by_cause[r["cause"]] = by_cause.get(r["cause"], 0) + 1
    lost = sum(1 for s in starts[:-1] if s["attempt"] not in ends)
    return Summary(len(starts), by_cause, lost, records[-1] if records else None)


def start_attempt(path: Path, job_id: str) -> int:
    attempt = summarize(read(path)).attempts + 1
    _append(
        path,
        {
            "event": "start",
            "attempt": attempt,
            "job_id": job_id,
            "node": socket.gethostname(),
            "pid": os.getpid(),
            "time": time.time(),
        },
    )
    return attempt


def end_attempt(path: Path, attempt: int, cause: str, step: int | None, error: str | None = None) -> None:
    assert cause in CAUSES, cause
    _append(
        path,
        {
            "event": "end",
            "attempt": attempt,
            "cause": cause,
            "step": step,
            "error": error,
            "time": time.time(),
        },
    )
