"""Statistics of the evaluation: bootstrap intervals, rank-sum tests with Bonferroni, Cliff's delta, IQM.

Following Agarwal et al., "Deep RL at the edge of the statistical precipice"
(NeurIPS 2021, rliable): percentile bootstrap confidence intervals (of the
mean per cell; stratified by task for aggregates) and the interquartile mean
(IQM) for continuous metrics. Methods are compared with BVCF by the
two-sided Mann-Whitney U (Wilcoxon rank-sum) test of ``scipy.stats``, the
p-values Bonferroni-corrected for the number of comparisons, and by Cliff's
delta with Romano et al.'s magnitude thresholds.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy import stats as sps

BOOTSTRAP_SAMPLES = 10_000
CLIFF_THRESHOLDS = ((0.147, "negligible"), (0.33, "small"), (0.474, "medium"))


def bootstrap_ci(values: Sequence[float], statistic=np.mean, level: float = 0.95, samples: int = BOOTSTRAP_SAMPLES,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic`` over ``values``."""
    x = np.asarray(values, dtype=np.float64)
    x = x[~np.isnan(x)]
    if len(x) == 0:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    draws = statistic(x[rng.integers(0, len(x), size=(samples, len(x)))], axis=1)
    tail = (1 - level) / 2 * 100
    return float(np.percentile(draws, tail)), float(np.percentile(draws, 100 - tail))


def iqm(values: Sequence[float], axis=None) -> np.ndarray:
    """Interquartile mean: the mean of the middle 50% (scipy's 25% trimmed mean)."""
    return sps.trim_mean(np.asarray(values, dtype=np.float64), 0.25, axis=axis)


def stratified_bootstrap_ci(groups: Sequence[Sequence[float]], statistic=iqm, level: float = 0.95,
                            samples: int = 2_000, seed: int = 0) -> tuple[float, float]:
    """Bootstrap interval of ``statistic`` over the union of ``groups``, each resampled within itself
    (strata: tasks), as rliable does for aggregates."""
    groups = [np.asarray(g, dtype=np.float64)[~np.isnan(np.asarray(g, dtype=np.float64))] for g in groups]
    groups = [g for g in groups if len(g)]
    if not groups:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    draws = np.empty(samples)
    for k in range(samples):
        draws[k] = statistic(np.concatenate([g[rng.integers(0, len(g), len(g))] for g in groups]))
    tail = (1 - level) / 2 * 100
    return float(np.percentile(draws, tail)), float(np.percentile(draws, 100 - tail))


def rank_sum_p(a: Sequence[float], b: Sequence[float]) -> float:
    """Two-sided Mann-Whitney U p-value of ``a`` vs ``b`` (1.0 when either is empty or all values tie)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    a, b = a[~np.isnan(a)], b[~np.isnan(b)]
    if len(a) == 0 or len(b) == 0 or np.unique(np.concatenate([a, b])).size == 1:
        return 1.0
    return float(sps.mannwhitneyu(a, b, alternative="two-sided").pvalue)


def bonferroni(p_values: Sequence[float]) -> list[float]:
    """Each p-value times the number of comparisons, capped at 1."""
    m = len(p_values)
    return [min(1.0, p * m) for p in p_values]


def cliffs_delta(a: Sequence[float], b: Sequence[float]) -> float:
    """P(a > b) - P(a < b) over all pairs, in [-1, 1]."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    a, b = a[~np.isnan(a)], b[~np.isnan(b)]
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    diff = a[:, None] - b[None, :]
    return float((np.sign(diff)).mean())


def cliffs_magnitude(delta: float) -> str:
    """negligible < 0.147 <= small < 0.33 <= medium < 0.474 <= large, on |delta|."""
    if np.isnan(delta):
        return "n/a"
    for threshold, label in CLIFF_THRESHOLDS:
        if abs(delta) < threshold:
            return label
    return "large"
