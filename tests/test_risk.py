"""The certified plan risk bound (safeguard_core.analysis.risk) and the sets' ``relevel``.

Oracles are independent of the code under test: the level-``m`` set of ``Z(c, G, Σ)`` is
``c ⊕ Z(G) ⊕ r(m)·Ell(Σ)`` with ``erfc(m/√2) = χ²₂.sf(r²)`` (scipy.stats), and two convex sets are disjoint iff a
direction separates them, brute-forced on a fine angle grid with local refinement. Set types and checkers come
from a ``Session`` (registered names), never from the plugin modules.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar
from scipy.special import erfcinv
from scipy.stats import binom, chi2

from safeguard_core.analysis.risk import (
    M_CAP,
    M_FLOOR,
    M_REF,
    M_TOL,
    certified_levels,
    plan_risk,
    risk_bound,
    step_risk,
)
from safeguard_core.contract.errors import InputError, PluginError
from safeguard_core.contract.kinds import CollisionChecker, ProbabilisticSet
from safeguard_core.contract.registry import Session
from safeguard_core.contract.world import Box, Disk, Moving

SESSION = Session()
PZ = SESSION.build("set_type", "probzonotope")
EXACT = SESSION.build("collision_checker", "exact")


# ---------------------------------------------------------------------------------------------------------------
# the independent oracle
# ---------------------------------------------------------------------------------------------------------------
def r_of_m(m: float) -> float:
    """Radius of the level-``m`` ellipse in 2-D, from the χ² survival function (accurate near m = 8)."""
    return math.sqrt(chi2.isf(math.erfc(m / math.sqrt(2.0)), 2))


def m_of_r(r: float) -> float:
    """Inverse of :func:`r_of_m`: ``erfc(m/√2) = χ²₂.sf(r²)`` (``inf`` for ``r = inf``, 0 for ``r <= 0``)."""
    if r == math.inf:
        return math.inf
    if r <= 0.0:
        return 0.0
    return math.sqrt(2.0) * float(erfcinv(chi2.sf(r * r, 2)))


N_ANGLES = 20000


def _margin_and_q(theta, c, G, S, obstacle, R):
    """For unit directions ``l(θ)``: ``min_{o∈O} lᵀo − (lᵀc + |Gᵀl|₁ + R)`` and ``lᵀΣl``."""
    th = np.atleast_1d(np.asarray(theta, dtype=float))
    l = np.stack([np.cos(th), np.sin(th)], axis=-1)
    h_set = l @ c + (np.abs(l @ G).sum(axis=-1) if G.shape[-1] else 0.0) + R
    oc = np.asarray(obstacle.center, dtype=float)
    if isinstance(obstacle, Box):
        h_obs = l @ oc - np.abs(l) @ np.asarray(obstacle.half_sizes, dtype=float)
    else:
        h_obs = l @ oc - float(obstacle.radius)
    return h_obs - h_set, np.einsum("ki,ij,kj->k", l, S, l)


def oracle_ratio(c, G, S, obstacle, R=0.0) -> float:
    """``r* = sup_l margin(l)/√(lᵀΣl)``: the set at level ``m`` misses ``obstacle`` iff ``r(m) < r*``. ``inf`` when a
    direction without variance (Σ singular or 0) already separates; ``<= 0`` when nothing separates."""
    S = 0.5 * (S + S.T)
    w, V = np.linalg.eigh(S)
    lam = max(float(w.max()), 0.0)
    null = [V[:, i] for i in range(2) if w[i] <= 1e-12 * lam] if lam > 0 else None
    th = np.linspace(0.0, 2.0 * math.pi, N_ANGLES, endpoint=False)
    step = th[1] - th[0]
    num, q = _margin_and_q(th, c, G, S, obstacle, R)
    if null is None:  # Σ = 0: the set is the zonotope at every level
        best = _refine(lambda t: _margin_and_q(t, c, G, S, obstacle, R)[0], th, num, step)
        return math.inf if best > 0 else -1.0
    for n in null:  # a direction of zero variance: separates at every level if its margin is positive
        for sgn in (1.0, -1.0):
            ang = math.atan2(sgn * n[1], sgn * n[0])
            if _margin_and_q(ang, c, G, S, obstacle, R)[0][0] > 0:
                return math.inf

    def ratio(t):
        nm, qq = _margin_and_q(t, c, G, S, obstacle, R)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(qq > 0, nm / np.sqrt(np.clip(qq, 1e-300, None)), np.where(nm > 0, np.inf, -np.inf))

    return _refine(ratio, th, ratio(th), step)


def _refine(f, th, vals, step) -> float:
    """The maximum of ``f`` over the circle: the grid's best few, each refined by a bounded scalar search."""
    best = float(np.max(vals))
    if not np.isfinite(best):
        return best
    for i in np.argsort(vals)[-4:]:
        res = minimize_scalar(
            lambda t: -float(f(t)[0]),
            bounds=(th[i] - 2 * step, th[i] + 2 * step),
            method="bounded",
            options={"xatol": 1e-12},
        )
        best = max(best, -float(res.fun))
    return best


def oracle_levels(c, G, S, obstacle, R=0.0) -> tuple[float, float]:
    """``(m*, m*_conservative)``: the true largest level at which the set misses the obstacle, and the same for the
    set with Σ grown by ``1e-9·(λ_max + |G|²_F) + 1e-14`` (1000× the exact checker's documented whitening
    floor, ``sets.whitening``), the most an exact checker may lose."""
    m_true = m_of_r(oracle_ratio(c, G, S, obstacle, R))
    w = np.linalg.eigvalsh(0.5 * (S + S.T))
    grow = 1e-9 * (max(float(w.max()), 0.0) + float(np.sum(G * G))) + 1e-14
    m_cons = m_of_r(oracle_ratio(c, G, S + grow * np.eye(2), obstacle, R + 1e-9 * (1.0 + R)))
    return m_true, m_cons


# ---------------------------------------------------------------------------------------------------------------
# 1. certified levels against the oracle
# ---------------------------------------------------------------------------------------------------------------
SLACK = 1e-6  # in m: the oracle's angle refinement and the χ² inversions are accurate far beyond this

#: Generator entries in [-1, 1], tiny magnitudes included (they found the pseudo-angle underflow of
#: test_exact_checker_with_a_tiny_generator_stays_sound).
unit = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def prob_zonotope_2d(draw):
    """``(c, G, Σ)``: 0..6 generators, Σ of rank 0, 1 or 2 (exactly singular covariances included)."""
    c = np.array([draw(st.floats(-3.0, 3.0)), draw(st.floats(-3.0, 3.0))])
    g = draw(st.integers(0, 6))
    gscale = draw(st.sampled_from([0.05, 0.2, 0.6]))
    G = gscale * np.array([[draw(unit) for _ in range(g)] for _ in range(2)]).reshape(2, g)
    rank = draw(st.sampled_from([0, 1, 2, 2]))
    ang = draw(st.floats(0.0, math.pi))
    V = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    lam = np.array([10.0 ** draw(st.floats(-4.0, 0.0)), 10.0 ** draw(st.floats(-4.0, 0.0))])
    lam[rank:] = 0.0
    S = (V * lam) @ V.T
    return c, G, 0.5 * (S + S.T)


@st.composite
def obstacle_2d(draw, kind):
    if kind == "box":
        return Box(
            [draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5))],
            [draw(st.floats(0.05, 1.2)), draw(st.floats(0.05, 1.2))],
        )
    return Disk([draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5))], draw(st.floats(0.05, 1.2)))


def _wrap_batch(parts):
    """One probabilistic-zonotope batch ``(T,)`` of the registered type; generators zero-padded to a common count."""
    g = max(G.shape[1] for _, G, _ in parts)
    c = np.stack([p[0] for p in parts])
    G = np.stack([np.pad(p[1], ((0, 0), (0, g - p[1].shape[1]))) for p in parts])
    S = np.stack([p[2] for p in parts])
    return PZ.wrap(c, G, S)


def _check_against_oracle(parts, obstacle, footprint):
    sets = _wrap_batch(parts)
    got = certified_levels(sets, EXACT, (obstacle,), footprint=footprint)
    assert got.shape == (len(parts),)
    for (c, G, S), lv in zip(parts, got):
        m_true, m_cons = oracle_levels(c, G, S, obstacle, footprint)
        what = (
            f"set c={c.tolist()} G={G.tolist()} Σ={S.tolist()} vs {obstacle}, footprint {footprint}: "
            f"certified {lv!r}, oracle m*={m_true!r} (conservative {m_cons!r})"
        )
        assert lv == 0.0 or M_FLOOR <= lv <= M_CAP, what
        # soundness: never certified above the truth
        assert lv <= min(m_true, M_CAP) + SLACK, what
        # tightness: bisection to M_TOL, from the floor to the cap
        if m_cons >= M_CAP + SLACK:
            assert lv == M_CAP, what
        elif m_true < M_FLOOR - SLACK:
            assert lv == 0.0, what
        elif m_cons > M_FLOOR + SLACK:
            assert lv >= min(m_cons, M_CAP) - M_TOL - SLACK, what
    return got


@settings(max_examples=60)
@given(st.lists(prob_zonotope_2d(), min_size=1, max_size=5), obstacle_2d("box"))
def test_certified_levels_match_oracle_box(parts, obstacle):
    """Soundness (never above the brute-force m*) and bisection tightness (within M_TOL below it), a box."""
    _check_against_oracle(parts, obstacle, 0.0)


@settings(max_examples=40)
@given(st.lists(prob_zonotope_2d(), min_size=1, max_size=4), obstacle_2d("disk"))
def test_certified_levels_match_oracle_disk(parts, obstacle):
    """The same against a disk obstacle (the checker's curved-summand path)."""
    _check_against_oracle(parts, obstacle, 0.0)


@settings(max_examples=40)
@given(st.lists(prob_zonotope_2d(), min_size=1, max_size=4), obstacle_2d("box"), st.floats(0.02, 0.6))
def test_certified_levels_match_oracle_footprint(parts, obstacle, footprint):
    """The same with a robot footprint > 0 (the set grown by a disk)."""
    _check_against_oracle(parts, obstacle, footprint)


def test_oracle_examples_cover_every_regime():
    """The oracle test is only as good as its cases: fixed sets hit 0 (centre inside), interior levels, and the cap
    (a zonotope with no covariance clear of the obstacle, a flat covariance whose null direction separates)."""
    box = Box([0.0, 0.0], [0.5, 0.5])
    eye = np.eye(2)
    parts = [
        (np.array([0.2, 0.1]), np.zeros((2, 0)), 0.01 * eye),  # centre inside: 0
        (np.array([1.5, 0.0]), np.zeros((2, 0)), 0.04 * eye),  # distance 1, σ = 0.2: r* = 5
        (np.array([1.5, 0.3]), 0.2 * eye, 0.01 * eye),
        (np.array([3.0, 0.0]), 0.3 * eye, np.zeros((2, 2))),  # pure zonotope clear of the box: M_CAP
        (np.array([0.0, 2.0]), np.zeros((2, 0)), np.array([[1.0, 0.0], [0.0, 0.0]])),  # flat along x: M_CAP
        (np.array([0.0, 0.5005]), np.zeros((2, 0)), 1.0 * eye),  # barely clear: r* = 5e-4, m* ≈ 2e-7 < M_FLOOR → 0
    ]
    got = _check_against_oracle(parts, box, 0.0)
    assert got[0] == 0.0 and got[3] == M_CAP and got[4] == M_CAP
    # r* = 5 exactly (distance 1 over σ 0.2): m* = √2 erfcinv(exp(−12.5)), about 4.61
    assert m_of_r(5.0) - M_TOL <= got[1] <= m_of_r(5.0)
    assert 0.0 < got[2] < M_CAP
    assert got[5] == 0.0


def test_exact_checker_with_a_tiny_generator_stays_sound():
    """Found by the oracle test: the segment x = 0, y ∈ [−0.7, 1.7] crosses the box |x| <= 1, |y| <= 0.25, so no
    level may be certified; a second, negligible generator (1e-170, whose squared norm underflows) must not change
    that. It did: the Minkowski sum's edges were sorted by a pseudo-angle computed with sqrt(x² + y²) = 0."""
    box = Box([0.0, 0.0], [1.0, 0.25])
    G = np.array([[[0.0, 0.0], [1.2, 1e-170]]])
    sets = PZ.wrap(np.array([[0.0, 0.5]]), G, np.zeros((1, 2, 2)))
    assert m_of_r(oracle_ratio(sets.center[0], G[0], np.zeros((2, 2)), box)) == 0.0
    assert certified_levels(sets, EXACT, (box,))[0] == 0.0
    for m in (0.5, 3.0):
        assert not EXACT.disjoint(sets, (box,), m)[0]


def test_certified_level_is_an_answer_of_the_checker():
    """A recorded level must be one the checker certified, and the next level up by M_TOL must be refuted (the exact
    checker is monotone in m for nested sets): this pins both ends of the final bisection bracket."""
    rng = np.random.default_rng(7)
    n = 40
    c = rng.uniform(-3, 3, (n, 2))
    G = 0.2 * rng.standard_normal((n, 2, 3))
    A = 0.3 * rng.standard_normal((n, 2, 2))
    sets = PZ.wrap(c, G, A @ np.swapaxes(A, -1, -2))
    obs = (Box([0.0, 0.0], [0.6, 0.4]),)
    got = certified_levels(sets, EXACT, obs)
    interior = (got > 0) & (got < M_CAP)
    assert interior.sum() >= 10, "the random sets should give many interior levels"
    for i in np.flatnonzero(got > 0):
        assert EXACT.disjoint(sets[i : i + 1], obs, float(got[i]))[0], (i, got[i])
    for i in np.flatnonzero(interior):
        assert not EXACT.disjoint(sets[i : i + 1], obs, float(got[i]) + M_TOL)[0], (i, got[i])
    for i in np.flatnonzero(got == 0):
        assert not EXACT.disjoint(sets[i : i + 1], obs, M_FLOOR)[0], i


def test_batch_shape_time_indices_and_offset():
    """Sets of batch ``(B, T)`` with a time-indexed obstacle: only the step whose global index meets the obstacle is
    below M_CAP, and its level is the oracle's for that set (indices and ``time_offset`` are honoured)."""
    B, T, off = 3, 5, 7
    rng = np.random.default_rng(3)
    c = np.tile(rng.uniform(1.0, 2.0, (B, 1, 2)), (1, T, 1)) + 0.01 * np.arange(T)[None, :, None]
    S = np.broadcast_to(0.05 * np.eye(2), (B, T, 2, 2)).copy()
    sets = PZ.wrap(c, None, S)
    near, far = Box([0.0, 0.0], [0.5, 0.5]), Box([100.0, 100.0], [0.5, 0.5])
    hit = off + 2
    obstacle = Moving(lambda k: near if k == hit else far)
    got = certified_levels(sets, EXACT, (obstacle,), time_offset=off)
    assert got.shape == (B, T)
    assert np.all(np.delete(got, 2, axis=1) == M_CAP)
    for b in range(B):
        m_true, m_cons = oracle_levels(c[b, 2], np.zeros((2, 0)), S[b, 2], near)
        assert M_FLOOR < m_cons and m_true < M_CAP
        assert m_cons - M_TOL - SLACK <= got[b, 2] <= m_true + SLACK


def test_lower_start_agrees_with_floor_start():
    """``lower`` (a level known disjoint) only shortens the bisection: the result is within M_TOL of the full one and
    never below ``lower``."""
    rng = np.random.default_rng(11)
    n = 30
    c = rng.uniform(1.5, 3.0, (n, 2)) * rng.choice([-1, 1], (n, 2))
    sets = PZ.wrap(c, None, np.broadcast_to(0.03 * np.eye(2), (n, 2, 2)).copy())
    obs = (Box([0.0, 0.0], [0.5, 0.5]),)
    full = certified_levels(sets, EXACT, obs)
    low = 1.0
    known = full > low
    sub = sets[np.flatnonzero(known)]
    part = certified_levels(sub, EXACT, obs, lower=low)
    assert np.all(part >= low)
    assert np.all(np.abs(part - full[known]) <= M_TOL + 1e-12)


def test_lower_below_the_floor_never_certifies_the_floor_unasked():
    """A scenario may run at m < M_FLOOR (m is accepted in (0, 8]); a set certified there only (lower = m) must not get
    m* = M_FLOOR, which nobody asked the checker about: the result equals the bisection from scratch (0 here)."""
    sets = PZ.wrap(np.array([[0.52, 0.0]]), None, np.eye(2)[None])  # 0.02 from the box: clear at m = 2e-4, not 1e-3
    obs = (Box([0.0, 0.0], [0.5, 0.5]),)
    assert EXACT.disjoint(sets, obs, 2e-4)[0] and not EXACT.disjoint(sets, obs, M_FLOOR)[0]
    scratch = certified_levels(sets, EXACT, obs)
    np.testing.assert_array_equal(scratch, [0.0])
    np.testing.assert_array_equal(certified_levels(sets, EXACT, obs, lower=2e-4), scratch)


def test_a_set_without_a_time_axis_is_an_input_error():
    """``certified_levels`` wants sets of batch shape ``(..., T)``: a single set (batch ``()``) is one InputError,
    not an IndexError from inside."""
    from safeguard_core.contract.errors import InputError

    with pytest.raises(InputError, match="certified_levels: expected sets of batch shape"):
        certified_levels(PZ.wrap(np.array([2.0, 0.0]), None, 0.01 * np.eye(2)), EXACT, (Box([0.0, 0.0], [1.0, 1.0]),))


# ---------------------------------------------------------------------------------------------------------------
# 2. relevel
# ---------------------------------------------------------------------------------------------------------------
def _random_sets(rng, n, d=2, g=3, rank=None):
    c = rng.standard_normal((n, d))
    G = 0.3 * rng.standard_normal((n, d, g))
    A = rng.standard_normal((n, d, d if rank is None else rank))
    return PZ.wrap(c, G, A @ np.swapaxes(A, -1, -2))


@pytest.mark.parametrize("d", [2, 3])
def test_relevel_support_equals_original_at_each_level(d):
    """The relevelled set at level M_REF has, per set, the support function of the original at that set's own level:
    checked against the set's ``support`` and against the closed form ``lᵀc + |Gᵀl|₁ + r(m)√(lᵀΣl)`` with r from
    scipy's χ² (independent of the set type's radii)."""
    rng = np.random.default_rng(5 + d)
    n = 25
    sets = _random_sets(rng, n, d=d)
    levels = np.concatenate([[M_FLOOR, M_TOL, 0.5, 1.0, M_REF, M_CAP], rng.uniform(0.01, M_CAP, n - 6)])
    rel = sets.relevel(levels, M_REF)
    assert isinstance(rel, ProbabilisticSet) and type(rel) is type(sets)
    assert np.array_equal(rel.center, sets.center)
    assert np.array_equal(rel.generators, sets.generators)
    c, G, S = sets.center, sets.generators, sets.covariance
    for i in range(n):
        for l in rng.standard_normal((6, d)):
            want = sets[i].support(l, float(levels[i]))
            got = rel[i].support(l, M_REF)
            r = math.sqrt(chi2.isf(math.erfc(levels[i] / math.sqrt(2)), d))
            closed = l @ c[i] + np.abs(l @ G[i]).sum() + r * math.sqrt(max(l @ S[i] @ l, 0.0))
            assert got == pytest.approx(want, rel=1e-9, abs=1e-12)
            assert got == pytest.approx(closed, rel=1e-7, abs=1e-10)


def test_relevel_broadcasts_a_scalar_and_keeps_batch_shape():
    rng = np.random.default_rng(1)
    c = rng.standard_normal((2, 4, 2))
    sets = PZ.wrap(c, None, np.broadcast_to(np.eye(2), (2, 4, 2, 2)).copy())
    rel = sets.relevel(2.0, M_REF)
    assert rel.batch_shape == (2, 4)
    assert np.allclose(rel.covariance, (r_of_m(2.0) / r_of_m(M_REF)) ** 2 * sets.covariance, rtol=1e-9)
    same = sets.relevel(np.full((2, 4), M_REF), M_REF)
    assert np.allclose(same.covariance, sets.covariance, rtol=1e-12)


@pytest.mark.parametrize(
    "bad",
    [
        0.0,
        -1.0,
        math.nan,
        math.inf,
        [1.0, 0.0, 2.0, 3.0],
        [1.0, 2.0, math.nan, 1.0],
        np.ones(5),
        np.ones((3, 4)),
        None,
        # a bool is no level; beyond m = 8 the radius erfc-underflows to infinity (m = 40: a
        # covariance of inf, and NaN where Σ is 0) — levels in (0, M_MAX] only
        True,
        [1.0, 2.0, True, 1.0],
        40.0,
        [1.0, 2.0, 9.0, 1.0],
    ],
)
def test_relevel_rejects_bad_levels(bad):
    rng = np.random.default_rng(2)
    sets = _random_sets(rng, 4)
    with pytest.raises(InputError):
        sets.relevel(bad, M_REF)


def test_interface_default_relevel_is_none():
    """The interface's optional ``relevel`` answers None (the caller then uses the per-level fallback)."""
    assert ProbabilisticSet.relevel(_random_sets(np.random.default_rng(0), 2), np.ones(2), M_REF) is None


class _Counting(CollisionChecker):
    """Delegates to a checker and records every call's level and batch size."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
        self.calls.append((m, np.shape(sets.center)[:-1]))
        return self.inner.disjoint(sets, obstacles, m, time_indices=time_indices, footprint=footprint)


class _Opaque(ProbabilisticSet):
    """A set type that is neither indexable nor relevellable: it delegates everything else to a probabilistic
    zonotope (the third path of ``certified_levels``: the whole batch at each level)."""

    kind = "opaque"

    def __init__(self, inner):
        self._inner = inner

    @classmethod
    def from_parts(cls, center, generators=None, covariance=None, **options):
        return cls(PZ.wrap(center, generators, covariance))

    dim = property(lambda self: self._inner.dim)
    center = property(lambda self: self._inner.center)

    def linear_map(self, M):
        return _Opaque(self._inner.linear_map(M))

    def minkowski_sum(self, other):
        return _Opaque(self._inner.minkowski_sum(other._inner))

    def translate(self, v):
        return _Opaque(self._inner.translate(v))

    def reduce(self, order):
        return _Opaque(self._inner.reduce(order))

    def project(self, dims):
        return _Opaque(self._inner.project(dims))

    def support(self, direction, m):
        return self._inner.support(direction, m)

    def contains(self, points, m):
        return self._inner.contains(points, m)

    def confidence_parts(self, m):
        return self._inner.confidence_parts(m)

    def confidence_shape(self, m):
        return self._inner.confidence_shape(m)


@pytest.mark.parametrize("footprint", [0.0, 0.2])
def test_relevel_and_fallback_paths_agree_exactly(monkeypatch, footprint):
    """Three ways to the same probes — relevelled sets in one call per round, per-level calls on subsets (relevel
    hidden), and per-level calls on the whole batch (a set type with neither) — must give identical levels; the
    relevel path asks the checker exactly once per bisection round, at M_REF."""
    rng = np.random.default_rng(21)
    n = 30
    sets = PZ.wrap(
        rng.uniform(-2.5, 2.5, (n, 2)),
        0.1 * rng.standard_normal((n, 2, 2)),
        np.broadcast_to(0.05 * np.eye(2), (n, 2, 2)) * rng.uniform(0.2, 3.0, (n, 1, 1)),
    )
    obs = (Box([0.0, 0.0], [0.6, 0.6]), Disk([0.0, 1.6], 0.4))
    counting = _Counting(EXACT)
    with_relevel = certified_levels(sets, counting, obs, footprint=footprint)
    assert 0 < np.sum((with_relevel > 0) & (with_relevel < M_CAP)) < n
    assert {m for m, _ in counting.calls} == {M_REF}
    rounds = math.ceil(math.log2((M_CAP - M_FLOOR) / M_TOL))
    assert len(counting.calls) == 2 + rounds  # the cap probe, the floor probe, one call per round
    opaque = certified_levels(_Opaque(sets), EXACT, obs, footprint=footprint)
    monkeypatch.setattr(type(sets), "relevel", lambda self, levels, m: None)
    fallback = certified_levels(sets, EXACT, obs, footprint=footprint)
    np.testing.assert_array_equal(with_relevel, fallback)
    np.testing.assert_array_equal(with_relevel, opaque)


# ---------------------------------------------------------------------------------------------------------------
# 3. untrusted plugins
# ---------------------------------------------------------------------------------------------------------------
class _Answers(CollisionChecker):
    def __init__(self, answer):
        self.answer = answer

    def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
        shape = np.shape(sets.center)[:-1]
        return self.answer(shape, m)


BAD_ANSWERS = {
    "list": lambda shape, m: np.ones(shape, dtype=bool).tolist(),
    "float": lambda shape, m: np.ones(shape),
    "int": lambda shape, m: np.ones(shape, dtype=int),
    "nan": lambda shape, m: np.full(shape, np.nan),
    "scalar": lambda shape, m: True,
    "np-bool": lambda shape, m: np.True_,
    "row": lambda shape, m: np.ones((1,) + shape, dtype=bool),
    "short": lambda shape, m: np.ones((shape[0] - 1,) + shape[1:], dtype=bool),
    "masked": lambda shape, m: np.ma.masked_array(np.ones(shape, dtype=bool)),
    "none": lambda shape, m: None,
    "late": lambda shape, m: np.zeros(shape, dtype=bool) if m >= M_CAP else np.ones(shape),  # bad after round 1
}


@pytest.mark.parametrize("name", sorted(BAD_ANSWERS))
@pytest.mark.parametrize("hide_relevel", [False, True])
def test_bad_checker_answer_is_plugin_error(name, hide_relevel, monkeypatch):
    rng = np.random.default_rng(0)
    sets = _random_sets(rng, 5)
    if hide_relevel:
        monkeypatch.setattr(type(sets), "relevel", lambda self, levels, m: None)
    answer = BAD_ANSWERS[name]
    if name == "late" and not hide_relevel:  # relevelled probes are all at M_REF: go bad on the second call
        calls = []

        def answer(shape, m):
            calls.append(m)
            return np.zeros(shape, dtype=bool) if len(calls) == 1 else np.ones(shape)

    with pytest.raises(PluginError):
        certified_levels(sets, _Answers(answer), (Box([0.0, 0.0], [0.5, 0.5]),))


def _relevel_subclass(name, fn):
    return type(name, (PZ.set_class,), {"__slots__": (), "relevel": fn})


BAD_RELEVELS = {
    "moved": lambda self, levels, m: self._new(self.center + 1e-9, self.generators, self.covariance),
    "reshaped": lambda self, levels, m: self._new(self.center[:1], self.generators[:1], self.covariance[:1]),
    "not-a-set": lambda self, levels, m: (self.center, self.generators, self.covariance),
    "array": lambda self, levels, m: self.center,
}


@pytest.mark.parametrize("name", sorted(BAD_RELEVELS))
def test_bad_relevel_is_plugin_error(name):
    cls = _relevel_subclass("Bad", BAD_RELEVELS[name])
    rng = np.random.default_rng(0)
    base = _random_sets(rng, 6)
    sets = cls(base.center, base.generators, base.covariance)
    with pytest.raises(PluginError):
        certified_levels(sets, EXACT, (Box([0.0, 0.0], [0.5, 0.5]),))


def test_always_disjoint_checker_gives_cap_but_non_finite_sets_give_zero():
    """A checker that always answers "disjoint" gets M_CAP (its responsibility); a set with NaN or infinity anywhere
    gets 0 whatever the checker says — also with no obstacles at all."""
    rng = np.random.default_rng(4)
    n = 8
    c = rng.standard_normal((n, 2))
    G = rng.standard_normal((n, 2, 2))
    S = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    c[1, 0] = np.nan
    G[3, 1, 1] = np.inf
    S[5] = np.inf
    c[6, 1] = -np.inf
    sets = PZ.set_class(c, G, S)  # unvalidated construction: a diverged reach set
    bad = np.zeros(n, dtype=bool)
    bad[[1, 3, 5, 6]] = True
    yes = _Answers(lambda shape, m: np.ones(shape, dtype=bool))
    for obstacles in [(Box([0.0, 0.0], [0.5, 0.5]),), ()]:
        got = certified_levels(sets, yes, obstacles)
        assert np.all(got[bad] == 0.0) and np.all(got[~bad] == M_CAP), got
    no = _Answers(lambda shape, m: np.zeros(shape, dtype=bool))
    assert np.all(certified_levels(sets, no, (Box([0.0, 0.0], [0.5, 0.5]),)) == 0.0)


def test_erratic_checker_levels_are_only_its_own_yes_answers(monkeypatch):
    """A non-monotone checker (random answers, per set and level) may make the bisection wander, but every level
    reported above 0 is one at which that set got a "disjoint" (the soundness claim of the module), a level below
    M_CAP had a "not disjoint" within M_TOL above it, and 0 means the checker refuted M_FLOOR."""
    rng = np.random.default_rng(9)
    n = 40
    sets = _random_sets(rng, n)
    monkeypatch.setattr(type(sets), "relevel", lambda self, levels, m: None)  # probes carry their true level
    answers: dict[tuple[float, float, float], bool] = {}
    coin = np.random.default_rng(10)

    def answer(subsets, m):
        keys = [tuple(c) + (m,) for c in np.round(subsets.center, 12)]
        out = np.array([answers.setdefault(k, bool(coin.random() < 0.6)) for k in keys], dtype=bool)
        return out

    class Erratic(CollisionChecker):
        def disjoint(self, s, obstacles, m, time_indices=None, footprint=0.0):
            return answer(s, float(m))

    got = certified_levels(sets, Erratic(), (Box([0.0, 0.0], [0.5, 0.5]),))
    assert np.any((got > 0) & (got < M_CAP)) and np.any(got == 0)
    for ci, lv in zip(np.round(sets.center, 12), got):
        asked = {k[2]: v for k, v in answers.items() if k[:2] == tuple(ci)}
        if lv > 0:
            assert asked.get(float(lv)) is True, (ci, lv)
        else:
            assert asked.get(M_CAP) is False and asked.get(M_FLOOR) is False, (ci, lv, asked)
        if lv < M_CAP:
            assert any(v is False and lv < m <= lv + M_TOL + 1e-12 for m, v in asked.items()), (ci, lv)


def test_step_risk_and_bound_formulas():
    """erfc(m/√2) is the Gaussian two-sided tail: 1 − erf(m/√2), checked against scipy's normal sf."""
    from scipy.stats import norm

    lv = np.array([0.0, 1.0, 2.0, 3.0, M_CAP])
    np.testing.assert_allclose(step_risk(lv), 2 * norm.sf(lv), rtol=1e-12)
    assert risk_bound(np.array([3.0, 3.0])) == pytest.approx(4 * norm.sf(3.0), rel=1e-12)
    assert risk_bound(np.zeros(3)) == 1.0
    np.testing.assert_allclose(risk_bound(np.array([[3.0, M_CAP], [0.0, 1.0]])), [2 * norm.sf(3.0), 1.0], rtol=1e-9)


# ---------------------------------------------------------------------------------------------------------------
# plan_risk: faults end in the vacuous bound, never a small number
# ---------------------------------------------------------------------------------------------------------------
_STACKS: dict = {}


def _stack(q=1.0, r=1.0, b=1.0):
    """The reference rover scenario (uncertainty scaled by q, r, b), built once per worker, and its direct plan."""
    from safeguard_core import load_scenario
    from safeguard_core.planning.safeguard import plan_direct

    key = (q, r, b)
    if key not in _STACKS:
        sc = load_scenario().scaled_uncertainty(q, r, b, session=SESSION)
        stack = sc.build(SESSION)
        _STACKS[key] = (stack, plan_direct(stack, sc.world).reference)
    return _STACKS[key]


def _with(stack, **parts):
    from safeguard_core.scenarios.scenario import Stack

    return Stack(stack.scenario, dict(stack.parts, **parts))


class _Raises(CollisionChecker):
    def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
        raise RuntimeError("checker exploded")


@pytest.mark.parametrize(
    "checker",
    [
        _Raises(),
        _Answers(lambda shape, m: np.ones(shape)),
        _Answers(lambda shape, m: np.ones(shape[:-1] + (shape[-1] + 1,), dtype=bool)),
    ],
    ids=["raises", "floats", "wrong-shape"],
)
def test_plan_risk_with_faulty_checker_is_vacuous(checker):
    stack, ref = _stack()
    world = stack.scenario.world
    good = plan_risk(stack, ref, world)
    assert good.error is None and good.bound < 1.0 or good.bound == 1.0  # a real bound, whatever it is
    assert good.levels.shape == (ref.n_steps + 1,)
    bad = plan_risk(_with(stack, collision_checker=checker), ref, world)
    assert bad.bound == 1.0 and bad.error
    assert bad.levels.shape == (ref.n_steps + 1,) and np.all(bad.levels == 0.0)
    summ = bad.summary()
    assert summ["risk_bound"] == 1.0 and summ["min_level"] == 0.0 and "risk_error" in summ


def test_plan_risk_with_faulty_relevel_is_vacuous():
    """A set type whose relevel moves the centres: PluginError inside, bound 1 with the error outside."""
    stack, ref = _stack()
    world = stack.scenario.world
    bad_cls = _relevel_subclass("Moved", BAD_RELEVELS["moved"])

    class MovedType(type(stack.set_type)):
        set_class = bad_cls

    st_ = MovedType(order=stack.set_type.order)
    res = plan_risk(_with(stack, set_type=st_), ref, world)
    assert res.bound == 1.0 and res.error and "relevel" in res.error


def test_plan_risk_summary_matches_levels():
    """``plan_risk`` = reach at RISK_LEVEL (the widest level certified: its linearization boxes back every level up
    to it) + certified_levels on every step's position set, union bound on top; the summary's min_level /
    worst_step are those of the levels."""
    from safeguard_core.analysis.reach import reach
    from safeguard_core.analysis.risk import RISK_LEVEL

    stack, ref = _stack()
    world = stack.scenario.world
    res = plan_risk(stack, ref, world)
    sc = stack.scenario
    rr = reach(
        ref,
        stack.dynamics,
        stack.sensor,
        stack.estimator,
        stack.controller,
        stack.set_type,
        RISK_LEVEL,
        P0=np.asarray(stack.estimator.P0, dtype=float),
        linearization=sc.linearization,
    )
    lv = certified_levels(rr.position, stack.collision_checker, tuple(world.obstacles))
    np.testing.assert_array_equal(res.levels, lv)
    at_m = reach(
        ref,
        stack.dynamics,
        stack.sensor,
        stack.estimator,
        stack.controller,
        stack.set_type,
        sc.m,
        P0=np.asarray(stack.estimator.P0, dtype=float),
        linearization=sc.linearization,
    ).position
    assert not np.array_equal(certified_levels(at_m, stack.collision_checker, tuple(world.obstacles)), lv), (
        "the safety analysis' sets at m are not the risk analysis': a bound from them would be certified for nothing"
    )
    assert res.bound == pytest.approx(min(1.0, float(np.sum(2 * chi2.sf(lv**2, 1)))), rel=1e-9)
    summ = res.summary()
    assert summ["min_level"] == lv.min() and summ["worst_step"] == int(np.argmin(lv))
    # the reference world's direct plan passes both obstacles: some steps are far from M_CAP
    assert lv.min() < 3.0 and lv.max() == M_CAP


# ---------------------------------------------------------------------------------------------------------------
# 4. Monte Carlo: the bound against real collisions
# ---------------------------------------------------------------------------------------------------------------
ALPHA = 1e-3
N_ROLLOUTS = 20000
#: (q, r, b) uncertainty scales and the lateral gap between the direct plan's position at step 40 and a 0.4 × 0.4 box
#: placed beside it: collisions happen (0.01–1 % of rollouts) and the bound is below 1.
MC_CASES = {
    "b0.1-gap0.2": ((1.0, 1.0, 0.1), 0.2),
    "b0.1-gap0.3": ((1.0, 1.0, 0.1), 0.3),
    "paper-gap0.3": ((1.0, 1.0, 1.0), 0.3),
}


def _near_world(stack, ref, gap, k=40, half=0.2):
    p = ref.x[:, list(stack.dynamics.position_dims)]
    t = p[k + 1] - p[k - 1]
    t = t / np.linalg.norm(t)
    normal = np.array([-t[1], t[0]])
    return replace(stack.scenario.world, obstacles=(Box(p[k] + normal * (gap + half), [half, half]),))


def _crit(n, p, alpha):
    """Smallest count x with P(X >= x | n, p) < alpha."""
    return int(binom.isf(alpha, n, p)) + 1


@pytest.mark.parametrize("bias_model", ["constant", "corners", "white", "walk"])
@pytest.mark.parametrize("case", sorted(MC_CASES))
def test_monte_carlo_collisions_within_bound(case, bias_model):
    """Simulated rollouts of the direct plan past a nearby box (fixed seed, N = 20,000) against the plan's bound.

    Plan level: X = colliding rollouts; fail if P(X >= observed | p = bound) < α = 1e-3 (one-sided binomial; false
    alarm <= α when the bound holds). Power, computed below for the case's own bound: the probability of failing
    when the true rate is bound + 1 point, and when it is 1.5 × bound (for b0.1-gap0.3, bound ≈ 0.008: both ≈ 1; for
    the cases with bound ≈ 0.4–0.5 only ≈ 0.4 and ≈ 1 — the union bound is loose, far from 1 there).

    Per step (much tighter than the union bound): X_k = rollouts whose true position at step k lies in the box; fail
    if P(X_k >= observed | p = erfc(m*_k/√2)) < α / (T+1) for some k (Bonferroni over the T+1 = 131 steps: false
    alarm <= α). Power, asserted below: at the worst step, a true rate of 3 × erfc(m*_k/√2) is detected with
    probability >= 0.9 (printed with -s, also for 2 ×: ≈ 0.82 at the smallest worst-step term, 0.0019, ≈ 1 elsewhere).
    """
    from safeguard_core.contract.world import any_contains
    from safeguard_core.simulation.simulate import simulate

    scales, gap = MC_CASES[case]
    stack, ref = _stack(*scales)
    world = _near_world(stack, ref, gap)
    risk = plan_risk(stack, ref, world)
    assert risk.error is None and 0.0 < risk.bound < 1.0, risk.bound
    rng = np.random.default_rng(20240607)
    sim = simulate(
        ref,
        stack.dynamics,
        stack.sensor,
        stack.estimator,
        stack.controller,
        np.asarray(stack.estimator.P0, dtype=float),
        rng,
        N_ROLLOUTS,
        bias_model,
        world.obstacles,
        world.footprint,
    )
    n = N_ROLLOUTS
    x = int(np.sum(sim.collided))
    p_value = binom.sf(x - 1, n, risk.bound)
    power_1pt = binom.sf(_crit(n, risk.bound, ALPHA) - 1, n, min(1.0, risk.bound + 0.01))
    power_15 = binom.sf(_crit(n, risk.bound, ALPHA) - 1, n, min(1.0, 1.5 * risk.bound))
    print(
        f"{case} {bias_model}: bound {risk.bound:.4g}, collided {x}/{n} = {x / n:.4g}, p-value {p_value:.3g}, "
        f"power(+1pt) {power_1pt:.3f}, power(1.5x) {power_15:.3f}"
    )
    assert p_value >= ALPHA, f"collision rate {x / n} exceeds the bound {risk.bound} (p = {p_value:.3g})"
    assert power_15 > 0.9

    pos = sim.x[..., list(stack.dynamics.position_dims)]
    T1 = ref.n_steps + 1
    hits = np.array([int(np.sum(any_contains(world.obstacles, pos[:, k], world.footprint, k))) for k in range(T1)])
    per_step = step_risk(risk.levels)
    p_steps = binom.sf(hits - 1, n, per_step)
    worst = int(np.argmin(risk.levels))
    a_step = ALPHA / T1
    power_step = {f: binom.sf(_crit(n, per_step[worst], a_step) - 1, n, min(1.0, f * per_step[worst])) for f in (2, 3)}
    k_max = int(np.argmax(hits / per_step))
    print(
        f"   per step: worst step {worst} m* {risk.levels[worst]:.3f} bound {per_step[worst]:.4g} in-box "
        f"{hits[worst] / n:.4g}; max ratio {hits[k_max] / n / per_step[k_max]:.3f} at step {k_max}; "
        f"min p {p_steps.min():.3g}; power(2x) {power_step[2]:.3f}, power(3x) {power_step[3]:.3f}"
    )
    assert hits.sum() > 0 or x == 0
    bad = np.flatnonzero(p_steps < a_step)
    assert bad.size == 0, [(int(k), int(hits[k]), float(per_step[k])) for k in bad]
    assert power_step[3] > 0.9


# ---------------------------------------------------------------------------------------------------------------
# every registered set type: the per-step term must cover the true probability mass in the obstacle
# ---------------------------------------------------------------------------------------------------------------
SET_TYPES = sorted(SESSION.components["set_type"])


@pytest.mark.parametrize("name", SET_TYPES)
def test_step_term_covers_true_gaussian_mass(name):
    """A pure Gaussian x ~ N(c, diag(s²)) (the data every set type is built from) next to axis-aligned boxes: the
    certified step term erfc(m*/√2) must be at least P(x ∈ box), computed exactly from normal cdfs. This is the
    claim the bound rests on, for whatever set type the scenario uses. (The ``zonotope`` type encloses the Gaussian
    at its construction level only, so its level-m set does not grow with m: certifying M_CAP there claims 1e-15
    where the mass is 1e-4.)"""
    from scipy.stats import norm

    st_ = SESSION.build("set_type", name)
    s = np.array([1.0, 0.5])
    cases = [
        Box([3.6 + 5.0, 0.0], [5.0, 10.0]),
        Box([0.0, -2.0 - 5.0], [10.0, 5.0]),
        Box([4.0, 1.5], [0.3, 0.3]),
        Box([-2.2 - 1.0, 0.0], [1.0, 1.0]),
    ]
    for m_build in (1.0, 3.0):
        sets = st_.wrap(np.zeros((1, 2)), None, np.diag(s**2)[None], m=m_build)
        for box in cases:
            lo = (box.center - box.half_sizes) / s
            hi = (box.center + box.half_sizes) / s
            mass = float(np.prod(norm.cdf(hi) - norm.cdf(lo)))
            lv = certified_levels(sets, EXACT, (box,))
            assert step_risk(lv)[0] >= mass, (name, m_build, box, float(lv[0]), mass)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, "3", True])
def test_bad_max_level_is_plugin_error(bad):
    cls = type("BadCap", (PZ.set_class,), {"__slots__": (), "max_level": property(lambda self: bad)})
    base = _random_sets(np.random.default_rng(0), 3)
    with pytest.raises(PluginError):
        certified_levels(cls(base.center, base.generators, base.covariance), EXACT, (Box([0.0, 0.0], [0.5, 0.5]),))


@pytest.mark.parametrize("cap", [2.0, 1e-4])
def test_max_level_caps_the_bisection(cap):
    """With max_level = cap, levels are those of the uncapped run clipped to the cap (within M_TOL), never above it;
    a cap below M_FLOOR leaves only "disjoint at the cap" or 0."""
    cls = type("Capped", (PZ.set_class,), {"__slots__": (), "max_level": property(lambda self: cap)})
    base = PZ.wrap(
        np.random.default_rng(2).uniform(-2.5, 2.5, (40, 2)), None, np.broadcast_to(0.1 * np.eye(2), (40, 2, 2)).copy()
    )
    obs = (Box([0.0, 0.0], [0.5, 0.5]),)
    free = certified_levels(base, EXACT, obs)
    capped = certified_levels(cls(base.center, base.generators, base.covariance), EXACT, obs)
    assert np.all(capped <= cap)
    assert np.any(free > cap) and np.any((free > 0) & (free < cap)) == (cap > M_FLOOR)
    np.testing.assert_allclose(capped, np.minimum(free, cap), atol=M_TOL)
    assert np.all((capped == 0) == (free == 0) | (cap < M_FLOOR) & (free < cap))


def test_zonotope_reach_sets_carry_the_scenario_level():
    """The zonotope type's cap is the level its reach sets were built at (the scenario's m), not a default."""
    from safeguard_core.analysis.reach import reach

    stack, ref = _stack()
    sc = stack.scenario
    zt = SESSION.build("set_type", "zonotope", order=16)
    for m in (2.0, 3.0):
        res = reach(
            ref,
            stack.dynamics,
            stack.sensor,
            stack.estimator,
            stack.controller,
            zt,
            m,
            P0=np.asarray(stack.estimator.P0, dtype=float),
            linearization=sc.linearization,
        )
        assert res.position.max_level == m
        lv = certified_levels(res.position, EXACT, tuple(sc.world.obstacles))
        assert lv.max() <= m


def test_run_episode_reports_the_plans_risk():
    """run_episode's metrics carry each plan's risk summary, equal to plan_risk of the executed reference (with
    time-interval sets, as the safeguard checked it)."""
    from safeguard_core.experiments.episode import run_episode
    from safeguard_core.planning.safeguard import SafeguardConfig

    stack, _ = _stack()
    world = stack.scenario.world
    res = run_episode(
        stack, world, np.random.default_rng(3), 20, config=SafeguardConfig(max_candidates=20, batch_size=20)
    )
    for name, m in res.metrics.items():
        plan = res.plans[name]
        risk = plan_risk(stack, plan.reference, world, continuous=True, gains=plan.gains)
        levels = risk.levels  # continuous mode: the risk analysis alone vouches for each step (no max with m)
        assert np.allclose(res.risks[name].levels, levels, rtol=0, atol=1e-12)
        assert m["risk_bound"] == res.risks[name].bound and np.isclose(m["risk_bound"], risk_bound(levels), rtol=1e-12)
        assert m["min_level"] == float(levels.min()) and m["worst_step"] == int(np.argmin(levels))
        assert "risk_error" not in m
