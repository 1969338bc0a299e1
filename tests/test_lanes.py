"""Parallel games' replay (env.num_envs): one lane per game, drawn from together."""

from __future__ import annotations

import numpy as np
import pytest

from dqn_core.replay import EmptyReplay, LanedReplay, ReplayBuffer

pytestmark = pytest.mark.unit


def _laned(lanes: int, capacity: int, alpha: float | None = None, n_step: int = 1) -> LanedReplay:
    return LanedReplay(
        [
            ReplayBuffer(capacity, (2,), 4, np.dtype(np.uint8), "zeros", n_step, 0.9, alpha)
            for _ in range(lanes)
        ]
    )


def _play(replay: LanedReplay, steps: int, game_steps: int, rng: np.random.Generator) -> None:
    """Every game writes frames that name it: (lane + 1) * 40 + its step within its game."""
    lanes = len(replay.lanes)
    start = [True] * lanes
    length = [0] * lanes
    for _ in range(steps):
        for k in range(lanes):
            value = (k + 1) * 40 + length[k] % 40
            replay.lanes[k].add(
                np.full(2, value, np.uint8), int(rng.integers(3)), 1.0, False, False, start[k]
            )
            start[k], length[k] = False, length[k] + 1
            if length[k] == game_steps + k:  # the games end at different times
                replay.lanes[k].add_last(np.full(2, (k + 1) * 40 + 39, np.uint8))
                start[k], length[k] = True, 0


def test_a_stack_never_joins_two_games_frames():
    replay = _laned(3, 50, n_step=3)
    rng = np.random.default_rng(0)
    _play(replay, 120, 7, rng)  # every lane has wrapped
    for _ in range(200):
        batch = replay.sample(16, rng)
        for obs in (batch.obs, batch.next_obs):
            frames = obs[..., 0].astype(int)  # (B, stack)
            lane_of = np.where(frames == 0, -1, frames // 40 - 1)
            for row in lane_of:
                assert len(set(row[row >= 0].tolist())) == 1, frames  # one game's frames only
        # a game's frames within a stack count up by one (zeros before its first)
        for row in batch.obs[..., 0].astype(int):
            seen = row[row > 0] % 40
            assert np.all(np.diff(seen) == 1), row


def test_uniform_draws_cover_every_lane_as_its_share_of_the_slots():
    replay = _laned(4, 40)
    rng = np.random.default_rng(1)
    _play(replay, 30, 9, rng)  # lanes of different sizes: their games end at different times
    sizes = np.array([lane.size for lane in replay.lanes])
    valid = np.array([lane.valid_mask(np.arange(lane.size)).sum() for lane in replay.lanes])
    assert len(set(sizes.tolist())) > 1
    draws = 4000
    lanes = np.concatenate([replay._draw_uniform(32, rng)[0] for _ in range(draws // 32)])
    counts = np.bincount(lanes, minlength=4)
    expected = len(lanes) * valid / valid.sum()
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 16.3, (counts, expected)  # 3 degrees of freedom: P(chi2 > 16.3) = 0.001


def test_prioritized_draws_follow_the_joint_priorities_and_weights_use_the_joint_mass():
    replay = _laned(2, 16, alpha=1.0)
    rng = np.random.default_rng(2)
    _play(replay, 12, 100, rng)  # no game ends: 12 slots per lane, the newest not yet valid
    prios = {0: np.linspace(0.5, 3.0, 12), 1: np.linspace(4.0, 0.25, 12)}
    for k, p in prios.items():
        replay.update_priorities(k * replay.lane_capacity + np.arange(12), p - 1e-6)
    assert all(lane.max_priority == 4.0 for lane in replay.lanes)  # the joint maximum, everywhere
    valid = {k: lane.valid_mask(np.arange(12)) for k, lane in enumerate(replay.lanes)}
    weight = np.concatenate([np.where(valid[k], prios[k], 0.0) for k in (0, 1)])
    counts = np.zeros(24)
    for _ in range(1500):
        batch = replay.sample(32, rng, beta=0.5)
        lane, slot = np.divmod(batch.slots, replay.lane_capacity)
        np.add.at(counts, lane * 12 + slot, 1)
        # importance weights over the joint mass, normalised by their maximum
        p = np.array([prios[k][s] for k, s in zip(lane, slot, strict=True)]) / replay._totals().sum()
        w = (replay.size * p) ** -0.5
        np.testing.assert_allclose(batch.weights, w / w.max(), rtol=1e-5)
    expected = counts.sum() * weight / weight.sum()
    keep = expected > 0
    assert counts[~keep].sum() == 0  # a slot that may not start a transition is never drawn
    chi2 = float((((counts - expected) ** 2)[keep] / expected[keep]).sum())
    dof = int(keep.sum()) - 1
    assert chi2 < dof + 5 * np.sqrt(2 * dof), (chi2, dof)  # about P < 0.001


def test_one_lane_is_the_plain_replay_and_many_lanes_round_trip():
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    one = _laned(1, 30, alpha=0.6)
    plain = ReplayBuffer(30, (2,), 4, np.dtype(np.uint8), "zeros", 1, 0.9, 0.6)
    play_rng = np.random.default_rng(4)
    _play(one, 40, 6, play_rng)
    plain.load_state_dict({k: v.copy() for k, v in one.lanes[0].state_dict().items()})
    assert one.state_dict().keys() == plain.state_dict().keys()  # the same checkpoint arrays
    a, b = one.sample(8, rng_a, 0.4), plain.sample(8, rng_b, 0.4)
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.slots, b.slots)

    many = _laned(3, 30, alpha=0.6)
    _play(many, 40, 6, np.random.default_rng(5))
    many.update_priorities(np.array([0, 31, 65]), np.array([2.0, 5.0, 1.0]))
    copy = _laned(3, 30, alpha=0.6)
    copy.load_state_dict({k: v.copy() for k, v in many.state_dict().items()})
    x, y = many.sample(16, np.random.default_rng(6), 0.4), copy.sample(16, np.random.default_rng(6), 0.4)
    np.testing.assert_array_equal(x.obs, y.obs)
    np.testing.assert_array_equal(x.weights, y.weights)


@pytest.mark.parametrize(("lanes", "alpha"), [(1, None), (1, 0.6), (3, None), (3, 0.6)])
def test_a_replay_with_no_drawable_slot_says_so_instead_of_drawing_forever(lanes, alpha):
    replay = _laned(lanes, 30, alpha=alpha, n_step=3)
    _play(replay, 2, 100, np.random.default_rng(7))  # 2 slots a lane: none has 3 newer ones
    with pytest.raises(EmptyReplay, match="none may start a transition yet"):
        replay.sample(4, np.random.default_rng(8))
