"""The experiment spec: one frozen, validated object from the command line to the trainer.

The training sections (seed, env, agent, replay, schedule, checkpoint) are
``dqn_core.spec.TrainingSpec``; this adds the experiment's name, its cluster resources and its
fault drills. The spec is written to ``spec.json`` in the run folder before anything else.
"""

from __future__ import annotations

import re

from pydantic import Field, field_validator, model_validator

from dqn_core.spec import (  # noqa: F401  (the sections, importable from here as before)
    SEED_MAX,
    AgentSpec,
    CheckpointSpec,
    EnvSpec,
    Frozen,
    ReplaySpec,
    ScheduleSpec,
    TrainingSpec,
    control_character,
    shown,
)

# An experiment name is a name, never a path: it names a file in jobs/experiments/ and a folder
# under RUNS and RESULTS, and reaches job names and sbatch lines.
NAME_PATTERN = r"^[a-z0-9][a-z0-9._-]*$"
NAME_MAX_CHARS = 64
# Where a job runs (CLUSTER=): auto picks slurm when sbatch is there, else local
CLUSTERS = ("auto", "local", "slurm", "debug")
# What the project itself sets in every sbatch script: extra_sbatch may not replace it.
RESERVED_SBATCH = frozenset(
    {
        "signal",
        "requeue",
        "no-requeue",
        "time",
        "job-name",
        "output",
        "error",
        "open-mode",
        "wckey",
        "array",
        "partition",
        "account",
        "qos",
        "cpus-per-task",
        "mem",
        "gpus-per-node",
        "nodes",
        "ntasks-per-node",
    }
)


class ResourcesSpec(Frozen):
    partition: str | None = Field(None, description="SLURM partition (None: the cluster's default).")
    gpus: int = Field(1, ge=0, description="GPUs per job on SLURM (local jobs use what is there).")
    cpus: int = Field(4, ge=1, description="CPU cores per job.")
    mem_gb: int = Field(16, ge=1, description="Memory per job (GiB).")
    time_limit_min: int = Field(24 * 60, ge=1, description="Wall-clock limit of one job attempt (minutes).")
    account: str | None = Field(None, description="SLURM account to charge (None: the default).")
    qos: str | None = Field(None, description="SLURM quality of service (None: the default).")
    extra_sbatch: dict[str, str] = Field(
        default_factory=dict,
        description="Extra sbatch options, name -> value (without --); not those the project sets.",
    )
    warning_lead_s: int = Field(
        120, ge=10, description="Seconds before the time limit at which the warning signal comes."
    )
    max_failures: int = Field(3, ge=0, description="Crash resumes allowed before the run fails.")
    max_timeouts: int = Field(100, ge=0, description="Timeout requeues allowed.")
    budget_steps: int | None = Field(
        None,
        gt=0,
        description="Stop the run at this agent step with a full checkpoint: a budget for now, not "
        "its science (resubmit with a larger one, or none, to go on); None: to schedule.total_steps.",
    )

    @field_validator("extra_sbatch")
    @classmethod
    def _own_options_stay(cls, value: dict[str, str]) -> dict[str, str]:
        for key, v in value.items():
            if not re.fullmatch(r"[a-z][a-z0-9-]*", key):
                raise ValueError(
                    f"option {shown(key)}: expected an sbatch long option name like 'constraint'"
                )
            # sbatch takes any unambiguous prefix of a long option ("sig" is --signal)
            taken = sorted(r for r in RESERVED_SBATCH if r.startswith(key))
            if taken:
                raise ValueError(
                    f"option {key!r} is (or abbreviates) {taken[0]!r}, which the project or another "
                    "resources.* field sets"
                )
            where = control_character(v)
            if where is not None:
                raise ValueError(
                    f"option {shown(key)}: control characters (newlines, tabs, U+0080-U+009F, U+2028, "
                    f"U+2029) are not allowed in its value: {where} of {shown(v)}"
                )
        return value


def off_the_games_step(name: str, step: int | None, num_envs: int) -> str | None:
    """Why ``step`` (of field ``name``) cannot be stopped at with ``num_envs`` games, or None."""
    if step is None or step % num_envs == 0:
        return None
    return (
        f"{name} ({step}) must be a multiple of env.num_envs ({num_envs}): the games step "
        f"together, so only every {num_envs}th agent step ends a step of all of them"
    )


class FaultSpec(Frozen):
    """Injected faults, to prove recovery (tests and drills); off by default."""

    crash_at_step: int | None = Field(
        None, gt=0, description="Raise an error right after this agent step (None: never)."
    )
    crash_attempts: int = Field(
        1, ge=0, description="How many attempts crash there; more than resources.max_failures never recovers."
    )


class EvaluationResourcesSpec(Frozen):
    """Where the evaluation that follows training runs on SLURM: its own job, CPU only by
    default, so a GPU training job never waits on it."""

    partition: str | None = Field(None, description="SLURM partition (None: the cluster's default).")
    gpus: int = Field(0, ge=0, description="GPUs per evaluation job (0: CPU only).")
    cpus: int = Field(2, ge=1, description="CPU cores per evaluation job (one game process each).")
    mem_gb: int = Field(8, ge=1, description="Memory per evaluation job (GiB).")
    time_limit_min: int = Field(240, ge=1, description="Wall-clock limit of one evaluation job (minutes).")
    account: str | None = Field(None, description="SLURM account to charge (None: the default).")
    qos: str | None = Field(None, description="SLURM quality of service (None: the default).")


class EvaluationSpec(Frozen):
    """Evaluation that follows training: each checkpoint a training attempt commits is
    evaluated under the full protocol, in its own process or job, into RESULTS."""

    follow: bool = Field(
        True, description="Evaluate each checkpoint as it is written (false: only make analyze does)."
    )
    episodes: int = Field(100, ge=1, le=100_000, description="Games per checkpoint (the protocol: 100).")
    max_episode_steps: int = Field(
        27_000, ge=1, le=1_000_000, description="Agent steps before a game is cut (the protocol: 27,000)."
    )
    resources: EvaluationResourcesSpec = Field(default_factory=EvaluationResourcesSpec)


class ExperimentSpec(TrainingSpec):
    """A training spec with a name, the resources of its jobs and its fault drills."""

    name: str = Field(
        pattern=NAME_PATTERN,
        max_length=NAME_MAX_CHARS,
        description="Experiment name (the file name in jobs/experiments/): lower-case letters, digits, "
        "'.', '_' and '-', starting with a letter or digit.",
    )
    resources: ResourcesSpec = Field(default_factory=ResourcesSpec)
    fault: FaultSpec = Field(default_factory=FaultSpec)
    evaluation: EvaluationSpec = Field(default_factory=EvaluationSpec)

    @model_validator(mode="after")
    def _fits_its_resources(self) -> ExperimentSpec:
        res, r = self.resources, self.replay
        if res.time_limit_min * 60 <= res.warning_lead_s:
            raise ValueError(
                f"resources.time_limit_min ({res.time_limit_min} min) must be longer than "
                f"resources.warning_lead_s ({res.warning_lead_s} s): the warning would come "
                "before the job started"
            )
        frame_bytes = {"image": 84 * 84, "ram": 128, "cartpole": 16}[self.env.observation] + 8
        frame_bytes += 32 if r.prioritized else 0  # the sum tree: two float64 nodes a slot, to 2^k
        replay_gib = r.capacity * frame_bytes / 2**30
        if replay_gib > 0.9 * res.mem_gb:
            raise ValueError(
                f"replay.capacity ({r.capacity}) needs {replay_gib:.1f} GiB, more than resources.mem_gb "
                f"({res.mem_gb} GiB) leaves room for: raise resources.mem_gb or lower replay.capacity"
            )
        off = off_the_games_step("fault.crash_at_step", self.fault.crash_at_step, self.env.num_envs)
        if off:
            raise ValueError(off)
        return self
