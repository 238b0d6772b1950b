"""The probellipsoid set type: safeguard-core's conformance kit (``safeguard_core.testing.sets``) passes it and
catches each planted slip of a set-type author; its own numerics (Cauchy–Schwarz bound, membership of a sum of
ellipsoids, reduction) against oracles that share no code with it (support-function derivations, explicit
decompositions, brute-force direction scans)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from safeguard_core.contract.errors import InputError
from safeguard_core.testing.sets import (
    check_from_parts,
    check_gaussian_coverage,
    check_linear_map,
    check_minkowski_sum,
    check_project,
    check_radius,
    check_reduce,
    set_type_checks,
)

from safeguard_probellipsoid.sets import ProbEllipsoid, ProbEllipsoidType, cauchy_schwarz_shape

CHECKS = [name for name, _ in set_type_checks(ProbEllipsoidType())]


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("check_name", CHECKS)
def test_the_kit_passes_probellipsoid(session, check_name, seed):
    st_ = session.build("set_type", "probellipsoid", {})
    dict(set_type_checks(st_, seed=seed))[check_name]()


# --- planted slips: each breaks one thing, as a set-type author might ------------------------------------------
class InnerSum(ProbEllipsoid):
    """``minkowski_sum`` keeps only its own bounded ellipsoids (the other operand's worst cases are lost)."""

    def minkowski_sum(self, other):
        full = super().minkowski_sum(other)
        return ProbEllipsoid(
            full.center, np.broadcast_to(self.shapes, full.center.shape[:-1] + self.shapes.shape[-3:]), full.covariance
        )


class InnerSumEverywhere(InnerSum):
    """... and ``map_add`` drops the entering generators too."""

    def map_add(self, M, generators=None, covariance=None):
        return super().map_add(M, None, covariance)


class ShortRadius(ProbEllipsoid):
    """The χ² radius of every level ×0.9."""

    def radius(self, m):
        return 0.9 * super().radius(m)


class NoSumFactor(ProbEllipsoid):
    """The zonotope-to-ellipsoid bound without its ``Σ|g_i|`` factor: ``Q = Σ_i g_i g_iᵀ / |g_i|``."""

    @classmethod
    def from_parts(cls, center, generators=None, covariance=None, **kw):
        s = ProbEllipsoid.from_parts(center, None, covariance, **kw)
        if generators is None or not np.any(np.asarray(generators)):
            return cls(s.center, s.shapes, s.covariance)
        G = np.asarray(generators, dtype=float)
        full = cauchy_schwarz_shape(G)
        Q = full / np.sum(np.linalg.norm(G, axis=-2), axis=-1)[..., None, None]
        Q = np.broadcast_to(Q[..., None, :, :], s.center.shape[:-1] + (1,) + Q.shape[-2:])
        return cls(s.center, Q, s.covariance)


class ProjectDropsGaussian(ProbEllipsoid):
    def project(self, dims):
        p = super().project(dims)
        return ProbEllipsoid(p.center, p.shapes, np.zeros_like(p.covariance))


class ReduceAddsShapes(ProbEllipsoid):
    """``reduce`` folds the extra ellipsoids into ``Σ_j Q_j`` (an ellipsoid inside their sum, not around it)."""

    def reduce(self, order):
        keep = max(1, int(math.floor(order + 1e-9)))
        Q = self.shapes
        if Q.shape[-3] <= keep:
            return self
        folded = np.sum(Q[..., keep - 1 :, :, :], axis=-3, keepdims=True)
        return ProbEllipsoid(self.center, np.concatenate([Q[..., : keep - 1, :, :], folded], -3), self.covariance)


def planted(cls):
    return type(f"{cls.__name__}Type", (ProbEllipsoidType,), {"set_class": cls, "wrap": _wrap_with(cls)})()


def _wrap_with(cls):
    def wrap(self, center, generators=None, covariance=None, m=3.0):
        return cls.from_parts(center, generators, covariance, m=m)

    return wrap


PLANTED = [
    (InnerSum, [check_minkowski_sum]),
    (InnerSumEverywhere, [check_minkowski_sum, check_linear_map]),
    (ShortRadius, [check_gaussian_coverage, check_radius]),
    (NoSumFactor, [check_from_parts]),
    (ProjectDropsGaussian, [check_project, check_gaussian_coverage]),
    (ReduceAddsShapes, [check_reduce]),
]


@pytest.mark.parametrize("bug, checks", PLANTED, ids=[b.__name__ for b, _ in PLANTED])
@pytest.mark.parametrize("seed", [0, 1])
def test_the_kit_catches_each_planted_slip(bug, checks, seed):
    st_ = planted(bug)
    for check in checks:
        with pytest.raises(AssertionError):
            check(st_, seed=seed)


# --- the type's own numerics against independent oracles --------------------------------------------------------
@given(seed=st.integers(0, 2**31 - 1), d=st.integers(1, 4), g=st.integers(1, 6))
def test_cauchy_schwarz_shape_holds_the_zonotope_and_touches_it_for_one_generator(seed, d, g):
    """Support of ``Ell(Q)`` (``√(lᵀQl)``) >= the zonotope's ``Σ_i |lᵀg_i|`` in every direction (the zonotope's
    support, derived, not read from the code); for a single generator the two are equal (a segment is an
    ellipsoid)."""
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(d, g)) * rng.uniform(0.01, 3.0, size=g)
    l = rng.normal(size=(200, d))
    h_Z = np.abs(l @ G).sum(-1)
    h_E = np.sqrt(np.einsum("ni,ij,nj->n", l, cauchy_schwarz_shape(G), l))
    assert np.all(h_E >= h_Z * (1 - 1e-9))
    one = G[:, :1]
    np.testing.assert_allclose(
        np.sqrt(np.einsum("ni,ij,nj->n", l, cauchy_schwarz_shape(one), l)), np.abs(l @ one)[:, 0], rtol=1e-9, atol=1e-12
    )


def _random_set(rng, d, k, flat=False):
    c = rng.normal(size=d)
    F = rng.normal(size=(k, d, d)) * rng.uniform(0.05, 1.0, size=(k, 1, 1))
    if flat:
        F[:, :, -1] = 0.0  # every bounded ellipsoid flat
    A = rng.normal(size=(d, d)) * 0.3
    return ProbEllipsoid(c, F @ np.swapaxes(F, -1, -2), A @ A.T), F, A


@pytest.mark.parametrize("d, flat", [(2, False), (2, True), (3, False)])
def test_contains_agrees_with_explicit_decompositions_and_a_direction_scan(d, flat):
    """Inside: points built as ``c + Σ_j F_j u_j + r A u`` with ``|u| <= 1 − 1e-5`` (a decomposition is a proof).
    Outside: points the brute-force scan puts beyond a supporting hyperplane by 1e-4 (a separating direction is a
    proof). Every random point the scan decides by 1e-4 either way gets the scan's answer."""
    rng = np.random.default_rng(d + 10 * flat)
    dirs = rng.normal(size=(20000, d))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    wrong_in = wrong_out = decided = 0
    for _ in range(30):
        s, F, A = _random_set(rng, d, k=3, flat=flat)
        r = s.radius(3.0)
        every = np.concatenate([F, (r * A)[None]], 0)
        u = rng.normal(size=(400, every.shape[0], d))
        u /= np.linalg.norm(u, axis=-1, keepdims=True)
        u *= (1 - 1e-5) * rng.uniform(0.5, 1.0, size=u.shape[:-1] + (1,)) ** 0.1
        inner = s.center + np.einsum("kde,nke->nd", every, u)
        wrong_in += int(np.sum(~s.contains(inner, 3.0)))
        # random points about the set; the scan's signed gap max_l lᵀ(p − c) − h(l), relative to the set's size
        h = s.support(dirs, 3.0) - dirs @ s.center  # (D,)
        p = s.center + rng.normal(size=(400, d)) * np.max(h) * 0.6
        gap = np.max((p - s.center) @ dirs.T / h - 1.0, axis=-1)
        got = s.contains(p, 3.0)
        wrong_out += int(np.sum(got & (gap > 1e-4)))
        wrong_in += int(np.sum(~got & (gap < -1e-3)))  # the scan under-estimates the gap by its step: a margin
        decided += int(np.sum((gap > 1e-4) | (gap < -1e-3)))
    assert wrong_in == 0 and wrong_out == 0
    assert decided > 0.9 * 30 * 400


def test_reduce_keeps_at_most_order_ellipsoids_and_holds_the_set():
    rng = np.random.default_rng(5)
    s, _, _ = _random_set(rng, 3, k=9)
    red = s.reduce(4)
    assert red.shapes.shape[-3] == 4 and red.n_generators == 12
    l = rng.normal(size=(500, 3))
    assert np.all(red.support(l, 3.0) >= s.support(l, 3.0) - 1e-12)
    assert s.reduce(9) is s


def test_operations_are_exact_where_the_math_is():
    """Bounded parts: ``h_{M S}(l) = h_S(Mᵀl)``, ``h_{A ⊕ B} = h_A + h_B``, a projection's support is the support in
    the embedded direction (support-function identities, derived). Gaussian parts: ``M Σ Mᵀ`` and ``Σ_A + Σ_B``
    (the random vector's own laws)."""
    rng = np.random.default_rng(8)
    a, _, A = _random_set(rng, 3, 2)
    b, _, _ = _random_set(rng, 3, 1)
    a0 = ProbEllipsoid(a.center, a.shapes, np.zeros((3, 3)))  # bounded part alone
    b0 = ProbEllipsoid(b.center, b.shapes, np.zeros((3, 3)))
    M = rng.normal(size=(2, 3))
    l2, l3 = rng.normal(size=(50, 2)), rng.normal(size=(50, 3))
    np.testing.assert_allclose(a0.linear_map(M).support(l2, 3.0), a0.support(l2 @ M, 3.0), rtol=1e-9)
    np.testing.assert_allclose(
        a0.minkowski_sum(b0).support(l3, 3.0), a0.support(l3, 3.0) + b0.support(l3, 3.0), rtol=1e-9
    )
    np.testing.assert_allclose(
        a0.project([2, 0]).support(l2, 3.0),
        a0.support(np.stack([l2[:, 1], np.zeros(50), l2[:, 0]], -1), 3.0),
        rtol=1e-9,
    )
    np.testing.assert_allclose(a.linear_map(M).covariance, M @ (A @ A.T) @ M.T, rtol=1e-9)
    np.testing.assert_allclose(a.minkowski_sum(b).covariance, a.covariance + b.covariance, rtol=1e-12)


@pytest.mark.parametrize(
    "args, message",
    [
        ((np.zeros(2), np.zeros((3, 1)), None), "generators: expected shape"),
        ((np.zeros(2), None, np.zeros((3, 3))), "covariance: expected shape"),
        ((np.array([np.nan, 0.0]), None, None), "finite"),
        ((np.zeros(2), None, np.array([[1.0, 0.0], [0.0, -1.0]])), "positive semi-definite"),
        ((np.zeros((3, 2)), None, np.zeros((2, 2, 2))), "do not broadcast"),
        ((np.array([True, False]), None, None), "got booleans"),
        ((np.zeros(2), np.array([[1e200], [0.0]]), None), "the bound overflows"),
    ],
)
def test_bad_input_gets_one_line_errors(args, message):
    with pytest.raises(InputError, match=message) as err:
        ProbEllipsoid.from_parts(*args)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda s: s.support(np.ones(2), -3.0), r"confidence level m in \(0, 8\], got -3"),
        (lambda s: s.contains(np.ones(2), float("nan")), "confidence level"),
        (lambda s: s.box("a"), "confidence level"),
        (lambda s: s.relevel(np.ones((2, 3)), 0), "confidence level"),
        (lambda s: s.support(np.ones((5, 2)), 3.0), r"batch shape \(5,\) does not broadcast with \(2, 3\)"),
        (lambda s: s.contains("p", 3.0), "expected an array of numbers, got str"),
        (lambda s: s.linear_map(np.ones((2, 3))), r"expected shape \(\.\.\., d', 2\)"),
        (lambda s: s.project(0), "list of coordinate indices"),
        (lambda s: s.project([0.5]), "integer indices"),
        (lambda s: s.reduce(float("inf")), "finite order >= 1"),
        (lambda s: s.reduce(0.5), "finite order >= 1"),
        (lambda s: s[5], "bad batch index 5"),
        (lambda s: ProbEllipsoid.stack(s), "expected a list of ProbEllipsoid sets"),
        (lambda s: s.sample_bounded(np.random.default_rng(0), -1), "number of draws n >= 1"),
        (lambda s: ProbEllipsoid.from_parts(np.zeros(2), m=-1.0), "confidence level"),
    ],
)
def test_bad_arguments_to_operations_get_one_line_errors(call, message):
    rng = np.random.default_rng(0)
    s = ProbEllipsoid.from_parts(rng.normal(size=(2, 3, 2)), rng.normal(size=(2, 3, 2, 2)), np.eye(2) * 0.1)
    with pytest.raises(InputError, match=message) as err:
        call(s)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("weights", [[0.0, 0.0], [np.nan, 1.0], [np.inf, 1.0]])
def test_outer_ellipsoid_stays_sound_for_degenerate_weights(weights):
    """Weights that are all zero or not finite (a direction's best weights can round to 0 for flat parts) still
    give an ellipsoid holding the sum: support >= the sum of supports (derived)."""
    from safeguard_core.contract.kinds import outer_ellipsoid

    Q = np.array([np.diag([1.0, 0.0]), np.diag([0.0, 1.0])])
    l = np.random.default_rng(1).normal(size=(100, 2))
    out = outer_ellipsoid(Q, np.array(weights))
    assert np.all(np.sqrt(np.einsum("ni,ij,nj->n", l, out, l)) >= np.abs(l).sum(-1) * (1 - 1e-9))


def test_order_is_validated():
    with pytest.raises(InputError, match=r"order: expected a number in \[2, 1000\], got 1"):
        ProbEllipsoidType(order=1)


def test_the_tightness_scale_is_the_brute_force_gauge_quantile():
    """``safeguard_core.analysis.coverage.scale_quantile`` (``validate``'s tightness) on sums of ellipsoids against
    the gauge ``γ(z) = max_l lᵀz / h(l)`` of the centred set over 20,000 directions (a support-function identity):
    the ``⌈pN⌉``-th smallest gauge, per step. Its decomposition bounds must use every part (a folded outer ellipsoid
    gives gauges below the true ones)."""
    from safeguard_core.analysis.coverage import nominal_probability, nominal_rank, scale_quantile

    rng = np.random.default_rng(11)
    T, n = 4, 400
    sets = []
    for _ in range(T):
        s, _, _ = _random_set(rng, 2, k=3)
        sets.append(s)
    stacked = ProbEllipsoid.stack(sets)
    pts = stacked.center + rng.normal(size=(n, T, 2)) * 0.5
    got = scale_quantile(pts, stacked, 3.0)
    a = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    dirs = np.stack([np.cos(a), np.sin(a)], -1)
    rank = nominal_rank(nominal_probability(3.0), n)
    for k, s in enumerate(sets):
        h = s.support(dirs, 3.0) - dirs @ s.center
        gauge = np.max((pts[:, k] - s.center) @ dirs.T / h, axis=-1)
        want = np.sort(gauge)[rank - 1]
        assert math.isclose(got[k], want, rel_tol=2e-4), (k, got[k], want)


def test_the_soundness_kits_shortcut_counts_what_contains_counts():
    """``safeguard_core.testing.soundness.contains_many`` decides the points inside the Gaussian ellipsoid without
    ``contains``: on sums of ellipsoids it must agree with ``contains`` point by point (an outer ellipsoid of the
    bounded parts as its shortcut would count points outside the sum)."""
    from safeguard_core.testing.soundness import contains_many

    rng = np.random.default_rng(12)
    sets = []
    for _ in range(5):
        s, _, _ = _random_set(rng, 2, k=3)
        sets.append(ProbEllipsoid(s.center, s.shapes, s.covariance * 4.0))
    stacked = ProbEllipsoid.stack(sets)
    dirs = np.stack([np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)], -1)
    size = np.max([stacked.support(np.broadcast_to(l, (5, 2)), 3.0) - stacked.center @ l for l in dirs], axis=0)
    pts = stacked.center + rng.normal(size=(2000, 5, 2)) * 0.6 * size[:, None]
    want = stacked.contains(pts, 3.0)
    assert 0.2 < want.mean() < 0.8
    np.testing.assert_array_equal(contains_many(stacked, pts, 3.0), want)


def test_the_checker_kit_judges_checkers_on_sums_of_ellipsoids(session):
    """The kit's checker oracles take the set's own parts: on probellipsoid sets (a bounded ellipsoid beside the
    Gaussian one) the exact checker passes the 2-D and 3-D brute force and the 3-D sampling check; a checker that
    ignores the bounded ellipsoids is caught; the 3-D gauge oracle (linear programs over one ellipsoid) refuses such
    sets in one line."""
    from safeguard_core.contract.kinds import CollisionChecker
    from safeguard_core.contract.world import Box
    from safeguard_core.testing.sets import check_checker_brute_force, check_checker_sound_3d, gauge_bounds_3d

    exact = session.build("collision_checker", "exact", {})
    st_ = session.build("set_type", "probellipsoid", {})
    counts = check_checker_brute_force(exact, st_, n_sets=3000)
    assert counts.surely_hit > 300 and counts.surely_free > 300
    assert check_checker_brute_force(exact, st_, n_sets=600, d=3).surely_hit > 50
    check_checker_sound_3d(exact, st_, examples=10)

    class IgnoresBoundedEllipsoids(CollisionChecker):
        def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
            gaussian_only = ProbEllipsoid(sets.center, sets.shapes[..., :0, :, :], sets.covariance)
            return exact.disjoint(gaussian_only, obstacles, m, time_indices=time_indices, footprint=footprint)

    with pytest.raises(AssertionError, match="false 'disjoint'"):
        check_checker_brute_force(IgnoresBoundedEllipsoids(), st_, n_sets=3000)
    s = st_.wrap(np.zeros((1, 3)), np.eye(3)[None] * 0.3, np.eye(3)[None] * 0.01)
    with pytest.raises(NotImplementedError, match="1 bounded ellipsoid") as err:
        gauge_bounds_3d(s, Box(np.ones(3), np.ones(3)), 3.0, 0.0)
    assert "\n" not in str(err.value)


def test_flat_parts_perpendicular_to_a_scan_direction_are_not_cleared(session):
    """Regression (hostile review): two flat ellipses in the plane perpendicular to one of the exact checker's
    refinement directions. There every part's ``lᵀQ_j l`` rounds to 0 or below; all-zero best weights once
    collapsed the outer bound to the centre, and a box inside the sum (witness ``|u_1| = |u_2| = 0.945``) was called
    disjoint."""
    from safeguard_core.contract.world import Box

    # the 10th of the exact checker's 512 Fibonacci hemisphere directions, written out
    i, n = 9.5, 512
    z, phi = i / n, math.pi * (1 + math.sqrt(5)) * i
    l = np.array([math.sqrt(1 - z * z) * math.cos(phi), math.sqrt(1 - z * z) * math.sin(phi), z])
    a = np.cross(l, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(l, a)
    M1, M2 = np.outer(a, a) + 0.1 * np.outer(b, b), np.outer(b, b) + 0.1 * np.outer(a, a)
    ball = session.build("set_type", "probellipsoid", {}).wrap(np.zeros(3), np.eye(3))  # Ell(3 I)
    s = ball.linear_map(M1 / np.sqrt(3)).minkowski_sum(ball.linear_map(M2 / np.sqrt(3))).translate(np.zeros((1, 3)))
    x = 0.95 * (a + b)
    u = np.linalg.lstsq(np.hstack([M1, M2]), x, rcond=None)[0]
    assert np.allclose(np.hstack([M1, M2]) @ u, x) and max(np.linalg.norm(u[:3]), np.linalg.norm(u[3:])) < 1
    exact = session.build("collision_checker", "exact", {})
    assert not exact.disjoint(s, [Box(x, np.full(3, 0.01))], 3.0)[0]
