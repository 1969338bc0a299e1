"""Every path of a run, in one place. The run folder is the truth about a run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RunFolder:
    """``RUNS/<experiment>/seed-<seed>/`` and everything under it."""

    root: Path

    @classmethod
    def of(cls, runs_root: Path | str, experiment: str, seed: int) -> RunFolder:
        return cls(Path(runs_root) / experiment / f"seed-{seed}")

    @property
    def spec_path(self) -> Path:
        return self.root / "spec.json"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    def checkpoint_dir(self, step: int) -> Path:
        return self.checkpoints / f"step-{step:010d}"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics"

    @property
    def metrics_jsonl(self) -> Path:
        """Machine-readable training metrics, one JSON object a line (kind: episode|train)."""
        return self.metrics / "train.jsonl"

    @property
    def tensorboard(self) -> Path:
        return self.metrics / "tensorboard"

    @property
    def ledger(self) -> Path:
        """The attempt ledger, one JSON object a line (written by the job layer)."""
        return self.root / "attempts.jsonl"

    @property
    def progress(self) -> Path:
        """A small JSON file the trainer rewrites now and then: step, steps/s, time."""
        return self.root / "progress.json"
