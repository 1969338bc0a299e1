"""Checkpoint -> one row per evaluation episode: many games at once, one batched forward.

Every game gets a fixed quota of episodes (game ``g`` plays episodes ``g, g+K, g+2K, ...``),
so short episodes do not finish first and bias the mean, and each episode's seed alone
decides its reward. With ``workers > 1`` the episodes are dealt to that many processes (each
one core, its own batch of games): the emulator, not the network, is most of the time.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from analysis.protocol import Protocol
from analysis.workers import gather, spawned
from dqn_core.envs import env_of
from dqn_core.networks import build_q_network, place
from jobs.spec import ExperimentSpec


@dataclass
class Episode:
    episode: int
    episode_seed: int
    reward: float = 0.0
    length_steps: int = 0
    terminated: bool = False
    truncated: bool = False
    actions: list[int] = field(default_factory=list)


def load_network(spec: ExperimentSpec, model_state: dict[str, Any], device: torch.device) -> tuple[Any, Any]:
    """The checkpoint's online network, in eval mode, and an env to learn its shapes from."""
    probe = env_of(spec.env, 0, spec.env.noop_max, None)  # the run's game: its actions, its shapes
    a = spec.agent
    net = build_q_network(
        spec.env.observation, probe.num_actions, probe.obs_shape, a.mlp_hidden_sizes, a.dueling, a.noisy
    )
    net.load_state_dict(model_state)
    return place(net, device).eval(), probe


def make_eval_env(spec: ExperimentSpec, protocol: Protocol) -> Any:
    # the stack padding and the serve after a lost life as in training; the protocol's own
    # no-op starts and cap
    return env_of(spec.env, 0, protocol.noop_max, protocol.max_episode_steps)


def evaluate(
    spec: ExperimentSpec,
    net: torch.nn.Module,
    protocol: Protocol,
    device: torch.device,
    parallel_games: int | None = None,
    on_episode: Callable[[Episode], None] | None = None,
    workers: int = 1,
    episode_ids: Sequence[int] | None = None,
) -> list[Episode]:
    """Play ``protocol.episodes`` whole games (or just ``episode_ids``) with epsilon-greedy
    ``net``; ``on_episode`` is called as each one ends (progress). ``parallel_games`` is the
    total batch of games, shared out among ``workers`` processes (CPU only)."""
    ids = list(range(protocol.episodes)) if episode_ids is None else list(episode_ids)
    games = parallel_games or protocol.parallel_games
    workers = max(1, min(workers, len(ids)))
    if workers > 1 and device.type == "cpu":
        return _evaluate_in_workers(spec, net, protocol, ids, games, workers, on_episode)
    k = max(1, min(games, len(ids)))
    envs = [make_eval_env(spec, protocol) for _ in range(k)]
    quotas = [ids[g::k] for g in range(k)]
    current: list[Episode | None] = [None] * k
    rngs: list[np.random.Generator | None] = [None] * k
    obs: list[np.ndarray | None] = [None] * k
    done: list[Episode] = []

    def start(g: int) -> None:
        if not quotas[g]:
            current[g] = None
            return
        i = quotas[g].pop(0)
        ep = Episode(i, protocol.episode_seed(i))
        current[g], rngs[g] = ep, np.random.default_rng(ep.episode_seed)
        obs[g] = envs[g].reset(seed=ep.episode_seed)

    for g in range(k):
        start(g)
    with torch.inference_mode():
        while any(c is not None for c in current):
            active = [g for g in range(k) if current[g] is not None]
            batch = torch.as_tensor(np.stack([obs[g] for g in active]), device=device)
            greedy = net(batch).argmax(dim=1).cpu().numpy()
            for g, best in zip(active, greedy, strict=True):
                ep, rng = current[g], rngs[g]
                assert ep is not None and rng is not None
                explore = rng.random() < protocol.epsilon
                random_action = int(rng.integers(envs[g].num_actions))
                action = random_action if explore else int(best)
                result = envs[g].step(action)
                ep.actions.append(action)
                ep.reward += result.reward
                ep.length_steps += 1
                obs[g] = result.obs
                if result.game_over or result.truncated:
                    ep.terminated, ep.truncated = result.game_over, result.truncated
                    done.append(ep)
                    if on_episode is not None:
                        on_episode(ep)
                    start(g)
    return sorted(done, key=lambda e: e.episode)


_progress: Any = None  # the worker's end of the parent's episode queue


def _worker_init(progress: Any) -> None:
    global _progress
    _progress = progress
    torch.set_num_threads(1)  # one core per worker; the workers fill the machine together


def _worker_evaluate(
    spec: ExperimentSpec, model_state: dict[str, Any], protocol: Protocol, ids: list[int], games: int
) -> int:
    net, _ = load_network(spec, model_state, torch.device("cpu"))
    done = evaluate(
        spec, net, protocol, torch.device("cpu"), games, on_episode=_progress.put, episode_ids=ids
    )
    return len(done)


def _evaluate_in_workers(
    spec: ExperimentSpec,
    net: torch.nn.Module,
    protocol: Protocol,
    ids: list[int],
    games: int,
    workers: int,
    on_episode: Callable[[Episode], None] | None,
) -> list[Episode]:
    """Deal ``ids`` round-robin to ``workers`` spawned processes and gather their episodes as
    they end. A worker's exception (or death) is raised here, with no partial result."""
    progress = mp.get_context("spawn").Queue()
    model_state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    per_worker = max(1, games // workers)
    work = (spec, model_state, protocol)
    jobs = [(_worker_evaluate, (*work, ids[w::workers], per_worker)) for w in range(workers)]
    with spawned(workers, jobs, _worker_init, (progress,)) as futures:
        done = gather(futures, progress, len(ids), on_episode)
    return sorted(done, key=lambda e: e.episode)


def replay_episode(
    spec: ExperimentSpec,
    protocol: Protocol,
    episode_seed: int,
    actions: list[int],
    on_frame: Callable[[np.ndarray], None] | None = None,
    net: torch.nn.Module | None = None,
    on_q: Callable[[np.ndarray], None] | None = None,
) -> float:
    """Re-play a logged episode from its seed and actions (no network needed); returns the
    reward, which must equal the logged one. ``on_frame`` gets each RGB screen, ``on_q`` the
    Q-values of each observation when ``net`` is given."""
    env = make_eval_env(spec, protocol)
    obs = env.reset(seed=episode_seed)
    total = 0.0
    for action in actions:
        if on_frame is not None:
            on_frame(env.render_rgb())
        if net is not None and on_q is not None:
            with torch.inference_mode():
                on_q(net(torch.as_tensor(obs[None])).cpu().numpy()[0])
        result = env.step(int(action))
        total += result.reward
        obs = result.obs
    if on_frame is not None:
        on_frame(env.render_rgb())
    return total
