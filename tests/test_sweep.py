"""Sweeps (issue 22): a grid of overrides expanded into named variants, validated whole before
anything is written, submitted as one array, resumed cell by cell, evaluated as it trains."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jobs import sweep as sw
from jobs.catalogue import SpecError
from tests.helpers import kill_processes_under, processes_under, wait_for

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.unit
def test_the_grid_is_the_cartesian_product_with_readable_deterministic_names():
    s = sw.expand("image-50k-buffer", "agent.learning_rate=1e-3,2.5e-4 replay.n_step=1,3", [])
    assert [c.name for c in s.cells] == [
        "image-50k-buffer.lr1e-3.n1",
        "image-50k-buffer.lr1e-3.n3",
        "image-50k-buffer.lr2.5e-4.n1",
        "image-50k-buffer.lr2.5e-4.n3",
    ]
    assert s.name == "image-50k-buffer.sweep-lr-n"
    assert s.cells[2].overrides == ("agent.learning_rate=2.5e-4", "replay.n_step=1")
    # the name is of the value as read, not as typed: 0.00025 and 2.5e-4 are one variant; the
    # keys in any order are one sweep (sorted by path)
    again = sw.expand("image-50k-buffer", "replay.n_step=3,1 agent.learning_rate=0.00025", [])
    assert {c.name for c in again.cells} == {"image-50k-buffer.lr2.5e-4.n3", "image-50k-buffer.lr2.5e-4.n1"}
    assert again.name == s.name
    specs = sw.specs(s, ["schedule.total_steps=200000"], [0, 1])
    assert [(x.name, x.seed) for x in specs[:3]] == [
        ("image-50k-buffer.lr1e-3.n1", 0),
        ("image-50k-buffer.lr1e-3.n1", 1),
        ("image-50k-buffer.lr1e-3.n3", 0),
    ]
    assert specs[-1].agent.learning_rate == 2.5e-4 and specs[-1].replay.n_step == 3
    assert all(x.schedule.total_steps == 200_000 for x in specs)
    # a name too long for the rules becomes the experiment and a short stable digest
    grid = "agent.mlp_hidden_sizes=[64,64],[128,128] env.stack_padding=zeros"
    long = sw.expand("image-50k-buffer", grid, [])
    assert all(len(c.name) <= 64 and c.name.startswith("image-50k-buffer.") for c in long.cells)
    assert [c.name for c in long.cells] == [c.name for c in sw.expand("image-50k-buffer", grid, []).cells]
    assert [sw._float_text(v) for v in (2.5e-4, 0.001, 0.5)] == ["2.5e-4", "1e-3", "0.5"]


@pytest.mark.unit
@pytest.mark.parametrize(
    "text, expected",
    [
        ("agent.learning_rate=1e-3,-1", r"(?s)SWEEP cell agent\.learning_rate='-1': .*greater than 0"),
        ("agent.learning_rate=1e-3 agent.learning_rate=2e-3", "the key is given twice"),
        ("agent.learning_rate=", "no values"),
        ("agent.learning_rate=1e-3,,2e-3", "an empty value"),
        ("agent.learning_rate=1e-3,1e-3", "a value is given twice"),
        ("agent.nope=1,2", r"'agent\.nope': not a field of the spec"),
        ("agent=1,2", "'agent': not a field of the spec"),
        ("seed=0,1", "SEEDS gives the seeds"),
        ("name=a,b", "the name is the experiment's"),
        ("replay.capacity", "not of the form"),
        ("replay.batch_size=32,64", "also given in OVERRIDES"),
        ("agent.learning_rate=1e-3,0.001", "the same variant"),
        ("", "SWEEP is empty"),
    ],
)
def test_every_bad_sweep_is_one_message_naming_the_key(text, expected):
    with pytest.raises(SpecError, match=expected):
        if not text:
            sw.parse(text)
        sw.expand("smoke-ram", text, ["replay.batch_size=16"])


@pytest.mark.unit
def test_a_bad_cell_through_the_cli_writes_and_submits_nothing(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "jobs", "submit", "--exp", "smoke-ram", "--runs", str(tmp_path / "runs"),
         "--results", str(tmp_path / "results"), "--cluster", "local", "--seeds", "0-4",
         "--sweep", "agent.learning_rate=1e-3,5e-4,-2 replay.n_step=1,3"],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2, out.stdout + out.stderr
    assert out.stderr.startswith("error: SWEEP cell agent.learning_rate='-2' replay.n_step='1'"), out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""
    assert not (tmp_path / "runs").exists() and not (tmp_path / "results").exists()


def _submit(runs: Path, results: Path, sweep: str, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "jobs", "submit", "--exp", "smoke-ram", "--runs", str(runs),
         "--results", str(results), "--cluster", "local", "--seeds", "0", "--sweep", sweep,
         "--max-running", "1", "--follow", "1", "--wait",
         "--overrides", "evaluation.episodes=2 evaluation.max_episode_steps=1000", *extra],
        capture_output=True, text=True, cwd=ROOT, timeout=900,
    )  # fmt: skip


def _summaries(results: Path, variant: str) -> list[str]:
    return sorted(p.name for p in (results / "summary" / f"experiment={variant}").rglob("ckpt-*.parquet"))


def test_a_local_sweep_trains_is_evaluated_as_it_goes_and_resumes_cell_by_cell(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    out = _submit(runs, results, "agent.learning_rate=1e-3,5e-4")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "submitted sweep smoke-ram.sweep-lr: 2 runs (2 of 2 cells x 1 seed" in out.stdout
    assert "at most 1 at once" in out.stdout
    cells = ["smoke-ram.lr1e-3", "smoke-ram.lr5e-4"]
    for cell in cells:
        run = runs / cell / "seed-0"
        spec = json.loads((run / "spec.json").read_text())
        record = json.loads((run / "variant.json").read_text())
        assert spec["name"] == cell and record["sweep"] == "smoke-ram.sweep-lr"
        assert record["experiment"] == "smoke-ram" and record["cell"] == [
            f"agent.learning_rate={cell.removeprefix('smoke-ram.lr')}"
        ]
        recorded = json.loads((run / "evaluation.json").read_text())
        assert recorded == {"results": str(results.resolve()), "follow": True}

    # one at a time: the second run started after the first ended
    def first(cell: str, event: str) -> float:
        records = map(json.loads, (runs / cell / "seed-0" / "attempts.jsonl").read_text().splitlines())
        return next(r["time"] for r in records if r["event"] == event)

    starts, ends = [first(c, "start") for c in cells], [first(c, "end") for c in cells]
    assert starts[1] >= ends[0] or starts[0] >= ends[1]
    # every checkpoint evaluated with nobody running make analyze (the last within a minute)
    deadline = time.monotonic() + 180
    want = [f"ckpt-{s:010d}" for s in (1000, 2000, 3000)]
    evaluated = lambda c: [n[:15] for n in _summaries(results, c)]  # noqa: E731
    while time.monotonic() < deadline and any(evaluated(c) != want for c in cells):
        time.sleep(1)
    for cell in cells:
        assert [n[:15] for n in _summaries(results, cell)] == want, (cell, _summaries(results, cell))
    status = subprocess.run(
        [sys.executable, "-m", "jobs", "status", "--runs", str(runs), "--sweep", "smoke-ram.sweep-lr"],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    ).stdout  # fmt: skip
    assert "sweep smoke-ram.sweep-lr: 2 cells" in status
    cell_lines = status.split("sweep smoke-ram.sweep-lr: 2 cells")[1].splitlines()
    line = next(ln for ln in cell_lines if ln.startswith("smoke-ram.lr5e-4  "))
    assert line.split()[:6] == ["smoke-ram.lr5e-4", "1", "1", "0", "0", "0"] and "(1 seed)" in line
    # the same sweep again: nothing to do; a value added: only its cell
    again = _submit(runs, results, "agent.learning_rate=1e-3,5e-4")
    assert again.returncode == 0, again.stdout + again.stderr
    assert "nothing to submit (2 finished or at their budget)" in again.stdout, again.stdout
    before = {
        p: p.stat().st_mtime_ns
        for p in runs.rglob("*")
        if p.is_file() and "lr2e-4" not in str(p) and not {"logs", "smoke-ram.sweep-lr"} & set(p.parts)
    }
    more = _submit(runs, results, "agent.learning_rate=1e-3,5e-4,2e-4", "--follow", "0")
    assert more.returncode == 0, more.stdout + more.stderr
    assert "1 run (1 of 3 cells x 1 seed; 2 finished or at their budget)" in more.stdout
    assert (runs / "smoke-ram.lr2e-4" / "seed-0" / "checkpoints" / "step-0000003000").is_dir()
    assert {p: p.stat().st_mtime_ns for p in before} == before  # no finished run folder touched
    # a cell's folder holding other science is refused, naming the field, nothing submitted
    spec_path = runs / "smoke-ram.lr2e-4" / "seed-0" / "spec.json"
    spec = json.loads(spec_path.read_text())
    spec["replay"]["n_step"] = 3
    spec_path.write_text(json.dumps(spec))
    refused = _submit(runs, results, "agent.learning_rate=2e-4,1e-4")
    assert refused.returncode == 2 and "replay.n_step: stored 3, asked 1" in refused.stderr, refused.stderr
    assert not (runs / "smoke-ram.lr1e-4").exists()


@pytest.mark.unit
def test_float_labels_read_back_exactly_so_no_two_values_share_a_name():
    """200 learning rates 1e-4 .. 2e-2: 200 distinct names, each label reading back as its value
    (a label that rounded would put two cells into one run folder)."""
    values = [1e-4 * (k + 1) for k in range(200)]
    labels = [sw._float_text(v) for v in values]
    assert len(set(labels)) == 200 and [float(x) for x in labels] == values
    s = sw.expand("smoke-ram", "agent.learning_rate=" + ",".join(f"{v:.6g}" for v in values), [])
    assert len({c.name for c in s.cells}) == 200


@pytest.mark.unit
def test_two_keys_with_one_last_part_are_two_names_and_capitals_stay_apart():
    """Audit: env.max_episode_steps and evaluation.max_episode_steps were both labelled
    max-episode-steps (one run folder for two grids); Foo and foo were one cell."""
    a = sw.expand("smoke-ram", "env.max_episode_steps=500,400", [])
    b = sw.expand("smoke-ram", "evaluation.max_episode_steps=500,400", [])
    assert a.name != b.name and not {c.name for c in a.cells} & {c.name for c in b.cells}
    cells = sw.expand("smoke-ram", "resources.account=Foo,foo", []).cells
    assert len({c.name for c in cells}) == 2


@pytest.mark.unit
def test_cells_times_seeds_is_capped_before_any_spec_is_built():
    s = sw.expand("smoke-ram", "agent.learning_rate=" + ",".join(f"{k + 1}e-4" for k in range(100)), [])
    with pytest.raises(SpecError, match=r"100 cells x 101 seeds = 10100 runs, more than 10000"):
        sw.specs(s, [], list(range(101)))


def test_two_submits_of_one_sweep_at_once_submit_it_once(tmp_path):
    """Audit: two submits of one sweep at the same instant both found its runs idle and both
    submitted; the sweep's submit lock makes the second see the first's jobs."""
    runs = tmp_path / "runs"
    argv = [sys.executable, "-m", "jobs", "submit", "--exp", "smoke-ram", "--runs", str(runs),
            "--results", str(tmp_path / "results"), "--cluster", "local", "--seeds", "0",
            "--sweep", "agent.gamma=0.99,0.9", "--max-running", "1",
            "--overrides", "schedule.total_steps=200000 checkpoint.dense_until_steps=200000"]  # fmt: skip
    procs = [
        subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in "ab"
    ]
    outs = [p.communicate(timeout=180) for p in procs]
    try:
        assert all(p.returncode == 0 for p in procs), outs
        submitted = [o for o, _ in outs if "submitted sweep smoke-ram.sweep-gamma: 2 runs" in o]
        left = [o for o, _ in outs if o.count("; left as it is") == 2]
        assert len(submitted) == 1 and len(left) == 1, outs
        ledger_lines = (runs / "smoke-ram.gamma0.9" / "seed-0" / "attempts.jsonl").read_text().splitlines()
        submits = [r for r in map(json.loads, ledger_lines) if r["event"] == "submit"]
        assert len(submits) == 1
        # audit: after the sweep's cancel, its queued run took the slot the cancel freed and
        # trained; no process of a cancelled sweep is left, and none starts afterwards
        events = lambda g: [  # noqa: E731
            r["event"] for r in map(json.loads, (runs / f"smoke-ram.gamma{g}" / "seed-0" / "attempts.jsonl")
                                     .read_text().splitlines())
        ]  # fmt: skip
        wait_for(lambda: "start" in events("0.99") + events("0.9"), 180, "one of the runs to train")
        queued = "0.9" if "start" not in events("0.9") else "0.99"
        cancel = subprocess.run(
            [sys.executable, "-m", "jobs", "cancel", "--runs", str(runs), "--sweep", "smoke-ram.sweep-gamma"],
            cwd=ROOT, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert cancel.returncode == 0, cancel.stdout + cancel.stderr
        assert processes_under(tmp_path) == {}, processes_under(tmp_path)
        time.sleep(8)  # longer than a slot waiter's poll
        assert processes_under(tmp_path) == {}, processes_under(tmp_path)
        assert events(queued) == ["submit", "cancel"]  # it never started
    finally:
        subprocess.run(
            [sys.executable, "-m", "jobs", "cancel", "--runs", str(runs), "--sweep", "smoke-ram.sweep-gamma"],
            cwd=ROOT, capture_output=True, timeout=300,
        )  # fmt: skip
        kill_processes_under(tmp_path)


def _refused(tmp_path: Path, sweep: str, overrides: str = "") -> str:
    """A submit through the CLI that must be refused: exit 2, one message, nothing written."""
    out = subprocess.run(
        [sys.executable, "-m", "jobs", "submit", "--exp", "image-50k-buffer",
         "--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "results"),
         "--cluster", "local", "--seeds", "0",
         "--sweep", sweep, "--overrides", overrides],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    if out.returncode == 0:  # accepted (the bug): its jobs must not train on after the test
        for grid in (tmp_path / "runs").glob("*/sweep.json"):
            subprocess.run(
                [sys.executable, "-m", "jobs", "cancel", "--runs", str(tmp_path / "runs"),
                 "--sweep", grid.parent.name],
                cwd=ROOT, capture_output=True, timeout=300,
            )  # fmt: skip
    assert out.returncode == 2, out.stdout + out.stderr
    assert out.stderr.startswith("error: SWEEP") and "Traceback" not in out.stderr and out.stdout == ""
    assert not (tmp_path / "runs").exists() and not (tmp_path / "results").exists()
    return out.stderr


@pytest.mark.unit
def test_a_sweep_key_inside_an_overrides_table_is_refused(tmp_path):
    """Audit item 5: OVERRIDES agent={learning_rate=0.1} beside SWEEP agent.learning_rate=...
    passed (the keys were compared as strings): each cell's value silently replaced the
    override, and variant.json recorded an override the run did not have. Keys are compared as
    paths: one holding the other is refused, as the same key is."""
    err = _refused(tmp_path, "agent.learning_rate=1e-3,2.5e-4", "agent={learning_rate=0.1}")
    assert "SWEEP agent.learning_rate: also given in OVERRIDES (as 'agent': one holds the other)" in err, err
    err = _refused(tmp_path, "resources.extra_sbatch={constraint=\"a\"},{constraint=\"b\"}",
                   "resources.extra_sbatch.constraint=c")  # fmt: skip
    assert "SWEEP resources.extra_sbatch: also given in OVERRIDES" in err, err
    with pytest.raises(SpecError, match="also given in OVERRIDES; give it"):
        sw.expand("smoke-ram", "agent.learning_rate=1e-3,2.5e-4", ["agent.learning_rate=0.1"])
    # another key of the same section is no overlap
    assert len(sw.expand("smoke-ram", "agent.learning_rate=1e-3,2.5e-4", ["agent.gamma=0.9"]).cells) == 2


@pytest.mark.unit
def test_a_quoted_sweep_value_keeps_its_comma():
    """Audit item 6: resources.account="a,b","c" was three cells: the quotes went (shlex)
    before the value splitter looked for them. Two cells, accounts a,b and c."""
    s = sw.expand("smoke-ram", 'resources.account="a,b","c"  agent.learning_rate=1e-3', [])
    at = s.keys.index("resources.account")  # the keys in their canonical order
    assert [c.overrides[at] for c in s.cells] == ['resources.account="a,b"', 'resources.account="c"']
    assert [x.resources.account for x in sw.specs(s, [], [0])] == ["a,b", "c"]
    assert s.values[at] == ('"a,b"', '"c"')
    # single quotes and a list with a space stay one value; an unclosed quote is one message
    spaced = sw.expand("smoke-ram", "resources.account='x y',z", [])
    assert [x.resources.account for x in sw.specs(spaced, [], [0])] == ["x y", "z"]
    assert len(sw.expand("smoke-ram", "agent.mlp_hidden_sizes=[64, 64],[128]", []).cells) == 2
    with pytest.raises(SpecError, match=r"""SWEEP='resources.account="a,b': a quote is not closed"""):
        sw.parse('resources.account="a,b')


@pytest.mark.unit
def test_distinct_string_values_get_distinct_names_and_equal_ones_the_right_message():
    """Audit item 7: x and -x were refused as "the same variant ... (their values are equal once
    read)": both were labelled resources-account-x. A string that is not a plain word (a leading
    '-', a '.', capitals) gets a digest name; equal values are refused saying which key's values
    read as one, and what they read as."""
    values = ["x", "-x", "x-", "_x", "x.y", "x_y", '"1"', '"-1"', "x.resources-qos-y"]
    cells = sw.expand("smoke-ram", "resources.account=" + ",".join(values), []).cells
    assert len({c.name for c in cells}) == len(values)
    assert cells[0].name == "smoke-ram.resources-account-x"
    assert cells[5].name == "smoke-ram.resources-account-x_y"
    # two keys: a value's '.' can not pass for the joint between two labels
    grid = 'resources.account="a.resources-qos-b","a" resources.qos="c","b.resources-qos-c"'
    two = sw.expand("smoke-ram", grid, [])
    assert len({c.name for c in two.cells}) == 4
    with pytest.raises(SpecError) as e:
        sw.expand("smoke-ram", 'resources.account=x,"x"', [])
    assert str(e.value).startswith(
        "SWEEP resources.account: the values 'x' and '\"x\"' read as one ('x'): cells resources.account='x' "
        "and resources.account='\"x\"' are the same variant smoke-ram.resources-account-x"
    ), e.value
    with pytest.raises(SpecError, match=r"the values '1e-3' and '0\.001' read as one \(0\.001\)"):
        sw.expand("smoke-ram", "replay.n_step=1,3 agent.learning_rate=1e-3,0.001", [])


@pytest.mark.unit
@pytest.mark.parametrize(
    "sweep",
    [
        "resources.account=a\x01b,c",  # the bad cell
        "agent.learn\x01ing_rate=1,2",  # not a field
        "agent.learning_rate=1e-3,1e-3\x85",  # not a plain number: the cell
        "resources.account=a\x1b[31m,a\x1b[31m",  # a value twice
        "resources.account=a\x07,,b",  # an empty value
        "resources.account\x07",  # not key=values
        'resources.account="a\x07',  # a quote not closed
    ],
)
def test_a_sweep_refusal_never_echoes_a_control_character(tmp_path, sweep):
    """Audit item 21: the cell's own text went out raw in the message's first line (only the
    value after it went through shown()): every echoed piece of SWEEP is shown()."""
    err = _refused(tmp_path, sweep)
    assert not any(ch in err for ch in "\x01\x07\x1b\x85"), repr(err)


@pytest.mark.unit
def test_a_sweeps_progress_line_sums_its_runs_and_sizes_the_rest_at_the_running_speed():
    from jobs.status import RunStatus, format_sweep_progress

    def status(exp: str, state: str, step: int, steps_per_s: float | None = None) -> RunStatus:
        return RunStatus(exp, 0, state, step, 1000, None, "1", "1", None, steps_per_s, None, None)

    statuses = [
        status("s.a", "finished", 1000),
        status("s.a", "pruned", 400),  # stopped by its pruner: nothing left of it
        status("s.b", "running", 500, 2.0),
        status("s.b", "running", 100, 3.0),
        status("s.c", "queued", 0),
        status("other", "running", 0, 50.0),  # not the sweep's
    ]
    line = format_sweep_progress(statuses, ["s.a", "s.b", "s.c"])
    # 1000 + 400 + 500 + 100 + 0 of 4 x 1000 + 400; the other 2,400 at 5 steps/s: 480 s
    assert line == (
        "agent steps: 2,000 of 4,400 (45%); 2 running at 5 steps/s together: the other 2,400 in about "
        "8m00s at that speed"
    )
    idle = format_sweep_progress([status("s.c", "queued", 0)], ["s.c"])
    assert idle == "agent steps: 0 of 1,000 (0%); 1,000 left, none running"


@pytest.mark.unit
def test_a_game_sweep_with_a_long_name_keeps_each_cells_game_and_one_agent(tmp_path):
    """Audit: a cell name over the name rules became ``<experiment>.<digest of the cell>``, so
    its game was gone from its name and the analysis across games made one agent per game (no
    games or aggregate tables, and nothing said why)."""
    import pyarrow as pa

    from analysis import across_games as ag

    games = ["breakout", "montezuma_revenge", "pong"]
    grid = f"env.max_episode_steps=27000 agent.mlp_hidden_sizes=[64,64] env.game={','.join(games)}"
    s = sw.expand("smoke-ram", grid, [])
    names = [c.name for c in s.cells]
    assert all(len(n) <= 64 for n in names), names
    assert [n.rpartition(".")[2] for n in names] == games
    assert len({n.rpartition(".")[0] for n in names}) == 1  # one agent part for every game
    rows = [{"experiment": n, "game": g} for n, g in zip(names, games, strict=True)]
    agents = ag.group_agents(pa.Table.from_pylist(rows), names)
    assert agents.multi_game() == [names[0].rpartition(".")[0]]
    # another value of the other keys is another agent
    other = sw.expand("smoke-ram", grid.replace("[64,64]", "[32,32]"), [])
    assert {c.name.rpartition(".")[0] for c in other.cells}.isdisjoint({n.rpartition(".")[0] for n in names})
    # room is left for the sweep's own longest game: a readable agent part stays readable
    # (audit: sized for every ROM, it became a digest and split from the cells already trained)
    fits = "env.max_episode_steps=27000 replay.capacity=50000 agent.learning_rate=1e-3 env.game=breakout,pong"
    assert [c.name for c in sw.expand("smoke-ram", fits, []).cells] == [
        "smoke-ram.lr1e-3.env-max-episode-steps27000.buf50000.breakout",
        "smoke-ram.lr1e-3.env-max-episode-steps27000.buf50000.pong",
    ]
    # short names read as before
    assert [c.name for c in sw.expand("smoke-ram", "env.game=breakout,pong", []).cells] == [
        "smoke-ram.breakout",
        "smoke-ram.pong",
    ]
    # a cell already submitted under its earlier (whole-cell digest) name keeps its run folders
    cell = [("agent.mlp_hidden_sizes", [64, 64]), ("env.max_episode_steps", 27000), ("env.game", "pong")]
    before = sw.plain_variant_name("smoke-ram", cell)
    assert before != names[2]
    (tmp_path / before / "seed-0").mkdir(parents=True)
    (tmp_path / before / "seed-0" / "spec.json").write_text("{}")
    kept = [c.name for c in sw.expand("smoke-ram", grid, [], tmp_path).cells]
    assert kept == [*names[:2], before]


@pytest.mark.unit
@pytest.mark.parametrize("target", ["status", "cancel", "analyze", "videos", "compare", "report", "publish"])
def test_every_make_target_that_takes_a_sweep_passes_sweep(target):
    """Audit: make videos SWEEP=<name> left SWEEP out of its command, which then asked for EXP."""
    from tests.helpers import ROOT, user_shell_env

    out = subprocess.run(
        ["make", "-n", target, "SWEEP=some.sweep-x"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=user_shell_env(),
    )
    (line,) = [ln for ln in out.stdout.splitlines() if " -m jobs " in ln or " -m analysis " in ln]
    assert '--sweep "$SWEEP"' in line, line
