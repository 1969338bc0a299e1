"""bench.q_probe's measures, on hand-built activations and a network with a unit killed."""

import pytest
import torch

from bench.q_probe import dead_share, probe

pytestmark = pytest.mark.unit


def test_dead_share_counts_units_positive_nowhere():
    mlp = torch.tensor([[0.0, 1.0, 0.0, -2.0], [0.0, 0.0, 3.0, -1.0]])  # units 0 and 3 dead
    assert dead_share(mlp) == 0.5
    conv = torch.zeros(2, 3, 2, 2)
    conv[1, 2, 1, 0] = 0.5  # channel 2 fires once, at one place, on one state
    assert dead_share(conv) == pytest.approx(2 / 3)


def test_probe_on_a_network_with_one_dead_unit_and_tied_actions():
    net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.ReLU(), torch.nn.Linear(2, 3))
    with torch.no_grad():
        net[0].weight.copy_(torch.eye(2))
        net[0].bias.copy_(torch.tensor([0.0, -100.0]))  # unit 1 never fires on these states
        net[2].weight.copy_(torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]]))
        net[2].bias.zero_()
    r = probe(net, torch.tensor([[1.0, 1.0], [2.0, 0.0], [-1.0, 3.0]]))
    assert r["dead_units"] == [0.5]
    # Q rows: (1,1,0), (2,2,0), (0,0,0): spreads 1, 2, 0; argmax picks the first of the tied
    assert r["q_spread"] == pytest.approx(1.0)
    assert r["greedy_share"] == pytest.approx([1.0, 0.0, 0.0])
