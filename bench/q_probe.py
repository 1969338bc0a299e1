"""What a checkpoint's network does on the states its run saw: the spread of its Q-values over
actions, the share of states on which each action is greedy, and the ReLU units that are dead
(zero on every probed state), layer by layer.

A DQN that stopped learning shows it here first: Q-values tied across actions (a spread far
below the values themselves) and a layer whose units have all died leave the greedy policy one
action everywhere. The states come from the newest checkpoint of the run that holds a replay.

    python -m bench.q_probe RUN_FOLDER [--states 5000] [--checkpoints step-0000100000 ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dqn_core import checkpoint as ck
from dqn_core import trainer
from dqn_core.envs import env_of
from dqn_core.replay import ReplayBuffer
from jobs.spec import ExperimentSpec


def probe_states(run: Path, spec: ExperimentSpec, count: int) -> tuple[np.ndarray, int]:
    """``count`` observations drawn from the replay of the run's newest checkpoint that has one,
    and the game's number of actions."""
    latest = ck.latest_verified(run / "checkpoints", need_replay=True, deep=False)
    if latest is None:
        raise SystemExit(f"{run}: no checkpoint with a replay to draw states from")
    e = spec.env
    env = env_of(e, spec.seed, e.noop_max, None)
    # with parallel games (env.num_envs) the states come from the first game's replay lane
    prefix = "replay/lane-0/" if e.num_envs > 1 else "replay/"
    replay = ReplayBuffer(
        spec.replay.capacity // e.num_envs, env.frame_shape, env.frame_stack, env.obs_dtype, e.stack_padding
    )
    state = replay.state_dict()  # its own arrays, filled in place
    for name, dst in state.items():
        ck.load_array(latest, f"{prefix}{name}", out=dst)
    replay.load_state_dict(state)
    idx = replay.sample_indices(count, np.random.default_rng(0))
    return replay.stacked(idx), env.num_actions


def dead_share(out: torch.Tensor) -> float:
    """The share of a layer's units (features, or conv channels) positive on no state anywhere."""
    return float((~alive_units(out)).float().mean())


def alive_units(out: torch.Tensor) -> torch.Tensor:
    """Per unit of a layer's output (B, units, ...): positive on some state, somewhere."""
    return (out > 0).transpose(0, 1).flatten(1).any(1)


def probe(net: torch.nn.Module, states: torch.Tensor, batch: int = 500) -> dict[str, Any]:
    """The measures over ``states``, ``batch`` at a time (an image layer's outputs for 5,000
    states would take half a gigabyte at once)."""
    alive: list[torch.Tensor] = []
    outputs: list[torch.Tensor] = []
    hooks = [
        m.register_forward_hook(lambda _m, _i, out: outputs.append(alive_units(out)))
        for m in net.modules()
        if isinstance(m, torch.nn.ReLU)
    ]
    qs = []
    try:
        with torch.no_grad():
            for chunk in states.split(batch):
                outputs.clear()
                qs.append(net(chunk).float())
                alive = outputs[:] if not alive else [a | o for a, o in zip(alive, outputs, strict=True)]
    finally:
        for h in hooks:
            h.remove()
    q = torch.cat(qs)
    return {
        "q_mean": q.mean().item(),
        "q_spread": (q.max(1).values - q.min(1).values).mean().item(),
        "greedy_share": (torch.bincount(q.argmax(1), minlength=q.shape[1]) / len(q)).tolist(),
        "dead_units": [float((~a).float().mean()) for a in alive],
    }


def _positive(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"at least 1, got {n}")
    return n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a run folder (RUNS/<experiment>/seed-<n>)")
    p.add_argument("--states", type=_positive, default=5000, help="replay states to probe on")
    p.add_argument("--checkpoints", nargs="*", help="step-* names (default: every committed one)")
    a = p.parse_args()
    if not (a.run / "spec.json").is_file():
        p.error(f"{a.run}: not a run folder (no spec.json); give RUNS/<experiment>/seed-<n>")
    committed = {d.name: d for d in ck.committed_dirs(a.run / "checkpoints")}
    unknown = sorted(set(a.checkpoints or ()) - committed.keys())
    if unknown:
        p.error(
            f"--checkpoints: {', '.join(unknown)} not in {a.run}/checkpoints ({', '.join(sorted(committed))})"
        )
    try:
        spec = ExperimentSpec.model_validate(json.loads((a.run / "spec.json").read_text()))
        observations, num_actions = probe_states(a.run, spec, a.states)
        states = torch.as_tensor(observations)
        for name in sorted(a.checkpoints or committed):
            c = ck.verify(committed[name], deep=False)
            net = trainer.build_network(spec, num_actions, tuple(states.shape[1:]))
            net.load_state_dict(ck.load_torch(c, "model"))
            net.eval()
            r = probe(net, states)
            share = " ".join(f"{s:.2f}" for s in r["greedy_share"])
            dead = " ".join(f"{d:.1%}" for d in r["dead_units"])
            print(
                f"{name}: Q mean {r['q_mean']:.3f}, spread over actions {r['q_spread']:.4f}, "
                f"greedy share {share}, dead ReLU units by layer {dead}"
            )
    except (ck.CheckpointError, OSError, ValueError) as e:
        raise SystemExit(f"q_probe: {e}") from None


if __name__ == "__main__":
    main()
