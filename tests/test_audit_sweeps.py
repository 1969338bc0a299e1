"""The project audit's items 1, 3 and 13, each through the real command line:

1. a sweep is its grid (``RUNS/<sweep>/sweep.json``): a cell whose ``variant.json`` is torn or
   missing is still one of its cells for status, cancel, analyze, compare and publish, named,
   and the command exits 1; a sweep whose grid is torn or missing is reported too;
3. status and the resubmit of a finished run judge evaluation by the run's own protocol, never
   by the rows of another (a one-game ``make analyze``);
13. every seed of a sweep cell is counted in some column of ``make status SWEEP=``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from dqn_core.run_folder import RunFolder
from jobs import sweep as sw
from jobs.status import process_start_ticks
from tests.helpers import ROOT, wait_for

SWEEP = "agent.gamma=0.99,0.9"
NAME = "smoke-ram.sweep-gamma"
CELLS = ["smoke-ram.gamma0.99", "smoke-ram.gamma0.9"]
# a RAM run of 600 steps, a checkpoint every 200 (tests.test_audit_faults' SHORT): seconds
SHORT = (
    "schedule.total_steps=600 schedule.learning_starts=100 schedule.log_every_steps=100 "
    "checkpoint.dense_every_steps=200 checkpoint.dense_until_steps=600 checkpoint.sparse_every_steps=200"
)
# the evaluation that follows training, small: 2 games of at most 300 steps per checkpoint
OWN_EVAL = "evaluation.episodes=2 evaluation.max_episode_steps=300"


def cli(stage: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", stage, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def hand_sweep(runs: Path, overrides: str = "") -> sw.Sweep:
    """The sweep's run folders as a submit leaves them (spec.json, variant.json, the grid),
    without training or a job."""
    found = sw.expand("smoke-ram", SWEEP, overrides.split())
    for spec in sw.specs(found, overrides.split(), [0]):
        run = RunFolder.of(runs, spec.name, spec.seed)
        run.root.mkdir(parents=True)
        run.spec_path.write_text(spec.to_json())
        cell = next(c for c in found.cells if c.name == spec.name)
        sw.write_record(run, found.record(cell, overrides.split()))
    sw.write_grid(runs, found)
    assert [c.name for c in found.cells] == CELLS and found.name == NAME
    return found


def cell_line(stdout: str, cell: str) -> list[str]:
    table = stdout.split(f"sweep {NAME}: ")[1]
    return next(ln for ln in table.splitlines() if ln.startswith(f"{cell} ")).split()


def torn(run: Path) -> Path:
    path = run / "variant.json"
    path.write_text('{"experiment": "smoke-ram", "vari')
    return path


# -- 1: status and cancel --------------------------------------------------------------------
@pytest.mark.unit
@pytest.mark.parametrize("damage", ["torn", "missing"])
def test_status_of_a_sweep_lists_the_cell_whose_variant_json_is_bad_names_it_and_exits_1(tmp_path, damage):
    runs = tmp_path / "runs"
    hand_sweep(runs)
    bad = runs / CELLS[1] / "seed-0" / "variant.json"
    torn(bad.parent) if damage == "torn" else bad.unlink()
    for extra in (["--sweep", NAME], []):  # make status SWEEP=<name>, and make status
        out = cli("jobs", "status", "--runs", str(runs), *extra)
        assert out.returncode == 1, out.stdout + out.stderr
        assert f"sweep {NAME}: 2 cells" in out.stdout, out.stdout
        assert cell_line(out.stdout, CELLS[1])[:2] == [CELLS[1], "1"]
        said = "is unreadable (" if damage == "torn" else "is missing (the grid names the cell"
        assert f"error: sweep {NAME}: cell {CELLS[1]}: {bad} {said}" in out.stderr, out.stderr
        assert "Traceback" not in out.stderr


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.unit
def test_cancel_of_a_sweep_cancels_the_cell_whose_variant_json_is_torn(tmp_path):
    runs = tmp_path / "runs"
    hand_sweep(runs)
    jobs = {}
    for cell in CELLS:  # each cell's "job": a live local process, as a local job's controller is
        # SIGINT as a controller has it (make_executor undoes an ignored one: a test run from a
        # background shell inherits SIG_IGN, and cancel stops a waiting controller by SIGINT)
        proc = subprocess.Popen(["sleep", "300"], preexec_fn=_default_sigint)
        # reaped the moment it dies, as init reaps a real controller: a zombie child of this
        # test still has its PID and start time, and cancel would wait its 120 s for it to end
        threading.Thread(target=proc.wait, daemon=True).start()
        jobs[cell] = proc
        info = {"cluster": "local", "job_id": str(proc.pid), "start_ticks": process_start_ticks(proc.pid)}
        (runs / cell / "seed-0" / "job.json").write_text(json.dumps(info))
    bad = torn(runs / CELLS[1] / "seed-0")
    try:
        out = cli("jobs", "cancel", "--runs", str(runs), "--sweep", NAME, timeout=120)
        for cell in CELLS:
            assert jobs[cell].wait(timeout=30) is not None, cell  # the torn cell's job too
            assert f"{runs / cell / 'seed-0'}: cancelled job {jobs[cell].pid}" in out.stdout, out.stdout
        assert out.returncode == 1, out.stdout + out.stderr
        assert f"cell {CELLS[1]}: {bad} is unreadable" in out.stderr, out.stderr
    finally:
        for proc in jobs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.mark.unit
@pytest.mark.parametrize("damage", ["torn", "missing"])
def test_a_sweep_whose_grid_is_torn_or_missing_is_reported_and_exits_1(tmp_path, damage):
    runs = tmp_path / "runs"
    hand_sweep(runs)
    grid = runs / NAME / "sweep.json"
    grid.write_text('{"cells": ["smoke') if damage == "torn" else grid.unlink()
    out = cli("jobs", "status", "--runs", str(runs), "--sweep", NAME)
    assert out.returncode == 1, out.stdout + out.stderr
    assert f"sweep {NAME}: 2 cells" in out.stdout  # from the variant.json files
    said = "is unreadable (" if damage == "torn" else "is missing: "
    assert f"error: sweep {NAME}: {grid} {said}" in out.stderr, out.stderr
    assert "its cells are taken from the variant.json files that name the sweep (2)" in out.stderr


@pytest.mark.unit
def test_a_grid_cell_without_a_run_folder_is_named_and_the_others_are_shown(tmp_path):
    runs = tmp_path / "runs"
    hand_sweep(runs)
    shutil.rmtree(runs / CELLS[0])
    out = cli("jobs", "status", "--runs", str(runs), "--sweep", NAME)
    assert out.returncode == 1, out.stdout + out.stderr
    assert f"sweep {NAME}: 2 cells" in out.stdout and cell_line(out.stdout, CELLS[1])[1] == "1"
    assert f"cell {CELLS[0]}: {runs / NAME / 'sweep.json'} names it, but no run folder of it" in out.stderr


# -- 13: every seed in some column -----------------------------------------------------------
@pytest.mark.unit
def test_a_cancelled_or_killed_seed_is_counted_in_the_sweep_table(tmp_path):
    runs = tmp_path / "runs"
    hand_sweep(runs)
    submit = {"event": "submit", "job_id": "999999999", "cluster": "local", "time": 1.0}
    start = {"event": "start", "attempt": 1, "job_id": "999999999", "pid": 999999999, "time": 2.0}
    cancel = {"event": "cancel", "job_id": "999999999", "time": 3.0}
    # the first cell's seed: started, never ended (a kill -9), its job gone; the second's: cancelled
    seeds = ((CELLS[0], [submit, start], "stopped"), (CELLS[1], [submit, cancel], "cancelled"))
    for cell, records, state in seeds:
        run = runs / cell / "seed-0"
        job = {"cluster": "local", "job_id": "999999999", "start_ticks": 1, "logs": str(run / "log.out")}
        (run / "job.json").write_text(json.dumps(job))
        (run / "attempts.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
        out = cli("jobs", "status", "--runs", str(runs), "--sweep", NAME)
        assert out.returncode == 0, out.stdout + out.stderr
        runs_table = out.stdout.split(f"sweep {NAME}: ")[0]
        assert next(ln for ln in runs_table.splitlines() if ln.startswith(f"{cell} ")).split()[2] == state
    header = out.stdout.split(f"sweep {NAME}: 2 cells\n")[1].splitlines()[0].split()
    assert header[:7] == ["variant", "seeds", "done", "running", "queued", "failed", "stopped"]
    for cell in CELLS:  # every seed in one column: here, stopped
        line = cell_line(out.stdout, cell)
        assert int(line[1]) == 1 == sum(int(x) for x in line[2:7]), line
        assert line[2:7] == ["0", "0", "0", "0", "1"], line


# -- 1: analyze, compare, publish, and the resubmit that repairs the records -------------------
@pytest.mark.unit
def test_compare_and_report_of_a_sweep_in_training_take_its_evaluated_cells_and_name_the_others(
    tmp_path, capsys
):
    """Audit: every cell submitted counted, so a compare of a sweep with a cell queued (nothing
    evaluated yet: the multi-game sweep for hours) failed, telling the user to analyze it; and
    it named the protocol asked for as if the rows had another."""
    from analysis.__main__ import main
    from analysis.protocol import Protocol
    from tests.test_analysis import _hand_summary

    runs, results = tmp_path / "runs", tmp_path / "results"
    hand_sweep(runs)
    protocol = Protocol(episodes=100, max_episode_steps=3000)
    for seed in (0, 1):
        _hand_summary(results, CELLS[0], seed, [1000, 2000], protocol.protocol_id)
    common = ["--sweep", NAME, "--runs", str(runs), "--results", str(results), "--episodes", "100"]
    common += ["--max-episode-steps", "3000"]
    out = cli("analysis", "compare", *common, "--by", "steps")
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"note: sweep {NAME}: {CELLS[1]} not evaluated yet" in out.stderr, out.stderr
    rows = pq.read_table(results / "compare" / "by-steps.parquet").to_pylist()
    assert {r["experiment"] for r in rows} == {CELLS[0]}
    page = cli("analysis", "report", *common)
    assert page.returncode == 0 and f"{CELLS[1]} not evaluated yet" in page.stderr, page.stderr
    html = (results / "report" / "index.html").read_text()
    assert f"<b>Not on this page yet:</b> {CELLS[1]}: nothing of it evaluated yet" in html
    # nothing evaluated at all: one message, exit 2, and the protocol asked is not named as another
    empty = tmp_path / "empty"
    common[common.index(str(results))] = str(empty)
    none = cli("analysis", "compare", *common, "--by", "steps")
    assert none.returncode == 2 and "none of its cells has an evaluated checkpoint" in none.stderr
    assert "Traceback" not in none.stderr and not (empty / "compare").exists()
    # EXPS naming a cell with no rows: still an error, with no other protocol to name
    argv = ["compare", "--exps", " ".join(CELLS), "--results", str(results), *common[-4:]]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"no evaluated checkpoints of {CELLS[1]}" in err and "evaluated there under" not in err, err


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """Both cells of the sweep trained to their end (600 steps), as a submit leaves them."""
    from dqn_core.trainer import train

    runs = tmp_path_factory.mktemp("sweep") / "runs"
    found = hand_sweep(runs, SHORT)
    for spec in sw.specs(found, SHORT.split(), [0]):
        train(spec, RunFolder.of(runs, spec.name, spec.seed))
    return runs


def test_analyze_compare_and_publish_of_a_sweep_keep_a_cell_whose_variant_json_is_torn(trained, tmp_path):
    runs, results, out_dir = tmp_path / "runs", tmp_path / "results", tmp_path / "published"
    shutil.copytree(trained, runs)
    bad = torn(runs / CELLS[1] / "seed-0")
    protocol = ["--episodes", "1", "--max-episode-steps", "100"]
    common = ["--sweep", NAME, "--runs", str(runs), "--results", str(results), *protocol]
    analyzed = cli("analysis", "evaluate", *common, "--cluster", "local")
    assert analyzed.returncode == 1, analyzed.stdout + analyzed.stderr
    for cell in CELLS:
        assert f"{cell}: evaluated 3 checkpoints" in analyzed.stdout, analyzed.stdout
        assert len(list((results / "summary" / f"experiment={cell}").rglob("ckpt-*.parquet"))) == 3
    named = f"error: sweep {NAME}: cell {CELLS[1]}: {bad} is unreadable"
    assert named in analyzed.stderr and "Traceback" not in analyzed.stderr, analyzed.stderr
    compared = cli("analysis", "compare", *common, "--by", "steps")
    assert compared.returncode == 1 and named in compared.stderr, compared.stdout + compared.stderr
    assert all(cell in compared.stdout for cell in CELLS), compared.stdout
    published = cli("analysis", "publish", *common, "--out", str(out_dir))
    assert published.returncode == 1 and named in published.stderr, published.stdout + published.stderr
    for cell in CELLS:
        assert (out_dir / "runs" / cell / "seed-0").is_dir(), sorted(p.name for p in out_dir.rglob("*"))
    # the same sweep submitted again: nothing to train, the torn record written anew
    again = cli(
        "jobs", "submit", "--exp", "smoke-ram", "--sweep", SWEEP, "--seeds", "0", "--runs", str(runs),
        "--results", str(results), "--cluster", "local", "--follow", "0", "--overrides", SHORT,
    )  # fmt: skip
    assert again.returncode == 0, again.stdout + again.stderr
    assert f"{bad} was missing or torn; written anew" in again.stdout, again.stdout
    assert json.loads(bad.read_text())["sweep"] == NAME
    status = cli("jobs", "status", "--runs", str(runs), "--sweep", NAME)
    assert status.returncode == 0 and "error" not in status.stderr, status.stderr


# -- 3: the run's own protocol -----------------------------------------------------------------
def test_a_one_game_analyze_is_not_the_runs_evaluation_for_status_or_the_resubmit(tmp_path):
    from dqn_core.trainer import train
    from jobs.catalogue import load_experiment, parse_overrides

    runs, results = tmp_path / "runs", tmp_path / "results"
    overrides = f"{SHORT} {OWN_EVAL}"
    spec = load_experiment("smoke-ram", overrides=parse_overrides(overrides))
    run = RunFolder.of(runs, spec.name, spec.seed)
    train(spec, run)  # a finished run whose evaluation that follows training never got through
    run.evaluation_path.write_text(json.dumps({"results": str(results.resolve()), "follow": True}))
    one_game = cli(
        "analysis", "evaluate", "--exp", "smoke-ram", "--runs", str(runs), "--results", str(results),
        "--episodes", "1", "--max-episode-steps", "300", "--cluster", "local",
    )  # fmt: skip
    assert one_game.returncode == 0, one_game.stdout + one_game.stderr
    status = cli("jobs", "status", "--runs", str(runs))
    line = next(ln for ln in status.stdout.splitlines() if ln.startswith("smoke-ram "))
    assert line.split()[2] == "finished" and line.rstrip().endswith("-, 3 waiting"), status.stdout
    again = cli(
        "jobs", "submit", "--exp", "smoke-ram", "--runs", str(runs), "--results", str(results),
        "--cluster", "local", "--overrides", overrides,
    )  # fmt: skip
    assert again.returncode == 0, again.stdout + again.stderr
    assert "already finished" in again.stdout and "3 checkpoints not evaluated under its protocol: " \
        "evaluation started" in again.stdout, again.stdout  # fmt: skip
    # the evaluation it started is of the run's own protocol (it runs at the lowest priority:
    # on a busy machine it may take long, so it is stopped here and the rows made below)
    pid = int(re.search(r"evaluation started \((\d+)\)", again.stdout).group(1))
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except FileNotFoundError:  # already done
        argv = None
    if argv is not None and str(runs.resolve()) in argv:
        assert argv[argv.index("follow") - 2 :][:3] == ["-m", "analysis", "follow"], argv
        assert argv[argv.index("--episodes") :][:4] == ["--episodes", "2", "--max-episode-steps", "300"], argv
        os.kill(pid, signal.SIGTERM)
        wait_for(lambda: process_start_ticks(pid) is None, 60, "the evaluation to stop", poll_s=0.5)
    own = cli(
        "analysis", "evaluate", "--exp", "smoke-ram", "--runs", str(runs), "--results", str(results),
        "--episodes", "2", "--max-episode-steps", "300", "--cluster", "local",
    )  # fmt: skip
    assert own.returncode == 0, own.stdout + own.stderr
    after = cli("jobs", "status", "--runs", str(runs))
    line = next(ln for ln in after.stdout.splitlines() if ln.startswith("smoke-ram "))
    assert line.rstrip().endswith("@600"), after.stdout  # its own protocol's mean, nothing waiting
    rerun = cli(
        "jobs", "submit", "--exp", "smoke-ram", "--runs", str(runs), "--results", str(results),
        "--cluster", "local", "--overrides", overrides,
    )  # fmt: skip
    assert rerun.returncode == 0 and "already finished" in rerun.stdout and "nothing to do" in rerun.stdout, (
        rerun.stdout + rerun.stderr
    )


@pytest.mark.unit
def test_cancel_of_a_sweep_keeps_to_seed_and_refuses_exp_beside_it(tmp_path, capsys):
    import argparse

    from jobs.__main__ import _selected_runs, main

    runs = tmp_path / "runs"
    _two_seeds(runs, sw.expand("smoke-ram", SWEEP, []))
    args = argparse.Namespace(sweep=NAME, exp=None, seed="1", runs=str(runs))
    chosen = sorted((r.experiment, r.seed) for r in _selected_runs(args))
    assert chosen == [(CELLS[1], 1), (CELLS[0], 1)]  # seed 1 of every cell, not every seed
    before = sorted(p.relative_to(runs) for p in runs.rglob("*"))
    assert main(["cancel", "--runs", str(runs), "--sweep", NAME, "--exp", CELLS[0]]) == 2
    assert "give SWEEP or EXP, not both" in capsys.readouterr().err
    assert sorted(p.relative_to(runs) for p in runs.rglob("*")) == before  # no cancel recorded
    # a search cancelled for one seed is not cancelled whole: its other trials are still decided
    (runs / NAME / "search.json").write_text("{}")
    assert main(["cancel", "--runs", str(runs), "--sweep", NAME, "--seed", "1"]) == 0
    assert not (runs / NAME / "cancelled").exists()


def _two_seeds(runs: Path, found: sw.Sweep) -> None:
    """Seeds 0 and 1 of each of the sweep's cells, as a submit leaves them (no job)."""
    for spec in sw.specs(found, [], [0, 1]):
        run = RunFolder.of(runs, spec.name, spec.seed)
        run.root.mkdir(parents=True)
        run.spec_path.write_text(spec.to_json())
        sw.write_record(run, found.record(next(c for c in found.cells if c.name == spec.name), []))
    sw.write_grid(runs, found)


@pytest.mark.unit
def test_a_search_cancel_waits_for_the_decision_under_way_and_cancels_what_it_submitted(tmp_path, capsys):
    from jobs import search
    from jobs.__main__ import main

    runs = tmp_path / "runs"
    one = sw.expand("smoke-ram", "agent.gamma=0.99", [])  # the grid before the pass submits more
    _two_seeds(runs, one)
    (runs / one.name / "search.json").write_text("{}")
    both = sw.expand("smoke-ram", SWEEP, [])
    held, release = threading.Event(), threading.Event()

    def a_pass_under_way() -> None:  # past its check of the mark: it submits a trial, then ends
        with search.decide_lock(runs / one.name):
            held.set()
            release.wait(10)
            new = RunFolder.of(runs, CELLS[1], 0)
            new.root.mkdir(parents=True)
            new.spec_path.write_text(sw.specs(both, [], [0])[1].to_json())
            sw.write_record(new, both.record(both.cells[1], []))
            grid = json.loads((runs / one.name / "sweep.json").read_text())
            grid["cells"].append(CELLS[1])
            (runs / one.name / "sweep.json").write_text(json.dumps(grid))

    thread = threading.Thread(target=a_pass_under_way)
    thread.start()
    held.wait(10)
    threading.Timer(1.0, release.set).start()
    try:
        assert main(["cancel", "--runs", str(runs), "--sweep", one.name]) == 0
    finally:
        release.set()
        thread.join()
    out = capsys.readouterr().out
    assert "waiting for the decision under way to end" in out
    assert f"{runs / CELLS[1] / 'seed-0'}: no live job" in out, out  # what the pass submitted: seen
    assert (runs / one.name / search.CANCELLED_MARK).exists()
