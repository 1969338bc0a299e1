"""Shared helpers: small specs built from the catalogue, so tests use the shipped code path."""

from __future__ import annotations

import logging

import pytest

from jobs.catalogue import load_experiment
from jobs.spec import ExperimentSpec


def small_spec(name: str = "smoke-ram", **dotted: object) -> ExperimentSpec:
    """A catalogue spec with dotted overrides given as keyword arguments (dots as __)."""
    overrides = [f"{k.replace('__', '.')}={v}" for k, v in dotted.items()]
    return load_experiment(name, overrides=overrides)


@pytest.fixture(autouse=True)
def _quiet_logs(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)


@pytest.fixture(autouse=True, scope="session")
def _own_evaluation_slots(tmp_path_factory: pytest.TempPathFactory) -> None:
    """The local evaluations the tests start share slots of their own, not the machine's (a
    user's runs evaluating beside the tests would hold those)."""
    import os

    from analysis.follow import SLOTS_DIR_ENV

    os.environ[SLOTS_DIR_ENV] = str(tmp_path_factory.mktemp("evaluation-slots"))


@pytest.fixture(autouse=True)
def _no_process_outlives_its_test(request: pytest.FixtureRequest):
    """A test that fails mid-way would leave its jobs training for the rest of the run, taking
    the cores every later test's deadlines count on: what names its tmp_path is killed."""
    from tests.helpers import kill_processes_under

    # asked for here, before the test: torn down after this fixture, not before
    folder = request.getfixturevalue("tmp_path") if "tmp_path" in request.fixturenames else None
    yield
    if folder is not None:
        kill_processes_under(folder)
