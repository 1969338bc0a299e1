"""The machine's evaluation slots: local evaluations of many runs take turns, a core each."""

from __future__ import annotations

import fcntl
import os
import threading
import time
from pathlib import Path

import pytest

from analysis import follow


@pytest.mark.unit
def test_an_evaluation_asks_for_a_slot_per_worker_on_the_cpu_and_one_on_cuda():
    import torch

    from analysis.analyze import slots_usable

    assert slots_usable(torch.device("cpu"), 3) == 3 and slots_usable(torch.device("cuda"), 3) == 1


def _hold(folder: Path, i: int) -> int:
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / f"slot-{i}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return fd


@pytest.mark.unit
def test_an_evaluation_takes_every_free_slot_and_waits_without_cpu_while_all_are_held(tmp_path, monkeypatch):
    monkeypatch.setattr(follow, "SLOT_POLL_S", 0.05)
    with follow.machine_slots(3, tmp_path) as n:
        assert n == 3  # alone on the machine: a worker per core
    with follow.machine_slots(3, tmp_path, most=1) as n, follow.machine_slots(3, tmp_path) as m:
        assert (n, m) == (1, 2)  # one that can use one core (CUDA) leaves the others theirs
    with follow.machine_slots(3, tmp_path, most=0) as n:
        assert n == 1  # never none
    other = _hold(tmp_path, 1)
    with follow.machine_slots(3, tmp_path) as n:
        assert n == 2
    held = [other, _hold(tmp_path, 0), _hold(tmp_path, 2)]
    got: list[int] = []

    cpu_s: list[float] = []

    def evaluation() -> None:
        start = time.thread_time()  # this thread's own CPU: not a GC or a thread of the test's
        with follow.machine_slots(3, tmp_path) as n:
            got.append(n)
        cpu_s.append(time.thread_time() - start)

    waiter = threading.Thread(target=evaluation)
    waiter.start()
    time.sleep(0.5)
    assert got == [] and waiter.is_alive()  # every slot held: it waits
    os.close(held.pop(1))  # one ends (a kill releases its lock the same way)
    waiter.join(timeout=10)
    assert got == [1]
    assert cpu_s[0] < 0.2  # waiting polled, it did not spin (a spin takes the 0.5 s it waited)
    for fd in held:
        os.close(fd)


@pytest.mark.unit
def test_the_slots_are_the_machines_unless_the_environment_names_others(tmp_path, monkeypatch):
    monkeypatch.delenv(follow.SLOTS_DIR_ENV, raising=False)
    assert follow.slots_dir().name == f"dqn-evaluation-slots-{os.getuid()}"
    monkeypatch.setenv(follow.SLOTS_DIR_ENV, str(tmp_path / "mine"))
    assert follow.slots_dir() == tmp_path / "mine"


@pytest.mark.unit
def test_slots_that_cannot_be_used_leave_the_evaluation_uncapped(tmp_path, caplog):
    (tmp_path / "a-file").write_text("")
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    for folder in (tmp_path / "a-file", tmp_path / "link"):
        with follow.machine_slots(2, folder, label="x seed 0") as n:
            assert n is None  # evaluated all the same, without the cap
    assert caplog.text.count("evaluating uncapped") == 2
    assert not list((tmp_path / "real").iterdir())  # nothing written through the link


@pytest.mark.unit
def test_a_start_that_only_waits_holds_no_torch(tmp_path):
    import subprocess
    import sys

    code = "import sys, analysis.follow, analysis.__main__; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "False", out.stderr


def _cgroup(tmp_path, own: str, files: dict[str, str]):
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    (tmp_path / "self-cgroup").write_text(own)
    return tmp_path, tmp_path / "self-cgroup"


@pytest.mark.unit
@pytest.mark.parametrize(
    ("own", "files", "cores"),
    [  # a container's CPU quota caps the slots: 1.5 cores' worth of time is 2 slots
        ("0::/job\n", {"job/cpu.max": "150000 100000\n"}, 2),
        ("0::/job\n", {"job/cpu.max": "max 100000\n"}, None),
        (  # v1, the container's own folder not mounted: its root's quota
            "4:cpu,cpuacct:/docker/x\n",
            {"cpu,cpuacct/cpu.cfs_quota_us": "100000", "cpu,cpuacct/cpu.cfs_period_us": "100000"},
            1,
        ),
        ("1:cpu:/\n", {"cpu/cpu.cfs_quota_us": "-1", "cpu/cpu.cfs_period_us": "100000"}, None),
        ("0::/job\n", {}, None),  # no cpu controller there: the machine's cores
        # a slice's cap above the process's own cgroup (systemd CPUQuota=, a system container)
        (
            "0::/user.slice/session.scope\n",
            {"user.slice/cpu.max": "200000 100000", "user.slice/session.scope/cpu.max": "max 100000"},
            2,
        ),
        ("0::/a/b\n", {"a/cpu.max": "400000 100000", "a/b/cpu.max": "300000 100000"}, 3),  # the smallest
        ("1:cpu:/\n", {"cpu/cpu.cfs_quota_us": "100000", "cpu/cpu.cfs_period_us": "0"}, None),  # unreadable
    ],
)
def test_the_slot_count_honours_a_cgroup_cpu_quota(tmp_path, monkeypatch, own, files, cores):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(64)))
    root, self_cgroup = _cgroup(tmp_path, own, files)
    assert follow.machine_cores(root, self_cgroup) == (cores or 64)


@pytest.mark.unit
def test_the_slot_count_is_the_cores_this_process_may_run_on(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 64)  # the host's
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})  # a cpuset or taskset's
    root, self_cgroup = _cgroup(tmp_path, "0::/job\n", {})
    assert follow.machine_cores(root, self_cgroup) == 2
