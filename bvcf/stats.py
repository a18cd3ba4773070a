"""Statistics of the evaluation: intervals, paired and rank-sum tests with Bonferroni, Cliff's delta, IQM.

Success rates get Wilson score intervals (``scipy.stats.binomtest``): a
percentile bootstrap collapses to [1, 1] at 20/20. For the same reason the
robustness ratio's interval comes from the two rates' Jeffreys posteriors,
not from a bootstrap. Continuous metrics follow
Agarwal et al., "Deep RL at the edge of the statistical precipice" (NeurIPS
2021, rliable): the interquartile mean (IQM) with a percentile bootstrap
interval. Every method meets the same seeds, so success is compared with
BVCF's by the exact McNemar test on the discordant seeds (paired), next to
the paper's two-sided Mann-Whitney U; p-values are Bonferroni-corrected over
the family of comparisons a table makes; Cliff's delta comes with Romano et
al.'s magnitude thresholds.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy import stats as sps

BOOTSTRAP_SAMPLES = 10_000
CLIFF_THRESHOLDS = ((0.147, "negligible"), (0.33, "small"), (0.474, "medium"))


def wilson_interval(successes: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate (NaN, NaN for no trials)."""
    if trials <= 0:
        return (float("nan"), float("nan"))
    ci = sps.binomtest(int(successes), int(trials)).proportion_ci(confidence_level=level, method="wilson")
    return float(ci.low), float(ci.high)


def ratio_interval(successes_a: int, trials_a: int, successes_b: int, trials_b: int, level: float = 0.95,
                   samples: int = BOOTSTRAP_SAMPLES, seed: int = 0) -> tuple[float, float, float]:
    """Rate a / rate b with an equal-tailed interval of the ratio of the two rates' Jeffreys posteriors,
    Beta(s + 1/2, n - s + 1/2) each, drawn by Monte Carlo. A binomial bootstrap would collapse to a point
    when a rate is 0 or 1 (no success in a hundred over one would read [0, 0]). NaNs where either has no
    trials or b has no success."""
    if trials_a <= 0 or trials_b <= 0 or successes_b <= 0:
        return (float("nan"), float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    a = rng.beta(successes_a + 0.5, trials_a - successes_a + 0.5, samples)
    b = rng.beta(successes_b + 0.5, trials_b - successes_b + 0.5, samples)
    tail = (1 - level) / 2 * 100
    ratio = (successes_a / trials_a) / (successes_b / trials_b)
    return float(ratio), *(float(x) for x in np.percentile(a / b, [tail, 100 - tail]))


def mcnemar_exact_p(a: Sequence[bool], b: Sequence[bool]) -> float:
    """Two-sided exact McNemar p-value of paired binary outcomes (the same seeds): the binomial test of the
    seeds where only ``a`` succeeded against those where only ``b`` did, at 1/2 (1.0 with none discordant)."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"McNemar needs paired outcomes, got {a.shape} and {b.shape}")
    only_a, only_b = int((a & ~b).sum()), int((~a & b).sum())
    if only_a + only_b == 0:
        return 1.0
    return float(sps.binomtest(only_a, only_a + only_b, 0.5).pvalue)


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


def runs_bootstrap_ci(runs: Sequence[Sequence[bool]], level: float = 0.95, samples: int = BOOTSTRAP_SAMPLES,
                      seed: int = 0) -> tuple[float, float]:
    """Two-stage (hierarchical) percentile bootstrap interval of the mean success rate over training runs:
    runs are drawn with replacement, then each drawn run's trials, so that the interval holds the spread
    between training runs as well as the binomial noise of each run's trials (NaNs for no runs)."""
    runs = [np.asarray(r, dtype=np.float64) for r in runs if len(r)]
    if not runs:
        return (float("nan"), float("nan"))
    trials = np.array([len(r) for r in runs])
    rates = np.array([r.mean() for r in runs])
    rng = np.random.default_rng(seed)
    picked = rng.integers(0, len(runs), size=(samples, len(runs)))
    # redrawing a run's trials with replacement is a binomial draw at its own rate
    draws = (rng.binomial(trials[picked], rates[picked]) / trials[picked]).mean(1)
    tail = (1 - level) / 2 * 100
    return float(np.percentile(draws, tail)), float(np.percentile(draws, 100 - tail))
