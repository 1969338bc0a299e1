"""Learning is proven by learning: the same agent and trainer solve CartPole-v1."""

import numpy as np
import pytest
import torch

from dqn_core import checkpoint as ck
from dqn_core import trainer
from dqn_core.envs import CartPoleEnv
from dqn_core.run_folder import RunFolder
from dqn_core.trainer import build_network, train
from jobs.catalogue import load_experiment

pytestmark = pytest.mark.slow


def greedy_returns(net: torch.nn.Module, games: int, seed: int) -> list[float]:
    env = CartPoleEnv(seed=seed)
    returns = []
    for _ in range(games):
        obs, total, done = env.reset(), 0.0, False
        while not done:
            with torch.no_grad():
                action = int(net(torch.as_tensor(obs[None])).argmax())
            r = env.step(action)
            total += r.reward
            obs, done = r.obs, r.game_over or r.truncated
        returns.append(total)
    return returns


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_dqn_solves_cartpole(tmp_path, monkeypatch, caplog, precision):
    """fp32 is the reference; bf16 is the fast path, which must learn just as well. bf16 is
    forced on, so it is tested on CPUs the trainer would keep in fp32 (an MLP is cheap there)."""
    monkeypatch.setattr(trainer, "bf16_native", lambda device: True)
    spec = load_experiment("cartpole", overrides=[f"agent.precision={precision}"])
    run = RunFolder.of(tmp_path, spec.name, spec.seed)
    assert train(spec, run).status == "finished"
    assert f"({precision})" in caplog.text  # the run said which precision it trained in
    means = {}
    for d in sorted(ck.committed_dirs(run.checkpoints), key=lambda p: p.name):
        c = ck.verify(d)
        net = build_network(spec, 2, (4,))
        net.load_state_dict(ck.load_torch(c, "model"))
        means[c.step] = float(np.mean(greedy_returns(net, 20, seed=10_000)))
    torch.manual_seed(spec.seed)
    untrained = float(np.mean(greedy_returns(build_network(spec, 2, (4,)), 20, seed=10_000)))
    print(f"mean greedy return: untrained {untrained}, by checkpoint step {means}")
    assert untrained < 100  # it did not start out solved ...
    assert max(means.values()) >= 195, means  # ... and a checkpoint of the run solves it (20 greedy games)
