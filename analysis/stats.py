"""Statistics over runs (seeds), as rliable defines them (Agarwal et al., "Deep RL at the Edge
of the Statistical Precipice", NeurIPS 2021).

A score array is ``(n_runs,)`` (one task) or ``(n_runs, n_tasks)``; here the one task is
Breakout and an experiment's runs are its seeds. Every interval is a 95% percentile bootstrap
with a fixed seed: the same scores give the same interval.

- :func:`iqm`: the interquartile mean, the mean of the middle 50% of runs, as
  ``scipy.stats.trim_mean(x, 0.25)``: ``int(0.25 * n)`` runs cut from each end (so 1 to 3 runs
  keep them all, 5 runs cut one from each end).
- :func:`stratified_bootstrap_ci`: runs resampled with replacement within each task.
- :func:`probability_of_improvement`: P(X > Y) + 0.5 P(X = Y) over all pairs of runs (the
  Mann-Whitney U over ``m * n``); its CI resamples X's and Y's runs independently.
- :func:`performance_profile`: the share of runs scoring above each threshold, with a band.

Numpy only: rliable 1.2.0 pulls in arch (with statsmodels, patsy, formulaic), scipy, pandas and
seaborn for what is a hundred lines here, and its arch 7.2 does not import under the pandas 3 pip
picks (it needs pandas < 3); tests/test_stats.py checks these against rliable where it imports.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

REPS = 2000
CONFIDENCE = 0.95
MIN_RUNS_FOR_CI = 2  # one run has no spread over runs: no interval, never a zero-width one

Interval = tuple[float, float] | tuple[None, None]


def _runs(scores: object) -> np.ndarray:
    """``scores`` as a float array ``(n_runs, n_tasks)``."""
    a = np.asarray(scores, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"scores must be (n_runs,) or (n_runs, n_tasks) with runs, not shape {a.shape}")
    return a


def iqm(scores: object, axis: int | None = None) -> float | np.ndarray:
    """The 25% trimmed mean (``scipy.stats.trim_mean(scores, 0.25, axis)``); ``axis=None``
    pools every run of every task, as rliable's ``aggregate_iqm``."""
    a = np.asarray(scores, dtype=np.float64)
    if axis is None:
        a, axis = a.ravel(), 0
    a = np.sort(np.moveaxis(a, axis, -1), axis=-1)
    n = a.shape[-1]
    if n == 0:
        raise ValueError("the IQM of no runs")
    cut = int(0.25 * n)
    out = a[..., cut : n - cut].mean(axis=-1)
    return float(out) if out.ndim == 0 else out


def mean(scores: object, axis: int | None = None) -> float | np.ndarray:
    """The mean over every run of every task (``axis=None``), as rliable's mean of one task."""
    out = np.asarray(scores, dtype=np.float64).mean(axis=axis)
    return float(out) if np.ndim(out) == 0 else out


STATISTICS: dict[str, Callable[..., float | np.ndarray]] = {"iqm": iqm, "mean": mean}


def _resample(a: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """``(reps, n_runs, n_tasks)``: each task's runs drawn with replacement, task by task."""
    n, t = a.shape
    idx = rng.integers(0, n, size=(reps, n, t))
    return a[idx, np.arange(t)]


def _percentiles(boot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tail = 100 * (1 - CONFIDENCE) / 2
    return np.percentile(boot, tail, axis=0), np.percentile(boot, 100 - tail, axis=0)


def _per_rep(statistic: Callable, samples: np.ndarray) -> np.ndarray:
    """``statistic`` of each resample ``samples[r]`` (``(n_runs, n_tasks)``); iqm and mean,
    which pool runs and tasks, in one vectorised call."""
    if statistic in (iqm, mean):
        return np.asarray(statistic(samples.reshape(samples.shape[0], -1), axis=1), dtype=np.float64)
    return np.array([statistic(s) for s in samples], dtype=np.float64)


def stratified_bootstrap_ci(
    scores: object, statistic: Callable = iqm, reps: int = REPS, seed: int = 0
) -> Interval:
    """95% percentile-bootstrap CI of ``statistic`` (``iqm``, ``mean`` or any function of an
    ``(n_runs, n_tasks)`` array to a number), resampling runs with replacement within each
    task; ``(None, None)`` with fewer than 2 runs."""
    a = _runs(scores)
    if a.shape[0] < MIN_RUNS_FOR_CI:
        return None, None
    boot = _per_rep(statistic, _resample(a, reps, np.random.default_rng(seed)))
    lo, hi = _percentiles(boot)
    return float(lo), float(hi)


def _poi(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + 0.5 P(X = Y) over all pairs, per task averaged; x ``(..., m, t)``, y ``(..., n, t)``."""
    xs, ys = x[..., :, None, :], y[..., None, :, :]
    wins = (xs > ys).mean(axis=(-3, -2)) + 0.5 * (xs == ys).mean(axis=(-3, -2))
    return wins.mean(axis=-1)


def probability_of_improvement(x: object, y: object) -> float:
    """P(X > Y) + 0.5 P(X = Y) over every pair (run of X, run of Y), averaged over tasks:
    the Mann-Whitney U of X over Y divided by ``m * n``."""
    a, b = _runs(x), _runs(y)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"X has {a.shape[1]} tasks and Y {b.shape[1]}")
    return float(_poi(a, b))


def probability_of_improvement_ci(x: object, y: object, reps: int = REPS, seed: int = 0) -> Interval:
    """95% percentile-bootstrap CI of :func:`probability_of_improvement`, X's runs and Y's
    resampled independently (each within its tasks); ``(None, None)`` when either has fewer
    than 2 runs."""
    a, b = _runs(x), _runs(y)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"X has {a.shape[1]} tasks and Y {b.shape[1]}")
    if min(a.shape[0], b.shape[0]) < MIN_RUNS_FOR_CI:
        return None, None
    rng = np.random.default_rng(seed)
    xa, yb = _resample(a, reps, rng), _resample(b, reps, rng)
    chunk = max(1, 2_000_000 // (a.shape[0] * b.shape[0] * a.shape[1]))  # bounded memory
    boot = np.concatenate([_poi(xa[i : i + chunk], yb[i : i + chunk]) for i in range(0, reps, chunk)])
    lo, hi = _percentiles(boot)
    return float(lo), float(hi)


def performance_profile(
    scores: object, taus: object, reps: int = REPS, seed: int = 0
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The share of runs (of every task) scoring above each ``tau``, and its 95% bootstrap band
    (runs resampled within each task): ``(profile, low, high)``, the band ``None`` with fewer
    than 2 runs."""
    a, t = _runs(scores), np.asarray(taus, dtype=np.float64).ravel()
    profile = (a.reshape(-1)[:, None] > t).mean(axis=0)
    if a.shape[0] < MIN_RUNS_FOR_CI:
        return profile, None, None
    samples = _resample(a, reps, np.random.default_rng(seed)).reshape(reps, -1)
    boot = (samples[:, :, None] > t).mean(axis=1)  # (reps, n_taus)
    lo, hi = _percentiles(boot)
    return profile, lo, hi
