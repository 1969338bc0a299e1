import json
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from jobs.catalogue import SpecError, known_experiments, load_experiment

ROOT = Path(__file__).resolve().parents[1]


def test_paper_experiments_hold_the_paper_numbers():
    image = load_experiment("image-50k-buffer")
    assert image.env.observation == "image" and image.replay.capacity == 50_000
    assert image.replay.batch_size == 32 and image.schedule.train_every == 4
    assert image.schedule.target_update_every == 10_000 and image.schedule.learning_starts == 50_000
    assert image.schedule.total_steps == 13_500_000
    assert (image.agent.epsilon_start, image.agent.epsilon_end) == (0.9, 0.1)
    assert image.agent.epsilon_decay_steps == 1_000_000
    ram = load_experiment("ram-50k-buffer")
    assert ram.env.observation == "ram" and ram.agent.mlp_hidden_sizes == (256, 256, 128)
    assert load_experiment("image-1m-buffer").replay.capacity == 1_000_000
    assert {"smoke-image", "smoke-ram"} <= set(known_experiments())


def test_overrides_are_validated_like_the_file_and_seed_applies():
    spec = load_experiment(
        "ram-50k-buffer", seed=3, overrides=["schedule.total_steps=2000000", "replay.capacity=100000"]
    )
    assert (spec.seed, spec.schedule.total_steps, spec.replay.capacity) == (3, 2_000_000, 100_000)
    with pytest.raises(ValidationError):  # frozen
        spec.seed = 4  # type: ignore[misc]


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        (["replay.capacity=-5"], "replay.capacity: Input should be greater than 0"),
        (["replay.capcity=5"], "replay.capcity: unknown field; allowed here: capacity, batch_size"),
        (["bogus.x=1"], "bogus: unknown field; allowed here: name, seed, env"),
        (
            ["replay.batch_size=64", "replay.capacity=32"],
            "replay.batch_size (64) must be at most replay.capacity",
        ),
        (
            ["schedule.learning_starts=200", "schedule.total_steps=100"],
            "schedule.learning_starts (200) must be at most",
        ),
        (["env.observation=rgb"], "env.observation: Input should be 'image', 'ram' or 'cartpole'"),
        (["schedule.train_every=often"], "schedule.train_every: expected a number, got a string"),
        (["capacity"], "is not of the form dotted.path=value"),
        (["env.num_envs=0"], "env.num_envs: Input should be greater than or equal to 1"),
        (["env.num_envs=3"], "replay.capacity (2000) must be a multiple of env.num_envs (3)"),
        (
            ["env.num_envs=4", "resources.budget_steps=1001"],
            "resources.budget_steps (1001) must be a multiple of env.num_envs (4)",
        ),
        (
            ["env.num_envs=8", "schedule.log_every_steps=500", "schedule.total_steps=3001"],
            "total_steps (3001), schedule.log_every_steps (500) must be multiples of env.num_envs (8)",
        ),
        (
            ["env.num_envs=50", "schedule.learning_starts=32"],
            "schedule.learning_starts (32) must be at least env.num_envs x (replay.n_step + 1) = 100",
        ),
    ],
)
def test_bad_specs_name_the_field(overrides, expected):
    with pytest.raises(SpecError) as e:
        load_experiment("smoke-ram", overrides=overrides)
    assert expected in str(e.value)


def test_unknown_experiment_lists_the_known_ones():
    with pytest.raises(SpecError, match=r"known experiments: .*image-50k-buffer.*ram-50k-buffer"):
        load_experiment("image-50k")


def _submit(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "jobs", "submit", "--runs", str(tmp_path / "runs"), *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )


@pytest.mark.parametrize(
    "args",
    [
        ["--exp", "no-such-exp"],
        ["--exp", "smoke-ram", "--overrides", "replay.capacity=-1"],
        ["--exp", "smoke-ram", "--overrides", "replay.batch_size=4096"],
        ["--exp", "smoke-ram", "--seed", "minus-one"],
        ["--exp", "smoke-ram", "--seeds", "4-x"],
        ["--exp", "smoke-ram", "--cluster", "moon"],
        # issue 10 item 2: names are names, never paths
        ["--exp", "../smoke-ram"],
        ["--exp", str(ROOT / "jobs" / "experiments" / "smoke-ram")],
        ["--exp", "x" * 300],
        ["--exp", "smoke-ram", "--overrides", "name=../../outside"],
        # item 3: no control characters reach an sbatch line; the project's own options stay
        ["--exp", "smoke-ram", "--overrides", """'resources.partition="gpu\necho pwned"'"""],
        ["--exp", "smoke-ram", "--overrides", """'resources.extra_sbatch={signal="B:USR2@1"}'"""],
        ["--exp", "smoke-ram", "--overrides", """'resources.extra_sbatch={sig="B:USR2@1"}'"""],
        ["--exp", "smoke-ram", "--overrides", """'resources.extra_sbatch={"x\ny"="1"}'"""],
        # item 12: each a message now, not a traceback or a crash later
        ["--exp", "smoke-ram", "--seed", "²"],
        ["--exp", "smoke-ram", "--seed", str(2**31)],
        ["--exp", "smoke-ram", "--seeds", f"0,{2**64}"],
        ["--exp", "smoke-ram", "--overrides", "replay.capacity=true"],
        ["--exp", "smoke-ram", "--overrides", "agent.mlp_hidden_sizes=[-1]"],
        ["--exp", "smoke-ram", "--overrides", "agent.adam_eps=inf"],
        ["--exp", "smoke-ram", "--overrides", "agent.learning_rate=nan"],
        [
            "--exp",
            "smoke-ram",
            "--overrides",
            "replay.capacity=1 replay.batch_size=1 schedule.learning_starts=1",
        ],
        ["--exp", "image-1m-buffer", "--overrides", "replay.capacity=10000000 resources.mem_gb=16"],
        ["--exp", "smoke-ram", "--overrides", "'replay.capacity=\"3000'"],
        ["--exp", "smoke-ram", "--overrides", "it's"],
        ["--exp", "smoke-ram", "--overrides", "agent.mlp_hidden_sizes=[true,2]"],
        ["--exp", "smoke-ram", "--overrides", "env.noop_max=100000000000"],
        ["--exp", "smoke-ram", "--seeds", "0-99999999999"],
        # issue 21 item 2: the name is the experiment's; item 20: a key once
        ["--exp", "smoke-ram", "--overrides", "name=smoke-image"],
        ["--exp", "smoke-ram", "--overrides", "replay.batch_size=32 replay.batch_size=64"],
    ],
)
def test_cli_bad_input_one_message_nonzero_nothing_written(tmp_path, args):
    out = (
        _submit(tmp_path, *args, "--cluster", "local")
        if "--cluster" not in args
        else _submit(tmp_path, *args)
    )
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert out.stderr.startswith("error: ")
    assert not (tmp_path / "runs").exists()


def test_cli_refuses_a_different_spec_in_an_existing_run_folder(tmp_path):
    run = tmp_path / "runs" / "smoke-ram" / "seed-0"
    run.mkdir(parents=True)
    spec = load_experiment("smoke-ram").model_dump(mode="json")
    (run / "spec.json").write_text(json.dumps(spec))
    out = _submit(tmp_path, "--exp", "smoke-ram", "--cluster", "local", "--overrides", "replay.capacity=3000")
    assert out.returncode == 2 and "differs in: replay.capacity" in out.stderr
    assert sorted(p.name for p in run.iterdir()) == ["spec.json"]


def test_cli_runs_naming_a_file_is_a_message(tmp_path):
    (tmp_path / "runs").write_text("not a folder")
    out = _submit(tmp_path, "--exp", "smoke-ram", "--cluster", "local")
    assert out.returncode == 2 and "is a file, not a folder" in out.stderr and "Traceback" not in out.stderr


def test_a_field_added_later_and_resources_may_differ_on_resubmit(tmp_path):
    """Issue 11: a run folder written before a field existed is no different spec; issue 10
    item 6: resources.* may change on a resubmit (the science may not)."""
    from jobs.submit import check_run_folder

    run = tmp_path / "smoke-ram" / "seed-0"
    run.mkdir(parents=True)
    old = load_experiment("smoke-ram").model_dump(mode="json")
    del old["env"]["stack_padding"]  # as written before the field existed
    (run / "spec.json").write_text(json.dumps(old))
    check_run_folder(load_experiment("smoke-ram"), tmp_path)
    check_run_folder(load_experiment("smoke-ram", overrides=["resources.max_failures=10"]), tmp_path)
    with pytest.raises(SpecError, match=r"differs in: env.stack_padding"):
        check_run_folder(load_experiment("smoke-ram", overrides=["env.stack_padding=repeat"]), tmp_path)
    (run / "spec.json").write_text("")  # torn
    with pytest.raises(SpecError, match=r"spec.json is unreadable"):
        check_run_folder(load_experiment("smoke-ram"), tmp_path)


def test_cli_runs_empty_or_unwritable_is_a_message(tmp_path):
    for runs in ("", "/etc/passwd/sub"):
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "jobs",
                "submit",
                "--runs",
                runs,
                "--exp",
                "smoke-ram",
                "--cluster",
                "local",
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=120,
        )
        assert out.returncode == 2 and out.stderr.startswith("error: RUNS") and "Traceback" not in out.stderr


def test_a_stored_spec_is_judged_with_the_new_resources_and_a_refusal_says_how_to_resume(tmp_path):
    """Audit: an old run whose replay did not fit its mem_gb could not be resumed with more."""
    from jobs.submit import check_run_folder

    run = tmp_path / "smoke-ram" / "seed-0"
    run.mkdir(parents=True)
    old = load_experiment("smoke-ram").model_dump(mode="json")
    old["replay"]["capacity"], old["resources"]["mem_gb"] = 8_000_000, 1  # valid before the rule
    (run / "spec.json").write_text(json.dumps(old))
    bigger = load_experiment("smoke-ram", overrides=["replay.capacity=8000000", "resources.mem_gb=4"])
    check_run_folder(bigger, tmp_path)
    with pytest.raises(SpecError) as e:
        check_run_folder(load_experiment("smoke-ram", overrides=["resources.mem_gb=4"]), tmp_path)
    assert "stored 8000000, asked 2000" in str(e.value)
    assert "OVERRIDES='replay.capacity=8000000'" in str(e.value)


def test_a_job_pickled_by_older_code_still_runs_with_new_fields_at_their_defaults():
    """Audit: submitit unpickles the job at every requeue; a spec object pickled before a
    field existed lacked it and crashed every attempt."""
    import pickle

    from jobs.job import TrainingJob

    spec = load_experiment("smoke-ram")
    assert pickle.loads(pickle.dumps(TrainingJob(spec, "runs"))).spec == spec
    old_spec = spec.model_copy(deep=True)
    env = dict(old_spec.env.__dict__)
    del env["stack_padding"]  # as an object of the older class would hold it
    object.__setattr__(old_spec.env, "__dict__", env)
    old = TrainingJob.__new__(TrainingJob)
    old.__dict__.update({"spec": old_spec, "runs_root": "runs"})
    revived = pickle.loads(pickle.dumps(old))
    assert revived.spec.env.stack_padding == "zeros" and revived.spec.model_dump() == spec.model_dump()


def test_changed_science_is_named_before_new_rules_judge_the_stored_spec(tmp_path):
    """Second audit: a stored replay too big for the new mem_gb read as "spec.json unreadable";
    lists and None in the stored spec must be named and compared too."""
    from jobs.submit import check_run_folder

    run = tmp_path / "smoke-ram" / "seed-0"
    run.mkdir(parents=True)
    stored = load_experiment(
        "smoke-ram",
        overrides=["replay.capacity=600000", "resources.mem_gb=8", "agent.mlp_hidden_sizes=[64,64]"],
    )
    (run / "spec.json").write_text(stored.to_json())
    with pytest.raises(SpecError) as e:
        check_run_folder(load_experiment("smoke-ram"), tmp_path)
    message = str(e.value)
    assert "differs in: agent.mlp_hidden_sizes: stored [64,64]" in message and "replay.capacity" in message
    assert "OVERRIDES='agent.mlp_hidden_sizes=[64,64] replay.capacity=600000'" in message
    # None stored, a number asked: a difference, though no override can spell None
    (run / "spec.json").write_text(load_experiment("smoke-ram").to_json())
    with pytest.raises(SpecError, match=r"env\.max_episode_steps: stored null, asked 100"):
        check_run_folder(load_experiment("smoke-ram", overrides=["env.max_episode_steps=100"]), tmp_path)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


@pytest.mark.parametrize(
    ("name", "differs"),
    [
        ("image-double-dqn", {"agent.double_dqn"}),
        ("image-dueling", {"agent.dueling"}),
        ("image-nstep", {"replay.n_step"}),
        ("image-noisy", {"agent.noisy", "env.fire_after_life_loss"}),
        ("image-prioritized", {"replay.prioritized", "agent.learning_rate"}),
        ("image-50k-buffer-lr2.5e-4", {"agent.learning_rate"}),
        ("image-parallel", {"env.num_envs"}),
        ("ram-50k-buffer-lr6.25e-5", {"agent.learning_rate", "agent.adam_eps"}),
        (
            "image-rainbow-lite",
            {
                "agent.double_dqn", "agent.dueling", "agent.noisy", "agent.learning_rate", "agent.adam_eps",
                "env.fire_after_life_loss", "replay.n_step", "replay.prioritized", "replay.alpha",
                "schedule.learning_starts", "schedule.target_update_every",
            },
        ),
    ],
)  # fmt: skip
def test_each_option_experiment_differs_from_the_paper_agent_only_where_it_says(name, differs):
    paper_agent = "ram-50k-buffer" if name.startswith("ram-") else "image-50k-buffer"
    base = _flat(load_experiment(paper_agent).model_dump())
    mine = _flat(load_experiment(name).model_dump())
    assert {k for k in base if base[k] != mine[k]} == differs | {"name"}


@pytest.mark.unit
def test_the_name_is_the_experiments_and_a_key_comes_once():
    """Issue 21 items 2 and 20: OVERRIDES="name=smoke-image" with EXP=smoke-ram trained the RAM
    agent into RUNS/smoke-image/; a key given twice let the last one win silently."""
    with pytest.raises(SpecError, match=r"name='smoke-image': the name is the experiment's \(EXP=smoke"):
        load_experiment("smoke-ram", overrides=["name=smoke-image"])
    assert load_experiment("smoke-ram", overrides=["name=smoke-ram"]).name == "smoke-ram"
    with pytest.raises(SpecError, match=r"override replay\.batch_size is given twice"):
        load_experiment("smoke-ram", overrides=["replay.batch_size=32", " replay.batch_size=64"])
    with pytest.raises(SpecError, match=r"\.\.\. \(100002 characters\)"):
        load_experiment("smoke-ram", overrides=["name=" + "x" * 100_000])


@pytest.mark.unit
def test_an_inline_table_override_merges_and_a_table_beside_a_key_inside_it_is_refused(tmp_path):
    """Audit item 5: OVERRIDES="agent.learning_rate=0.5 agent={learning_rate=0.1}" was accepted
    (TOML refuses it) and agent={...} replaced the experiment's whole agent section with the
    defaults (image-50k-buffer's bf16 became fp32). A table sets the keys it holds, merged into
    the section; a table and a key inside it are refused, in either order, through the CLI."""
    spec = load_experiment("image-50k-buffer", overrides=["agent={learning_rate=0.1}"])
    paper = load_experiment("image-50k-buffer")
    assert spec.agent.learning_rate == 0.1 and spec.agent.precision == paper.agent.precision == "bf16"
    assert spec.agent.model_dump() == {**paper.agent.model_dump(), "learning_rate": 0.1}
    assert load_experiment("image-50k-buffer", overrides=["agent={learning_rate=0.1}"]) == load_experiment(
        "image-50k-buffer", overrides=["agent.learning_rate=0.1"]
    )
    # paths, not strings: agent.gamma beside agent.gamma_x is no overlap (an unknown field instead)
    with pytest.raises(SpecError, match=r"agent\.gamma_x: unknown field"):
        load_experiment("smoke-ram", overrides=["agent.gamma=0.9", "agent.gamma_x=1"])
    for overrides in (
        "agent.learning_rate=0.5 agent={learning_rate=0.1}",
        "agent={learning_rate=0.1} agent.learning_rate=0.5",
        "agent={gamma=0.9} agent.learning_rate=0.5",
    ):
        out = subprocess.run(
            [sys.executable, "-m", "jobs", "submit", "--exp", "image-50k-buffer", "--cluster", "local",
             "--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "results"),
             "--overrides", overrides],
            capture_output=True, text=True, cwd=ROOT, timeout=120,
        )  # fmt: skip
        assert out.returncode == 2, (overrides, out.stdout, out.stderr)
        assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr and out.stdout == ""
        assert "overlaps" in out.stderr and "'agent'" in out.stderr, out.stderr
        assert "TOML refuses" in out.stderr, out.stderr
        assert not (tmp_path / "runs").exists() and not (tmp_path / "results").exists()


@pytest.mark.unit
def test_a_run_folders_spec_with_a_budget_off_the_games_step_still_reads():
    """The budget rule is asked of what a user submits: a spec.json of older code with such a
    budget is still read (analysed, listed), only submitting it again is refused."""
    from jobs.spec import ExperimentSpec

    ok = load_experiment("smoke-ram", overrides=["env.num_envs=4", "resources.budget_steps=1000"])
    old = json.loads(ok.to_json())
    old["resources"]["budget_steps"] = 1001
    assert ExperimentSpec.model_validate(old).resources.budget_steps == 1001


@pytest.mark.unit
def test_docs_spec_md_names_every_field_of_the_spec():
    """Audit: README promises every spec field with its default in docs/spec.md, which lacked
    env.stack_padding, agent.adam_eps, agent.mlp_hidden_sizes and schedule.log_every_steps.
    A field counts as named by its dotted path, by its name in a row of its section's, or by
    its section's ``*`` row."""
    from pydantic import BaseModel

    from jobs.spec import ExperimentSpec
    from tests.helpers import ROOT

    doc = (ROOT / "docs" / "spec.md").read_text()
    rows = doc.splitlines()
    missing = []
    for section, field in ExperimentSpec.model_fields.items():
        model = field.annotation
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            missing += [] if f"`{section}`" in doc else [section]
            continue
        for name in model.model_fields:
            named = f"`{section}.{name}`" in doc or f"`{section}.*`" in doc
            named = named or any(f"`{section}." in row and f"`{name}`" in row for row in rows)
            missing += [] if named else [f"{section}.{name}"]
    assert missing == [], f"docs/spec.md does not name {missing}"
