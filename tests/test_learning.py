"""Learning is proven by learning: the same agent and trainer solve CartPole-v1.

Four seeds per precision, judged together by the lower median of their best checkpoints (each
scored over 20 greedy games as soon as it is written): three of the four must reach the bar, so
one unlucky run on one CPU's kernels does not decide the verdict. A seed stops at its first
checkpoint that reaches the bar: its verdict is decided there, and the steps before are the
full run's. The seeds train side by side in worker processes, one per core.
``python -m bench.learning --mutant ...`` shows this check failing for a broken agent (no
target sync, the terminal mask ignored, the TD error's sign flipped): docs/tests.md.
"""

import statistics
from pathlib import Path

import numpy as np
import pytest
import torch

from bench import learning
from dqn_core import checkpoint as ck
from dqn_core import trainer
from dqn_core.run_folder import RunFolder, checkpoint_name
from jobs.catalogue import load_experiment

pytestmark = pytest.mark.slow

SEEDS = [0, 1, 2, 3]


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_dqn_solves_cartpole(tmp_path, precision):
    """fp32 is the reference; bf16 is the fast path, which must learn just as well. bf16 is
    forced on, so it is tested on CPUs the trainer would keep in fp32 (an MLP is cheap there)."""
    scores = learning.study(SEEDS, precision, tmp_path, stop_when_solved=True)
    for s in scores:  # each run trained in the precision asked for, and said so
        assert f"({precision})" in s.log, s.log
    untrained = []  # each seed's starting network (one init in five scores ~90: judged together too)
    for seed in SEEDS:
        torch.manual_seed(seed)
        net = trainer.build_network(load_experiment("cartpole", seed=seed), 2, (4,))
        untrained.append(
            float(np.mean(learning.greedy_returns(net, learning.EVAL_GAMES, learning.EVAL_SEED)))
        )
    bests = [s.best for s in scores]
    print(f"{precision}: untrained per seed {untrained}; best per seed {bests}")
    for s in scores:
        print(f"  seed {s.seed}: by checkpoint step {s.by_step}")
    assert statistics.median(untrained) < 100  # it did not start out solved ...
    # ... and three of the four seeds' best checkpoints solve it (a mean of >= 195 over 20 games)
    assert learning.median_best(scores) >= learning.SOLVED_RETURN, bests


@pytest.mark.parametrize(
    "option",
    [
        "agent.double_dqn=true",
        "agent.dueling=true",
        "replay.n_step=3",
        "replay.prioritized=true",
        "agent.noisy=true",
        "env.num_envs=4",
        "agent.double_dqn=true agent.dueling=true agent.noisy=true replay.n_step=3 replay.prioritized=true",
    ],
)
def test_each_agent_option_solves_cartpole(tmp_path, option):
    """Each of the paper's next steps, on alone, learns as the plain agent does (fp32, the
    same seeds, the same bar); parallel actors with four games side by side."""
    scores = learning.study(SEEDS, "fp32", tmp_path, tuple(option.split()), stop_when_solved=True)
    bests = [s.best for s in scores]
    print(f"{option}: best per seed {bests}")
    for s in scores:
        print(f"  seed {s.seed}: by checkpoint step {s.by_step}")
    assert learning.median_best(scores) >= learning.SOLVED_RETURN, bests


def _files_but_counters(root: Path, step: int) -> dict[str, str]:
    """A checkpoint's files by sha256, but state.json (its counters hold the wall time)."""
    c = ck.verify(RunFolder.of(root, "cartpole", 0).checkpoint_dir(step))
    return {rel: meta["sha256"] for rel, meta in c.manifest["files"].items() if rel != "state.json"}


def test_scoring_checkpoints_mid_run_leaves_the_run_as_it_was(tmp_path, monkeypatch):
    """The early stop is sound only if scoring a checkpoint between steps changes nothing the
    run draws (noisy nets draw from torch's RNG): a run scored at 2,500 steps, while it goes on,
    holds the same 5,000-step checkpoint as a run never watched; and a bar met stops the run at
    the step after that checkpoint, with one game or four."""
    overrides = ("schedule.total_steps=5000", "agent.noisy=true", "replay.prioritized=true")
    scored_mid_run = []
    score = learning._score

    def recording_score(spec, c):
        later = c.path.parent / checkpoint_name(5_000)
        scored_mid_run.append((c.step, not later.exists()))
        return score(spec, c)

    monkeypatch.setattr(learning, "_score", recording_score)
    monkeypatch.setattr(learning, "SOLVED_RETURN", float("inf"))  # scored, never solved
    watched = learning.train_and_score(0, "fp32", tmp_path / "watched", overrides, stop_when_solved=True)
    assert scored_mid_run[0] == (2_500, True)  # by the watch, while the run went on
    plain = learning.train_and_score(0, "fp32", tmp_path / "plain", overrides)
    assert watched.stopped_at_step is None and plain.stopped_at_step is None
    assert sorted(watched.by_step) == [2_500, 5_000] and watched.by_step == plain.by_step
    assert _files_but_counters(tmp_path / "watched", 5_000) == _files_but_counters(tmp_path / "plain", 5_000)

    monkeypatch.setattr(learning, "SOLVED_RETURN", 0.0)  # the first checkpoint solves it
    stopped = learning.train_and_score(0, "fp32", tmp_path / "stopped", overrides, stop_when_solved=True)
    assert stopped.stopped_at_step == 2_501 and stopped.by_step == {2_500: plain.by_step[2_500]}
    four = learning.train_and_score(
        0, "fp32", tmp_path / "four", (*overrides, "env.num_envs=4"), stop_when_solved=True
    )
    assert four.stopped_at_step == 2_504 and sorted(four.by_step) == [2_500]


def test_a_ctrl_c_ends_the_learning_checks_seeds_at_once_with_no_traceback_of_theirs():
    """Audit: a Ctrl-C reaches the whole process group. Each spawned seed printed a traceback of
    its own, and the pool then waited for the seeds still training. Now the parent alone answers
    it, ends its workers, and exits 130 with one line."""
    import os
    import signal
    import subprocess
    import sys
    import time

    repo = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "bench.learning", "--seeds", "0-1", "--precision", "fp32"]
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while len(_children(proc.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        workers = _children(proc.pid)
        assert len(workers) >= 2, "the seeds' workers never started"
        time.sleep(8)  # in training by now: a whole seed takes minutes
        os.killpg(proc.pid, signal.SIGINT)  # as the terminal sends it: to every process
        t = time.monotonic()
        _, err = proc.communicate(timeout=60)
        ended_s = time.monotonic() - t
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert "interrupted" in err
    assert ended_s < 30, f"{ended_s:.0f} s: the pool waited for the seeds' training"
    deadline = time.monotonic() + 10  # ended ones are reaped as their parent exits
    while [p for p in workers if Path(f"/proc/{p}").exists()] and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [p for p in workers if Path(f"/proc/{p}").exists()], "a seed's worker outlived the check"


def _children(pid: int) -> list[int]:
    """The process's spawned workers (Linux's /proc; not multiprocessing's resource tracker)."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        text = (task / "children").read_text() if (task / "children").exists() else ""
        for child in map(int, text.split()):
            cmdline = Path(f"/proc/{child}/cmdline")
            if cmdline.exists() and b"spawn_main" in cmdline.read_bytes():
                out.append(child)
    return out
