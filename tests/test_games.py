"""env.game: any ALE game, its reference scores, and rows that say which game they are."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest

from analysis import scores, tables
from analysis.analyze import summary_table
from analysis.protocol import Protocol
from jobs.catalogue import load_experiment
from tests.helpers import untrained_run
from tests.test_audit_inputs import cli

pytestmark = pytest.mark.unit


def test_an_unknown_game_is_one_message_with_the_closest_names_and_nothing_written(tmp_path):
    runs = tmp_path / "runs"
    out = cli("jobs", "submit", "--exp", "smoke-image", "--runs", str(runs), "--cluster", "local",
              "--overrides", "env.game=spaceinvaders")  # fmt: skip
    assert out.returncode == 2, out.stderr
    errors = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert any("env.game" in ln and "space_invaders" in ln for ln in errors), out.stderr
    assert "Traceback" not in out.stderr and not runs.exists()


def test_cartpole_takes_no_game():
    with pytest.raises(Exception, match=r"env\.game applies to image and ram"):
        load_experiment("cartpole", 0, ["env.game=pong"])


def test_the_default_game_leaves_every_existing_digest_as_it_was():
    spec = load_experiment("image-50k-buffer", 0)
    assert spec.env.game == "breakout" and "game" not in spec.science().get("env", {})
    pong = load_experiment("image-50k-buffer", 0, ["env.game=pong"])
    assert pong.science()["env"]["game"] == "pong" and pong.science_digest() != spec.science_digest()


@pytest.mark.parametrize(
    ("game", "random", "human", "dqn", "der_100k"),
    [  # DQN Zoo's atari_data.py (random, human); Mnih et al. 2015 Extended Data Table 2 (DQN);
        # van Hasselt et al. 2019 as SPR's table gives it (DER at 100k steps, Atari 100k games only)
        ("breakout", 1.7, 30.5, 401.2, 1.9),
        ("pong", -20.7, 14.6, 18.9, -19.3),
        ("freeway", 0.0, 29.6, 30.3, 27.9),
        ("ms_pacman", 307.3, 6951.6, 2311, 1204.1),
        ("road_runner", 11.5, 7845.0, 18257, 9600.0),
        ("boxing", 0.1, 12.1, 71.8, 0.2),
        ("space_invaders", 148.0, 1668.7, 1976, None),
        ("skiing", -17098.1, -4336.9, None, None),
    ],
)
def test_reference_scores_are_the_published_ones(game, random, human, dqn, der_100k):
    assert scores.reference(game) == (random, human, dqn, der_100k)
    assert scores.human_normalized(random, game) == 0.0
    assert scores.human_normalized(human, game) == pytest.approx(1.0)


def test_the_reference_table_is_atari_57_and_every_name_is_an_ale_rom():
    from dqn_core.games import known_games

    assert len(scores.REFERENCE) == 57 and set(scores.REFERENCE) <= set(known_games())
    assert len(scores.DER_100K) == 26 and set(scores.DER_100K) <= set(scores.REFERENCE)  # Atari 100k
    assert math.isnan(scores.human_normalized(3.0, "cartpole"))


def test_a_summary_row_carries_its_game_and_is_normalised_by_that_games_scores():
    protocol = Protocol()
    keys = {
        "checkpoint_step": 1000, "checkpoint_frames": 4000, "training_lives": 5, "train_wall_s": 1.0,
        "checkpoint_sha256": "0" * 64, "protocol_id": protocol.protocol_id, "spec_digest": "d",
        "game": "pong",
    }  # fmt: skip
    episodes = pa.table({"reward": [-20.0, -10.0], "truncated": [False, False]})
    row = summary_table(keys, episodes, protocol, {}).to_pylist()[0]
    assert row["game"] == "pong"
    assert row["human_normalized_mean"] == pytest.approx((-15.0 + 20.7) / (14.6 + 20.7))


def test_rows_written_before_the_game_column_read_as_breakouts(tmp_path):
    protocol = Protocol()
    old_schema = pa.schema([f for f in tables.SUMMARY_SCHEMA if f.name != "game"])
    row = {f.name: None for f in old_schema}
    row.update(checkpoint_step=1, checkpoint_frames=4, training_lives=0, train_wall_s=1.0,
               checkpoint_sha256="x", protocol_id=protocol.protocol_id, spec_digest="d", n_episodes=1,
               reward_mean=1.0, reward_min=1.0, reward_max=1.0, reward_std=0.0, reward_median=1.0,
               reward_iqm=1.0, reward_mean_ci_low=1.0, reward_mean_ci_high=1.0, n_truncated=0,
               human_normalized_mean=0.0)  # fmt: skip
    folder = tables.partition_dir(tmp_path, "summary", "old", 0)
    assert tables.write_once(pa.Table.from_pylist([row], schema=old_schema), folder / "a.parquet")
    assert tables.read(tmp_path, "summary")["game"].to_pylist() == ["breakout"]
    assert np.isfinite(tables.read(tmp_path, "summary")["reward_mean"].to_numpy()).all()


def test_a_sweep_over_games_shows_as_agents_by_games():
    from jobs.status import RunStatus, format_agents_by_games

    def status(exp: str, seed: int, state: str, mean: float | None) -> RunStatus:
        return RunStatus(exp, seed, state, 100, 100, 100, "1", "1", None, None, None, None, 0, mean, 100)

    statuses = [
        status("x.lr1e-3.pong", 0, "finished", -20.0),
        status("x.lr1e-3.pong", 1, "running", None),
        status("x.lr1e-3.breakout", 0, "finished", 2.0),
        status("x.lr1e-4.breakout", 0, "budget", 4.0),
    ]
    cells = {
        "x.lr1e-3.breakout": ["agent.learning_rate=1e-3", "env.game=breakout"],
        "x.lr1e-3.pong": ["agent.learning_rate=1e-3", "env.game=pong"],
        "x.lr1e-4.breakout": ["agent.learning_rate=1e-4", "env.game=breakout"],
    }
    lines = format_agents_by_games(statuses, cells).splitlines()
    assert lines[0].split() == ["agent", "breakout", "pong"]
    assert lines[1].split("  ")[0] == "agent.learning_rate=1e-3"
    # each entry says how many seeds its mean is of, and at which steps (audit: it did not)
    assert (
        "1/1 done, eval 2.0 (1 seed at 100)" in lines[1]
        and "1/2 done, eval -20.0 (1 seed at 100)" in lines[1]
    )
    assert lines[2].split("  ")[0] == "agent.learning_rate=1e-4"
    assert "1/1 done, eval 4.0 (1 seed at 100)" in lines[2] and lines[2].endswith("-")
    assert format_agents_by_games(statuses, {"x.lr1e-3.pong": ["agent.learning_rate=1e-3"]}) is None
    # seeds at other steps: the range; a cell with an unreadable record is named, the grid stays
    statuses[1] = RunStatus(
        "x.lr1e-3.pong", 1, "running", 50, 100, 50, "1", "1", None, None, None, None, 0, -10.0, 50
    )
    lines = format_agents_by_games(statuses, {**cells, "x.lr1e-5.pong": []}).splitlines()
    assert "1/2 done, eval -15.0 (2 seeds at 50-100)" in lines[1]
    assert lines[-1] == "not in the grid (no run folder with a readable variant.json yet): x.lr1e-5.pong"
    # a sweep over two games with one cell unreadable keeps its grid, and names the cell
    two = format_agents_by_games(
        statuses, {"x.lr1e-3.breakout": cells["x.lr1e-3.breakout"], "x.lr1e-3.pong": []}
    )
    assert two.splitlines()[0].split() == ["agent", "breakout"] and two.endswith(": x.lr1e-3.pong")


def test_a_checkpoint_of_another_game_is_evaluated_with_that_games_actions(tmp_path):
    """The evaluation once built its network from Breakout's 4 actions whatever the run's game:
    a Ms. Pac-Man checkpoint (9 actions) failed to load."""
    from dqn_core.envs import env_of

    spec = load_experiment("smoke-ram", 0, ["env.game=ms_pacman"])
    assert env_of(spec.env, 0, 0, None).num_actions == 9
    untrained_run(tmp_path / "runs", spec, (100,))
    results = tmp_path / "results"
    out = cli("analysis", "evaluate", "--exp", spec.name, "--runs", str(tmp_path / "runs"), "--results",
              str(results), "--episodes", "1", "--max-episode-steps", "50", "--cluster", "local")  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    (row,) = tables.read(results, "summary").to_pylist()
    assert row["game"] == "ms_pacman" and row["checkpoint_step"] == 100
    assert row["human_normalized_mean"] == pytest.approx((row["reward_mean"] - 307.3) / (6951.6 - 307.3))


LOAD_EACH = """
import sys
import ale_py
from ale_py import roms
ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)
for name in sys.argv[1:]:
    ale_py.ALEInterface().loadROM(roms.get_rom_path(name))
"""


@pytest.mark.unit
def test_every_game_env_game_accepts_loads_and_the_unplayable_roms_are_refused():
    """ALE ends the process (C exit) on a ROM it cannot play, so each game validation accepts is
    loaded here in a child; each refused one is checked to be such a ROM still (a newer ale-py
    that plays it should have it accepted)."""
    import subprocess
    import sys

    from dqn_core.games import UNPLAYABLE, known_games
    from jobs.catalogue import SpecError, load_experiment

    def load(*names: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", LOAD_EACH, *names], capture_output=True, timeout=600)

    playable = load(*known_games())
    assert playable.returncode == 0, playable.stderr[-2000:]
    for name in UNPLAYABLE:
        assert load(name).returncode != 0, f"{name} loads now: take it off games.UNPLAYABLE"
        with pytest.raises(SpecError, match=f"env.game: '{name}': a multi-player ROM"):
            load_experiment("smoke-ram", overrides=[f"env.game={name}"])
