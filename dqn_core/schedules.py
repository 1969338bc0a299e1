"""Pure functions of the agent step: exploration and checkpoint cadence."""

from __future__ import annotations


def epsilon_at(step: int, random_steps: int, start: float, end: float, decay_steps: int) -> float:
    """1.0 (uniformly random) for ``random_steps``, then linear ``start`` -> ``end`` over
    ``decay_steps``, then ``end``: the paper's 50k random steps, 0.9 -> 0.1 over 1M."""
    if step < random_steps:
        return 1.0
    if decay_steps <= 0:
        return end
    fraction = min(1.0, (step - random_steps) / decay_steps)
    return start + fraction * (end - start)


def is_checkpoint_step(
    step: int, total_steps: int, dense_every: int, dense_until: int, sparse_every: int
) -> bool:
    """Every ``dense_every`` steps up to ``dense_until``, then every ``sparse_every``; always the
    last step. The paper: every 100k to 1M, then every 500k (35 checkpoints in 13.5M)."""
    if step <= 0:
        return False
    if step == total_steps:
        return True
    if step <= dense_until:
        return step % dense_every == 0
    return step % sparse_every == 0


def checkpoint_steps(total_steps: int, dense_every: int, dense_until: int, sparse_every: int) -> list[int]:
    """All checkpoint steps of a run, in order (for planning and status)."""
    steps = list(range(dense_every, min(dense_until, total_steps) + 1, dense_every))
    start = (dense_until // sparse_every + 1) * sparse_every
    steps += list(range(start, total_steps + 1, sparse_every))
    if not steps or steps[-1] != total_steps:
        steps.append(total_steps)
    return steps


def beta_at(step: int, total_steps: int, beta_start: float) -> float:
    """Prioritized replay's importance-weight exponent: linear from ``beta_start`` at step 0
    to 1 at ``total_steps`` (Schaul et al. 2016), so the bias is corrected fully by the end."""
    return beta_start + (1.0 - beta_start) * min(1.0, step / total_steps)
