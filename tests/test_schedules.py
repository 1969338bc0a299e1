import pytest

from dqn_core.schedules import checkpoint_steps, epsilon_at, is_checkpoint_step

pytestmark = pytest.mark.unit


def test_epsilon_random_then_linear_then_flat():
    kw = dict(random_steps=50_000, start=0.9, end=0.1, decay_steps=1_000_000)
    assert epsilon_at(0, **kw) == 1.0
    assert epsilon_at(49_999, **kw) == 1.0
    assert epsilon_at(50_000, **kw) == pytest.approx(0.9)
    assert epsilon_at(550_000, **kw) == pytest.approx(0.5)
    assert epsilon_at(1_050_000, **kw) == pytest.approx(0.1)
    assert epsilon_at(5_000_000, **kw) == pytest.approx(0.1)


def test_paper_checkpoint_schedule_has_35_checkpoints():
    steps = checkpoint_steps(13_500_000, 100_000, 1_000_000, 500_000)
    assert len(steps) == 35
    assert steps[:3] == [100_000, 200_000, 300_000]
    assert steps[9:12] == [1_000_000, 1_500_000, 2_000_000]
    assert steps[-1] == 13_500_000
    flagged = [
        s
        for s in range(0, 13_500_001, 50_000)
        if is_checkpoint_step(s, 13_500_000, 100_000, 1_000_000, 500_000)
    ]
    assert flagged == steps


def test_last_step_is_always_a_checkpoint():
    assert checkpoint_steps(1_234, 500, 1_000, 500) == [500, 1_000, 1_234]
    assert is_checkpoint_step(1_234, 1_234, 500, 1_000, 500)
