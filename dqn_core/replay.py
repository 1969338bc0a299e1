"""Replay memory of single frames in a circular store; stacks are built when sampled.

Slot ``i`` holds the newest frame of the observation an action was taken in, with that action,
its reward and flags. The next observation's newest frame is slot ``i + 1``; a game's last slot
(``last``) holds only its final frame, so truncated transitions can still bootstrap. A stack
for slot ``i`` is frames ``i-S+1 .. i`` with every frame from before the newest ``first`` slot
zeroed (``padding="zeros"``) or replaced by the game's first frame (``"repeat"``), as the env
padded it when the agent acted, so no frame of an earlier game leaks in. ``terminated`` (a lost
life or the game's end) and ``truncated`` are kept apart.

With ``n_step`` > 1 a sampled transition carries the discounted sum of up to n rewards and the
observation n steps on, computed when sampled from the stored slots (no queue to checkpoint):
the sum stops at a terminal (no bootstrap) or at a truncation (bootstrap from the frame after
it, one step sooner), and ``discounts`` holds gamma^k for the k steps actually summed.

With ``alpha`` set (proportional prioritized replay, Schaul et al. 2016) slots are drawn with
probability p_i^alpha / sum p^alpha from a sum tree; a new transition enters at the largest
priority seen so far, a game's last slot at 0, and ``update_priorities`` sets |TD error| + eps.
A batch then carries its slots and importance weights (N P(i))^-beta over their maximum.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields, replace
from typing import Literal

import numpy as np

from dqn_core.sum_tree import SumTree

_FIELDS = ("frames", "actions", "rewards", "terminated", "truncated", "first", "last")
STUCK_ROUNDS = 100  # redraw rounds without a valid slot before the replay checks it has one


class EmptyReplay(RuntimeError):
    """No stored slot may start a transition yet: a draw would never end."""


@dataclass(frozen=True)
class Batch:
    """A sampled batch, in numpy; the agent moves it to its device."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    # gamma^k, k the steps between obs and next_obs (None: one step, the agent's own gamma)
    discounts: np.ndarray | None = None
    # prioritized replay: the slots drawn (for the priority update) and importance weights
    slots: np.ndarray | None = None
    weights: np.ndarray | None = None


class ReplayBuffer:
    """Circular store of ``capacity`` slots; ``stack`` frames per observation (1 = no stacking)."""

    def __init__(
        self,
        capacity: int,
        frame_shape: tuple[int, ...],
        stack: int,
        dtype: np.dtype,
        padding: Literal["zeros", "repeat"] = "zeros",
        n_step: int = 1,
        gamma: float = 0.99,
        alpha: float | None = None,
        priority_eps: float = 1e-6,
    ) -> None:
        if capacity < stack + n_step:
            raise ValueError(f"capacity must be at least stack + n_step ({stack + n_step}), got {capacity}")
        self.capacity = capacity
        self.n_step = n_step
        self.gamma = gamma
        self.stack = stack
        self.padding = padding
        self.frames = np.zeros((capacity, *frame_shape), dtype=dtype)
        self.actions = np.zeros(capacity, dtype=np.uint8)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=bool)
        self.truncated = np.zeros(capacity, dtype=bool)
        self.first = np.zeros(capacity, dtype=bool)
        self.last = np.zeros(capacity, dtype=bool)
        self.cursor = 0  # the slot written next
        self.size = 0  # slots written, at most capacity
        self.alpha = alpha
        self.priority_eps = priority_eps
        self.tree = SumTree(capacity) if alpha is not None else None
        self.max_priority = 1.0  # of |TD error| + eps, before the alpha power

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, f).nbytes for f in _FIELDS)

    def add(
        self,
        frame: np.ndarray,
        action: int,
        reward: float,
        terminated: bool,
        truncated: bool,
        first: bool,
    ) -> None:
        """Store one transition: ``frame`` is the newest frame of the observation acted in."""
        self._write(frame, action, reward, terminated, truncated, first, last=False)

    def add_last(self, frame: np.ndarray) -> None:
        """Store the final frame of a game (a slot with no transition of its own)."""
        self._write(frame, 0, 0.0, False, False, False, last=True)

    def _write(self, frame, action, reward, terminated, truncated, first, last) -> None:
        i = self.cursor
        self.frames[i] = frame
        self.actions[i] = action
        self.rewards[i] = reward
        self.terminated[i] = terminated
        self.truncated[i] = truncated
        self.first[i] = first
        self.last[i] = last
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        if self.tree is not None:
            weight = 0.0 if last else self.max_priority**self.alpha  # type: ignore[operator]
            self.tree.update_one(i, weight)

    # -- sampling ----------------------------------------------------------------------------
    def valid_mask(self, idx: np.ndarray) -> np.ndarray:
        """Which slots may start a transition: written, not a game's last frame, the ``n_step``
        slots after it written, and (once the store has wrapped) a history not overwritten by
        newer frames."""
        newest = (self.cursor - 1) % self.capacity
        ok = (idx < self.size) & ~self.last[idx] & ((newest - idx) % self.capacity >= self.n_step)
        if self.size == self.capacity:
            ok &= (idx - self.cursor) % self.capacity >= self.stack - 1
        return ok

    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform over valid slots: draw with headroom, keep the valid ones (no Python loop over
        the batch; a redraw happens only when fewer than ``batch_size`` were valid)."""
        chosen = np.empty(0, dtype=np.int64)
        rounds = 0
        while chosen.size < batch_size:
            draw = rng.integers(0, self.size, size=2 * batch_size)
            chosen = np.concatenate([chosen, draw[self.valid_mask(draw)]])
            rounds += 1
            if rounds == STUCK_ROUNDS and not chosen.size:
                self.check_drawable()
        return chosen[:batch_size]

    def drawable(self) -> bool:
        """Whether some stored slot may start a transition."""
        return bool(self.size) and bool(self.valid_mask(np.arange(self.size)).any())

    def check_drawable(self) -> None:
        """Raise :class:`EmptyReplay` when no stored slot may start a transition."""
        if not self.drawable():
            raise EmptyReplay(
                f"the replay holds {self.size} slots and none may start a transition yet (each needs "
                f"replay.n_step = {self.n_step} newer slots): raise schedule.learning_starts"
            )

    def stacked(self, idx: np.ndarray) -> np.ndarray:
        """Observations ending at slots ``idx``: shape (B, stack, *frame) or (B, *frame)."""
        if self.stack == 1:
            return self.frames[idx]
        offsets = np.arange(-self.stack + 1, 1)
        slots = (idx[:, None] + offsets[None, :]) % self.capacity  # (B, S)
        obs = self.frames[slots]  # (B, S, *frame)
        first = self.first[slots]
        # frame k is from an earlier game when some slot after it (k+1 .. S-1) starts a game
        later_first = np.flip(np.logical_or.accumulate(np.flip(first[:, 1:], 1), 1), 1)
        if self.padding == "zeros":
            obs[:, :-1][later_first] = 0
            return obs
        for k in range(self.stack - 2, -1, -1):  # right to left: the game's first frame moves left
            rows = later_first[:, k]
            obs[rows, k] = obs[rows, k + 1]
        return obs

    def sample(self, batch_size: int, rng: np.random.Generator, beta: float = 1.0) -> Batch:
        """A batch drawn uniformly, or by priority (``beta``: the importance-weight exponent)."""
        if self.tree is None:
            return self.batch_at(self.sample_indices(batch_size, rng))
        idx = self.sample_prioritized(batch_size, rng)
        probs = self.tree.leaves[idx] / self.tree.total
        weights = (self.size * probs) ** -beta
        return replace(self.batch_at(idx), slots=idx, weights=(weights / weights.max()).astype(np.float32))

    def sample_prioritized(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Stratified by priority mass: one draw in each of ``batch_size`` equal segments of the
        total; a draw on a slot that may not start a transition (the newest, a history being
        overwritten) is drawn again from the whole mass."""
        assert self.tree is not None
        total = self.tree.total
        prefix = (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
        idx = self.tree.find(np.minimum(prefix, np.nextafter(total, 0)))
        bad = ~self.valid_mask(idx)
        rounds = 0
        while bad.any():
            idx[bad] = self.tree.find(rng.random(int(bad.sum())) * total)
            bad = ~self.valid_mask(idx)
            rounds += 1
            if rounds == STUCK_ROUNDS:
                self.check_drawable()
        return idx

    def update_priorities(self, slots: np.ndarray, td_abs: np.ndarray) -> None:
        """Priorities |TD error| + eps for the slots of the batch just learned from."""
        assert self.tree is not None and self.alpha is not None
        priorities = np.asarray(td_abs, dtype=np.float64) + self.priority_eps
        self.max_priority = max(self.max_priority, float(priorities.max()))
        self.tree.update(slots, priorities**self.alpha)

    def batch_at(self, idx: np.ndarray) -> Batch:
        """The transitions starting at slots ``idx`` (all must be valid)."""
        if self.n_step == 1:
            rewards, terminated, nxt, discounts = (
                self.rewards[idx],
                self.terminated[idx],
                (idx + 1) % self.capacity,
                None,
            )
        else:
            rewards, terminated, nxt, discounts = self._n_step_returns(idx)
        return Batch(
            obs=self.stacked(idx),
            actions=self.actions[idx].astype(np.int64),
            rewards=rewards,
            next_obs=self.stacked(nxt),
            terminated=terminated,
            discounts=discounts,
        )

    def _n_step_returns(
        self, idx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Per start slot: the discounted reward sum over up to ``n_step`` slots, whether it
        ended at a terminal, the slot of the observation to bootstrap from, and gamma^k."""
        returns = np.zeros(idx.shape, dtype=np.float64)
        terminated = np.zeros(idx.shape, dtype=bool)
        open_ = np.ones(idx.shape, dtype=bool)  # still summing
        steps = np.zeros(idx.shape, dtype=np.int64)
        for j in range(self.n_step):
            slot = (idx + j) % self.capacity
            returns[open_] += self.gamma**j * self.rewards[slot[open_]]
            steps[open_] += 1
            ends = self.terminated[slot] | self.truncated[slot]
            terminated |= open_ & self.terminated[slot]
            open_ &= ~ends
        nxt = (idx + steps) % self.capacity
        return returns.astype(np.float32), terminated, nxt, (self.gamma**steps).astype(np.float32)

    # -- state and invariants ---------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Arrays only, so a checkpoint stores them as .npy streams. The fields are the store's
        own arrays, not copies: a checkpoint loader may fill them in place."""
        state = {f: getattr(self, f) for f in _FIELDS}
        state["position"] = np.array([self.cursor, self.size], dtype=np.int64)
        if self.tree is not None:  # the leaves alone: the sums are rebuilt bit for bit
            state["priorities"] = self.tree.leaves
            state["max_priority"] = np.array([self.max_priority], dtype=np.float64)
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        for f in _FIELDS:
            src = state[f]
            dst = getattr(self, f)
            if src.shape != dst.shape or src.dtype != dst.dtype:
                raise ValueError(f"replay field {f}: {src.shape}/{src.dtype} != {dst.shape}/{dst.dtype}")
            if src is not dst:  # filled in place already when restored from a checkpoint
                dst[:] = src
        self.cursor, self.size = (int(x) for x in state["position"])
        if self.tree is not None:
            if "priorities" not in state:
                raise ValueError("replay.alpha is set but the checkpoint's replay has no priorities")
            leaves = self.tree.leaves
            if state["priorities"] is not leaves:
                leaves[:] = state["priorities"]
            self.tree.rebuild()
            self.max_priority = float(state["max_priority"][0])
        self.check_valid()

    def check_valid(self) -> None:
        """Raise AssertionError when the store breaks one of its invariants."""
        assert 0 <= self.size <= self.capacity, "size out of range"
        assert 0 <= self.cursor < self.capacity, "cursor out of range"
        if self.size < self.capacity:
            assert self.cursor == self.size, "cursor and size disagree before wrapping"
            written = np.arange(self.size)
            assert not self.first[self.size :].any() and not self.last[self.size :].any()
            if self.size:
                assert self.first[0], "the first slot written must start a game"
        else:
            written = np.arange(self.capacity)
        # a game's last slot carries no transition and is followed by a game start
        assert not (self.last & (self.terminated | self.truncated | self.first)).any()
        nxt = (written + 1) % self.capacity
        after_last = written[self.last[written] & (nxt != self.cursor)]
        assert self.first[(after_last + 1) % self.capacity].all(), "a game starts after a last"
        # a game start follows a last slot (unless it is the oldest written slot)
        starts = written[self.first[written]]
        prev = (starts - 1) % self.capacity
        oldest = 0 if self.size < self.capacity else self.cursor
        assert self.last[prev[starts != oldest]].all(), "a game start not preceded by a last"


def _concat(batches: list[Batch]) -> Batch:
    """The batches one after another, field by field (a field None in them stays None)."""

    def cat(name: str) -> np.ndarray | None:
        parts = [getattr(b, name) for b in batches]
        return None if parts[0] is None else np.concatenate(parts)

    return Batch(**{f.name: cat(f.name) for f in fields(Batch)})


def _by_lane(lane: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    """Each lane drawn, with the mask of its draws."""
    for k in np.unique(lane):
        yield int(k), lane == k


class LanedReplay:
    """The replay of ``env.num_envs`` games played side by side: one lane (a
    :class:`ReplayBuffer` of ``capacity // lanes`` slots) per game, so a stack or an n-step
    return never joins two games' frames. A batch is drawn over every lane's slots together:
    uniformly, or by priority over one mass (each lane a sum tree; a new transition enters at
    the largest priority seen in any lane). A slot of lane k is ``k * lane_capacity + slot``.

    With one lane it is that lane: the same draws, the same checkpoint arrays."""

    def __init__(self, lanes: list[ReplayBuffer]) -> None:
        self.lanes = lanes
        self.lane_capacity = lanes[0].capacity
        self.prioritized = lanes[0].tree is not None

    @property
    def size(self) -> int:
        return sum(lane.size for lane in self.lanes)

    @property
    def nbytes(self) -> int:
        return sum(lane.nbytes for lane in self.lanes)

    def sample(self, batch_size: int, rng: np.random.Generator, beta: float = 1.0) -> Batch:
        if len(self.lanes) == 1:
            return self.lanes[0].sample(batch_size, rng, beta)
        if self.prioritized:
            lane, slot = self._draw_prioritized(batch_size, rng)
        else:
            lane, slot = self._draw_uniform(batch_size, rng)
        order = np.argsort(lane, kind="stable")  # lane by lane: one batch_at call per lane
        lane, slot = lane[order], slot[order]
        batch = _concat([self.lanes[k].batch_at(slot[here]) for k, here in _by_lane(lane)])
        if not self.prioritized:
            return batch
        leaves = np.empty(lane.shape, dtype=np.float64)
        for k, here in _by_lane(lane):
            leaves[here] = self.lanes[k].tree.leaves[slot[here]]  # type: ignore[union-attr]
        probs = leaves / self._totals().sum()
        weights = (self.size * probs) ** -beta
        slots = lane * self.lane_capacity + slot
        return replace(batch, slots=slots, weights=(weights / weights.max()).astype(np.float32))

    def _valid(self, lane: np.ndarray, slot: np.ndarray) -> np.ndarray:
        ok = np.zeros(lane.shape, dtype=bool)
        for k, here in _by_lane(lane):
            ok[here] = self.lanes[k].valid_mask(slot[here])
        return ok

    def _draw_uniform(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Uniform over every lane's written slots (valid ones kept, as one lane does)."""
        sizes = np.array([lane.size for lane in self.lanes])
        ends = np.cumsum(sizes)
        lanes, slots = np.empty(0, np.int64), np.empty(0, np.int64)
        rounds = 0
        while lanes.size < batch_size:
            g = rng.integers(0, ends[-1], size=2 * batch_size)
            lane = np.searchsorted(ends, g, side="right")
            slot = g - (ends[lane] - sizes[lane])
            ok = self._valid(lane, slot)
            lanes, slots = np.concatenate([lanes, lane[ok]]), np.concatenate([slots, slot[ok]])
            rounds += 1
            if rounds == STUCK_ROUNDS and not lanes.size:
                self._check_drawable()
        return lanes[:batch_size], slots[:batch_size]

    def _check_drawable(self) -> None:
        """Raise :class:`EmptyReplay` unless some lane has a slot that may start a transition."""
        if not any(lane.drawable() for lane in self.lanes):
            raise EmptyReplay(
                f"the {len(self.lanes)} games' replay lanes hold {self.size} slots and none may start a "
                f"transition yet (each needs replay.n_step = {self.lanes[0].n_step} newer slots in its "
                "lane): raise schedule.learning_starts"
            )

    def _totals(self) -> np.ndarray:
        return np.array([lane.tree.total for lane in self.lanes])  # type: ignore[union-attr]

    def _find(self, mass: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (lane, slot) whose range of the lanes' joint priority mass holds each value."""
        totals = self._totals()
        ends = np.cumsum(totals)
        mass = np.minimum(mass, np.nextafter(ends[-1], 0))
        lane = np.minimum(np.searchsorted(ends, mass, side="right"), len(totals) - 1)
        within = mass - (ends[lane] - totals[lane])
        slot = np.empty(lane.shape, np.int64)
        for k, here in _by_lane(lane):
            top = np.nextafter(totals[k], 0)
            slot[here] = self.lanes[k].tree.find(np.clip(within[here], 0, top))  # type: ignore[union-attr]
        return lane, slot

    def _draw_prioritized(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Stratified over the joint mass, as one lane draws; invalid draws drawn again."""
        total = float(self._totals().sum())
        lane, slot = self._find((np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size))
        bad = ~self._valid(lane, slot)
        rounds = 0
        while bad.any():
            lane[bad], slot[bad] = self._find(rng.random(int(bad.sum())) * total)
            bad = ~self._valid(lane, slot)
            rounds += 1
            if rounds == STUCK_ROUNDS:
                self._check_drawable()
        return lane, slot

    def update_priorities(self, slots: np.ndarray, td_abs: np.ndarray) -> None:
        lane, slot = np.divmod(np.asarray(slots), self.lane_capacity)
        td_abs = np.asarray(td_abs)
        for k, here in _by_lane(lane):
            self.lanes[k].update_priorities(slot[here], td_abs[here])
        top = max(lane.max_priority for lane in self.lanes)
        for one in self.lanes:  # new transitions in every lane enter at the joint maximum
            one.max_priority = top

    def state_dict(self) -> dict[str, np.ndarray]:
        if len(self.lanes) == 1:
            return self.lanes[0].state_dict()
        return {
            f"lane-{k}/{name}": v
            for k, lane in enumerate(self.lanes)
            for name, v in lane.state_dict().items()
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        if len(self.lanes) == 1:
            self.lanes[0].load_state_dict(state)
            return
        for k, lane in enumerate(self.lanes):
            prefix = f"lane-{k}/"
            lane.load_state_dict({n[len(prefix) :]: v for n, v in state.items() if n.startswith(prefix)})
