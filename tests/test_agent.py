import numpy as np
import pytest
import torch
from torch import nn

from dqn_core.agent import DQNAgent
from dqn_core.replay import Batch

pytestmark = pytest.mark.unit


class TableQ(nn.Module):
    """Q(s) = a learnable row per integer state: easy to compute targets by hand."""

    def __init__(self, table: list[list[float]]) -> None:
        super().__init__()
        self.table = nn.Parameter(torch.tensor(table))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.table[obs.long().squeeze(-1)]


def make_agent(gamma: float = 0.9, double: bool = False) -> DQNAgent:
    table = [[0.0, 1.0], [2.0, 5.0], [3.0, -1.0]]
    agent = DQNAgent(
        TableQ(table),
        TableQ(table),
        2,
        learning_rate=0.1,
        gamma=gamma,
        max_grad_norm=100.0,
        adam_eps=1e-8,
        device=torch.device("cpu"),
        double=double,
    )
    with torch.no_grad():  # a target that differs from the online net
        agent.target.table.copy_(torch.tensor([[0.0, 0.0], [10.0, 4.0], [-2.0, 6.0]]))
    return agent


def test_td_target_and_huber_loss_on_a_hand_built_batch():
    agent = make_agent(gamma=0.9)
    batch = Batch(
        obs=np.array([[0], [1], [2]]),
        actions=np.array([1, 0, 1]),
        rewards=np.array([1.0, 0.0, 2.0], np.float32),
        next_obs=np.array([[1], [2], [0]]),
        terminated=np.array([False, False, True]),
    )
    # targets: 1 + 0.9*max(10,4) = 10; 0 + 0.9*max(-2,6) = 5.4; terminal: 2
    # q(s,a):  1, 2, -1 -> errors 9, 3.4, 3 -> Huber: 8.5, 2.9, 2.5 -> mean 4.6333
    stats = agent.update(batch)
    assert abs(float(stats.loss) - np.mean([8.5, 2.9, 2.5])) < 1e-5
    assert abs(float(stats.mean_q) - (1 + 2 - 1) / 3) < 1e-6
    # Adam moves each used Q-value towards its target by about the learning rate
    new = agent.online.table.detach()
    assert new[0, 1] > 1.0 and new[1, 0] > 2.0 and new[2, 1] > -1.0
    assert new[0, 0] == 0.0  # untouched entries stay


def test_double_dqn_target_takes_the_online_argmax_and_the_target_value():
    batch_next = torch.tensor([[1], [2], [0]])
    # online rows: s1 [2, 5] -> argmax 1, s2 [3, -1] -> argmax 0, s0 [0, 1] -> argmax 1
    # target rows: s1 [10, 4], s2 [-2, 6], s0 [0, 0]
    plain = make_agent().next_value(batch_next)
    double = make_agent(double=True).next_value(batch_next)
    assert plain.tolist() == [10.0, 6.0, 0.0]  # max of the target's row
    assert double.tolist() == [4.0, -2.0, 0.0]  # the target's value of the online's choice
    # and through a whole update: target 1 + 0.9 * 4 = 4.6 for (s0, a1), whose q is 1
    agent = make_agent(double=True)
    one = Batch(
        np.array([[0]]), np.array([1]), np.array([1.0], np.float32), np.array([[1]]), np.array([False])
    )
    assert abs(float(agent.update(one).loss) - (3.6 - 0.5)) < 1e-5  # Huber of an error of 3.6


def test_dueling_head_is_value_plus_mean_subtracted_advantage():
    from dqn_core.networks import DuelingHead, build_q_network

    torch.manual_seed(0)
    head = DuelingHead(8, 4)
    x = torch.randn(5, 8)
    q = head(x)
    value, advantage = head.value(x), head.advantage(x)
    torch.testing.assert_close(q.mean(dim=1, keepdim=True), value)  # the advantages average to 0
    torch.testing.assert_close(q - value, advantage - advantage.mean(dim=1, keepdim=True))
    for observation, shape in (("image", (4, 84, 84)), ("ram", (128,))):
        net = build_q_network(observation, 3, shape, (16,), dueling=True)
        assert isinstance(net.body[-1], DuelingHead)  # the Q head, kept out of autocast
        obs = torch.zeros((2, *shape), dtype=torch.uint8)
        assert net(obs).shape == (2, 3)


def test_sync_target_and_epsilon_greedy():
    agent = make_agent()
    agent.sync_target()
    assert torch.equal(agent.target.table, agent.online.table)
    rng = np.random.default_rng(0)
    assert all(agent.act(np.array([1]), 0.0, rng) == 1 for _ in range(20))  # argmax of [2, 5]
    actions = {agent.act(np.array([1]), 1.0, rng) for _ in range(50)}
    assert actions == {0, 1}


def test_state_dict_round_trip():
    a, b = make_agent(), make_agent()
    a.update(
        Batch(np.array([[0]]), np.array([0]), np.array([1.0], np.float32), np.array([[1]]), np.array([False]))
    )
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.online.table, b.online.table)
    assert a.optimizer.state_dict()["state"].keys() == b.optimizer.state_dict()["state"].keys()


def _nature_agent(precision: str) -> DQNAgent:
    from dqn_core.networks import NatureCNN

    torch.manual_seed(0)
    online, target = NatureCNN(4, 4), NatureCNN(4, 4)
    return DQNAgent(online, target, 4, 1e-4, 0.99, 1.0, 1e-7, torch.device("cpu"), precision)


def test_bf16_updates_track_fp32_losses():
    """The fast path computes the same losses as fp32, within bf16's rounding, over a run of
    updates from the same weights on the same batches (so its gradients point the same way)."""
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (8, 4, 84, 84), dtype=np.uint8)  # a few screens, revisited
    batches = []
    for _ in range(30):
        i, j = rng.integers(0, 8, 32), rng.integers(0, 8, 32)
        batches.append(
            Batch(frames[i], rng.integers(0, 4, 32), rng.random(32).astype(np.float32), frames[j], j == 0)
        )
    agents = {p: _nature_agent(p) for p in ("fp32", "bf16")}
    assert agents["bf16"].online.body[0].weight.is_contiguous(memory_format=torch.channels_last)
    losses = {p: [float(a.update(b).loss) for b in batches] for p, a in agents.items()}
    fp32, bf16 = np.array(losses["fp32"]), np.array(losses["bf16"])
    assert not np.array_equal(fp32, bf16)  # bf16 really ran
    np.testing.assert_allclose(bf16, fp32, rtol=0.02, atol=1e-3)
    assert fp32[-5:].mean() < fp32[:5].mean()  # the updates fit the batches (both paths)
    assert bf16[-5:].mean() < bf16[:5].mean()
    # weights stay fp32 masters in both
    assert all(p.dtype == torch.float32 for p in agents["bf16"].online.parameters())


def test_td_target_with_n_step_discounts():
    agent = make_agent(gamma=0.9)
    r, term, next_q = (
        torch.tensor([3.0, 1.0, 2.0]),
        torch.tensor([False, False, True]),
        torch.tensor([8.0] * 3),
    )
    one = agent.td_target(r, term, next_q)
    assert one.tolist() == pytest.approx([3 + 0.9 * 8, 1 + 0.9 * 8, 2])
    n = agent.td_target(r, term, next_q, torch.tensor([0.729, 0.81, 0.9]))
    assert n.tolist() == pytest.approx([3 + 0.729 * 8, 1 + 0.81 * 8, 2])  # no bootstrap past a terminal


def test_noisy_linear_factorised_noise_fresh_in_training_and_none_in_eval():
    from dqn_core.networks import NoisyLinear, build_q_network

    torch.manual_seed(0)
    layer = NoisyLinear(6, 3)
    x = torch.randn(4, 6)
    mean = torch.nn.functional.linear(x, layer.weight_mu, layer.bias_mu)
    a, b = layer(x), layer(x)
    assert not torch.equal(a, b) and not torch.equal(a, mean)  # fresh noise at every forward
    torch.manual_seed(5)
    c = layer(x)
    torch.manual_seed(5)
    assert torch.equal(c, layer(x))  # the noise comes from torch's RNG (checkpointed)
    # factorised: the weight noise is an outer product f(e_out) f(e_in)^T, rank one
    torch.manual_seed(7)
    e_in, e_out = layer._f(torch.randn(6)), layer._f(torch.randn(3))
    torch.manual_seed(7)
    noisy_out = layer(torch.eye(6))  # row i: column i of the noisy weight, plus the noisy bias
    weight = (noisy_out - (layer.bias_mu + layer.bias_sigma * e_out)).T
    torch.testing.assert_close(weight, layer.weight_mu + layer.weight_sigma * torch.outer(e_out, e_in))
    # the forward draws exactly those two noise vectors (a checkpoint's RNG state resumes it)
    torch.manual_seed(7)
    layer(x)
    after_forward = torch.random.get_rng_state()
    torch.manual_seed(7)
    torch.randn(6), torch.randn(3)
    assert torch.equal(torch.random.get_rng_state(), after_forward)
    # and its gradients are those of that weight and bias, for the parameters and the input
    xg = x.clone().requires_grad_()
    torch.manual_seed(7)
    layer(xg).pow(2).sum().backward()
    w = (layer.weight_mu + layer.weight_sigma * torch.outer(e_out, e_in)).detach().requires_grad_()
    b = (layer.bias_mu + layer.bias_sigma * e_out).detach().requires_grad_()
    xr = x.clone().requires_grad_()
    torch.nn.functional.linear(xr, w, b).pow(2).sum().backward()
    torch.testing.assert_close(xg.grad, xr.grad)
    torch.testing.assert_close(layer.weight_mu.grad, w.grad)
    torch.testing.assert_close(layer.weight_sigma.grad, w.grad * torch.outer(e_out, e_in))
    torch.testing.assert_close(layer.bias_mu.grad, b.grad)
    torch.testing.assert_close(layer.bias_sigma.grad, b.grad * e_out)
    # under the update's bf16 autocast it stays bf16, as a plain linear layer does
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert layer(x.bfloat16()).dtype == torch.nn.functional.linear(x, layer.weight_mu).dtype
    layer.eval()
    assert torch.equal(layer(x), mean) and torch.equal(layer(x), layer(x))  # noise-free
    net = build_q_network("image", 4, (4, 84, 84), (16,), dueling=True, noisy=True)
    noisy = [m for m in net.modules() if isinstance(m, NoisyLinear)]
    assert len(noisy) == 3  # the dense layer and both streams of the head
