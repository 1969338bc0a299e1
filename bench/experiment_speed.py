"""Training speed of whole experiments, side by side in one invocation: what an option costs
per agent step, on this machine, measured in turn so that a noisy neighbour hits each alike.

    python -m bench.experiment_speed image-50k-buffer image-rainbow-lite [--steps 6000]
        [--learning-starts 2000] [--repeats 2]

Each experiment trains from step 0 with ``schedule.total_steps=--steps`` and updates from
``--learning-starts`` (checkpoints at both), everything else its own spec. The figure is the
learning phase's rate, (steps - learning_starts) / (training seconds between the two
checkpoints), the one that decides a long run's hours: the random steps before are an
emulator's speed. Prints one line per run and the ratio of the medians.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from dqn_core import checkpoint as ck
from dqn_core.run_folder import RunFolder
from dqn_core.trainer import train
from jobs.catalogue import load_experiment


def learning_steps_per_s(experiment: str, steps: int, learning_starts: int, root: Path) -> float:
    spec = load_experiment(
        experiment,
        seed=0,
        overrides=[
            f"schedule.total_steps={steps}",
            f"schedule.learning_starts={learning_starts}",
            f"checkpoint.dense_every_steps={learning_starts}",
            f"checkpoint.dense_until_steps={steps}",
            f"checkpoint.sparse_every_steps={learning_starts}",
        ],
    )
    run = RunFolder.of(root, spec.name, spec.seed)
    train(spec, run, progress_bar=False)
    wall_s = {
        c.step: ck.load_state(c)["counters"]["train_wall_s"]
        for c in (ck.verify(d, deep=False) for d in ck.committed_dirs(run.checkpoints))
    }
    return (steps - learning_starts) / (wall_s[steps] - wall_s[learning_starts])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("experiments", nargs="+")
    p.add_argument("--steps", type=int, default=6_000)
    p.add_argument("--learning-starts", type=int, default=2_000)
    p.add_argument("--repeats", type=int, default=2)
    a = p.parse_args()
    if not 0 < a.learning_starts < a.steps or a.steps % a.learning_starts:
        p.error("--learning-starts must be above 0, below --steps, and divide it")
    rates: dict[str, list[float]] = {e: [] for e in a.experiments}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.repeats):
            for e in a.experiments:
                rate = learning_steps_per_s(e, a.steps, a.learning_starts, Path(tmp) / f"{r}")
                rates[e].append(rate)
                print(f"{e} (run {r + 1}): {rate:.1f} steps/s with updates", flush=True)
    base = statistics.median(rates[a.experiments[0]])
    for e, rs in rates.items():
        median = statistics.median(rs)
        print(f"{e}: median {median:.1f} steps/s, {median / base:.2f}x {a.experiments[0]}")


if __name__ == "__main__":
    main()
