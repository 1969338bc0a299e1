"""Statistics over runs (seeds), as rliable defines them (Agarwal et al., "Deep RL at the Edge
of the Statistical Precipice", NeurIPS 2021).

A score array is ``(n_runs,)`` (one task: an experiment's seeds on its game) or one array per
game (the ``games_*`` functions: an agent's seeds on each of its games). Every interval is a
95% percentile bootstrap with a fixed seed: the same scores give the same interval.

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


# --- aggregates over games (tasks), runs per game possibly unequal ----------------------------
# rliable's aggregate metrics of human-normalised scores, with each game's runs in a list of
# its own (a game may have fewer seeds than another): the IQM and the optimality gap pool every
# run of every game; the mean and the median are of the per-game means (rliable's
# ``aggregate_mean``/``aggregate_median``: with equal runs per game the pooled mean is the same).
OPTIMALITY_GAMMA = 1.0


def _games(per_game: list[object]) -> list[np.ndarray]:
    out = [np.asarray(g, dtype=np.float64).ravel() for g in per_game]
    if not out or any(g.size == 0 for g in out):
        raise ValueError("every game needs at least one run")
    return out


def games_iqm(per_game: list[object]) -> float:
    return float(iqm(np.concatenate(_games(per_game))))


def games_mean(per_game: list[object]) -> float:
    return float(np.mean([g.mean() for g in _games(per_game)]))


def games_median(per_game: list[object]) -> float:
    return float(np.median([g.mean() for g in _games(per_game)]))


def games_optimality_gap(per_game: list[object], gamma: float = OPTIMALITY_GAMMA) -> float:
    """The mean over every run of max(gamma - score, 0): how far from human (gamma 1) runs fall."""
    pooled = np.concatenate(_games(per_game))
    return float(gamma - np.minimum(pooled, gamma).mean())


GAMES_STATISTICS: dict[str, Callable[[list[object]], float]] = {
    "iqm": games_iqm,
    "median": games_median,
    "mean": games_mean,
    "optimality_gap": games_optimality_gap,
}


def games_bootstrap_ci(
    per_game: list[object], statistic: Callable[[list[object]], float], reps: int = REPS, seed: int = 0
) -> Interval:
    """95% stratified bootstrap CI of ``statistic`` over games: each game's runs resampled with
    replacement within that game (its own number of runs); ``(None, None)`` where no game has
    2 runs (there is no spread over runs to resample)."""
    games = _games(per_game)
    if max(g.size for g in games) < MIN_RUNS_FOR_CI:
        return None, None
    rng = np.random.default_rng(seed)
    draws = [g[rng.integers(0, g.size, size=(reps, g.size))] for g in games]
    boot = np.array([statistic([d[r] for d in draws]) for r in range(reps)])
    lo, hi = _percentiles(boot)
    return float(lo), float(hi)


def games_probability_of_improvement(x: list[object], y: list[object]) -> float:
    """P(X > Y) + 0.5 P(X = Y) over pairs of runs, game by game, averaged over the games (both
    lists in the same game order)."""
    xs, ys = _games(x), _games(y)
    if len(xs) != len(ys):
        raise ValueError(f"X has {len(xs)} games and Y {len(ys)}")
    return float(np.mean([_poi(a[:, None], b[:, None]) for a, b in zip(xs, ys, strict=True)]))


def games_probability_of_improvement_ci(
    x: list[object], y: list[object], reps: int = REPS, seed: int = 0
) -> Interval:
    """Its 95% CI: X's and Y's runs resampled independently within each game; ``(None, None)``
    where either has no game with 2 runs."""
    xs, ys = _games(x), _games(y)
    if max(g.size for g in xs) < MIN_RUNS_FOR_CI or max(g.size for g in ys) < MIN_RUNS_FOR_CI:
        return None, None
    rng = np.random.default_rng(seed)
    per_game = []
    for a, b in zip(xs, ys, strict=True):
        xa = a[rng.integers(0, a.size, size=(reps, a.size))][:, :, None]
        yb = b[rng.integers(0, b.size, size=(reps, b.size))][:, :, None]
        per_game.append(_poi(xa, yb))
    lo, hi = _percentiles(np.mean(per_game, axis=0))
    return float(lo), float(hi)


def games_performance_profile(
    per_game: list[object], taus: object, reps: int = REPS, seed: int = 0
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The share of runs above each ``tau``, game by game, averaged over games (rliable's
    profile: with equal runs per game, the share of all runs), and its 95% band with each
    game's runs resampled within the game; the band ``None`` where no game has 2 runs."""
    games, t = _games(per_game), np.asarray(taus, dtype=np.float64).ravel()
    profile = np.mean([(g[:, None] > t).mean(axis=0) for g in games], axis=0)
    if max(g.size for g in games) < MIN_RUNS_FOR_CI:
        return profile, None, None
    rng = np.random.default_rng(seed)
    boot = np.mean(
        [(g[rng.integers(0, g.size, size=(reps, g.size))][:, :, None] > t).mean(axis=1) for g in games],
        axis=0,
    )
    lo, hi = _percentiles(boot)
    return profile, lo, hi
