"""The evaluation protocol's identity: what decides a reward, and the id every row and table
file of it carries (``ckpt-<step>-<protocol_id>.parquet``).

Stated here, below both stages, so that the job layer can tell which checkpoints still wait
for a run's own protocol (``jobs.follow.waiting``, ``make status``) by the very ids the
analysis stage writes; ``analysis.protocol`` re-exports it with the literature's scores.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Protocol:
    """The paper's evaluation: whole games (to game over: Breakout's 5 lives), epsilon-greedy
    0.01, FIRE after reset (and after each lost life where the run's
    ``env.fire_after_life_loss`` says so: always for Breakout's RAM agent, which has no FIRE), a cap
    of 108,000 emulator frames (27,000 agent steps) with truncation recorded, unclipped score."""

    episodes: int = 100
    epsilon: float = 0.01
    max_episode_steps: int = 27_000
    noop_max: int = 30
    parallel_games: int = 8
    base_seed: int = 20210000
    # a game's first stack is padded (as the run's env.stack_padding says) after the FIRE, as
    # the replay rebuilds it; before 2026-12-14 the pre-FIRE frame was in it: other rewards
    first_stack: str = "padded-after-fire"
    # the RAM agent's three actions as Breakout plays them; before 2026-12-15 they reached the
    # emulator as NOOP, UP, RIGHT (no LEFT): RAM rewards from then are not comparable
    ram_actions: str = "noop-right-left"
    # noisy nets are evaluated with their mean weights (eval mode), epsilon-greedy as above
    noisy_nets: str = "noise-free"

    @property
    def protocol_id(self) -> str:
        """Changes whenever anything that decides a reward changes (not ``parallel_games``:
        each episode's seed alone decides it)."""
        fields = {k: v for k, v in asdict(self).items() if k != "parallel_games"}
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:12]

    def episode_seed(self, episode: int) -> int:
        """A fixed seed per episode index, so a re-run reproduces every reward exactly."""
        digest = hashlib.sha256(f"{self.base_seed}:{episode}".encode()).digest()
        return int.from_bytes(digest[:4], "little")

    def to_json(self) -> str:
        return json.dumps({**asdict(self), "protocol_id": self.protocol_id}, sort_keys=True)
