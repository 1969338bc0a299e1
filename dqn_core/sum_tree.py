"""A sum tree over replay slots, for proportional prioritized replay (Schaul et al. 2016).

Vectorised numpy: an update of a batch of leaves recomputes each touched parent from its two
children, level by level, and a batch of prefix sums descends all levels at once. Parents are
always ``left + right`` of the current children (never adjusted by deltas), so the sums after
any number of updates equal a rebuild from the leaves bit for bit: a tree restored from its
leaves (the checkpoint holds only those) samples exactly like the one that was saved.

Chosen over TorchRL's C++ sampler: a batch of 32 costs a few numpy calls per tree level (17
levels for a million slots), no new dependency, and the state is one plain array.
"""

from __future__ import annotations

import numpy as np


class SumTree:
    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.leaves_at = 1 << max(0, (capacity - 1).bit_length())  # first leaf's index
        self.tree = np.zeros(2 * self.leaves_at, dtype=np.float64)  # node 1 is the root

    @property
    def total(self) -> float:
        return float(self.tree[1])

    @property
    def leaves(self) -> np.ndarray:
        """The priorities of slots 0 .. capacity-1 (a view)."""
        return self.tree[self.leaves_at : self.leaves_at + self.capacity]

    def update(self, slots: np.ndarray, priorities: np.ndarray) -> None:
        """Set the priorities of ``slots`` (repeats: the last one wins) and refresh the sums."""
        nodes = np.asarray(slots, dtype=np.int64) + self.leaves_at
        self.tree[nodes] = priorities
        while nodes[0] > 1:  # every leaf is on one level, so the parents are too
            nodes = np.unique(nodes >> 1)
            self.tree[nodes] = self.tree[2 * nodes] + self.tree[2 * nodes + 1]

    def update_one(self, slot: int, priority: float) -> None:
        """:meth:`update` for one slot, in plain Python (every stored transition calls it:
        about 20 times faster than the batch path's numpy calls for a single leaf)."""
        tree = self.tree
        node = slot + self.leaves_at
        tree[node] = priority
        node >>= 1
        while node:
            tree[node] = tree[2 * node] + tree[2 * node + 1]
            node >>= 1

    def rebuild(self) -> None:
        """Recompute every parent from the leaves (after the leaves were loaded)."""
        level = self.leaves_at
        while level > 1:
            parents = np.arange(level // 2, level)
            self.tree[parents] = self.tree[2 * parents] + self.tree[2 * parents + 1]
            level //= 2

    def find(self, prefix: np.ndarray) -> np.ndarray:
        """For each prefix sum in [0, total), the slot whose cumulative range holds it."""
        nodes = np.ones(len(prefix), dtype=np.int64)
        rest = np.asarray(prefix, dtype=np.float64).copy()
        while nodes[0] < self.leaves_at:
            left = 2 * nodes
            go_right = rest >= self.tree[left]
            rest -= np.where(go_right, self.tree[left], 0.0)
            nodes = left + go_right
        slots = nodes - self.leaves_at
        # a prefix at the very top of a range can land on a zero leaf through rounding: step
        # back to the nearest slot with weight (never returns a slot of priority 0)
        zero = self.tree[nodes] <= 0
        if zero.any():
            nonzero = np.flatnonzero(self.leaves > 0)
            at = np.searchsorted(nonzero, slots[zero], side="right") - 1
            slots[zero] = nonzero[np.clip(at, 0, len(nonzero) - 1)]
        return slots
