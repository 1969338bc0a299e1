"""Resume: a run stopped (or killed) and resumed ends with the same weights as one that was not."""

import json

import pytest
import torch

from dqn_core import machine, trainer
from dqn_core.run_folder import RunFolder
from dqn_core.trainer import train
from tests.conftest import small_spec


def weights(run: RunFolder, step: int) -> dict[str, torch.Tensor]:
    return torch.load(run.checkpoint_dir(step) / "model.pt", weights_only=True)


def stop_after(n_calls: int):
    calls = {"n": 0}

    def should_stop(step: int) -> bool:
        calls["n"] += 1
        return calls["n"] == n_calls

    return should_stop


OPTIONS = {  # each of the agent's and replay's options on, and all together
    "double": {"agent__double_dqn": "true"},
    "dueling": {"agent__dueling": "true"},
    "nstep": {"replay__n_step": 3},
    "prioritized": {"replay__prioritized": "true"},
    "all": {
        "agent__double_dqn": "true",
        "agent__dueling": "true",
        "replay__n_step": 3,
        "replay__prioritized": "true",
    },
    "parallel": {"env__num_envs": 4},  # four games, one replay lane each
    "parallel-all": {
        "env__num_envs": 2,
        "agent__double_dqn": "true",
        "agent__dueling": "true",
        "agent__noisy": "true",
        "replay__n_step": 3,
        "replay__prioritized": "true",
    },
}


# 1,200 steps, updates from 300, checkpoints every 400: a stop at 555 is mid-interval
SHORT_RUN = {
    "schedule__total_steps": 1_200,
    "schedule__learning_starts": 300,
    "checkpoint__dense_every_steps": 400,
    "checkpoint__dense_until_steps": 1_200,
    "checkpoint__sparse_every_steps": 400,
}


@pytest.mark.parametrize(
    ("name", "precision", "option"),
    [
        ("smoke-ram", "fp32", None),
        ("smoke-image", "bf16", None),
        ("smoke-ram", "bf16", None),
        *[("smoke-ram", "fp32", option) for option in OPTIONS],
        ("smoke-image", "bf16", "all"),
        ("smoke-image", "bf16", "parallel-all"),
    ],
)
def test_interrupted_and_resumed_equals_uninterrupted(tmp_path, monkeypatch, name, precision, option):
    """smoke-image takes bf16 where the machine has bf16 units, else fp32; smoke-ram in bf16
    forces autocast on (cheap for an MLP on any CPU), so bf16 resumes are always tested. With
    each option on, its state (the sum tree's priorities) must come back exactly too."""
    if name == "smoke-ram" and precision == "bf16":
        monkeypatch.setattr(machine, "bf16_native", lambda device: True)
    spec = small_spec(
        name,
        **OPTIONS.get(option or "", {}),
        **SHORT_RUN,
        agent__precision=precision,
        schedule__target_update_every=200,
    )
    straight = RunFolder.of(tmp_path / "a", spec.name, 0)
    assert train(spec, straight).status == "finished"
    resumed = RunFolder.of(tmp_path / "b", spec.name, 0)
    n = spec.env.num_envs  # should_stop is asked after each step of all the games
    first = train(spec, resumed, should_stop=stop_after(555 // n))  # mid-interval, updates began
    assert (first.status, first.step) == ("stopped", 555 // n * n)
    second = train(spec, resumed, should_stop=stop_after(300 // n))  # resumes there, stops later
    assert (second.status, second.step) == ("stopped", 555 // n * n + 300 // n * n)
    assert train(spec, resumed).status == "finished"
    a, b = weights(straight, 1_200), weights(resumed, 1_200)
    assert all(torch.equal(a[k], b[k]) for k in a)
    # metrics show each step once, as in the uninterrupted run
    rows = [json.loads(x) for x in resumed.metrics_jsonl.read_text().splitlines()]
    ref = [json.loads(x) for x in straight.metrics_jsonl.read_text().splitlines()]
    assert [(r["kind"], r["step"]) for r in rows] == [(r["kind"], r["step"]) for r in ref]

    # and the mean return of the last 100 games, across the resumes, as if never interrupted
    def mean100(rs: list[dict]) -> list:
        return [(r["step"], r.get("game_return_mean100")) for r in rs if r["kind"] == "train"]

    assert mean100(rows) == mean100(ref) and any(v is not None for _, v in mean100(ref))


def test_resume_continues_from_the_checkpoint_step_and_a_finished_run_says_so(tmp_path, caplog):
    spec = small_spec(
        "smoke-ram",
        schedule__total_steps=900,
        schedule__learning_starts=100,
        checkpoint__dense_every_steps=300,
        checkpoint__dense_until_steps=900,
        checkpoint__keep_replay_last=2,
    )
    run = RunFolder.of(tmp_path, spec.name, 0)
    train(spec, run, should_stop=stop_after(400))
    # simulate a hard kill after step 400: the checkpoint at 400 is lost, 300 stays
    import shutil

    shutil.rmtree(run.checkpoint_dir(400))
    caplog.clear()
    assert train(spec, run).step == 900
    assert "resumed from step-0000000300 at step 300" in caplog.text
    state = json.loads((run.checkpoint_dir(900) / "state.json").read_text())
    counters = state["counters"]
    assert counters["step"] == 900 and counters["updates"] == (900 - 100) // 4 + 1
    assert counters["lives_lost"] >= counters["games"] >= 1
    assert train(spec, run).status == "already_finished"


@pytest.mark.parametrize(
    ("flags", "expected"),
    [({"avx2", "fma"}, "fp32"), ({"avx2", "avx512f", "avx512_bf16"}, "bf16"), ({"avx2", "amx_bf16"}, "bf16")],
)
def test_bf16_only_on_a_cpu_with_bf16_units(monkeypatch, caplog, flags, expected):
    """Without AMX or AVX512-BF16, torch's bf16 convolution is a reference kernel 6x slower
    than fp32, so the trainer keeps fp32 and says so."""
    monkeypatch.setattr(machine, "cpu_flags", lambda: flags)
    spec = small_spec("smoke-image")
    assert spec.agent.precision == "bf16"
    caplog.clear()
    pieces = trainer.build(spec, torch.device("cpu"))
    assert pieces.agent.precision == expected
    assert ("no bf16 units" in caplog.text) == (expected == "fp32")
    conv = pieces.agent.online.body[0].weight  # channels-last on the CPU in both precisions
    assert conv.is_contiguous(memory_format=torch.channels_last)


@pytest.mark.unit
@pytest.mark.parametrize(
    ("flags", "trained", "expected", "said"),
    [
        ({"avx2", "amx_bf16"}, "fp32", "fp32", "trained in fp32 up to step 500"),  # not bf16 half-way
        ({"avx2", "amx_bf16"}, None, "bf16", ""),  # a checkpoint that does not say: as this device picks
        ({"avx2", "fma"}, "bf16", "fp32", "no bf16 units"),  # bf16 would be 6x slower here
        ({"avx2", "fma"}, "fp32", "fp32", ""),
    ],
)
def test_a_resumed_run_keeps_its_precision(monkeypatch, caplog, flags, trained, expected, said):
    monkeypatch.setattr(machine, "cpu_flags", lambda: flags)
    agent = trainer.build(small_spec("smoke-image"), torch.device("cpu")).agent
    caplog.clear()
    trainer.keep_precision(trained, agent, 500)
    assert agent.precision == expected
    assert (said in caplog.text) if said else "trained in" not in caplog.text


def test_a_run_begun_in_fp32_resumes_in_fp32_where_bf16_units_are(tmp_path, monkeypatch, caplog):
    spec = small_spec(
        "cartpole",
        agent__precision="bf16",
        schedule__total_steps=600,
        schedule__learning_starts=100,
        checkpoint__dense_every_steps=300,
        checkpoint__dense_until_steps=600,
    )
    run = RunFolder.of(tmp_path, spec.name, 0)
    monkeypatch.setattr(machine, "cpu_flags", lambda: {"avx2"})  # begun on a CPU without them
    train(spec, run, should_stop=stop_after(300))
    monkeypatch.setattr(machine, "cpu_flags", lambda: {"avx2", "amx_bf16"})  # requeued on one with
    caplog.clear()
    assert train(spec, run).step == 600
    assert "trained in fp32 up to step 300: the run goes on in fp32" in caplog.text
    state = json.loads((run.checkpoint_dir(600) / "state.json").read_text())
    assert state["trained_on"]["precision"] == "fp32"


def test_run_folder_layout(tmp_path):
    spec = small_spec("smoke-ram")
    run = RunFolder.of(tmp_path, spec.name, spec.seed)
    train(spec, run)
    names = sorted(p.name for p in run.checkpoints.iterdir())
    assert names == ["step-0000001000", "step-0000002000", "step-0000003000"]
    newest = run.checkpoint_dir(3000)
    files = json.loads((newest / "manifest.json").read_text())["files"]
    assert {
        "model.pt",
        "target.pt",
        "optimizer.pt",
        "torch_rng.pt",
        "state.json",
        "replay/frames.npy.zst",
    } <= set(files)
    assert not (run.checkpoint_dir(1000) / "replay").exists()  # replay only in the newest
    assert list(run.tensorboard.glob("events.out.tfevents.*"))
    kinds = {json.loads(x)["kind"] for x in run.metrics_jsonl.read_text().splitlines()}
    assert kinds == {"life", "game", "train"}


def test_a_checkpoint_of_older_code_resumes_as_it_would_have(tmp_path):
    """Checkpoints written before parallel games held the one game's counters at the top level,
    its env state under "env" and its observation alone: a run folder started months ago
    resumes from one exactly as an uninterrupted run goes on."""
    from dqn_core import checkpoint as ck
    from dqn_core import codec

    spec = small_spec("smoke-ram", **SHORT_RUN)
    straight = RunFolder.of(tmp_path / "a", spec.name, 0)
    train(spec, straight)
    old = RunFolder.of(tmp_path / "b", spec.name, 0)
    assert train(spec, old, should_stop=stop_after(555)).step == 555
    folder = old.checkpoint_dir(555)
    state = json.loads((folder / "state.json").read_text())
    state["counters"].update(state["counters"].pop("playing")[0])  # the older layout
    state["env"] = state.pop("envs")[0]
    obs = ck.load_array(ck.verify(folder), "obs")[0]
    manifest = ck.read_manifest(folder)
    manifest["files"]["state.json"] = ck._write_file(folder / "state.json", json.dumps(state).encode())
    manifest["files"]["obs" + codec.SUFFIX] = ck._write_file(folder / ("obs" + codec.SUFFIX), obs)
    ck._write_manifest(folder, manifest)
    assert ck.verify(folder).step == 555
    assert train(spec, old).status == "finished"
    a, b = weights(straight, 1_200), weights(old, 1_200)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_game_that_runs_past_the_evaluation_cap_is_reported_once(tmp_path, monkeypatch, caplog):
    """A stalled game (a greedy policy that never serves) would otherwise fill the replay with
    one frame in silence: the log names it when it reaches the cap, once per game."""
    monkeypatch.setattr(trainer, "STALL_WARN_STEPS", 40)  # random play's games run ~200 steps
    spec = small_spec("smoke-ram", schedule__total_steps=400, schedule__learning_starts=100)
    run = RunFolder.of(tmp_path, spec.name, 0)
    train(spec, run)
    warnings = [r.getMessage() for r in caplog.records if "without ending" in r.getMessage()]
    rows = [json.loads(line) for line in run.metrics_jsonl.read_text().splitlines()]
    ended_long = sum(1 for r in rows if r["kind"] == "game" and r["game_steps"] > 40)  # not at 40
    counters = json.loads((run.checkpoint_dir(400) / "state.json").read_text())["counters"]
    in_play_long = sum(1 for g in counters["playing"] if g["game_steps"] >= 40)
    assert warnings[0].startswith("game 1 has run 40 agent steps without ending")
    assert len(warnings) == ended_long + in_play_long >= 1


@pytest.mark.unit
def test_tensorboard_keeps_the_resume_steps_rows_as_the_jsonl_does(tmp_path):
    """A resume at step S keeps every row up to S (the checkpoint's) and drops those after it,
    in train.jsonl and in TensorBoard alike: purge_step=S hid the rows at S too."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from dqn_core.metrics import MetricsLog

    jsonl, tb = tmp_path / "train.jsonl", tmp_path / "tb"
    first = MetricsLog(jsonl, tb, resume_step=0)
    for step in (100, 200, 300):  # the attempt's checkpoint was at 200; it logged 300 and died
        first.write("train", step, loss=float(step))
    first.close()
    again = MetricsLog(jsonl, tb, resume_step=200)
    again.write("train", 300, loss=-1.0)  # the resumed attempt's own 300
    again.close()
    events = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    events.Reload()
    shown = [(e.step, e.value) for e in events.Scalars("train/loss")]
    assert shown == [(100, 100.0), (200, 200.0), (300, -1.0)]
    assert [json.loads(x)["step"] for x in jsonl.read_text().splitlines()] == [100, 200, 300]
