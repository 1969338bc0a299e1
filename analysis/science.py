"""One name, one science: results of runs trained under different specs are never pooled.

Every table row carries ``spec_digest`` (the digest of the run's env, agent, replay, schedule and
checkpoint sections). An experiment name whose seeds carry different digests (a seed resubmitted
with other OVERRIDES into another RUNS, two results roots merged) is refused by everything that
averages seeds: compare, the curves, the improvement table, publish.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa

from analysis import tables

UNKNOWN = "(unknown: evaluated before rows carried spec_digest)"


class MixedScience(LookupError):
    """An experiment's rows come from runs of different science."""


def refuse_mixed(summary: pa.Table, experiments: list[str], results_root: Path | None = None) -> None:
    """MixedScience naming the seeds of each digest and the fields that differ, for the first
    experiment of ``experiments`` whose seeds were trained under more than one science. A seed
    evaluated before digests existed counts as its own science once there are two seeds."""
    if not summary.num_rows:
        return
    cols = summary.select(["experiment", "seed", "spec_digest"]).to_pylist()
    for exp in experiments:
        by_seed: dict[int, set[str | None]] = {}
        for r in cols:
            if r["experiment"] == exp:
                by_seed.setdefault(r["seed"], set()).add(r["spec_digest"])
        digests: dict[str | None, list[int]] = {}
        for seed, found in sorted(by_seed.items()):
            known = found - {None}
            if len(known) > 1:  # one seed, two sciences: a results root holding two run folders
                raise MixedScience(
                    f"{exp} seed {seed}: rows of {len(known)} different specs "
                    f"({', '.join(sorted(known))}); evaluate each run into its own RESULTS"
                )
            digests.setdefault(next(iter(known), None), []).append(seed)
        if len(digests) <= 1:
            continue
        groups = "; ".join(
            f"seeds {', '.join(map(str, seeds))}: {d or UNKNOWN}" for d, seeds in digests.items()
        )
        differ = _differing_fields(results_root, exp, digests) if results_root else []
        raise MixedScience(
            f"{exp}: its seeds were trained under different specs and are not pooled ({groups})"
            + (f"; the fields that differ: {', '.join(differ)}" if differ else "")
            + "; give each spec its own experiment name (a sweep names its variants) or evaluate "
            "them into separate RESULTS"
        )


def _differing_fields(results_root: Path, exp: str, digests: dict[str | None, list[int]]) -> list[str]:
    """The dotted fields where the stored sciences of the groups differ (from the files'
    metadata; a group without it is skipped)."""
    sciences = []
    for seeds in digests.values():
        part = tables.partition_dir(results_root, "summary", exp, seeds[0])
        for path in sorted(part.glob("ckpt-*.parquet")):
            try:
                science = tables.science_of_file(path)
            except (OSError, ValueError, pa.ArrowException):
                continue
            if science is not None:
                sciences.append(_flat(science))
                break
    if len(sciences) < 2:
        return []
    keys = set().union(*sciences)
    return sorted(
        f"{k} ({' vs '.join(json.dumps(s.get(k, 'default')) for s in sciences)})"
        for k in keys
        if len({json.dumps(s.get(k, "default")) for s in sciences}) > 1
    )


def _flat(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
