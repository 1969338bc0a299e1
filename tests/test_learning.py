"""Learning is proven by learning: the same agent and trainer solve CartPole-v1.

Three seeds per precision, judged together by the median of their best checkpoints (each
scored over 20 greedy games), so one unlucky run on one CPU's kernels does not decide the
verdict. ``python -m bench.learning --mutant ...`` shows this check failing for a broken agent
(no target sync, the terminal mask ignored, the TD error's sign flipped): README, Tests.
"""

import numpy as np
import pytest
import torch

from bench import learning
from dqn_core import machine, trainer
from jobs.catalogue import load_experiment

pytestmark = pytest.mark.slow

SEEDS = [0, 1, 2]


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_dqn_solves_cartpole(tmp_path, monkeypatch, caplog, precision):
    """fp32 is the reference; bf16 is the fast path, which must learn just as well. bf16 is
    forced on, so it is tested on CPUs the trainer would keep in fp32 (an MLP is cheap there)."""
    monkeypatch.setattr(machine, "bf16_native", lambda device: True)
    scores = learning.study(SEEDS, precision, tmp_path)
    assert caplog.text.count(f"({precision})") == len(SEEDS)  # each run said its precision
    spec = load_experiment("cartpole")
    torch.manual_seed(spec.seed)
    untrained = trainer.build_network(spec, 2, (4,))
    untrained_mean = float(
        np.mean(learning.greedy_returns(untrained, learning.EVAL_GAMES, learning.EVAL_SEED))
    )
    bests = [s.best for s in scores]
    print(f"{precision}: untrained {untrained_mean}; best per seed {bests}")
    for s in scores:
        print(f"  seed {s.seed}: by checkpoint step {s.by_step}")
    assert untrained_mean < 100  # it did not start out solved ...
    # ... and the seeds' median best checkpoint solves it (a mean of >= 195 over 20 games)
    assert learning.median_best(scores) >= learning.SOLVED_RETURN, bests


@pytest.mark.parametrize(
    "option",
    [
        "agent.double_dqn=true",
        "agent.dueling=true",
        "replay.n_step=3",
        "replay.prioritized=true",
        "agent.noisy=true",
        "agent.double_dqn=true agent.dueling=true agent.noisy=true replay.n_step=3 replay.prioritized=true",
    ],
)
def test_each_agent_option_solves_cartpole(tmp_path, option):
    """Each of the paper's next steps, on alone, learns as the plain agent does (fp32, the
    same seeds, the same bar)."""
    scores = learning.study(SEEDS, "fp32", tmp_path, tuple(option.split()))
    bests = [s.best for s in scores]
    print(f"{option}: best per seed {bests}")
    assert learning.median_best(scores) >= learning.SOLVED_RETURN, bests
