"""The set-type kit judges a set type by its own random vector (``safeguard_core.testing.oracle``): it passes the
sound shipped types on several seeds and catches each planted unsound one (issue #26).

The planted bugs subclass the reference probabilistic zonotope and break one thing each, as a plugin author's slip
would: an inner Minkowski sum (in ``minkowski_sum`` only, and everywhere: ``map_add`` too), a χ² radius shrunk to
0.9, a ``project`` that drops the Gaussian part, a ``reduce`` that truncates instead of boxing the rest.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from safeguard_core import Session
from safeguard_core.testing import oracle
from safeguard_core.testing.sets import (
    check_gaussian_coverage,
    check_linear_map,
    check_minkowski_sum,
    check_project,
    check_radius,
    check_reduce,
    set_type_checks,
)
from safeguard_reference.sets import ProbZonotope, ProbZonotopeType


class InnerSum(ProbZonotope):
    """``minkowski_sum`` keeps only its own generators (the other operand's bounded part is lost)."""

    def minkowski_sum(self, other):
        full = super().minkowski_sum(other)
        return self._new(full.center, self.generators, full.covariance)


class InnerSumEverywhere(InnerSum):
    """... and ``map_add`` drops the entering generators too."""

    def map_add(self, M, generators=None, covariance=None):
        return super().map_add(M, None, covariance)


class ShortRadius(ProbZonotope):
    """The χ² radius of every level ×0.9."""

    def radius(self, m):
        return 0.9 * super().radius(m)


class ProjectDropsGaussian(ProbZonotope):
    def project(self, dims):
        p = super().project(dims)
        return self._new(p.center, p.generators, np.zeros_like(p.covariance))


class ReduceTruncates(ProbZonotope):
    """Keeps the ``floor(order·d)`` largest generators and forgets the rest (no box around them)."""

    def reduce(self, order, method=None):
        d, G = self.dim, self.generators
        target = int(math.floor(order * d + 1e-9))
        if G.shape[-1] <= target:
            return self
        idx = np.argsort(np.linalg.norm(G, axis=-2), axis=-1)[..., -target:]
        return self._new(self.center, np.take_along_axis(G, idx[..., None, :], axis=-1), self.covariance)


def planted(cls):
    return type(f"{cls.__name__}Type", (ProbZonotopeType,), {"set_class": cls})()


#: (bug, the checks that must catch it)
PLANTED = [
    (InnerSum, [check_minkowski_sum]),
    (InnerSumEverywhere, [check_minkowski_sum, check_linear_map]),
    (ShortRadius, [check_gaussian_coverage, check_radius]),
    (ProjectDropsGaussian, [check_project, check_gaussian_coverage]),
    (ReduceTruncates, [check_reduce]),
]


@pytest.mark.parametrize("bug, checks", PLANTED, ids=[b.__name__ for b, _ in PLANTED])
def test_the_kit_catches_each_planted_unsound_set_type(bug, checks):
    st = planted(bug)
    for check in checks:
        with pytest.raises(AssertionError):
            check(st, seed=0)


def test_the_kit_catches_an_inner_sum_on_every_seed_it_is_run_with():
    """Not a lucky seed: the bounded check is deterministic given the examples, and every seed finds one."""
    for seed in range(3):
        with pytest.raises(AssertionError, match="bounded image points"):
            check_minkowski_sum(planted(InnerSum), seed=seed)


@pytest.fixture(scope="module")
def session():
    return Session()


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, seed", [("probzonotope", 1), ("probzonotope", 2), ("gaussian", 1), ("gaussian", 2), ("zonotope", 1)]
)
def test_the_kit_passes_the_shipped_set_types(session, name, seed):
    """No false alarm on the shipped types at seeds other than tests/test_sets.py's 0 (20 seeds were measured for
    issue #26; these keep CI short: ``zonotope``'s exact containment is the slow one)."""
    st = session.build("set_type", name, {})
    for check_name, check in set_type_checks(st, seed=seed):
        check()


def test_the_kit_is_reproducible_and_writes_no_database(tmp_path, monkeypatch):
    """Same seed, same examples; no ``.hypothesis`` directory appears in the working directory."""
    monkeypatch.chdir(tmp_path)
    seen: list[list[float]] = [[], []]

    class Recording(ProbZonotope):
        def minkowski_sum(self, other):
            seen[run].append(float(np.sum(self.center)))
            return super().minkowski_sum(other)

    for run in (0, 1):
        check_minkowski_sum(planted(Recording), examples=10, seed=7)
    assert seen[0] == seen[1] and len(seen[0]) >= 10
    assert not (tmp_path / ".hypothesis").exists()


def test_the_pooled_coverage_test_has_its_stated_size_and_power():
    """Derived, not simulated: the limit is the binomial quantile, so a sound set's chance to exceed it is at most
    ALPHA; the power at 60,000 draws (check_gaussian_coverage's pool) is 0.86 against a 1.5× miss rate and
    1 − 5e-9 against 2× (what its docstring states)."""
    from scipy.stats import binom

    n, m = 60000, 3.0
    limit = oracle.coverage_limit(n, m)
    assert binom.sf(limit, n, 1 - oracle.nominal(m)) <= oracle.ALPHA
    assert 0.85 < oracle.power(n, m, 1.5 * (1 - oracle.nominal(m))) < 0.86
    assert oracle.power(n, m, 2.0 * (1 - oracle.nominal(m))) > 1 - 1e-8
    assert oracle.power(n, m, 1 - oracle.nominal(m)) <= oracle.ALPHA


def test_the_oracle_samples_zonotope_data_independently_of_any_set_type():
    """``image_of_parts``: vertices first (every ±1 coefficient), then uniform; the Gaussian draws have covariance Σ."""
    rng = np.random.default_rng(0)
    G = np.array([[1.0, 0.5], [0.0, 2.0]])
    S = np.array([[0.5, 0.1], [0.1, 0.2]])
    img = oracle.image_of_parts(np.zeros(2), G, S, rng, nb=8, ng=200000)
    beta = np.linalg.solve(G, img.bounded.T).T
    assert np.allclose(np.abs(beta[:4]), 1.0) and np.all(np.abs(beta) <= 1 + 1e-12)
    np.testing.assert_allclose(np.cov(img.gaussian.T), S, atol=0.01)
