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

import numpy as np
import torch

from dqn_core import checkpoint as ck
from dqn_core import trainer
from dqn_core.envs import make_env
from dqn_core.replay import ReplayBuffer
from jobs.spec import ExperimentSpec


def probe_states(run: Path, spec: ExperimentSpec, count: int) -> tuple[np.ndarray, int]:
    """``count`` observations drawn from the replay of the run's newest checkpoint that has one,
    and the game's number of actions."""
    latest = ck.latest_verified(run / "checkpoints", need_replay=True, deep=False)
    if latest is None:
        raise SystemExit(f"{run}: no checkpoint with a replay to draw states from")
    e = spec.env
    env = make_env(e.observation, spec.seed, e.noop_max, e.frame_skip, e.frame_stack, None, e.stack_padding)
    replay = ReplayBuffer(
        spec.replay.capacity, env.frame_shape, env.frame_stack, env.obs_dtype, e.stack_padding
    )
    state = replay.state_dict()  # its own arrays, filled in place
    for name, dst in state.items():
        ck.load_array(latest, f"replay/{name}", out=dst)
    replay.load_state_dict(state)
    idx = replay.sample_indices(count, np.random.default_rng(0))
    return replay.stacked(idx), env.num_actions


def dead_share(out: torch.Tensor) -> float:
    """The share of a layer's units (features, or conv channels) positive on no state anywhere."""
    alive = (out > 0).transpose(0, 1).flatten(1).any(1)
    return float((~alive).float().mean())


def probe(net: torch.nn.Module, states: torch.Tensor) -> dict[str, object]:
    outputs: list[torch.Tensor] = []
    hooks = [
        m.register_forward_hook(lambda _m, _i, out: outputs.append(out))
        for m in net.modules()
        if isinstance(m, torch.nn.ReLU)
    ]
    with torch.no_grad():
        q = net(states).float()
    for h in hooks:
        h.remove()
    dead = [dead_share(o) for o in outputs]
    return {
        "q_mean": q.mean().item(),
        "q_spread": (q.max(1).values - q.min(1).values).mean().item(),
        "greedy_share": (torch.bincount(q.argmax(1), minlength=q.shape[1]) / len(q)).tolist(),
        "dead_units": dead,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a run folder (RUNS/<experiment>/seed-<n>)")
    p.add_argument("--states", type=int, default=5000)
    p.add_argument("--checkpoints", nargs="*", help="step-* names (default: every committed one)")
    a = p.parse_args()
    spec = ExperimentSpec.model_validate(json.loads((a.run / "spec.json").read_text()))
    observations, num_actions = probe_states(a.run, spec, a.states)
    states = torch.as_tensor(observations)
    names = a.checkpoints or [d.name for d in ck.committed_dirs(a.run / "checkpoints")]
    for name in sorted(names):
        c = ck.verify(a.run / "checkpoints" / name, deep=False)
        net = trainer.build_network(spec, num_actions, tuple(states.shape[1:]))
        net.load_state_dict(ck.load_torch(c, "model"))
        net.eval()
        r = probe(net, states)
        share = " ".join(f"{s:.2f}" for s in r["greedy_share"])  # type: ignore[union-attr]
        dead = " ".join(f"{d:.1%}" for d in r["dead_units"])  # type: ignore[union-attr]
        print(
            f"{name}: Q mean {r['q_mean']:.3f}, spread over actions {r['q_spread']:.4f}, "
            f"greedy share {share}, dead ReLU units by layer {dead}"
        )


if __name__ == "__main__":
    main()
