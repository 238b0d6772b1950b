"""``CoverageReport.lower_bound`` against scipy's exact (Clopper–Pearson) binomial interval.

``validate`` documents it as the one-sided Clopper–Pearson lower confidence bound, at level ``1 − alpha/tests``
(Bonferroni over the ``tests`` steps of both set families), of the worst step's coverage: for ``k`` of ``n``
rollouts covered, the ``L`` with ``P(Bin(n, L) >= k) = alpha/tests`` (0 for ``k = 0``). The oracle is
``scipy.stats.binomtest(k, n, alternative="greater").proportion_ci(1 − alpha/tests, method="exact").low``, which
solves the defining equation by root finding (``brentq``, absolute ``xtol`` 2e-12: rel. 1e-9 plus 4e-12 absolute);
the beta quantile ``B⁻¹(alpha/tests; k, n − k + 1)`` (the same bound in closed form, exact for tiny bounds too:
rel. 1e-9, no absolute slack); the closed form at ``k = n`` (``(alpha/tests)^(1/n)``); and the defining tail
equation itself. An off-by-one in either beta parameter, ``n + 1`` rollouts, the two-sided level, a missing
Bonferroni split or the normal approximation each fail it. About 2 s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats

from safeguard_core.analysis.coverage import CoverageReport, coverage, coverage_test


def exact_lower(k: int, n: int, level: float) -> float:
    """One-sided exact lower bound at confidence ``1 − level`` (scipy's ``binomtest``; 0 at ``k = 0``)."""
    return float(stats.binomtest(k, n, alternative="greater").proportion_ci(1.0 - level, method="exact").low)


def assert_clopper_pearson(lower: float, k: int, n: int, level: float) -> None:
    """``lower`` is the exact one-sided lower bound of ``k`` successes in ``n`` at confidence ``1 − level``: 0 at
    ``k = 0``; else scipy's ``binomtest`` bound (within its root finder's tolerance), the beta quantile, and the
    root of ``P(Bin(n, L) >= k) = level``."""
    if k == 0:
        assert lower == 0.0 == exact_lower(0, n, level)
        return
    assert lower == pytest.approx(exact_lower(k, n, level), rel=1e-9, abs=4e-12), (k, n, level, lower)
    assert lower == pytest.approx(float(stats.beta.ppf(level, k, n - k + 1)), rel=1e-9, abs=0.0), (k, n, level)
    assert 0.0 < lower < k / n or k == n
    assert stats.binom.sf(k - 1, n, lower) == pytest.approx(level, rel=1e-6), (k, n, level, lower)


@given(
    n=st.integers(1, 20_000),
    frac=st.floats(0.0, 1.0),
    alpha=st.floats(1e-6, 0.5),
    tests=st.integers(1, 60),
)
def test_coverage_test_lower_bound_is_the_exact_one_sided_bound(n, frac, alpha, tests):
    """``coverage_test``'s lower bound of the worst count ``k`` (the others at ``n``) equals the exact one-sided
    Clopper–Pearson bound at confidence ``1 − alpha/tests``, for any ``k``, ``n``, ``alpha`` and number of
    tests; and it solves its defining equation ``P(Bin(n, L) >= k) = alpha/tests``."""
    k = int(round(frac * n))
    counts = np.full(tests, n)
    counts[tests // 2] = k
    level = alpha / tests
    _, lower, worst, _ = coverage_test(counts, n, 0.9973, alpha)
    assert_clopper_pearson(lower, k, n, level)
    if k < n:
        assert worst == tests // 2


@pytest.mark.parametrize("n", [1, 2, 7, 100, 1000, 1765, 12_000])
@pytest.mark.parametrize("alpha, tests", [(1e-3, 1), (1e-3, 52), (0.05, 1), (0.05, 26), (0.3, 3)])
def test_edge_counts_none_and_all_covered(n, alpha, tests):
    """``k = 0``: the bound is 0 (nothing rules out zero coverage); ``k = n``: it is ``(alpha/tests)^(1/n)``
    (the ``L`` with ``L^n = alpha/tests``), below 1 however large ``n`` is. The normal approximation gives 1 at
    ``k = n``; an off-by-one in the beta parameters misses the closed form."""
    level = alpha / tests
    assert_clopper_pearson(coverage_test(np.full(tests, 0), n, 0.9973, alpha)[1], 0, n, level)
    full = coverage_test(np.full(tests, n), n, 0.9973, alpha)[1]
    assert full == pytest.approx(level ** (1.0 / n), rel=1e-9, abs=0.0)
    assert_clopper_pearson(full, n, n, level)
    assert full < 1.0


def test_lower_bound_at_the_rover_validation_numbers():
    """The rover's validation size: 1,765 rollouts, 52 tests, alpha 1e-3. Worst counts 1,755 (10 misses), 1,765
    (none), 1,700 and 1; the last has a bound of 1.1e-8, where ``binomtest``'s root finder is off by 1.6e-7
    relative and only the beta quantile and the closed form ``1 − (1 − level)^(1/n)`` are exact."""
    n, tests, alpha = 1765, 52, 1e-3
    level = alpha / tests
    for k in (1755, 1765, 1700, 1):
        counts = np.full(tests, n)
        counts[5] = k
        assert_clopper_pearson(coverage_test(counts, n, 0.9973, alpha)[1], k, n, level)
    one = coverage_test(np.array([1] + [n] * (tests - 1)), n, 0.9973, alpha)[1]
    assert one == pytest.approx(-math.expm1(math.log1p(-level) / n), rel=1e-12, abs=0.0)


class _Masked:
    """A stand-in ``ProbabilisticSet``: rollout ``i`` (stored in state 0) is covered at step ``t`` iff
    ``mask[i, t]`` — whatever the level (``coverage`` only asks ``contains``)."""

    def __init__(self, mask: np.ndarray) -> None:
        self.mask = mask
        self.center = np.zeros((mask.shape[1], 1))

    def contains(self, points: np.ndarray, m: float) -> np.ndarray:
        return self.mask[points[:, 0, 0].astype(int)]


@given(
    n=st.integers(1, 2500),
    T=st.integers(1, 6),
    misses=st.lists(st.floats(0.0, 0.2), min_size=12, max_size=12),
    alpha=st.floats(1e-5, 0.2),
    seed=st.integers(0, 2**32 - 1),
)
def test_coverage_report_lower_bound_end_to_end(n, T, misses, alpha, seed):
    """Through ``coverage`` (more than ``COVERAGE_CHUNK`` rollouts are counted in chunks): ``report.lower_bound``
    is the exact one-sided bound of the smallest count among the ``2·T`` steps (state and position sets), at
    confidence ``1 − alpha/(2T)``, and ``min_coverage`` is that count over ``n``."""
    rng = np.random.default_rng(seed)
    state_mask = rng.random((n, T)) >= np.array(misses[:T])
    pos_mask = rng.random((n, T)) >= np.array(misses[6 : 6 + T])
    states = np.zeros((n, T, 2))
    states[:, :, 0] = np.arange(n)[:, None]
    rep = coverage(states, _Masked(state_mask), _Masked(pos_mask), [0], 3.0, alpha=alpha)
    assert isinstance(rep, CoverageReport)
    k = int(min(state_mask.sum(axis=0).min(), pos_mask.sum(axis=0).min()))
    assert rep.min_coverage == k / n and rep.rollouts == n and rep.alpha == alpha
    assert_clopper_pearson(rep.lower_bound, k, n, alpha / (2 * T))
    assert rep.as_dict()["lower_bound"] == rep.lower_bound
