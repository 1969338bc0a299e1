"""Helpers for the end-to-end tests: run the real commands, read the run folder."""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def user_shell_env() -> dict[str, str]:
    """The environment of a user's shell, for a test that runs make: under make test the
    Makefile's exported variables (RUNS among them) are in the environment, where their origin
    is no longer the Makefile's default, and make's own variables would pass its flags on."""
    makefile = (ROOT / "Makefile").read_text().splitlines()
    exported = {w for line in makefile if line.startswith("export ") for w in line.split()[1:]}
    return {k: v for k, v in os.environ.items() if k not in exported and not k.startswith(("MAKE", "MFLAGS"))}


def make(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    return subprocess.run(
        ["make", "--no-print-directory", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def ledger(run: Path) -> list[dict]:
    path = run / "attempts.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def progress_step(run: Path) -> int:
    try:
        return int(json.loads((run / "progress.json").read_text())["step"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return -1


def wait_for(
    predicate: Callable[[], bool],
    timeout_s: float,
    what: str,
    poll_s: float = 0.2,
    details: Callable[[], str] | None = None,
) -> None:
    """Poll ``predicate``; on time-out fail with ``details()`` (what the run and queue show),
    so a failure seen once in CI says why."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(poll_s)
    said = ""
    if details is not None:
        try:
            said = f"\n{details()}"
        except Exception as e:  # a half-written file must not hide the time-out itself
            said = f"\n(no details: {e!r})"
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}{said}")


def final_weights(run: Path, step: int) -> dict[str, torch.Tensor]:
    return torch.load(run / "checkpoints" / f"step-{step:010d}" / "model.pt", weights_only=True)


def same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def processes_under(folder: Path) -> dict[int, str]:
    """PID -> command line of every live process (not a zombie) whose command line names
    ``folder``: a local job's controller, its task (slot waiter, then attempt) and its
    evaluations all do."""
    from jobs.status import process_start_ticks

    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(folder) in cmdline and process_start_ticks(int(entry.name)) is not None:
            out[int(entry.name)] = cmdline
    return out


def kill_processes_under(folder: Path, timeout_s: float = 30.0) -> None:
    """SIGKILL, by PID, what :func:`processes_under` finds, pass after pass until a pass finds
    none: a process forked after a pass listed /proc (a controller starting an evaluation) is
    caught by the next, as a user's ``kill -9`` of everything would have to. A failed test
    leaves no training."""
    import contextlib
    import signal

    deadline = time.monotonic() + timeout_s
    while (found := processes_under(folder)) and time.monotonic() < deadline:
        for pid in found:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        time.sleep(0.05)


def untrained_run(runs: Path, spec, steps: tuple[int, ...], lives_per_step: int = 0):
    """A run folder of ``spec`` with real checkpoints of an untrained network at ``steps`` (no
    training): what the entry points read, built in a second. ``lives_per_step``: training lives
    recorded as ``step // lives_per_step`` (0: none), train_wall_s as the step (1.0 with no lives)."""
    from dqn_core import checkpoint as ck
    from dqn_core.envs import env_of
    from dqn_core.networks import build_q_network
    from dqn_core.run_folder import RunFolder

    run = RunFolder.of(runs, spec.name, spec.seed)
    run.root.mkdir(parents=True)
    run.spec_path.write_text(spec.to_json())
    probe = env_of(spec.env, 0, 0, None)
    net = build_q_network(
        spec.env.observation, probe.num_actions, probe.obs_shape, spec.agent.mlp_hidden_sizes
    )
    for step in steps:
        lives, wall_s = (step // lives_per_step, float(step)) if lives_per_step else (0, 1.0)
        state = {"counters": {"lives_lost": lives, "train_wall_s": wall_s}, "action_map": "minimal-set"}
        ck.write_checkpoint(run.checkpoint_dir(step), step, {"model": net.state_dict()}, {}, state)
    return run
