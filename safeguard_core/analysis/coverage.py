"""Soundness validation: per-step Monte Carlo coverage of the m-level state and position sets.

A reach set at level m claims ``P(x_k ∈ X_k^{mσ}) >= p = erf(m/√2)`` at every step. With ``N`` independent
rollouts the number of covered rollouts at a step is ``Binomial(N, q_k)``; we test ``H0: q_k >= p`` one-sided
at every step of both set families and reject when any p-value ``P(Bin(N, p) <= count)`` falls below
``alpha / tests`` (Bonferroni). The false-alarm rate of one validation is therefore at most ``alpha``
(less in practice: the steps are positively correlated). ``lower_bound`` is the one-sided Clopper–Pearson
lower confidence bound (level ``1 − alpha/tests``) of the worst step's coverage.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import erf, erfc, sqrt
from typing import Any

import numpy as np
from scipy import stats

from ..contract.kinds import ProbabilisticSet, wrap_angle


@dataclass(frozen=True)
class CoverageReport:
    """Result of one coverage validation (JSON-ready via ``as_dict``)."""

    state_coverage: np.ndarray  # (T,)
    position_coverage: np.ndarray  # (T,)
    nominal: float
    rollouts: int
    alpha: float
    min_coverage: float
    worst: str  # "state" or "position"
    worst_step: int
    lower_bound: float
    min_p_value: float
    passed: bool

    def as_dict(self) -> dict[str, Any]:
        return {
            "min_coverage": self.min_coverage,
            "nominal": self.nominal,
            "lower_bound": self.lower_bound,
            "passed": self.passed,
            "rollouts": self.rollouts,
            "alpha": self.alpha,
            "min_p_value": self.min_p_value,
            "worst": {"set": self.worst, "step": self.worst_step},
            "min_state_coverage": float(self.state_coverage.min()),
            "min_position_coverage": float(self.position_coverage.min()),
            "state_coverage": self.state_coverage.round(6).tolist(),
            "position_coverage": self.position_coverage.round(6).tolist(),
        }


def tail_probability(m: float) -> float:
    """``1 − p = erfc(m/√2)``, computed directly (accurate where ``p`` itself rounds to 1)."""
    return erfc(m / sqrt(2.0))


def nominal_probability(m: float) -> float:
    """``p = erf(m/√2)``: the per-step probability an m-level set claims (``1 − erfc`` in the tail)."""
    x = m / sqrt(2.0)
    return erf(x) if x < 1.0 else 1.0 - erfc(x)


#: Rollouts whose containment is tested at once (bounds the memory of ``contains`` on long batches).
COVERAGE_CHUNK = 2000


def coverage_test(counts: np.ndarray, n: int, p: float, alpha: float) -> tuple[float, float, int, bool]:
    """One-sided binomial test of every count against ``p`` with Bonferroni over ``counts.size`` tests.

    Returns ``(min_p_value, lower_bound_of_worst, worst_index, passed)``.
    """
    counts = np.asarray(counts).ravel()
    tests = counts.size
    p_values = stats.binom.cdf(counts, n, p)
    worst = int(np.argmin(counts))
    level = alpha / tests
    c = int(counts[worst])
    lower = 0.0 if c == 0 else float(stats.beta.ppf(level, c, n - c + 1))
    return float(p_values.min()), lower, worst, bool(p_values.min() >= level)


def coverage(
    states: np.ndarray,
    state_sets: ProbabilisticSet,
    position_sets: ProbabilisticSet,
    position_dims: list[int],
    m: float,
    alpha: float = 1e-3,
    angle_dims: tuple[int, ...] = (),
) -> CoverageReport:
    """Coverage of rollouts ``states (N, T, n)`` by sets with time batch axis ``T`` (absolute coordinates).

    Angle dimensions of the rollouts are unwrapped onto the set's centre before the test.
    """
    states = np.asarray(states, dtype=float)
    n_roll = states.shape[0]
    count_state: int | np.ndarray = 0
    count_pos: int | np.ndarray = 0
    for lo in range(0, n_roll, COVERAGE_CHUNK):  # counts add up: the memory of `contains` stays bounded
        block = states[lo : lo + COVERAGE_CHUNK]
        if angle_dims:
            centre = state_sets.center
            idx = list(angle_dims)
            diff = block[..., idx] - centre[..., idx]
            block = block.copy()
            block[..., idx] = centre[..., idx] + wrap_angle(diff)
        count_state = count_state + state_sets.contains(block, m).sum(axis=0)  # (T,): broadcast over time
        count_pos = count_pos + position_sets.contains(block[..., position_dims], m).sum(axis=0)
    count_state, count_pos = np.asarray(count_state), np.asarray(count_pos)
    cov_state = count_state / n_roll
    cov_pos = count_pos / n_roll
    p = nominal_probability(m)
    counts = np.concatenate([count_state, count_pos])
    min_p, lower, worst, passed = coverage_test(counts, n_roll, p, alpha)
    T = cov_state.shape[0]
    return CoverageReport(
        state_coverage=cov_state,
        position_coverage=cov_pos,
        nominal=p,
        rollouts=n_roll,
        alpha=alpha,
        min_coverage=float(counts.min() / n_roll),
        worst="state" if worst < T else "position",
        worst_step=worst % T,
        lower_bound=lower,
        min_p_value=min_p,
        passed=passed,
    )
