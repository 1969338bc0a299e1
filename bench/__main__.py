"""``make bench``: speed and memory figures, each measured side by side in this one run.

Not part of ``make test``. Prints a table and writes ``bench/results.json``. Optional parts:
``BENCH_SB3=1`` trains Stable-Baselines3's DQN on the same work (``pip install -e .[bench]``);
``BENCH_1M=1`` fills a 1M-transition image replay and writes/loads its checkpoint.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dqn_core import checkpoint as ck
from dqn_core.agent import DQNAgent
from dqn_core.envs import BreakoutEnv
from dqn_core.networks import NatureCNN
from dqn_core.replay import Batch, ReplayBuffer
from dqn_core.run_folder import RunFolder
from dqn_core.trainer import train
from jobs.catalogue import load_experiment

RESULTS = Path(__file__).parent / "results.json"


def timed(fn, repeat: int) -> float:
    """Median seconds of ``fn()`` over ``repeat`` calls, after two warm-up calls."""
    fn()
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def bench_bound() -> dict[str, float]:
    """The parts a training step is made of: env step, batch-1 forward, one update."""
    env = BreakoutEnv("image", seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    n = 2000
    t = time.perf_counter()
    for _ in range(n):
        if env.step(int(rng.integers(4))).game_over:
            env.reset()
    env_step_s = (time.perf_counter() - t) / n
    agent = DQNAgent(NatureCNN(4, 4), NatureCNN(4, 4), 4, 1e-3, 0.99, 1.0, 1e-7, torch.device("cpu"))
    obs = rng.integers(0, 255, (4, 84, 84), dtype=np.uint8)
    forward_s = timed(lambda: agent.greedy(obs[None]), 50)
    batch = Batch(
        rng.integers(0, 255, (32, 4, 84, 84), dtype=np.uint8),
        rng.integers(0, 4, 32),
        rng.random(32).astype(np.float32),
        rng.integers(0, 255, (32, 4, 84, 84), dtype=np.uint8),
        np.zeros(32, bool),
    )
    update_s = timed(lambda: agent.update(batch), 20)
    replay = ReplayBuffer(50_000, (84, 84), 4, np.dtype(np.uint8))
    for i in range(5_000):
        replay.add(obs[-1], 0, 0.0, False, False, i == 0)
    sample_s = timed(lambda: replay.sample(32, rng), 50)
    return {
        "env_step_ms": 1e3 * env_step_s,
        "forward_batch1_ms": 1e3 * forward_s,
        "update_batch32_ms": 1e3 * update_s,
        "sample_batch32_ms": 1e3 * sample_s,
    }


def bench_training(steps: int, learning_starts: int, precision: str) -> dict[str, float]:
    """Our trainer on the SB3 peer's work: buffer 50k, update every 4, target 10k, and SB3's
    exploration (random until learning starts; its epsilon has decayed to 0.05 by then)."""
    overrides = [
        f"schedule.total_steps={steps}",
        f"schedule.learning_starts={learning_starts}",
        "schedule.train_every=4",
        "schedule.target_update_every=10000",
        "replay.capacity=50000",
        f"checkpoint.dense_every_steps={steps}",
        f"checkpoint.dense_until_steps={steps}",
        f"checkpoint.sparse_every_steps={steps}",
        f"schedule.log_every_steps={steps}",
        "agent.epsilon_start=0.05",
        "agent.epsilon_end=0.05",
        "resources.cpus=2",
        f"agent.precision={precision}",
    ]
    spec = load_experiment("image-50k-buffer", overrides=overrides)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        train(spec, RunFolder.of(tmp, spec.name, 0), progress_bar=False)
        wall_s = time.perf_counter() - t
    return {"steps": steps, "wall_s": wall_s, "steps_per_s": steps / wall_s, "precision": precision}


def bench_sb3(steps: int, learning_starts: int) -> dict[str, float] | None:
    try:
        import gymnasium as gym
        from stable_baselines3 import DQN
        from stable_baselines3.common.atari_wrappers import AtariWrapper
    except ImportError:
        return None
    import ale_py

    gym.register_envs(ale_py)
    env = AtariWrapper(gym.make("BreakoutNoFrameskip-v4"), terminal_on_life_loss=True, clip_reward=False)
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

    venv = VecFrameStack(DummyVecEnv([lambda: env]), 4)
    model = DQN(
        "CnnPolicy",
        venv,
        buffer_size=50_000,
        learning_starts=learning_starts,
        train_freq=4,
        batch_size=32,
        target_update_interval=10_000,
        optimize_memory_usage=False,
        device="cpu",
        replay_buffer_kwargs={"handle_timeout_termination": False},
        seed=0,
    )
    t = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall_s = time.perf_counter() - t
    return {"steps": steps, "wall_s": wall_s, "steps_per_s": steps / wall_s}


def bench_replay_memory() -> dict[str, float]:
    image = ReplayBuffer(10_000, (84, 84), 4, np.dtype(np.uint8))
    ram = ReplayBuffer(10_000, (128,), 1, np.dtype(np.uint8))
    return {
        "image_bytes_per_transition": image.nbytes / image.capacity,
        "ram_bytes_per_transition": ram.nbytes / ram.capacity,
    }


def _fill_like_breakout(replay: ReplayBuffer, rng: np.random.Generator) -> None:
    """Frames that compress like game screens: mostly flat with a few objects."""
    frame = np.zeros((84, 84), np.uint8)
    frame[10:20] = 142
    for i in range(replay.capacity):
        if i % 10_000 == 0:
            frame[40:44, :] = rng.integers(0, 255, (4, 84), dtype=np.uint8)
        replay.add(frame, i % 4, 0.0, False, False, i == 0)


def bench_checkpoint(capacity: int) -> dict[str, float]:
    """Size on disk and write/load time of a full checkpoint with a full replay."""
    rng = np.random.default_rng(0)
    replay = ReplayBuffer(capacity, (84, 84), 4, np.dtype(np.uint8))
    _fill_like_breakout(replay, rng)
    net = NatureCNN(4, 4)
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        arrays = {f"replay/{k}": v for k, v in replay.state_dict().items()}
        t = time.perf_counter()
        c = ck.write_checkpoint(Path(tmp) / "step-0000000001", 1, {"model": net.state_dict()}, arrays, {})
        write_s = time.perf_counter() - t
        size = sum(p.stat().st_size for p in c.path.rglob("*") if p.is_file())
        t = time.perf_counter()
        v = ck.verify(c.path)
        loaded = {k: ck.load_array(v, f"replay/{k}") for k in replay.state_dict()}
        load_s = time.perf_counter() - t
        assert np.array_equal(loaded["frames"], replay.frames)
        shutil.rmtree(c.path)
    return {"capacity": capacity, "write_s": write_s, "load_verify_s": load_s, "size_gb": size / 1e9}


def bench_evaluation() -> dict[str, float]:
    """16 image episodes (capped at 2,000 steps) of an untrained net: 8 games batched vs 1."""
    from analysis.evaluate import evaluate
    from analysis.protocol import Protocol

    spec = load_experiment("smoke-image")
    torch.manual_seed(0)
    net = NatureCNN(4, 4).eval()
    protocol = Protocol(episodes=16, max_episode_steps=2_000)
    out = {}
    for k in (1, 8):
        t = time.perf_counter()
        episodes = evaluate(spec, net, protocol, torch.device("cpu"), parallel_games=k)
        out[f"games_{k}_s"] = time.perf_counter() - t
        out[f"games_{k}_steps"] = sum(e.length_steps for e in episodes)
    out["speedup"] = out["games_1_s"] / out["games_8_s"]
    return out


def main() -> int:
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    results: dict[str, Any] = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "torch": torch.__version__,
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        },
    }
    steps = int(os.environ.get("BENCH_STEPS", "8000"))
    starts = int(os.environ.get("BENCH_LEARNING_STARTS", str(steps // 3)))
    print("bound parts ...", flush=True)
    results["bound"] = bench_bound()
    b = results["bound"]
    bound_step_s = (
        b["env_step_ms"] + b["forward_batch1_ms"] + (b["update_batch32_ms"] + b["sample_batch32_ms"]) / 4
    ) / 1e3
    # the bound of the measured work: random steps before learning_starts, then act + 1/4 update
    bound_s = starts * b["env_step_ms"] / 1e3 + (steps - starts) * bound_step_s
    print(f"training {steps} steps (learning starts {starts}) ...", flush=True)
    results["ours"] = bench_training(steps, starts)
    results["ours"]["fraction_of_bound"] = bound_s / results["ours"]["wall_s"]
    if os.environ.get("BENCH_SB3") == "1":
        print("SB3 on the same work ...", flush=True)
        sb3 = bench_sb3(steps, starts)
        results["sb3"] = (
            sb3 if sb3 is not None else "stable-baselines3 not installed (pip install -e .[bench])"
        )
        if sb3 is not None:
            results["ours_over_sb3_speed"] = results["ours"]["steps_per_s"] / sb3["steps_per_s"]
    results["replay"] = bench_replay_memory()
    print("checkpoint with a full 50k replay ...", flush=True)
    results["checkpoint_50k"] = bench_checkpoint(50_000)
    if os.environ.get("BENCH_1M") == "1":
        print("checkpoint with a full 1M replay ...", flush=True)
        results["checkpoint_1m"] = bench_checkpoint(1_000_000)
    results["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    print("evaluation, batched vs one game ...", flush=True)
    results["evaluation"] = bench_evaluation()
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    print(_table(results))
    return 0


def _table(r: dict[str, Any]) -> str:
    b, o = r["bound"], r["ours"]
    lines = [
        "| figure | value |",
        "|---|---|",
        f"| env step (image, 1 core) | {b['env_step_ms']:.2f} ms |",
        f"| batch-1 forward | {b['forward_batch1_ms']:.2f} ms |",
        f"| update, batch 32 (fwd+bwd, target fwd, Adam) | {b['update_batch32_ms']:.1f} ms |",
        f"| replay sample, batch 32 | {b['sample_batch32_ms']:.2f} ms |",
        f"| our training: {o['steps']} steps | {o['wall_s']:.0f} s, {o['steps_per_s']:.0f} steps/s, "
        f"{100 * o['fraction_of_bound']:.0f}% of the bound |",
    ]
    if isinstance(r.get("sb3"), dict):
        lines.append(
            f"| SB3 DQN, same work | {r['sb3']['wall_s']:.0f} s, {r['sb3']['steps_per_s']:.0f} steps/s |"
        )
        lines.append(f"| ours / SB3 speed | {r['ours_over_sb3_speed']:.2f}x |")
    rp = r["replay"]
    lines.append(
        f"| replay bytes per transition | image {rp['image_bytes_per_transition']:.0f}, "
        f"RAM {rp['ram_bytes_per_transition']:.0f} |"
    )
    for key in ("checkpoint_50k", "checkpoint_1m"):
        if key in r:
            c = r[key]
            lines.append(
                f"| checkpoint, full {c['capacity']:,} replay | write {c['write_s']:.1f} s, "
                f"verify+load {c['load_verify_s']:.1f} s, {c['size_gb']:.2f} GB |"
            )
    e = r["evaluation"]
    lines.append(
        f"| evaluation, 16 episodes: 8 games batched vs 1 | {e['games_8_s']:.1f} s vs "
        f"{e['games_1_s']:.1f} s ({e['speedup']:.2f}x) |"
    )
    lines.append(f"| peak RSS of the bench | {r['peak_rss_gb']:.2f} GB |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
