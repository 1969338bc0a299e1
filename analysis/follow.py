"""``python -m analysis follow``: evaluate one run's checkpoints as training commits them.

Started by the job layer after each committed checkpoint (``jobs/follow.py``), in a process or
job of its own. One evaluation per run at a time (``flock`` on the run folder's
``.evaluation.lock``) and at most one waiting behind it: a start finds either nothing
running (it runs), or one running and none waiting (it waits, and then evaluates whatever is
pending), or one waiting (it exits: the waiter will see its checkpoint). Tables appear
whole (``tables.write_once``), so a kill at any instant leaves no partial table; the next start
evaluates what the killed one did not finish.

Locally (``--machine-slots``) the evaluations of a user's runs on the machine share one slot
per core (:func:`machine_slots`): a sweep's or a search's runs each start an evaluation, and
dozens of them at once thrash (a load of 80 seen on two cores, far slower than one after
another). Each checkpoint's evaluation waits for a slot without using the CPU and takes every
slot free then, as many as it can use (one on CUDA), one worker each. On SLURM the cluster
gives each evaluation job its cores.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import math
import os
import stat
import tempfile
import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from analysis import tables
from analysis.protocol import Protocol
from dqn_core import checkpoint as ck
from dqn_core.metrics import atomic_write_text
from dqn_core.run_folder import RunBusy, RunFolder

log = logging.getLogger(__name__)


@dataclass
class FollowReport:
    """What one follow did, over all its passes: each checkpoint never evaluable is counted
    (``skipped_bad``) and named (``unevaluable``) once, and ``set_aside`` says, by folder name,
    what became of each one that fails verification. (Not analyze's report, whose module
    imports torch: a start that only waits should not hold torch's memory.)"""

    evaluated: int = 0
    episodes: int = 0
    skipped_bad: int = 0
    unevaluable: dict[Path, str] = field(default_factory=dict)
    set_aside: dict[str, str] = field(default_factory=dict)


def pending_steps(run: RunFolder, results: Path, protocol: Protocol, skip: Collection[str] = ()) -> list[int]:
    """Committed checkpoints of ``run`` with no summary row under ``protocol`` yet (but the
    folders named in ``skip``: found never evaluable by an earlier pass)."""
    part = tables.partition_dir(results, "summary", run.experiment, run.seed or 0)
    out = []
    for d in ck.committed_dirs(run.checkpoints):
        step = ck.step_of_name(d)
        if step is None or not (d / ck.MANIFEST).exists() or d.name in skip:
            continue
        if not (part / tables.file_name(step, protocol.protocol_id)).exists():
            out.append(step)
    return sorted(out)


SLOTS_DIR_ENV = "DQN_EVALUATION_SLOTS_DIR"  # where the slots are (tests give their own)
SLOT_POLL_S = 1.0


def slots_dir() -> Path:
    """The user's evaluation slots on this machine: one lock file per slot, shared by every
    run root (a folder of the user's own, mode 0700)."""
    given = os.environ.get(SLOTS_DIR_ENV)
    return Path(given) if given else Path(tempfile.gettempdir()) / f"dqn-evaluation-slots-{os.getuid()}"


def machine_cores(cgroup_root: Path = Path("/sys/fs/cgroup"), own: Path = Path("/proc/self/cgroup")) -> int:
    """How many cores this machine lets the user's evaluations use: the cores this process may
    run on (a cpuset or taskset pins fewer than the host has), fewer still where a cgroup CPU
    quota caps it or any cgroup above it (v2 ``cpu.max``, v1 ``cpu.cfs_quota_us``), so a
    container with a 2-core quota on a 64-core host does not start 64 evaluations."""
    cores = len(os.sched_getaffinity(0))
    quota = _cgroup_quota(cgroup_root, own)
    return max(1, min(cores, math.ceil(quota))) if quota else cores


def _cgroup_quota(root: Path, own: Path) -> float | None:
    """The smallest CPU quota, in cores, of the process's cgroup and those above it (a systemd
    slice's or a system container's cap sits above the process's own); None where none caps."""
    quotas: list[float] = []
    try:
        for line in own.read_text().splitlines():
            hierarchy, controllers, path = line.split(":", 2)
            v2 = hierarchy == "0" and not controllers
            if not v2 and "cpu" not in controllers.split(","):
                continue
            base = root if v2 else root / controllers
            mine = base / path.lstrip("/")
            # up to the hierarchy's root (a container sees its own cgroup as the root)
            for folder in [mine, *(p for p in mine.parents if p == base or base in p.parents)]:
                quota = _quota_in(folder, v2)
                if quota is not None:
                    quotas.append(quota)
    except (OSError, ValueError, ZeroDivisionError):
        pass  # no cgroup, or a layout not known here: what was read, or the machine's cores
    return min(quotas) if quotas else None


def _quota_in(folder: Path, v2: bool) -> float | None:
    """One cgroup's CPU quota in cores: v2 ``cpu.max`` ("max 100000" or "200000 100000"), v1
    ``cpu.cfs_quota_us`` over ``cpu.cfs_period_us`` (-1: not capped); None where it has none."""
    if not (folder / ("cpu.max" if v2 else "cpu.cfs_quota_us")).exists():
        return None
    if v2:
        quota, period = (folder / "cpu.max").read_text().split()
    else:
        quota, period = ((folder / f).read_text().strip() for f in ("cpu.cfs_quota_us", "cpu.cfs_period_us"))
    return None if quota == "max" or int(quota) <= 0 else int(quota) / int(period)


@contextlib.contextmanager
def machine_slots(
    count: int, folder: Path | None = None, label: str = "", most: int | None = None
) -> Iterator[int | None]:
    """Hold at least one of the machine's ``count`` evaluation slots (``flock`` on
    ``slot-<i>.lock``; a killed holder's lock goes with it), and then every other slot free, up
    to ``most`` (an evaluation that cannot use more, one on CUDA): yields how many are held
    (the workers to use). Waiters line up on ``queue.lock`` in the
    kernel, so only the first polls (once a second) and none spins. Slots that cannot be
    used (a folder not the user's, a file system without locks) are warned about once and the
    evaluation runs uncapped (yields None): a cap must never stop an evaluation."""
    folder = folder or slots_dir()
    try:
        held = _take_slots(count, folder, label, count if most is None else max(1, most))
    except OSError as e:
        log.warning("%s: the evaluation slots in %s are unusable (%s): evaluating uncapped", label, folder, e)
        yield None
        return
    try:
        yield len(held)
    finally:
        for fd in held:
            os.close(fd)  # releases its lock


def _take_slots(count: int, folder: Path, label: str, most: int) -> list[int]:
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = os.lstat(folder)
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid():
        raise PermissionError(f"{folder} is not a folder of this user's")
    flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW
    held: list[int] = []
    queue = os.open(folder / "queue.lock", flags, 0o600)
    try:
        fcntl.flock(queue, fcntl.LOCK_EX)  # the first waiter in line
        said = False
        while True:
            for i in range(count):
                if len(held) == most:
                    break
                fd = os.open(folder / f"slot-{i}.lock", flags, 0o600)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    held.append(fd)
                except BlockingIOError:
                    os.close(fd)
            if held:
                return held
            if not said:
                log.info("%s: the machine's %d evaluation slots are busy; waiting for one", label, count)
                said = True
            time.sleep(SLOT_POLL_S)
    except BaseException:
        for fd in held:
            os.close(fd)
        raise
    finally:
        os.close(queue)  # the next in line polls now


Slot = Callable[[int], contextlib.AbstractContextManager[int | None]]  # most usable -> held


def _checkpoint_slots(count: int, label: str) -> Slot:
    """Each checkpoint's evaluation inside :func:`machine_slots` (taken again for each one, so
    a run with a backlog does not keep the slots from the others), holding at most the slots
    it can use, its torch threads as many as the slots held (the evaluation in this process
    when one is)."""

    @contextlib.contextmanager
    def slot(most: int) -> Iterator[int | None]:
        with machine_slots(count, label=label, most=most) as held:
            if held is not None:
                import torch

                torch.set_num_threads(held)
            yield held

    return slot


def follow(
    runs_root: Path,
    results: Path,
    experiment: str,
    seed: int,
    protocol: Protocol,
    machine_slots_count: int = 0,
) -> FollowReport | None:
    """Evaluate every pending checkpoint of one run; None when this start was not needed.

    Two locks: one evaluation runs (``.evaluation.lock``) and at most one waits behind it
    (``.evaluation.lock.next``). A start that finds a waiter exits at once: the waiter runs
    after the runner and sees every checkpoint committed meanwhile. A runner killed mid-way
    (kill -9, pre-emption) lets the waiter in, which evaluates what the runner left.
    ``machine_slots_count`` > 0: each checkpoint's evaluation waits for :func:`machine_slots`."""
    run = RunFolder.of(runs_root, experiment, seed)
    wait_fd = os.open(run.evaluation_wait_lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(wait_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info(
                "%s seed %d: an evaluation already waits to follow this run; it takes these", experiment, seed
            )
            return None
        run_fd = os.open(run.evaluation_lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(run_fd, fcntl.LOCK_EX)  # behind the one running, if any
            os.close(wait_fd)  # the next start may wait now
            wait_fd = -1
            slot = None
            if machine_slots_count > 0:
                slot = _checkpoint_slots(machine_slots_count, f"{experiment} seed {seed}")
            return _evaluate_pending(run, runs_root, results, protocol, slot)
        finally:
            os.close(run_fd)  # releases the lock
    finally:
        if wait_fd >= 0:
            os.close(wait_fd)


def _evaluate_pending(
    run: RunFolder,
    runs_root: Path,
    results: Path,
    protocol: Protocol,
    slot: Slot | None = None,
) -> FollowReport:
    from analysis.analyze import analyze  # torch: only once there is something to evaluate

    total = FollowReport()
    while pending := pending_steps(run, results, protocol, skip={d.name for d in total.unevaluable}):
        log.info("%s seed %s: evaluating steps %s", run.experiment, run.seed, pending)
        report = analyze(runs_root, results, run.experiment, run.seed, protocol, slot=slot)
        total.evaluated += report.evaluated
        total.episodes += report.episodes
        total.unevaluable.update(report.unevaluable)  # one checkpoint, counted once over passes
        if report.evaluated == 0:  # nothing new evaluable: the next start tries again
            break
    corrupt = [d for d, why in total.unevaluable.items() if why.startswith(FAILS_VERIFICATION)]
    total.set_aside = set_aside(run, corrupt)
    kept = [d for d in corrupt if total.set_aside.get(d.name) == ck.WEIGHTS_KEPT]
    if kept:  # whole again as weights (only their replay was bad): evaluated now, not waiting
        for d in kept:
            total.unevaluable.pop(d, None)
        report = analyze(runs_root, results, run.experiment, run.seed, protocol, slot=slot)
        total.evaluated += report.evaluated
        total.episodes += report.episodes
        total.unevaluable.update(report.unevaluable)
    total.skipped_bad = len(total.unevaluable)
    return total


FAILS_VERIFICATION = "fails verification"  # how analysis.analyze.evaluable names a corrupt one


def set_aside(run: RunFolder, corrupt: list[Path]) -> dict[str, str]:
    """Move each of ``corrupt`` (checkpoint folders that failed verification) aside as
    ``corrupt-step-...`` (never deleted), as the trainer does with one it meets, so that none
    waits for evaluation for good: one off the checkpoint schedule (a budget's, a stop's) is
    never written again at its step. Only while no attempt holds the run folder (its lock), and
    each verified again under that lock: nothing writes or prunes checkpoints meanwhile. While
    an attempt holds it they are recorded instead (``.unverifiable.json``, with their files'
    stat signature), which ``jobs.follow.waiting`` does not count. Returns what became of each."""
    from jobs.follow import checkpoint_signature, read_unverifiable

    out: dict[str, str] = {}
    corrupt = [d for d in corrupt if d.is_dir()]
    if not corrupt:
        return out
    record = read_unverifiable(run)
    before = dict(record)
    try:
        with run.exclusive():
            for folder in corrupt:
                try:
                    ck.verify(folder)
                    continue  # whole now (rewritten since): evaluated by the next start
                except ck.CheckpointError:
                    pass
                out[folder.name] = ck.set_aside_corrupt(folder)  # weights kept where only its replay is bad
                record.pop(folder.name, None)
    except RunBusy:
        for folder in corrupt:
            record[folder.name] = checkpoint_signature(folder)
            out[folder.name] = (
                "a training attempt holds the run, so it stays (not counted as waiting); the next "
                "evaluation with the run free moves it aside"
            )
    live = {name: sig for name, sig in record.items() if (run.checkpoints / name).is_dir()}
    try:
        if live:
            if live != before:
                atomic_write_text(run.unverifiable_path, json.dumps(live) + "\n")
        else:
            run.unverifiable_path.unlink(missing_ok=True)
    except OSError as e:  # a read-only run folder: they wait, as before
        log.warning("%s not written: %s", run.unverifiable_path, e)
    return out
