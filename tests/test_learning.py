"""Learning is proven by learning: the same agent and trainer solve CartPole-v1.

Four seeds per precision, judged together by the lower median of their best checkpoints (each
scored over 20 greedy games): three of the four must reach the bar, so one unlucky run on one
CPU's kernels does not decide the verdict. The seeds train side by side in worker processes,
one per core (four seeds on two cores take the time of two rounds, as three would).
``python -m bench.learning --mutant ...`` shows this check failing for a broken agent (no
target sync, the terminal mask ignored, the TD error's sign flipped): README, Tests.
"""

import statistics

import numpy as np
import pytest
import torch

from bench import learning
from dqn_core import trainer
from jobs.catalogue import load_experiment

pytestmark = pytest.mark.slow

SEEDS = [0, 1, 2, 3]


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_dqn_solves_cartpole(tmp_path, precision):
    """fp32 is the reference; bf16 is the fast path, which must learn just as well. bf16 is
    forced on, so it is tested on CPUs the trainer would keep in fp32 (an MLP is cheap there)."""
    scores = learning.study(SEEDS, precision, tmp_path)
    for s in scores:  # each run trained in the precision asked for, and said so
        assert f"({precision})" in s.log, s.log
    untrained = []  # each seed's starting network (one init in five scores ~90: judged together too)
    for seed in SEEDS:
        torch.manual_seed(seed)
        net = trainer.build_network(load_experiment("cartpole", seed=seed), 2, (4,))
        untrained.append(
            float(np.mean(learning.greedy_returns(net, learning.EVAL_GAMES, learning.EVAL_SEED)))
        )
    bests = [s.best for s in scores]
    print(f"{precision}: untrained per seed {untrained}; best per seed {bests}")
    for s in scores:
        print(f"  seed {s.seed}: by checkpoint step {s.by_step}")
    assert statistics.median(untrained) < 100  # it did not start out solved ...
    # ... and three of the four seeds' best checkpoints solve it (a mean of >= 195 over 20 games)
    assert learning.median_best(scores) >= learning.SOLVED_RETURN, bests


@pytest.mark.parametrize(
    "option",
    [
        "agent.double_dqn=true",
        "agent.dueling=true",
        "replay.n_step=3",
        "replay.prioritized=true",
        "agent.noisy=true",
        "env.num_envs=4",
        "agent.double_dqn=true agent.dueling=true agent.noisy=true replay.n_step=3 replay.prioritized=true",
    ],
)
def test_each_agent_option_solves_cartpole(tmp_path, option):
    """Each of the paper's next steps, on alone, learns as the plain agent does (fp32, the
    same seeds, the same bar); parallel actors with four games side by side."""
    scores = learning.study(SEEDS, "fp32", tmp_path, tuple(option.split()))
    bests = [s.best for s in scores]
    print(f"{option}: best per seed {bests}")
    for s in scores:
        print(f"  seed {s.seed}: by checkpoint step {s.by_step}")
    assert learning.median_best(scores) >= learning.SOLVED_RETURN, bests
