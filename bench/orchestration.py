"""``python -m bench.orchestration``: the orchestration's own costs at a hundred-job scale.

- ``make status`` (``python -m jobs status``, the whole process) over 1,000 run folders: copies
  (hard links) of one real smoke run's folder, finished, each with its checkpoints;
- a sweep of N cells x 5 seeds validated and submitted to the one-node SLURM of ``make slurm-up``
  as one array (``sbatch`` counted), for N = 25, 50, 100, 200, so the growth with N shows; each
  array is cancelled at once. Skipped without ``sbatch``.

Knobs: ``BENCH_RUNS`` (1000), ``BENCH_CELLS`` ("25,50,100,200"), ``BENCH_TMP`` (a temp dir).
Prints a table and adds ``orchestration`` to ``bench/results.json``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], timeout: float = 600) -> tuple[float, subprocess.CompletedProcess]:
    t = time.perf_counter()
    out = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=timeout)
    return time.perf_counter() - t, out


def bench_status(tmp: Path, n_runs: int) -> dict[str, Any]:
    """Wall seconds of ``python -m jobs status`` over ``n_runs`` finished run folders, and of
    the same process over one (the start-up: Python, imports)."""
    from dqn_core.run_folder import RunFolder
    from dqn_core.trainer import train
    from jobs.catalogue import load_experiment

    spec = load_experiment(
        "smoke-ram", overrides=["schedule.total_steps=1000", "checkpoint.dense_until_steps=1000"]
    )
    one = tmp / "one"
    train(spec, RunFolder.of(one, spec.name, spec.seed), progress_bar=False)
    template = one / spec.name / f"seed-{spec.seed}"
    many = tmp / "many"
    for i in range(n_runs):
        dest = many / f"exp-{i // 5:04d}" / f"seed-{i % 5}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(["cp", "-al", str(template), str(dest)], check=True)
        data = json.loads((dest / "spec.json").read_text())
        data["name"], data["seed"] = dest.parent.name, i % 5
        (dest / "spec.json").unlink()  # a link shared with the template: replace, never edit
        (dest / "spec.json").write_text(json.dumps(data))
    startup_s, _ = _run([sys.executable, "-m", "jobs", "status", "--runs", str(one)])
    # the first status hashes each finished run's final checkpoint whole (and remembers it by
    # its files' stat signature); every later one only stats them
    cold_s, _ = _run([sys.executable, "-m", "jobs", "status", "--runs", str(many)])
    wall_s, out = _run([sys.executable, "-m", "jobs", "status", "--runs", str(many)])
    lines = [ln for ln in out.stdout.splitlines() if " finished " in ln]
    assert out.returncode == 0 and len(lines) == n_runs, (out.stdout[-500:], out.stderr[-500:])
    return {
        "runs": n_runs,
        "status_wall_s": wall_s,
        "status_first_wall_s": cold_s,
        "status_one_run_wall_s": startup_s,
    }


def _slurm_up() -> bool:
    if shutil.which("sbatch") is None:
        return False
    out = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    return out.returncode == 0 and any(s in out.stdout for s in ("idle", "mixed", "alloc"))


def bench_sweep_submit(tmp: Path, cells_list: list[int], seeds: int = 5) -> list[dict[str, Any]]:
    """Validation and submission of a cells x seeds sweep to SLURM, as one array: wall seconds
    of the whole ``python -m jobs submit`` process, and how many jobs squeue then lists."""
    out_rows = []
    for cells in cells_list:
        values = ",".join(f"{1e-4 * (k + 1):.6g}" for k in range(cells))
        runs = tmp / f"sweep-{cells}"
        wall_s, out = _run(
            [sys.executable, "-m", "jobs", "submit", "--exp", "smoke-ram", "--cluster", "slurm",
             "--runs", str(runs), "--results", str(tmp / "results"), "--seeds", f"0-{seeds - 1}",
             "--sweep", f"agent.learning_rate={values}", "--max-running", "1",
             "--overrides", "resources.cpus=1 resources.mem_gb=1"],
        )  # fmt: skip
        assert out.returncode == 0, (out.stdout[-800:], out.stderr[-800:])
        job = out.stdout.split(" as slurm job ")[1].split(",")[0].split()[0]
        listed = subprocess.run(["squeue", "-h", "-r", "-j", job, "-o", "%i"], capture_output=True, text=True)
        tasks = len(listed.stdout.split())
        subprocess.run(["scancel", job], check=False)
        out_rows.append(
            {
                "cells": cells,
                "runs": cells * seeds,
                "submit_wall_s": wall_s,
                "array_job": job,
                "tasks_listed": tasks,
            }
        )
    return out_rows


def main() -> int:
    n_runs = int(os.environ.get("BENCH_RUNS", "1000"))
    cells_list = [int(c) for c in os.environ.get("BENCH_CELLS", "25,50,100,200").split(",")]
    tmp = Path(os.environ.get("BENCH_TMP") or tempfile.mkdtemp(prefix="bench-orch-"))
    result: dict[str, Any] = {"status": bench_status(tmp, n_runs)}
    result["sweep_submit"] = bench_sweep_submit(tmp, cells_list) if _slurm_up() else None
    s = result["status"]
    print(f"make status over {s['runs']} run folders: {s['status_wall_s']:.2f} s "
          f"(the first time, hashing each final checkpoint: {s['status_first_wall_s']:.2f} s; "
          f"over one run: {s['status_one_run_wall_s']:.2f} s, the start-up)")  # fmt: skip
    for row in result["sweep_submit"] or []:
        print(
            f"sweep {row['cells']} cells x 5 seeds ({row['runs']} runs): "
            f"submitted in {row['submit_wall_s']:.1f} s "
            f"as one array (job {row['array_job']}, {row['tasks_listed']} tasks listed), "
            f"{row['submit_wall_s'] / row['runs'] * 1000:.1f} ms a run"
        )
    if result["sweep_submit"] is None:
        print("sweep submit: skipped (no SLURM; make slurm-up)")
    results_path = ROOT / "bench" / "results.json"
    stored = json.loads(results_path.read_text()) if results_path.exists() else {}
    stored["orchestration"] = result
    results_path.write_text(json.dumps(stored, indent=2) + "\n")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
