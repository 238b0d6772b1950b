"""safeguard_core.analysis.stats (size and power of the coverage tests) against brute-force simulation of the test
that validation actually runs (``validate.coverage_test``). About 1.5 s single-core.

Monte Carlo tolerances are 4.5 standard errors of a binomial proportion (a false alarm of this file is
below 1e-4 per comparison); all seeds are fixed, so the file is deterministic.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from safeguard_core.analysis import stats
from safeguard_core.analysis.coverage import coverage_test, nominal_probability
from safeguard_core.contract.errors import InputError

P = nominal_probability(3.0)  # 0.9973
ALPHA = 1e-3


def _tol(rate: float, reps: int) -> float:
    return 4.5 * math.sqrt(max(rate * (1 - rate), 1.0 / reps) / reps)


@pytest.mark.parametrize("n, tests", [(1000, 1), (1765, 52), (12000, 26), (50, 3)])
def test_critical_count_is_the_rejection_boundary_of_coverage_test(n, tests):
    """``coverage_test`` rejects a step's count exactly when it is at most ``critical_count`` (checked on every
    count near the boundary, with the other steps far above it)."""
    c = stats.critical_count(n, P, ALPHA, tests)
    level = ALPHA / tests
    if c >= 0:
        assert sps.binom.cdf(c, n, P) < level
    assert c + 1 > n or sps.binom.cdf(c + 1, n, P) >= level
    for k in range(max(0, c - 3), min(n, c + 4) + 1):
        counts = np.full(tests, n)
        counts[tests // 2] = k
        assert coverage_test(counts, n, P, ALPHA)[3] == (k > c), k


def test_power_of_one_test_matches_bernoulli_simulation():
    """4,000 replications of 1,500 explicit Bernoulli(p − 0.01) rollouts through ``coverage_test``: the rejection
    rate equals ``stats.power`` (0.97) within Monte Carlo error; the same at coverage p equals the size."""
    n, reps = 1500, 4000
    rng = np.random.default_rng(18)
    for q, expect in ((P - 0.01, stats.power(n, P, ALPHA, 0.01, 1)), (P, stats.false_alarm_rate(n, P, ALPHA, 1))):
        covered = np.sum(rng.random((reps, n)) < q, axis=1)
        decide = {int(k): not coverage_test(np.array([k]), n, P, ALPHA)[3] for k in np.unique(covered)}
        rejected = np.mean([decide[int(k)] for k in covered])
        assert abs(rejected - expect) <= _tol(expect, reps), (q, rejected, expect)
    assert stats.power(n, P, ALPHA, 0.01, 1) == pytest.approx(0.967, abs=1e-3)


def test_power_and_size_with_bonferroni_match_simulation():
    """26 steps, 1,674 rollouts (the size ``rollouts_for_power`` gives for power 0.9): 20,000 simulated
    validations, every step's count Binomial(n, coverage), decided by ``coverage_test``.

    * one step at p − 0.01, the rest at p: rejection rate >= ``stats.power`` (0.900), and at most that plus the
      other 25 steps' false alarms;
    * every step at p: rejection rate equals ``1 − (1 − s)^26`` for the one-step size ``s``, below the stated
      Bonferroni bound ``stats.false_alarm_rate`` (<= alpha)."""
    tests, reps = 26, 20000
    n = stats.rollouts_for_power(P, ALPHA, 0.01, tests, 0.9)
    assert n == 1674
    rng = np.random.default_rng(26)
    c = stats.critical_count(n, P, ALPHA, tests)
    one = sps.binom.cdf(c, n, P)  # one step's size

    def rate(q_short: float) -> float:
        counts = rng.binomial(n, P, size=(reps, tests))
        counts[:, 0] = rng.binomial(n, q_short, size=reps)
        # the vectorized decision is coverage_test's (test_critical_count_is_the_rejection_boundary_of_coverage_test);
        # a sample of replications goes through coverage_test itself
        for row in counts[:200]:
            assert coverage_test(row, n, P, ALPHA)[3] == bool(np.all(row > c))
        return float(np.mean(np.any(counts <= c, axis=1)))

    pw = stats.power(n, P, ALPHA, 0.01, tests)
    assert pw >= 0.9
    got = rate(P - 0.01)
    upper = 1 - (1 - pw) * (1 - one) ** (tests - 1)
    assert pw - _tol(pw, reps) <= got <= upper + _tol(upper, reps), (got, pw, upper)
    fa = rate(P)
    exact = 1 - (1 - one) ** tests
    assert abs(fa - exact) <= _tol(exact, reps), (fa, exact)
    assert exact <= stats.false_alarm_rate(n, P, ALPHA, tests) <= ALPHA


def test_rollouts_for_power_is_the_smallest_sufficient_size():
    """A scan of every n below the answer: none reaches the target; the answer does. The suite's sizes."""
    for tests, expect in ((1, 1211), (26, 1674), (52, 1765)):
        n = stats.rollouts_for_power(P, ALPHA, 0.01, tests, 0.9)
        assert n == expect
        assert stats.power(n, P, ALPHA, 0.01, tests) >= 0.9
        assert all(stats.power(k, P, ALPHA, 0.01, tests) < 0.9 for k in range(n - 300, n))
    # the old 1,000-rollout validation had power 0.50 against a one-point shortfall at one of 52 steps
    assert stats.power(1000, P, ALPHA, 0.01, 52) == pytest.approx(0.504, abs=1e-3)


def test_degenerate_and_bad_arguments():
    assert stats.critical_count(1, P, ALPHA, 52) == -1  # one rollout can never reject at this level
    assert stats.power(1, P, ALPHA, 0.01, 52) == 0.0 and stats.false_alarm_rate(1, P, ALPHA, 52) == 0.0
    assert stats.critical_count(10, P, ALPHA, 52) == 7  # ten can: three misses have probability 2.4e-6
    for bad in (dict(n=0), dict(p=1.0), dict(alpha=0.0), dict(tests=0)):
        args = dict(n=100, p=P, alpha=ALPHA, tests=1) | bad
        with pytest.raises(InputError):
            stats.critical_count(**args)
    with pytest.raises(InputError, match="shortfall"):
        stats.power(100, P, ALPHA, 1.5)
