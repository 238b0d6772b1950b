"""Size and power of the Monte Carlo coverage tests (``validate.coverage_test``), from ``scipy.stats.binom``.

The coverage test of a validation with ``tests`` per-step checks (steps × set families) and ``n`` rollouts
rejects when some step's covered count ``c`` has ``P(Bin(n, p) <= c) < alpha / tests`` (one-sided binomial,
Bonferroni), i.e. when ``c <= c*`` with ``c*`` the :func:`critical_count`. So, exactly:

* false-alarm rate (sets exactly at the nominal ``p`` at every step): at most ``tests · P(Bin(n, p) <= c*)``,
  which is ``<= alpha`` (:func:`false_alarm_rate`);
* power against a coverage shortfall ``s`` at one step (true coverage ``p − s`` there, the rest sound): at
  least ``P(Bin(n, p − s) <= c*)`` (:func:`power`) — more when several steps fall short;
* :func:`rollouts_for_power` is the smallest ``n`` with power at least the target. Power is a saw-tooth in
  ``n`` (the critical count is an integer), so check the ``n`` you use, not a neighbour.
"""

from __future__ import annotations

import math

from scipy import stats

from ..contract.errors import InputError


def _check(n: int, p: float, alpha: float, tests: int) -> None:
    if not (isinstance(n, int) and n >= 1):
        raise InputError(f"n: expected an integer >= 1, got {n!r}")
    if not (0.0 < p < 1.0):
        raise InputError(f"p: expected a probability in (0, 1), got {p!r}")
    if not (0.0 < alpha < 1.0):
        raise InputError(f"alpha: expected a level in (0, 1), got {alpha!r}")
    if not (isinstance(tests, int) and tests >= 1):
        raise InputError(f"tests: expected an integer >= 1, got {tests!r}")


def critical_count(n: int, p: float, alpha: float, tests: int = 1) -> int:
    """Largest count ``c`` with ``P(Bin(n, p) <= c) < alpha / tests`` (the test rejects at ``count <= c``);
    ``-1`` when even ``c = 0`` is too likely under ``p`` (then the test can never reject)."""
    _check(n, p, alpha, tests)
    level = alpha / tests
    c = int(stats.binom.ppf(level, n, p))  # smallest c with cdf(c) >= level
    while c >= 0 and stats.binom.cdf(c, n, p) >= level:
        c -= 1
    while c + 1 <= n and stats.binom.cdf(c + 1, n, p) < level:
        c += 1
    return c


def false_alarm_rate(n: int, p: float, alpha: float, tests: int = 1) -> float:
    """Bonferroni bound ``tests · P(Bin(n, p) <= c*)`` on the rejection probability of sets whose coverage is
    exactly ``p`` at every step (``<= alpha`` by construction; below it, because counts are integers)."""
    c = critical_count(n, p, alpha, tests)
    return 0.0 if c < 0 else min(1.0, tests * float(stats.binom.cdf(c, n, p)))


def power(n: int, p: float, alpha: float, shortfall: float = 0.01, tests: int = 1) -> float:
    """Probability that the test rejects when one step's true coverage is ``p − shortfall`` (a lower bound
    when other steps fall short too): ``P(Bin(n, p − shortfall) <= c*)``."""
    if not (0.0 < shortfall < p):
        raise InputError(f"shortfall: expected a value in (0, p), got {shortfall!r}")
    c = critical_count(n, p, alpha, tests)
    return 0.0 if c < 0 else float(stats.binom.cdf(c, n, p - shortfall))


def rollouts_for_power(
    p: float, alpha: float, shortfall: float = 0.01, tests: int = 1, target: float = 0.9, n_max: int = 10**7
) -> int:
    """Smallest ``n`` with :func:`power` ``>= target`` (bisection on a normal-approximation bracket, then a
    linear scan down to the first ``n`` that reaches the target)."""
    _check(1, p, alpha, tests)
    if not (0.0 < target < 1.0):
        raise InputError(f"target: expected a power in (0, 1), got {target!r}")
    q = p - shortfall
    z_a, z_b = stats.norm.isf(alpha / tests), stats.norm.isf(1 - target)
    guess = ((z_a * math.sqrt(p * (1 - p)) - z_b * math.sqrt(q * (1 - q))) / shortfall) ** 2
    hi = max(10, int(2 * guess) + 10)
    while power(hi, p, alpha, shortfall, tests) < target:
        hi *= 2
        if hi > n_max:
            raise InputError(f"rollouts_for_power: more than {n_max} rollouts needed")
    lo = 1
    while hi - lo > 64:  # coarse bisection (power is nearly monotone on this scale)
        mid = (lo + hi) // 2
        if power(mid, p, alpha, shortfall, tests) >= target:
            hi = mid
        else:
            lo = mid
    for n in range(lo, hi + 1):
        if power(n, p, alpha, shortfall, tests) >= target:
            return n
    return hi
