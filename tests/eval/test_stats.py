"""Table statistics against independent references: Wilson against scipy's binomtest and a brute-force score-test
inversion, the exact McNemar / sign test against scipy's binomtest and an enumeration of every split of the
discordant pairs, the t interval against scipy's ttest_1samp."""

import itertools
import math

import numpy as np
import pytest
from scipy import stats as sps

from amc_jax.eval import stats as S
from amc_jax.typing import unchecked


@pytest.mark.parametrize("k,n", [(0, 1), (1, 1), (0, 7), (3, 7), (7, 7), (12, 48), (180, 412), (1, 1000)])
def test_wilson_matches_scipy(k, n):
    lo, hi = S.wilson_interval(k, n)
    ref = sps.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert lo == pytest.approx(ref.low, abs=1e-12) and hi == pytest.approx(ref.high, abs=1e-12)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_is_the_score_test_inversion():
    """Brute force: the interval is exactly the set of p whose score statistic |k/n - p| / sqrt(p(1-p)/n) <= z."""
    z = 1.959963984540054
    grid = np.linspace(1e-6, 1 - 1e-6, 200001)
    for k, n in ((2, 9), (5, 20), (0, 12), (30, 31)):
        keep = np.abs(k / n - grid) <= z * np.sqrt(grid * (1 - grid) / n)
        lo, hi = S.wilson_interval(k, n)
        inside = grid[keep]
        assert inside.min() == pytest.approx(lo, abs=2e-5) and inside.max() == pytest.approx(hi, abs=2e-5)
    lo90, hi90 = S.wilson_interval(5, 20, confidence=0.90)
    lo95, hi95 = S.wilson_interval(5, 20)
    assert lo95 < lo90 < 0.25 < hi90 < hi95  # a lower confidence gives a narrower interval


def test_wilson_errors_and_empty():
    assert all(math.isnan(v) for v in S.wilson_interval(0, 0))
    for k, n in ((3, 2), (-1, 4), (1.5, 4)):
        with unchecked(), pytest.raises(ValueError, match="k"):  # 1.5: the annotation would answer first
            S.wilson_interval(k, n)
    with pytest.raises(ValueError, match="confidence"):
        S.wilson_interval(1, 2, confidence=1.0)


def _enumerated_mcnemar(b, c):
    """p by enumeration: every way the b + c discordant pairs could fall (2^m equally likely under H0); the
    two-sided p sums the probability of outcomes at least as extreme as |b - c|."""
    m = b + c
    extreme = abs(b - c)
    hits = sum(1 for bits in itertools.product((0, 1), repeat=m) if abs(2 * sum(bits) - m) >= extreme)
    return hits / 2**m


@pytest.mark.parametrize("b,c", [(0, 0), (0, 1), (1, 0), (3, 3), (5, 1), (0, 9), (7, 2), (4, 10)])
def test_mcnemar_matches_scipy_and_enumeration(b, c):
    p = S.mcnemar_exact(b, c)
    if b + c == 0:
        assert p == 1.0
        return
    assert p == pytest.approx(sps.binomtest(b, b + c, 0.5).pvalue, rel=1e-12)
    assert p == pytest.approx(_enumerated_mcnemar(b, c), rel=1e-12)


def test_mcnemar_large_counts_and_errors():
    assert S.mcnemar_exact(400, 520) == pytest.approx(sps.binomtest(400, 920, 0.5).pvalue, rel=1e-9)
    assert S.mcnemar_exact(1500, 1500) == 1.0
    with pytest.raises(ValueError, match="non-negative"):
        S.mcnemar_exact(-1, 3)


def test_paired_binary_counts_discordant_pairs():
    rng = np.random.default_rng(0)
    a = rng.random(60) < 0.7
    b = rng.random(60) < 0.4
    r = S.paired_binary(a, b)
    assert r["b10"] == int(np.sum(a & ~b)) and r["b01"] == int(np.sum(~a & b))
    assert r["k_a"] == a.sum() and r["k_b"] == b.sum() and r["n"] == 60
    # the concordant pairs carry no information: adding them leaves p unchanged
    r2 = S.paired_binary(np.r_[a, [True] * 40], np.r_[b, [True] * 40])
    assert r2["p"] == r["p"] and r2["n"] == 100
    assert r["p"] == pytest.approx(sps.binomtest(r["b10"], r["b10"] + r["b01"]).pvalue)
    with pytest.raises(ValueError, match="one length"):
        S.paired_binary(a, b[:-1])


def test_sign_test_reduces_to_mcnemar_on_binary_and_drops_ties():
    a = np.array([1, 1, 0, 0, 1, 0, 1, 1], float)
    b = np.array([0, 1, 0, 1, 0, 0, 0, 1], float)
    s = S.sign_test(a, b)
    m = S.paired_binary(a.astype(bool), b.astype(bool))
    assert (s["wins"], s["losses"], s["p"]) == (m["b10"], m["b01"], m["p"])
    x = np.array([0.5, 0.25, 0.75, 0.75, 0.0])
    y = np.array([0.25, 0.25, 0.5, 1.0, 0.0])
    s = S.sign_test(x, y)
    assert (s["wins"], s["losses"], s["ties"]) == (2, 1, 2)
    assert s["p"] == pytest.approx(sps.binomtest(2, 3).pvalue)
    with pytest.raises(ValueError, match="finite"):
        S.sign_test([np.nan], [0.0])


def test_t_interval_matches_scipy():
    x = np.array([0.0, 0.25, 0.5, 0.25, 1.0])
    lo, hi = S.t_interval(x)
    ref = sps.ttest_1samp(x, 0.0).confidence_interval(0.95)
    assert lo == pytest.approx(ref.low, rel=1e-10) and hi == pytest.approx(ref.high, rel=1e-10)
    assert S.t_interval([0.4, 0.4, 0.4]) == (pytest.approx(0.4), pytest.approx(0.4))
    assert all(math.isnan(v) for v in S.t_interval([0.3]))
