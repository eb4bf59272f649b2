"""Statistics of the evaluation tables: 95% Wilson intervals, the exact paired McNemar test, the exact sign test and a
Student-t interval for a mean.

Every table counts n in independent units (interventions, reversal pairs, trials, examples), gives a 95% interval
for each proportion, and compares two policies on the SAME units with an exact paired test:
  wilson_interval  score interval of a binomial proportion k / n (Wilson 1927): the p with |k/n - p| <= z sigma(p);
  mcnemar_exact    two-sided exact McNemar test: under H0 the b + c discordant pairs split Binomial(b + c, 1/2);
                   p = min(1, 2 P[X <= min(b, c)]);
  sign_test        the same test for paired numbers: pairs where one side is strictly larger are the discordant
                   ones, ties drop out (for 0/1 outcomes it is McNemar's test exactly);
  t_interval       mean +- t_{n-1} s / sqrt(n) (closed-loop progress is a bounded score per trial, not a 0/1).
Wilson and the binomial tests use the standard library only (`math.comb`, `statistics.NormalDist`); the tests check
them against scipy (`scipy.stats.binomtest`) and brute-force enumeration, and the t interval (scipy's t quantile)
against `scipy.stats.ttest_1samp(...).confidence_interval`.

Axis legend: N paired units.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from statistics import NormalDist

import numpy as np
from scipy.stats import t as student_t

__all__ = ["mcnemar_exact", "paired_binary", "sign_test", "t_interval", "wilson_interval"]


Count = int | np.integer  # a count: Python or numpy integer (validated by _count)


def _z(confidence: float) -> float:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    return NormalDist().inv_cdf(0.5 + confidence / 2.0)


def _count(k, n) -> tuple[int, int]:
    if int(k) != k or int(n) != n:
        raise ValueError(f"counts must be integers, got k={k!r}, n={n!r}")
    k, n = int(k), int(n)
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    return k, n


def wilson_interval(k: Count, n: Count, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval (lower, upper) of a proportion k / n, in [0, 1]; (nan, nan) for n = 0."""
    k, n = _count(k, n)
    if n == 0:
        return (math.nan, math.nan)
    z = _z(confidence)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # exact ends: k = 0 gives lower 0, k = n upper 1 (the formula reaches them only up to rounding)
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return (lo, hi)


def _binom_cdf_half(x: int, m: int) -> float:
    """P[X <= x] for X ~ Binomial(m, 1/2): an exact integer sum, divided once (Python rounds int / int correctly)."""
    return sum(math.comb(m, i) for i in range(x + 1)) / 2**m


def mcnemar_exact(b: Count, c: Count) -> float:
    """Two-sided exact McNemar p-value from the discordant counts b (A right, B wrong) and c (A wrong, B right)."""
    if int(b) != b or int(c) != c or b < 0 or c < 0:
        raise ValueError(f"discordant counts must be non-negative integers, got b={b!r}, c={c!r}")
    b, c = int(b), int(c)
    m = b + c
    if m == 0:
        return 1.0
    return min(1.0, 2.0 * _binom_cdf_half(min(b, c), m))


def paired_binary(a: Sequence[bool] | np.ndarray, b: Sequence[bool] | np.ndarray) -> dict:
    """Exact McNemar test of two policies' 0/1 outcomes on the same units (a[i] and b[i] are one unit).

    Returns n, the successes of each, the discordant counts (b10: a right and b wrong, b01: the reverse) and p."""
    x, y = np.asarray(a, bool), np.asarray(b, bool)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"paired outcomes must be two 1-D arrays of one length, got {x.shape} and {y.shape}")
    b10, b01 = int(np.sum(x & ~y)), int(np.sum(~x & y))
    return {"n": int(len(x)), "k_a": int(x.sum()), "k_b": int(y.sum()), "b10": b10, "b01": b01,
            "p": mcnemar_exact(b10, b01)}  # fmt: skip


def sign_test(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> dict:
    """Exact two-sided sign test of paired numbers: wins (a > b), losses (a < b), ties, p (ties dropped)."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"paired values must be two 1-D arrays of one length, got {x.shape} and {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("paired values must be finite")
    wins, losses = int(np.sum(x > y)), int(np.sum(x < y))
    return {"n": int(len(x)), "wins": wins, "losses": losses, "ties": int(len(x)) - wins - losses,
            "p": mcnemar_exact(wins, losses)}  # fmt: skip


def t_interval(values: Sequence[float] | np.ndarray, confidence: float = 0.95) -> tuple[float, float]:
    """Student-t interval of the mean of independent values; (nan, nan) below 2 values, (m, m) with zero spread."""
    x = np.asarray(values, np.float64)
    if x.ndim != 1 or not np.all(np.isfinite(x)):
        raise ValueError(f"values must be a finite 1-D array, got shape {x.shape}")
    _z(confidence)
    n = len(x)
    if n < 2:
        return (math.nan, math.nan)
    m, s = float(x.mean()), float(x.std(ddof=1))
    half = float(student_t.ppf(0.5 + confidence / 2.0, n - 1)) * s / math.sqrt(n)
    return (m - half, m + half)
