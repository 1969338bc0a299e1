"""The learning check: train the ``cartpole`` experiment over several seeds, score every
checkpoint with greedy games, and judge the seeds together.

One seed's best checkpoint sits near any bar one might set (188 on one CPU, 208 on another, for
the same code): a verdict from it depends on the machine's kernels. Several seeds judged by
their median keep the verdict while single runs move. The learning test calls :func:`study`;
``python -m bench.learning`` prints the distributions, and ``--mutant`` breaks the agent on
purpose to show that the check fails for a broken learner.

    python -m bench.learning --seeds 0-4 --precision fp32,bf16 [--mutant flipped-sign]
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from analysis.workers import results, spawned
from dqn_core import agent as agent_mod
from dqn_core import checkpoint as ck
from dqn_core import machine, trainer
from dqn_core.envs import CartPoleEnv
from dqn_core.run_folder import RunFolder
from dqn_core.spec import TrainingSpec
from jobs.catalogue import load_experiment
from jobs.inputs import parse_seeds

SOLVED_RETURN = 195.0  # CartPole-v1's classic "solved" mean return
EVAL_GAMES = 20
EVAL_SEED = 10_000  # the greedy games' seeds: apart from every training seed
MUTANTS = ("none", "no-target-sync", "no-terminal-mask", "flipped-sign")


@dataclass(frozen=True)
class SeedScore:
    seed: int
    precision: str
    by_step: dict[int, float]  # checkpoint step -> mean greedy return over EVAL_GAMES
    wall_s: float
    log: str = ""  # what the trainer logged (it names the precision it trained in)
    # stopped once solved (the test: then ``final`` is the checkpoint that solved it), else None
    stopped_at_step: int | None = None

    @property
    def best(self) -> float:
        return max(self.by_step.values())

    @property
    def final(self) -> float:
        return self.by_step[max(self.by_step)]


def greedy_returns(net: torch.nn.Module, games: int, seed: int) -> list[float]:
    """Whole CartPole games (500 steps at most) with the network's greedy action."""
    env = CartPoleEnv(seed=seed)
    returns = []
    for g in range(games):
        obs, total, done = env.reset(seed=seed + g), 0.0, False
        while not done:
            with torch.no_grad():
                action = int(net(torch.as_tensor(obs[None])).argmax())
            r = env.step(action)
            total += r.reward
            obs, done = r.obs, r.game_over or r.truncated
        returns.append(total)
    return returns


def _score(spec: TrainingSpec, ckpt: ck.Checkpoint) -> float:
    """A checkpoint's mean greedy return over EVAL_GAMES. The network is built under a forked
    RNG, so scoring between training steps leaves the run's own draws untouched."""
    with torch.random.fork_rng(devices=[]):
        net = trainer.build_network(spec, 2, (4,))
    net.load_state_dict(ck.load_torch(ckpt, "model"))
    net.eval()  # as the analysis plays: noisy layers with their mean weights
    return float(np.mean(greedy_returns(net, EVAL_GAMES, EVAL_SEED)))


class _StopWhenSolved:
    """The trainer's ``should_stop``: scores each checkpoint as soon as it is written, and stops
    the run at the first one that reaches the bar. The seed's verdict (its best checkpoint
    reaches the bar) is then decided, and the steps it trained are those of the full run (the
    same draws), so the check costs only the training it needs."""

    def __init__(self, spec: TrainingSpec, run: RunFolder) -> None:
        self.spec, self.run = spec, run
        self.every_steps = spec.checkpoint.dense_every_steps  # cartpole: dense to the end
        self.by_step: dict[int, float] = {}
        self._multiples_seen = 0

    def __call__(self, step: int) -> bool:
        """Called after each step, before that step's checkpoint is written: the checkpoint at
        a multiple of every_steps is scored at the next call (one step, or N games' steps,
        later), and a True makes the trainer write one more checkpoint there and stop."""
        written = (step - 1) // self.every_steps
        if written == self._multiples_seen:
            return False
        self._multiples_seen = written
        folder = self.run.checkpoint_dir(written * self.every_steps)
        if not folder.is_dir():  # before this attempt (a resumed folder): nothing new to score
            return False
        c = ck.verify(folder, deep=False)  # sizes only: load_torch reads the weights whole
        self.by_step[c.step] = _score(self.spec, c)
        return self.by_step[c.step] >= SOLVED_RETURN


def train_and_score(
    seed: int,
    precision: str,
    root: Path,
    overrides: tuple[str, ...] = (),
    stop_when_solved: bool = False,
) -> SeedScore:
    """Train the cartpole experiment for ``seed`` in ``root`` and score each checkpoint; with
    ``stop_when_solved``, only up to the first checkpoint that reaches the bar."""
    spec = load_experiment("cartpole", seed=seed, overrides=[f"agent.precision={precision}", *overrides])
    run = RunFolder.of(root, spec.name, spec.seed)
    if stop_when_solved and spec.checkpoint.dense_until_steps < spec.schedule.total_steps:
        raise ValueError("stop_when_solved watches dense checkpoints: dense_until_steps >= total_steps")
    watch = _StopWhenSolved(spec, run)
    t = time.monotonic()
    should_stop: Callable[[int], bool] = watch if stop_when_solved else lambda step: False
    outcome = trainer.train(spec, run, should_stop=should_stop, progress_bar=False)
    wall_s = time.monotonic() - t
    if outcome.status not in ("finished", "stopped"):
        raise RuntimeError(f"cartpole seed {seed} did not finish: {outcome}")
    by_step = dict(watch.by_step)
    for d in ck.committed_dirs(run.checkpoints):
        c = ck.verify(d)
        stop_checkpoint = outcome.status == "stopped" and c.step == outcome.step
        if c.step not in by_step and not stop_checkpoint:
            by_step[c.step] = _score(spec, c)
    stopped_at_step = outcome.step if outcome.status == "stopped" else None
    return SeedScore(seed, precision, dict(sorted(by_step.items())), wall_s, stopped_at_step=stopped_at_step)


class _Lines(logging.Handler):
    """Keeps the messages logged in a worker, to return with its score."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(self.format(record))


def _train_and_score_here(
    seed: int,
    precision: str,
    root: Path,
    overrides: tuple[str, ...],
    mutant_name: str,
    stop_when_solved: bool,
) -> SeedScore:
    """One seed, in a worker process of its own (it patches the process): bf16 forced on (the
    learning test measures it on every CPU), the mutant applied, the trainer's log kept."""
    machine.bf16_native = lambda device: True
    lines = _Lines()
    logging.getLogger("dqn_core").addHandler(lines)
    logging.getLogger("dqn_core").setLevel(logging.INFO)
    with mutant(mutant_name):
        score = train_and_score(seed, precision, root, overrides, stop_when_solved)
    return replace(score, log="\n".join(lines.lines))


def study(
    seeds: list[int],
    precision: str,
    root: Path,
    overrides: tuple[str, ...] = (),
    mutant_name: str = "none",
    workers: int | None = None,
    stop_when_solved: bool = False,
) -> list[SeedScore]:
    """Every seed trained and scored, ``workers`` at a time (default: one per usable core; the
    cartpole experiment trains on one thread). Always in worker processes, each a fresh
    interpreter (spawn, not fork: a forked torch thread pool can hang): what a worker patches
    stays there, and what it needs comes as arguments. A Ctrl-C is answered here alone, and it
    or a seed's failure ends the other seeds at once. A script that calls this needs the
    ``if __name__ == "__main__"`` guard that spawn asks for."""
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    workers = workers or min(len(seeds), len(os.sched_getaffinity(0)))
    jobs = [
        (s, precision, root / f"{precision}-{s}", overrides, mutant_name, stop_when_solved) for s in seeds
    ]
    with spawned(workers, [(_train_and_score_here, job) for job in jobs]) as futures:
        return results(futures)  # a seed's failure as it happens: the others are ended


def median_best(scores: list[SeedScore]) -> float:
    """The seeds' lower median of their best checkpoints: with four seeds, three must reach a
    bar (a plain median of four would pass with two, the mean of the middle pair)."""
    return statistics.median_low(s.best for s in scores)


@contextmanager
def mutant(name: str) -> Iterator[None]:
    """Break the agent one way for the duration (to show the learning check catches it)."""
    if name == "none":
        yield
        return
    cls = agent_mod.DQNAgent
    saved = cls.td_target, cls.td_loss, cls.sync_target
    if name == "no-target-sync":
        cls.sync_target = lambda self: None
    elif name == "no-terminal-mask":
        cls.td_target = lambda self, rewards, terminated, next_q, discounts=None: (
            rewards + (self.gamma if discounts is None else discounts) * next_q
        )
    elif name == "flipped-sign":  # gradient ascent on the TD error
        cls.td_loss = lambda self, q, target, weights=None: -saved[1](self, q, target, weights)
    else:
        raise ValueError(f"mutant {name!r}: expected one of {', '.join(MUTANTS)}")
    try:
        yield
    finally:
        cls.td_target, cls.td_loss, cls.sync_target = saved


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0-3", help="e.g. 0-4 or 0,3,7 (the learning test: 0-3)")
    p.add_argument("--precision", default="fp32,bf16", help="fp32, bf16 or both (comma-separated)")
    p.add_argument("--mutant", default="none", choices=MUTANTS)
    p.add_argument("--overrides", default="", help="dotted overrides of the cartpole spec, for tuning")
    p.add_argument("--workers", type=int, default=None, help="seeds trained at once (default: one per core)")
    p.add_argument(
        "--stop-when-solved",
        action="store_true",
        help="as the test does: stop each seed at its first checkpoint that reaches the bar",
    )
    a = p.parse_args()
    if a.workers is not None and a.workers < 1:
        p.error(f"--workers: at least 1, got {a.workers}")
    seeds = parse_seeds(a.seeds)
    flags = machine.cpu_flags() & {"amx_bf16", "avx512_bf16", "avx2"}
    print(f"CPU: {machine.cpu_info('model name')} ({', '.join(sorted(flags)) or 'no listed flags'})")
    # bf16 is forced on in the workers, as in the learning test, so it is measured even on CPUs
    # without bf16 units
    with tempfile.TemporaryDirectory() as tmp:
        for precision in a.precision.split(","):
            overrides = tuple(a.overrides.split())
            scores = study(seeds, precision, Path(tmp), overrides, a.mutant, a.workers, a.stop_when_solved)
            for s in scores:
                steps = " ".join(f"{v:.0f}" for _, v in sorted(s.by_step.items()))
                end = f"stopped at step {s.stopped_at_step}" if s.stopped_at_step else f"final {s.final:.1f}"
                print(
                    f"{a.mutant} {precision} seed {s.seed}: best {s.best:.1f} {end} "
                    f"({s.wall_s:.0f} s) by checkpoint: {steps}"
                )
            print(
                f"{a.mutant} {precision}: lower median best {median_best(scores):.1f}, "
                f"bests {sorted(round(s.best, 1) for s in scores)}, "
                f"finals {sorted(round(s.final, 1) for s in scores)}"
            )


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:  # study has already ended the seeds' workers
        print("interrupted: the seeds in training were ended (their runs were temporary)", file=sys.stderr)
        sys.exit(130)
