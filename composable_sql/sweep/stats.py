"""Statistics over seeds for sweep reports: mean, interquartile mean, stratified bootstrap interval, paired difference.

The unit is a run (one seed): each value is a seed's evaluation score (already averaged over its evaluation
episodes), so the bootstrap resamples seeds, never episodes. Several tasks are strata: each resample draws every
task's seeds with replacement from that task's own seeds (``scipy.stats.bootstrap`` with one sample per task does
the same), and the statistic is taken over the pooled resampled values.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

STATISTICS = ("mean", "iqm")


def mean(x: Sequence[float]) -> float:
    x = np.asarray(x, dtype=float)
    return float(x.mean()) if x.size else float("nan")


def iqm(x: Sequence[float]) -> float:
    """Interquartile mean: the mean of the values left after cutting ``int(n / 4)`` from each end of the sorted values
    (``scipy.stats.trim_mean(x, 0.25)``)."""
    x = np.asarray(x, dtype=float)
    return float(_along(x[None, :], "iqm")[0]) if x.size else float("nan")


def _along(samples: np.ndarray, statistic: str) -> np.ndarray:
    """The statistic of each row of ``samples`` [B, n]."""
    if statistic == "mean":
        return samples.mean(axis=-1)
    if statistic == "iqm":
        n = samples.shape[-1]
        cut = int(0.25 * n)
        return np.sort(samples, axis=-1)[..., cut:n - cut].mean(axis=-1)
    raise ValueError(f"unknown statistic {statistic!r}; choose one of {', '.join(STATISTICS)}")


def bootstrap_ci(groups: Sequence[Sequence[float]], statistic: str = "mean", confidence: float = 0.95,
                 n_resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Percentile-method bootstrap interval of ``statistic`` over the pooled values, stratified by group.

    ``groups``: one sequence of per-seed values per stratum (task). One group is the plain bootstrap over seeds.
    An interval from a single seed per group is that value (there is nothing to resample).
    """
    arrays = [np.asarray(g, dtype=float) for g in groups if len(g)]
    if not arrays:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    stats = np.empty(n_resamples)
    chunk = max(1, 2_000_000 // sum(a.size for a in arrays))  # bounded memory for many seeds
    for lo in range(0, n_resamples, chunk):
        b = min(chunk, n_resamples - lo)
        parts = [a[rng.integers(0, a.size, size=(b, a.size))] for a in arrays]
        stats[lo:lo + b] = _along(np.concatenate(parts, axis=1), statistic)
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(stats, [tail, 100 - tail])
    return float(low), float(high)


def describe(groups: Sequence[Sequence[float]], confidence: float = 0.95, n_resamples: int = 10_000,
             seed: int = 0) -> dict:
    """n, mean, IQM and the bootstrap interval of the mean of the pooled values (stratified by group)."""
    pooled = np.concatenate([np.asarray(g, dtype=float) for g in groups]) if groups else np.zeros(0)
    low, high = bootstrap_ci(groups, "mean", confidence, n_resamples, seed)
    return {"n": int(pooled.size), "mean": mean(pooled), "iqm": iqm(pooled), "ci_low": low, "ci_high": high}


def paired(values: Mapping[int, float], baseline: Mapping[int, float]) -> list[float]:
    """value - baseline for every seed both have (the same seed: the same environment seeds), in seed order."""
    return [float(values[s]) - float(baseline[s]) for s in sorted(set(values) & set(baseline))]


def paired_difference(values: Sequence[Mapping[int, float]], baseline: Sequence[Mapping[int, float]],
                      confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0) -> dict:
    """The mean paired difference (seed by seed, stratified by task: one mapping seed -> value per task, in the same
    task order for both) with its bootstrap interval over the seeds."""
    diffs = [paired(v, b) for v, b in zip(values, baseline, strict=True)]
    return describe([d for d in diffs if d], confidence, n_resamples, seed)
