"""The DQN learner: acting, one TD update, target sync, and its state. No I/O, no paths."""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from dqn_core.networks import place
from dqn_core.replay import Batch


@dataclass(frozen=True)
class UpdateStats:
    """Detached device tensors, so the hot path never waits on a device sync."""

    loss: torch.Tensor
    mean_q: torch.Tensor
    td_abs: torch.Tensor | None  # |target - Q| per sample, for prioritized replay's priorities


class DQNAgent:
    """Q-learning with a target network, Huber loss, Adam and gradient-norm clipping (and, as
    the spec asks, Double DQN's target)."""

    def __init__(
        self,
        online: nn.Module,
        target: nn.Module,
        num_actions: int,
        learning_rate: float,
        gamma: float,
        max_grad_norm: float,
        adam_eps: float,
        device: torch.device,
        precision: Literal["fp32", "bf16"] = "fp32",
        double: bool = False,
    ) -> None:
        self.device = device
        self.double = double
        self.precision = precision
        self.online = place(online, device, precision)
        self.target = place(target, device, precision)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        self.num_actions = num_actions
        self.gamma = gamma
        self.max_grad_norm = max_grad_norm
        # fused: one kernel for the whole step; 1.1 ms against 5.7 ms (foreach) for the
        # Nature CNN on this CPU, timed on its own; fused Adam exists on CUDA too
        self.optimizer = torch.optim.Adam(
            self.online.parameters(), lr=learning_rate, eps=adam_eps, fused=True
        )

    def act(self, obs: np.ndarray, epsilon: float, rng: np.random.Generator) -> int:
        """Epsilon-greedy. Both random draws are made every call so the RNG stream, and so a
        resumed run, does not depend on which branch was taken."""
        return int(self.act_all(obs[None], epsilon, rng)[0])

    def act_all(self, obs: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
        """:meth:`act` for a batch of games (B, ...), one forward for the greedy ones. The draws
        go game by game (explore?, random action), so one game draws as :meth:`act` does."""
        actions = np.empty(len(obs), dtype=np.int64)
        explore = np.empty(len(obs), dtype=bool)
        for k in range(len(obs)):
            explore[k] = rng.random() < epsilon
            actions[k] = rng.integers(self.num_actions)
        if not explore.any():  # the common case once epsilon has decayed: no copy of obs
            return self.greedy(obs).astype(np.int64)
        if not explore.all():
            actions[~explore] = self.greedy(obs[~explore])
        return actions

    @torch.inference_mode()
    def q_values(self, obs: np.ndarray) -> torch.Tensor:
        """Q-values for a batch of observations (B, ...)."""
        return self.online(torch.as_tensor(obs, device=self.device))

    def greedy(self, obs: np.ndarray) -> np.ndarray:
        return self.q_values(obs).argmax(dim=1).cpu().numpy()

    def _to_device(self, array: np.ndarray) -> torch.Tensor:
        """On CUDA: through pinned memory, without blocking (the caching host allocator keeps
        the pinned copy alive until the transfer is done); on the CPU: no copy at all."""
        t = torch.from_numpy(np.ascontiguousarray(array))
        if self.device.type != "cuda":
            return t
        return t.pin_memory().to(self.device, non_blocking=True)

    def _autocast(self) -> Any:
        """bf16 autocast for the update's forward passes; the loss and Adam stay fp32."""
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return nullcontext()

    def update(self, batch: Batch) -> UpdateStats:
        """One gradient step on the TD error of ``batch``."""
        obs, next_obs, actions, rewards, terminated = (
            self._to_device(a)
            for a in (batch.obs, batch.next_obs, batch.actions, batch.rewards, batch.terminated)
        )
        discounts = None if batch.discounts is None else self._to_device(batch.discounts)
        with self._autocast():
            with torch.no_grad():
                next_q = self.next_value(next_obs)
            q_all = self.online(obs).float()
        target = self.td_target(rewards, terminated, next_q, discounts)
        q = q_all.gather(1, actions[:, None]).squeeze(1)
        weights = None if batch.weights is None else self._to_device(batch.weights)
        loss = self.td_loss(q, target, weights)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.online.parameters(), self.max_grad_norm)
        self.optimizer.step()
        td_abs = None if weights is None else (target - q).detach().abs()
        return UpdateStats(loss=loss.detach(), mean_q=q.detach().mean(), td_abs=td_abs)

    def next_value(self, next_obs: torch.Tensor) -> torch.Tensor:
        """The bootstrap value of each next state: max_a' Q_target(s', a'), or with Double DQN
        Q_target(s', argmax_a' Q_online(s', a')), the online net choosing, the target valuing."""
        next_q = self.target(next_obs).float()
        if not self.double:
            return next_q.max(dim=1).values
        choice = self.online(next_obs).float().argmax(dim=1, keepdim=True)
        return next_q.gather(1, choice).squeeze(1)

    def td_target(
        self,
        rewards: torch.Tensor,
        terminated: torch.Tensor,
        next_q: torch.Tensor,
        discounts: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """r + gamma * max_a' Q_target(s', a'), no bootstrap past a terminal (a lost life);
        with n-step returns r is the discounted sum and ``discounts`` holds gamma^k."""
        discount = self.gamma if discounts is None else discounts
        return rewards + discount * (1.0 - terminated.float()) * next_q

    def td_loss(
        self, q: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Huber loss, averaged over the batch; with prioritized replay each sample's loss
        times its importance weight."""
        if weights is None:
            return F.smooth_l1_loss(q, target)
        return (weights * F.smooth_l1_loss(q, target, reduction="none")).mean()

    def sync_target(self) -> None:
        self.target.load_state_dict(self.online.state_dict())

    def state_dict(self) -> dict[str, Any]:
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
