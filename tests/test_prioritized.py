"""Prioritized replay: the sum tree's sampling and sums, the replay's priorities and weights."""

from __future__ import annotations

import numpy as np
import pytest

from dqn_core.replay import ReplayBuffer
from dqn_core.sum_tree import SumTree

pytestmark = pytest.mark.unit


def test_sampling_frequencies_match_the_priorities_chi_square():
    tree = SumTree(10)
    priorities = np.array([1.0, 2.0, 0.5, 4.0, 0.0, 3.0, 1.5, 0.25, 6.0, 2.0])
    tree.update(np.arange(10), priorities)
    rng = np.random.default_rng(0)
    draws = 200_000
    slots = tree.find(rng.random(draws) * tree.total)
    counts = np.bincount(slots, minlength=10)
    assert counts[4] == 0  # priority 0: never drawn
    expected = draws * priorities / priorities.sum()
    keep = expected > 0
    chi2 = float((((counts - expected) ** 2)[keep] / expected[keep]).sum())
    # 8 degrees of freedom: P(chi2 > 26.1) = 0.001
    assert chi2 < 26.1, (chi2, counts.tolist(), expected.round().tolist())


def test_sums_stay_exact_after_many_updates():
    tree = SumTree(1000)
    rng = np.random.default_rng(1)
    for _ in range(2000):
        slots = rng.integers(0, 1000, size=32)
        tree.update(slots, rng.random(32) * 10)
        tree.update_one(int(rng.integers(1000)), float(rng.random()))
    fresh = SumTree(1000)
    fresh.leaves[:] = tree.leaves
    fresh.rebuild()
    np.testing.assert_array_equal(tree.tree, fresh.tree)  # bit for bit, every node
    assert tree.total == pytest.approx(float(tree.leaves.sum()), rel=1e-12)


def _filled(alpha: float | None = 0.6, capacity: int = 64) -> ReplayBuffer:
    replay = ReplayBuffer(capacity, (2,), 1, np.dtype(np.float32), alpha=alpha)
    for i in range(40):
        replay.add(np.full(2, i, np.float32), i % 3, float(i), i % 10 == 9, False, first=i == 0)
    return replay


def test_new_transitions_enter_at_the_largest_priority_and_weights_are_normalised():
    replay = _filled()
    assert replay.tree is not None
    np.testing.assert_array_equal(replay.tree.leaves[:40], np.ones(40))  # max priority 1 at first
    replay.update_priorities(np.array([3, 5]), np.array([9.0, 0.0]))
    assert replay.max_priority == pytest.approx(9.0 + 1e-6)
    replay.add(np.zeros(2, np.float32), 0, 0.0, False, False, first=False)
    assert replay.tree.leaves[40] == pytest.approx((9.0 + 1e-6) ** 0.6)  # the newest: the max
    assert replay.tree.leaves[5] == pytest.approx(1e-6**0.6)
    batch = replay.sample(32, np.random.default_rng(0), beta=0.5)
    assert batch.slots is not None and batch.weights is not None
    assert replay.valid_mask(batch.slots).all()
    assert batch.weights.max() == pytest.approx(1.0) and (batch.weights > 0).all()
    probs = replay.tree.leaves[batch.slots] / replay.tree.total
    expect = (replay.size * probs) ** -0.5
    np.testing.assert_allclose(batch.weights, expect / expect.max(), rtol=1e-6)
    # the heavy slot 3 is drawn far more often than its uniform share
    many = np.concatenate([replay.sample(32, np.random.default_rng(s)).slots for s in range(50)])
    assert (many == 3).mean() > 3 / 40  # 9^0.6 = 3.7 of ~42 in mass: ~0.09, uniform 0.025


def test_a_restored_prioritized_replay_samples_exactly_like_the_original():
    a = _filled()
    rng = np.random.default_rng(3)
    for _ in range(20):
        b = a.sample(8, rng)
        a.update_priorities(b.slots, rng.random(8) * 5)
    state = {k: v.copy() for k, v in a.state_dict().items()}
    c = ReplayBuffer(64, (2,), 1, np.dtype(np.float32), alpha=0.6)
    c.load_state_dict(state)
    assert c.tree is not None and a.tree is not None
    np.testing.assert_array_equal(c.tree.tree, a.tree.tree)
    assert c.max_priority == a.max_priority
    x, y = a.sample(16, np.random.default_rng(9)), c.sample(16, np.random.default_rng(9))
    np.testing.assert_array_equal(x.slots, y.slots)
    np.testing.assert_array_equal(x.weights, y.weights)
    with pytest.raises(ValueError, match="no priorities"):
        uniform_state = {k: v for k, v in _filled(alpha=None).state_dict().items()}
        ReplayBuffer(64, (2,), 1, np.dtype(np.float32), alpha=0.6).load_state_dict(uniform_state)


def test_alpha_zero_is_uniform():
    replay = _filled(alpha=0.0)
    replay.update_priorities(np.array([3]), np.array([1000.0]))
    assert replay.tree is not None and np.all(replay.tree.leaves[:40] == 1.0)
