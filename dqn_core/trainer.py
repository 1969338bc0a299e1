"""``train(spec, run)``: build the pieces, resume from the newest checkpoint, run the loop.

One training step reads top to bottom in :func:`_train`: act, step the env, store, update,
sync, log, checkpoint. The trainer alone owns the run folder's checkpoints and metrics.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

import numpy as np
import torch

from dqn_core import checkpoint as ckpt_io
from dqn_core.agent import DQNAgent, UpdateStats
from dqn_core.envs import ACTION_MAP, AtariEnv, CartPoleEnv, StepResult, env_of
from dqn_core.machine import (
    bf16_native,
    device_name,
    keep_freed_memory,
    pick_device,
    precision_for,
    usable_threads,
)
from dqn_core.metrics import MetricsLog, atomic_write_text, format_duration
from dqn_core.networks import build_q_network, place
from dqn_core.replay import LanedReplay, ReplayBuffer
from dqn_core.run_folder import RunFolder
from dqn_core.schedules import beta_at, epsilon_at, is_checkpoint_step
from dqn_core.spec import TrainingSpec

log = logging.getLogger(__name__)
# The run's numpy stream (exploration and replay sampling) is seeded by (seed, this tag): torch
# and the env take the bare seed, so the tag keeps this stream apart from theirs. Its value is
# arbitrary but fixed: changing it changes every run.
ACTING_STREAM = 0xD9


@dataclass(frozen=True)
class TrainOutcome:
    status: Literal["finished", "already_finished", "stopped"]
    step: int


@dataclass
class GameCounters:
    """One game in play (of ``env.num_envs``): its returns so far and whether its next step is
    its first."""

    life_return: float = 0.0
    game_return: float = 0.0
    game_steps: int = 0
    game_start: bool = True


RECENT_GAMES = 100  # the games game_return_mean100 is the mean of


@dataclass
class Counters:
    """Everything countable about a run; saved in every checkpoint."""

    step: int = 0  # agent steps, over all games
    updates: int = 0
    lives_lost: int = 0  # training episodes
    games: int = 0
    train_wall_s: float = 0.0
    # after a resume from weights alone (the replay lost): no updates before this step, while
    # acting refills the replay (0: the schedule's learning_starts alone decides)
    updates_resume_step: int = 0
    playing: list[GameCounters] = field(default_factory=lambda: [GameCounters()])
    # the newest RECENT_GAMES whole games' returns: a resumed run's game_return_mean100 is the
    # uninterrupted run's, not a mean of the few games since the resume
    recent_game_returns: list[float] = field(default_factory=list)

    @classmethod
    def fresh(cls, num_envs: int) -> Counters:
        return cls(playing=[GameCounters() for _ in range(num_envs)])

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> Counters:
        """From a checkpoint's ``counters``; one written before parallel games held its one
        game's fields at the top level."""
        state = dict(state)
        if "playing" in state:
            playing = [GameCounters(**g) for g in state.pop("playing")]
        else:
            playing = [GameCounters(**{f.name: state.pop(f.name) for f in fields(GameCounters)})]
        return cls(**state, playing=playing)


@dataclass
class Pieces:
    envs: list[AtariEnv | CartPoleEnv]  # env.num_envs games, stepped together
    agent: DQNAgent
    replay: LanedReplay  # a lane per game
    rng: np.random.Generator


def configure_torch(spec: TrainingSpec, threads: int | None) -> None:
    """Seed torch, fix its thread count and choose deterministic kernels before any network
    exists. The thread count is set every time (CPU reductions depend on it), so a resumed
    attempt computes exactly like the first one on the same kind of machine. ``threads``: what
    the job was given (None: ``agent.torch_threads``, else every usable core)."""
    explicit = spec.agent.torch_threads
    wanted = explicit or threads or len(os.sched_getaffinity(0))
    torch.set_num_threads(usable_threads(wanted, explicit is not None))
    keep_freed_memory()
    if spec.agent.deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True)
        # no NaN-filling of fresh tensors: no kernel here reads memory it did not write, and
        # the filling costs ~10% of an update (make bench)
        torch.utils.deterministic.fill_uninitialized_memory = False
    torch.manual_seed(spec.seed)


def build_network(spec: TrainingSpec, num_actions: int, obs_shape: tuple[int, ...]) -> torch.nn.Module:
    a = spec.agent
    return build_q_network(
        spec.env.observation, num_actions, obs_shape, a.mlp_hidden_sizes, a.dueling, a.noisy
    )


def env_seed(seed: int, game: int) -> int:
    """The seed of game ``game`` of ``env.num_envs``: the run's own for the first, so one
    game plays as before parallel games existed; the others' apart from every run seed's."""
    if game == 0:
        return seed
    return int(np.random.SeedSequence([seed, game]).generate_state(1)[0])


def build(spec: TrainingSpec, device: torch.device) -> Pieces:
    """The composition root: envs, networks, agent, replay and the run's RNG."""
    e = spec.env
    envs = [env_of(e, env_seed(spec.seed, k), e.noop_max, e.max_episode_steps) for k in range(e.num_envs)]
    env = envs[0]
    online = build_network(spec, env.num_actions, env.obs_shape)
    target = build_network(spec, env.num_actions, env.obs_shape)
    a = spec.agent
    agent = DQNAgent(
        online,
        target,
        env.num_actions,
        a.learning_rate,
        a.gamma,
        a.max_grad_norm,
        a.adam_eps,
        device,
        precision_for(a.precision, device),
        double=a.double_dqn,
    )
    lanes = [
        ReplayBuffer(
            spec.replay.capacity // e.num_envs,
            env.frame_shape,
            env.frame_stack,
            env.obs_dtype,
            e.stack_padding,
            spec.replay.n_step,
            a.gamma,
            spec.replay.alpha if spec.replay.prioritized else None,
            spec.replay.priority_eps,
        )
        for _ in range(e.num_envs)
    ]
    rng = np.random.default_rng([spec.seed, ACTING_STREAM])
    return Pieces(envs, agent, LanedReplay(lanes), rng)


def train(
    spec: TrainingSpec,
    run: RunFolder,
    should_stop: Callable[[int], bool] = lambda step: False,
    progress_bar: bool | None = None,
    threads: int | None = None,
    on_checkpoint: Callable[[int], None] = lambda step: None,
) -> TrainOutcome:
    """Train ``spec`` in ``run`` until ``schedule.total_steps`` or until ``should_stop(step)``
    turns true after a step (then a full checkpoint is written first). Resumes from the newest
    verified checkpoint that holds a replay. Holds the run folder's lock throughout (raises
    :class:`RunBusy` if another attempt has it). ``threads``: the CPU cores the job was given.
    ``on_checkpoint(step)``: called once each checkpoint is committed (the job layer starts the
    evaluation that follows training there; it must not raise)."""
    with run.exclusive():
        return _train(spec, run, should_stop, progress_bar, threads, on_checkpoint)


def _train(
    spec: TrainingSpec,
    run: RunFolder,
    should_stop: Callable[[int], bool],
    progress_bar: bool | None,
    threads: int | None,
    on_checkpoint: Callable[[int], None],
) -> TrainOutcome:
    configure_torch(spec, threads)
    device = pick_device(spec.agent.device)
    sch, ck = spec.schedule, spec.checkpoint
    run.checkpoints.mkdir(parents=True, exist_ok=True)
    if not run.spec_path.exists():  # the job layer writes it first; a direct call writes it here
        atomic_write_text(run.spec_path, spec.to_json())
    ckpt_io.clean_temporaries(run.checkpoints)
    pieces = build(spec, device)
    envs, agent, replay, rng = pieces.envs, pieces.agent, pieces.replay, pieces.rng
    started = _start(spec, run, pieces)
    if isinstance(started, TrainOutcome):
        return started
    c, obs = started
    metrics = MetricsLog(run.metrics_jsonl, run.tensorboard, resume_step=c.step)
    report = _Report(spec, run, metrics, c, _progress_bar(progress_bar, c.step, sch.total_steps), device)
    outcome: Literal["finished", "stopped"] = "finished"
    try:
        while c.step < sch.total_steps:
            # act and step the games (one, or env.num_envs side by side: as many agent steps)
            epsilon = epsilon_at(
                c.step,
                sch.learning_starts,
                spec.agent.epsilon_start,
                spec.agent.epsilon_end,
                spec.agent.epsilon_decay_steps,
            )
            if spec.agent.noisy and c.step >= sch.learning_starts:
                epsilon = 0.0  # the network's noise explores
            actions = agent.act_all(obs, epsilon, rng)
            before = c.step
            for k, (env, lane, action) in enumerate(zip(envs, replay.lanes, actions.tolist(), strict=True)):
                result = env.step(action)
                lane.add(
                    env.newest_frame(obs[k]),
                    action,
                    result.reward,
                    result.life_lost,
                    result.truncated,
                    c.playing[k].game_start,
                )
                obs[k] = _count_step(c, k, result, pieces, metrics, report)

            # learn: an update for each agent step of these that the schedule trains on
            first_update = max(sch.learning_starts, c.updates_resume_step)
            for _ in range(_multiples(max(before, first_update - 1), c.step, sch.train_every)):
                report.update(_learn(spec, c, pieces))
            if _multiples(before, c.step, sch.target_update_every):
                agent.sync_target()

            # report, then checkpoint
            report.step(c, before, epsilon)
            stop = should_stop(c.step)
            if stop or is_checkpoint_step(
                c.step, sch.total_steps, ck.dense_every_steps, ck.dense_until_steps, ck.sparse_every_steps
            ):
                c.train_wall_s = report.wall_s()
                metrics.flush()
                save(run, c, obs, pieces, ck.keep_replay_last)
                report.checkpointed(c)
                on_checkpoint(c.step)
                if stop and c.step < sch.total_steps:
                    outcome = "stopped"
                    log.info("stop requested: checkpoint written at step %d", c.step)
                    break
    finally:
        metrics.close()
        report.close()
    if outcome == "finished":
        log.info(
            "finished: %d steps, %d games, %d lives lost, %.0f s of training",
            c.step,
            c.games,
            c.lives_lost,
            c.train_wall_s,
        )
    return TrainOutcome(outcome, c.step)


def _multiples(after: int, upto: int, every: int) -> int:
    """How many multiples of ``every`` lie in (after, upto]: with one game, whether ``upto``
    is one."""
    return max(0, upto // every - after // every)


def _reset_all(pieces: Pieces) -> np.ndarray:
    """A new game in every env: their first observations, stacked (games, *obs_shape)."""
    return np.stack([env.reset() for env in pieces.envs])


def _start(spec: TrainingSpec, run: RunFolder, pieces: Pieces) -> tuple[Counters, np.ndarray] | TrainOutcome:
    """Where this attempt starts: the newest verified checkpoint with its replay; failing
    that, the newest whole weights with an empty replay (refilled before updates resume);
    failing that, step 0. A run already at its last step says so instead."""
    sch = spec.schedule
    # a corrupt checkpoint on the way is moved aside (corrupt-step-...): one off the schedule (a
    # budget's, a stop's) is never rewritten at its step, and would wait for evaluation for good
    latest = ckpt_io.latest_verified(run.checkpoints, need_replay=True, set_aside=True)
    if latest is None:  # every replay lost or corrupt: the newest whole weights beat step 0
        latest = ckpt_io.latest_verified(run.checkpoints, need_replay=False, set_aside=True)
    if latest is not None and latest.step >= sch.total_steps:
        log.info("run already finished: %s holds step %d of %d", latest.path, latest.step, sch.total_steps)
        return TrainOutcome("already_finished", latest.step)
    if latest is not None and latest.has_replay:
        c, obs = restore(latest, pieces)
        log.info("resumed from %s at step %d", latest.path.name, c.step)
        return c, obs
    if latest is not None:
        c, _ = restore(latest, pieces, with_replay=False)
        # the replay is empty: a new game starts it, and acting with the restored network at
        # the scheduled epsilon refills it before any update
        obs = _reset_all(pieces)
        c.playing = [GameCounters() for _ in pieces.envs]
        refill = max(sch.learning_starts, spec.replay.batch_size)
        c.updates_resume_step = c.step + refill
        log.warning(
            "no checkpoint with a whole replay: resumed from the weights of %s at step %d; "
            "acting %d steps to refill the replay before updates resume",
            latest.path.name,
            c.step,
            refill,
        )
        return c, obs
    agent = pieces.agent
    log.info("starting seed %d in %s on %s (%s)", spec.seed, run.root, agent.device, agent.precision)
    return Counters.fresh(len(pieces.envs)), _reset_all(pieces)


# A game this long is no longer a game being played: the evaluation protocol's cap (27,000
# agent steps, 108k frames: Machado et al. 2018). Training games are not cut unless the spec
# says so; the log says it once per game.
STALL_WARN_STEPS = 27_000


def _count_step(
    c: Counters, k: int, result: StepResult, pieces: Pieces, metrics: MetricsLog, report: _Report
) -> np.ndarray:
    """Count the step game ``k`` just took (a life lost, a game over) and return its next
    observation: the step's own, or a new game's first when this one ended."""
    g = c.playing[k]
    c.step += 1
    g.life_return += result.reward
    g.game_return += result.reward
    g.game_steps += 1
    g.game_start = False
    if g.game_steps == STALL_WARN_STEPS and not (result.game_over or result.truncated):
        log.warning(
            "game %d has run %d agent steps without ending (game lane %d, at step %d): the policy "
            "may be stuck, e.g. never serving after a lost life (env.fire_after_life_loss, "
            "env.max_episode_steps)",
            c.games + 1,
            g.game_steps,
            k,
            c.step,
        )
    if result.life_lost:
        c.lives_lost += 1
        metrics.write("life", c.step, life_return=g.life_return, lives_lost=c.lives_lost)
        g.life_return = 0.0
    if not (result.game_over or result.truncated):
        return result.obs
    env = pieces.envs[k]
    pieces.replay.lanes[k].add_last(env.newest_frame(result.obs))
    c.games += 1
    c.recent_game_returns.append(g.game_return)
    del c.recent_game_returns[:-RECENT_GAMES]
    metrics.write(
        "game",
        c.step,
        game_return=g.game_return,
        game_steps=g.game_steps,
        truncated=int(result.truncated),
        games=c.games,
    )
    c.playing[k] = GameCounters()
    return env.reset()


def _learn(spec: TrainingSpec, c: Counters, pieces: Pieces) -> UpdateStats:
    """One update from a sampled batch (and, with prioritized replay, its new priorities)."""
    replay = pieces.replay
    beta = beta_at(c.step, spec.schedule.total_steps, spec.replay.beta_start) if replay.prioritized else 1.0
    batch = replay.sample(spec.replay.batch_size, pieces.rng, beta)
    stats = pieces.agent.update(batch)
    if batch.slots is not None and stats.td_abs is not None:
        replay.update_priorities(batch.slots, stats.td_abs.cpu().numpy())
    c.updates += 1
    return stats


class _Report:
    """The attempt's reporting: loss and Q sums over the log window (kept on the device, read
    once a window), the last 100 games, the training clock, the metrics rows, progress.json and
    the progress bar or log line."""

    def __init__(
        self,
        spec: TrainingSpec,
        run: RunFolder,
        metrics: MetricsLog,
        c: Counters,
        bar: Any,
        device: torch.device,
    ) -> None:
        self.spec, self.run, self.metrics, self.bar = spec, run, metrics, bar
        self.loss_sum = torch.zeros((), device=device)
        self.q_sum = torch.zeros((), device=device)
        self.window_updates = 0
        self.attempt_start_s = time.monotonic()
        self.wall_at_start_s = c.train_wall_s
        self.window_t, self.window_step = time.monotonic(), c.step
        self.progress_step: int | None = None  # the step progress.json says
        self.steps_per_s: float | None = None  # the newest log window's

    def wall_s(self) -> float:
        """Training seconds over every attempt so far."""
        return self.wall_at_start_s + (time.monotonic() - self.attempt_start_s)

    def update(self, stats: UpdateStats) -> None:
        self.loss_sum += stats.loss
        self.q_sum += stats.mean_q
        self.window_updates += 1

    def step(self, c: Counters, before: int, epsilon: float) -> None:
        """After the agent steps (before, c.step]: a metrics row when a log step is among them."""
        if self.bar is not None:
            self.bar.update(c.step - before)
        total = self.spec.schedule.total_steps
        if not _multiples(before, c.step, self.spec.schedule.log_every_steps) and c.step != total:
            return
        now = time.monotonic()
        steps_per_s = (c.step - self.window_step) / max(now - self.window_t, 1e-9)
        c.train_wall_s = self.wall_s()
        row: dict[str, float | int] = {
            "epsilon": epsilon,
            "steps_per_s": steps_per_s,
            "updates": c.updates,
            "lives_lost": c.lives_lost,
            "games": c.games,
            "train_wall_s": c.train_wall_s,
        }
        if self.window_updates:
            row["loss"] = float(self.loss_sum) / self.window_updates
            row["mean_q"] = float(self.q_sum) / self.window_updates
        if c.recent_game_returns:
            row["game_return_mean100"] = float(np.mean(c.recent_game_returns))
        self.metrics.write("train", c.step, **row)
        _report(self.bar, self.spec, c, row, steps_per_s)
        atomic_write_text(self.run.progress, _progress_json(c, total, steps_per_s))
        self.progress_step, self.steps_per_s = c.step, steps_per_s
        self.loss_sum.zero_()
        self.q_sum.zero_()
        self.window_updates = 0
        self.window_t, self.window_step = now, c.step

    def checkpointed(self, c: Counters) -> None:
        """After a checkpoint at ``c.step``: progress.json says that step too. A stop (a
        cancel, a pre-emption, a budget) or a checkpoint between log steps would otherwise
        leave it at the last log step, behind the newest checkpoint."""
        if self.progress_step == c.step:
            return
        steps_per_s = self.steps_per_s
        if steps_per_s is None:  # no log step yet in this attempt: its steps so far
            steps_per_s = (c.step - self.window_step) / max(time.monotonic() - self.window_t, 1e-9)
        atomic_write_text(self.run.progress, _progress_json(c, self.spec.schedule.total_steps, steps_per_s))
        self.progress_step = c.step

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# The checkpoint file of each part of DQNAgent.state_dict(): model.pt (the online network) is
# what the analysis, make publish and users' own loops read.
AGENT_FILES = {"online": "model", "target": "target", "optimizer": "optimizer"}


def save(run: RunFolder, c: Counters, obs: np.ndarray, pieces: Pieces, keep_replay_last: int) -> None:
    """A full checkpoint at ``c.step``: weights, optimizer, replay, every RNG, env, counters."""
    agent = pieces.agent
    t = time.monotonic()
    torch_rng: dict[str, Any] = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        torch_rng["cuda"] = torch.cuda.get_rng_state_all()
    state = {
        "counters": asdict(c),
        "rng": pieces.rng.bit_generator.state,
        "envs": [env.get_state() for env in pieces.envs],
        "action_map": ACTION_MAP,
        # where it was trained: a resume elsewhere (CUDA -> CPU) is exact only to a tolerance
        "trained_on": {"device": device_name(agent.device), "precision": agent.precision},
    }
    arrays = {f"replay/{k}": v for k, v in pieces.replay.state_dict().items()}
    arrays["obs"] = obs
    ckpt_io.write_checkpoint(
        run.checkpoint_dir(c.step),
        c.step,
        {
            **{AGENT_FILES[part]: v for part, v in agent.state_dict().items()},
            "torch_rng": torch_rng,
        },
        arrays,
        state,
    )
    ckpt_io.prune_replays(run.checkpoints, keep_replay_last)
    log.info("checkpoint step %d written in %.2f s", c.step, time.monotonic() - t)


class NotResumable(RuntimeError):
    """A checkpoint this trainer must not resume: published weights, or the old RAM actions."""


def refuse_unresumable(ckpt: ckpt_io.Checkpoint, env: Any) -> None:
    if ckpt.manifest.get("kind") == ckpt_io.WEIGHTS_EXPORT:
        raise NotResumable(
            f"{ckpt.path} is published weights (make publish), not a training checkpoint: "
            "train in a run folder of its own"
        )
    if (
        getattr(env, "observation", None) == "ram"
        and ckpt_io.load_state(ckpt).get("action_map") != ACTION_MAP
    ):
        raise NotResumable(
            f"{ckpt.path} was trained before the RAM agent's actions were fixed (it played NOOP, "
            "UP, RIGHT: no LEFT); its weights mean other actions now. Move the run folder aside "
            "and start afresh"
        )


def restore(
    ckpt: ckpt_io.Checkpoint, pieces: Pieces, with_replay: bool = True
) -> tuple[Counters, np.ndarray]:
    """Put every piece back as it was at ``ckpt`` (the replay too, unless ``with_replay`` is
    false); returns the counters and current obs."""
    refuse_unresumable(ckpt, pieces.envs[0])
    state = ckpt_io.load_state(ckpt)
    env_states = state["envs"] if "envs" in state else [state["env"]]  # "env": one game, older code
    counters = Counters.from_state(state["counters"])
    if len(env_states) != len(pieces.envs) or len(counters.playing) != len(pieces.envs):
        raise NotResumable(
            f"{ckpt.path} holds {len(env_states)} games in play, the spec plays env.num_envs="
            f"{len(pieces.envs)}"
        )
    agent = pieces.agent
    agent.load_state_dict(
        {part: ckpt_io.load_torch(ckpt, name, agent.device) for part, name in AGENT_FILES.items()}
    )
    keep_precision(state.get("trained_on", {}).get("precision"), agent, counters.step)
    torch_rng = ckpt_io.load_torch(ckpt, "torch_rng")
    torch.set_rng_state(torch_rng["cpu"])
    if "cuda" in torch_rng and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(torch_rng["cuda"])
    if with_replay:
        replay_state = pieces.replay.state_dict()  # its own arrays: filled in place, never twice
        for name, dst in replay_state.items():
            ckpt_io.load_array(ckpt, f"replay/{name}", out=dst)
        pieces.replay.load_state_dict(replay_state)
    pieces.rng.bit_generator.state = state["rng"]
    for env, env_state in zip(pieces.envs, env_states, strict=True):
        env.set_state(env_state)
    obs = ckpt_io.load_array(ckpt, "obs")
    if obs.shape == pieces.envs[0].obs_shape:  # older code saved one game's observation alone
        obs = obs[None]
    return counters, obs


def keep_precision(trained: str | None, agent: DQNAgent, step: int) -> None:
    """A run goes on in the precision it was trained in: resumed on a node of another kind
    (a pre-empted job requeued elsewhere, a session on another CPU), the precision this device
    alone would pick could change the run's numerics half-way. The exception: bf16 where the
    device has no bf16 units, about 6x slower than fp32 there (machine.bf16_native)."""
    if trained not in ("fp32", "bf16") or trained == agent.precision:
        return
    if trained == "bf16" and not bf16_native(agent.device):
        log.warning(
            "trained in bf16 up to step %d, but this device has no bf16 units: the run goes on in "
            "fp32 (its numerics change at this step; the checkpoints say which they were)",
            step,
        )
        return
    log.warning(
        "trained in %s up to step %d: the run goes on in %s (this device alone would pick %s)",
        trained,
        step,
        trained,
        agent.precision,
    )
    agent.precision = trained
    for net in (agent.online, agent.target):  # the layout that precision runs fastest in (in place)
        place(net, agent.device, trained)


def _progress_bar(enabled: bool | None, start: int, total: int) -> Any:
    """tqdm on a terminal; plain log lines in batch logs."""
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=start, unit="step", dynamic_ncols=True, smoothing=0.05)


def _report(bar: Any, spec: TrainingSpec, c: Counters, row: dict[str, Any], steps_per_s: float) -> None:
    ret = row.get("game_return_mean100")
    ret_s = f"{ret:.1f}" if ret is not None else "-"
    if bar is not None:
        bar.set_postfix(eps=f"{row['epsilon']:.3f}", ret100=ret_s, games=c.games, refresh=False)
        return
    total = spec.schedule.total_steps
    eta_s = (total - c.step) / steps_per_s if steps_per_s > 0 else float("inf")
    loss = f"{row['loss']:.4f}" if "loss" in row else "-"
    log.info(
        "step %d/%d (%.1f%%) eps %.3f loss %s games %d lives %d return100 %s | %.0f steps/s ETA %s",
        c.step,
        total,
        100 * c.step / total,
        row["epsilon"],
        loss,
        c.games,
        c.lives_lost,
        ret_s,
        steps_per_s,
        format_duration(eta_s),
    )


def _progress_json(c: Counters, total: int, steps_per_s: float) -> str:
    return json.dumps(
        {
            "step": c.step,
            "total_steps": total,
            "steps_per_s": steps_per_s,
            "time": time.time(),
            "games": c.games,
            "lives_lost": c.lives_lost,
        }
    )
