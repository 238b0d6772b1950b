"""Conformance checks for set types and collision checkers (like scikit-learn's ``check_estimator``).

Use them on your own plugin::

    from safeguard_core.testing import set_type_checks, check_set_type

    @pytest.mark.parametrize("name, check", list(set_type_checks(MySetType())))
    def test_my_set_type(name, check):
        check()

Semantics checked. A set ``Z(c, G, Σ)`` is the random vector ``c + Gβ + w``, ``β ∈ [−1, 1]^g`` worst-case,
``w ~ N(0, Σ)``; its level-``m`` set is ``c + Gβ ⊕ {E u : |u| <= 1}``, ``E = r_d Σ^{1/2}``. For each operation
the suite computes the *exact* result data from the operands' ``confidence_parts`` and samples its level-``m``
set (``β`` uniform in the box and at vertices; ``u`` on and inside the unit sphere). A set type declares
``sound_for_bounded`` (class attribute of its set class):

* True: every such sample of the exact result must lie in the computed result (``contains``), for
  ``from_parts``, ``linear_map``, ``translate``, ``project``, ``minkowski_sum``, ``map_add``, ``reduce``
  and ``stack``;
* False (e.g. ``gaussian``): where bounded data enters (``from_parts``/``map_add`` with generators) the type
  only has to match the mean and the covariance ``Σ + G Gᵀ/3`` of the uniform-β model; everything else is
  checked as above.

Samples are shrunk towards the centre by a relative 1e-7 before ``contains`` (boundary points are a
knife edge in floating point). Statistical coverage checks use a binomial bound whose false-alarm rate is
stated in their docstrings.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Iterator, Sequence

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binom, chi2

from ..errors import InputError
from ..interfaces import CollisionChecker, ProbabilisticSet, SetType
from ..obstacles import Box, Disk, Moving
from .strategies import Parts, checker_cases, linear_maps, prob_zonotope_parts

SHRINK = 1e-7
M_LEVEL = 3.0


def level_radius(m: float, d: int) -> float:
    """Independent ``√χ²_d⁻¹(erf(m/√2))``."""
    return math.sqrt(chi2.ppf(math.erf(m / math.sqrt(2)), d))


def _sqrtm(S: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(S)
    return (V * np.sqrt(np.clip(w, 0, None))[..., None, :]) @ np.swapaxes(V, -1, -2)


def exact_parts(s: ProbabilisticSet, m: float = M_LEVEL) -> Parts:
    """``(c, G, Σ)`` of a set read back through ``confidence_parts`` (``Σ = E Eᵀ / r²``)."""
    c, G, E = s.confidence_parts(m)
    r = level_radius(m, s.dim)
    return Parts(np.asarray(c, float), np.asarray(G, float), E @ np.swapaxes(E, -1, -2) / r**2)


def sample_level_set(p: Parts, m: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points ``(n, ..., d)`` of the level-``m`` set of ``Z(c, G, Σ)``: β half at box vertices, half
    uniform; Gaussian part half on the r-ellipsoid, half inside it."""
    c, G, S = p.c, p.G, p.S
    d, g = c.shape[-1], G.shape[-1]
    batch = np.broadcast_shapes(c.shape[:-1], G.shape[:-2], S.shape[:-2])
    beta = rng.uniform(-1, 1, size=(n,) + batch + (g,))
    beta[: n // 2] = np.sign(beta[: n // 2])
    u = rng.normal(size=(n,) + batch + (d,))
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-300)
    u[n // 2 :] *= rng.uniform(0, 1, size=(n - n // 2,) + batch + (1,)) ** (1.0 / d)
    E = level_radius(m, d) * _sqrtm(np.broadcast_to(S, batch + (d, d)))
    return c + np.einsum("...dg,n...g->n...d", G, beta) + np.einsum("...de,n...e->n...d", E, u)


def _assert_contains(s: ProbabilisticSet, pts: np.ndarray, m: float, what: str) -> None:
    c = np.asarray(s.center)
    inner = c + (pts - c) * (1 - SHRINK)
    ok = np.asarray(s.contains(inner, m))
    if not np.all(ok):
        raise AssertionError(f"{what}: {int(np.sum(~ok))} of {ok.size} sampled points are not contained")


def _wrap(st_: SetType, p: Parts) -> ProbabilisticSet:
    return st_.wrap(p.c, p.G, p.S, m=M_LEVEL)


def _sound(st_: SetType) -> bool:
    return bool(getattr(st_.set_class, "sound_for_bounded", True))


def _check_moments(s: ProbabilisticSet, p: Parts, what: str) -> None:
    """Mean and uniform-β covariance ``Σ + G Gᵀ/3`` agree (for types that are not bound-sound)."""
    q = exact_parts(s)
    want = p.S + p.G @ np.swapaxes(p.G, -1, -2) / 3
    got = q.S + q.G @ np.swapaxes(q.G, -1, -2) / 3
    np.testing.assert_allclose(q.c, np.broadcast_to(p.c, q.c.shape), rtol=1e-9, atol=1e-9, err_msg=what)
    np.testing.assert_allclose(got, np.broadcast_to(want, got.shape), rtol=1e-7, atol=1e-9, err_msg=what)


def _run(fn: Callable[..., None], examples: int, *strategies: Any) -> None:
    settings(max_examples=examples, deadline=None)(given(*strategies)(fn))()


# ---------------------------------------------------------------------------------------------------
# set type checks
# ---------------------------------------------------------------------------------------------------
def check_radius(set_type: SetType, examples: int = 10) -> None:
    """A unit Gaussian's level-m set has support ``√χ²_d⁻¹(erf(m/√2))`` in every unit direction."""
    for d in (1, 2, 3):
        s = set_type.wrap(np.zeros(d), None, np.eye(d), m=M_LEVEL)
        for i in range(d):
            e = np.eye(d)[i]
            np.testing.assert_allclose(s.support(e, M_LEVEL), level_radius(M_LEVEL, d), rtol=1e-9)


def check_from_parts(set_type: SetType, examples: int = 30) -> None:
    """Points of the given ``Z(c, G, Σ)`` lie in the wrapped set (or moments match, if not bound-sound)."""

    def body(p: Parts, seed: int) -> None:
        s = _wrap(set_type, p)
        assert s.dim == p.dim
        if _sound(set_type):
            _assert_contains(s, sample_level_set(p, M_LEVEL, 64, np.random.default_rng(seed)), M_LEVEL, "from_parts")
        else:
            _check_moments(s, p, "from_parts")

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31))


def check_support(set_type: SetType, examples: int = 30) -> None:
    """``support`` bounds every sample and is attained (its support point is contained)."""

    def body(p: Parts, seed: int) -> None:
        rng = np.random.default_rng(seed)
        s = _wrap(set_type, p)
        q = exact_parts(s)
        l = rng.normal(size=q.c.shape)
        h = np.asarray(s.support(l, M_LEVEL))
        pts = sample_level_set(q, M_LEVEL, 128, rng)
        proj = np.einsum("n...d,...d->n...", pts, l)
        scale = 1 + np.abs(h)
        assert np.all(proj <= h + 1e-9 * scale), "a sample exceeds the support function"
        c, G, E = s.confidence_parts(M_LEVEL)
        El = np.einsum("...de,...d->...e", E, l)
        nEl = np.linalg.norm(El, axis=-1, keepdims=True)
        x = c + np.einsum("...dg,...g->...d", G, np.sign(np.einsum("...dg,...d->...g", G, l)))
        x = x + np.einsum("...de,...e->...d", E, El / np.where(nEl > 0, nEl, 1.0))
        np.testing.assert_allclose(np.einsum("...d,...d->...", x, l), h, rtol=1e-8, atol=1e-9)
        _assert_contains(s, x[None], M_LEVEL, "support point")

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31))


def check_contains(set_type: SetType, examples: int = 30) -> None:
    """``contains`` accepts samples and rejects points beyond a supporting hyperplane."""

    def body(p: Parts, seed: int) -> None:
        rng = np.random.default_rng(seed)
        s = _wrap(set_type, p)
        q = exact_parts(s)
        _assert_contains(s, sample_level_set(q, M_LEVEL, 64, rng), M_LEVEL, "contains(samples)")
        l = rng.normal(size=q.c.shape)
        h = np.asarray(s.support(l, M_LEVEL))
        delta = 1e-3 * (1 + np.abs(h))
        out = q.c + l * ((h - np.einsum("...d,...d->...", l, q.c) + delta) / np.sum(l * l, -1))[..., None]
        assert not np.any(s.contains(out, M_LEVEL)), "a point beyond the support hyperplane is contained"

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31))


def check_linear_map(set_type: SetType, examples: int = 30) -> None:
    """``linear_map`` and ``map_add``: samples of the exact image lie in the computed set."""

    def body(p: Parts, data: Any, seed: int) -> None:
        rng = np.random.default_rng(seed)
        s = _wrap(set_type, p)
        q = exact_parts(s)
        M = data.draw(linear_maps(p.dim))
        img = s.linear_map(M)
        ex = Parts(np.einsum("ij,...j->...i", M, q.c), M @ q.G, M @ q.S @ M.T)
        _assert_contains(img, sample_level_set(ex, M_LEVEL, 48, rng), M_LEVEL, "linear_map")
        d2 = M.shape[0]
        Gn = rng.normal(size=(d2, 2)) * 0.3
        A = rng.normal(size=(d2, d2)) * 0.2
        Sn = A @ A.T
        fused = s.map_add(M, Gn, Sn)
        if _sound(set_type):
            ex2 = Parts(ex.c, np.concatenate([np.broadcast_to(ex.G, ex.G.shape[:-1] + (ex.G.shape[-1],)),
                                              np.broadcast_to(Gn, ex.G.shape[:-2] + Gn.shape)], -1), ex.S + Sn)
            _assert_contains(fused, sample_level_set(ex2, M_LEVEL, 48, rng), M_LEVEL, "map_add")
        else:
            _check_moments(fused, Parts(ex.c, np.concatenate(
                [ex.G, np.broadcast_to(Gn, ex.G.shape[:-2] + Gn.shape)], -1), ex.S + Sn), "map_add")
        again = fused.map_add(np.eye(d2))  # ping-pong reuse must not corrupt the previous result
        np.testing.assert_allclose(np.asarray(again.support(np.ones(d2), M_LEVEL)),
                                   np.asarray(fused.support(np.ones(d2), M_LEVEL)), rtol=1e-9, atol=1e-12)

    _run(body, examples, prob_zonotope_parts(dims=(1, 2, 3)), st.data(), st.integers(0, 2**31))


def check_minkowski_sum(set_type: SetType, examples: int = 30) -> None:
    """``minkowski_sum`` (and ``translate``): exact sum of independent operands is contained."""

    def body(p: Parts, seed: int) -> None:
        rng = np.random.default_rng(seed)
        a = _wrap(set_type, p)
        q = Parts(rng.normal(size=p.c.shape), rng.normal(size=p.c.shape + (2,)) * 0.2,
                  np.eye(p.dim) * rng.uniform(0, 0.2))
        b = _wrap(set_type, q)
        pa, pb = exact_parts(a), exact_parts(b)
        ssum = a.minkowski_sum(b)
        ex = Parts(pa.c + pb.c, np.concatenate([np.broadcast_to(pa.G, pa.c.shape + pa.G.shape[-1:]),
                                                np.broadcast_to(pb.G, pb.c.shape + pb.G.shape[-1:])], -1),
                   pa.S + pb.S)
        _assert_contains(ssum, sample_level_set(ex, M_LEVEL, 48, rng), M_LEVEL, "minkowski_sum")
        v = rng.normal(size=p.dim)
        moved = a.translate(v)
        _assert_contains(moved, sample_level_set(Parts(pa.c + v, pa.G, pa.S), M_LEVEL, 32, rng), M_LEVEL, "translate")

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31))


def check_reduce(set_type: SetType, examples: int = 30) -> None:
    """``reduce(order)`` keeps at most ``floor(order·d)`` generators and encloses the original set."""

    def body(p: Parts, order: float, seed: int) -> None:
        rng = np.random.default_rng(seed)
        s = _wrap(set_type, p)
        q = exact_parts(s)
        red = s.reduce(order)
        c, G, E = red.confidence_parts(M_LEVEL)
        assert G.shape[-1] <= math.floor(order * p.dim + 1e-9), f"{G.shape[-1]} generators after reduce({order})"
        _assert_contains(red, sample_level_set(q, M_LEVEL, 64, rng), M_LEVEL, "reduce")

    _run(body, examples, prob_zonotope_parts(max_generators=12), st.sampled_from([1.0, 1.5, 2.0]), st.integers(0, 2**31))


def check_project(set_type: SetType, examples: int = 30) -> None:
    """``project(dims)``: samples of the exact projection (at the projected dimension's radius) lie inside."""

    def body(p: Parts, data: Any, seed: int) -> None:
        rng = np.random.default_rng(seed)
        s = _wrap(set_type, p)
        q = exact_parts(s)
        dims = data.draw(st.lists(st.integers(0, p.dim - 1), min_size=1, max_size=p.dim, unique=True))
        pr = s.project(dims)
        assert pr.dim == len(dims)
        idx = np.array(dims)
        ex = Parts(q.c[..., idx], q.G[..., idx, :], q.S[..., idx[:, None], idx])
        _assert_contains(pr, sample_level_set(ex, M_LEVEL, 48, rng), M_LEVEL, "project")

    _run(body, examples, prob_zonotope_parts(), st.data(), st.integers(0, 2**31))


def check_box(set_type: SetType, examples: int = 20) -> None:
    """``box(m)`` holds every sample of the bounded part plus the per-coordinate m-sigma interval."""

    def body(p: Parts, seed: int) -> None:
        s = _wrap(set_type, p)
        q = exact_parts(s)
        lo, hi = s.box(M_LEVEL)
        pts = sample_level_set(Parts(q.c, q.G, q.S * 0), M_LEVEL, 64, np.random.default_rng(seed))
        sd = np.sqrt(np.clip(np.einsum("...ii->...i", q.S), 0, None))
        tol = 1e-9 * (1 + np.abs(hi) + np.abs(lo))
        assert np.all(pts >= lo - tol) and np.all(pts <= hi + tol), "a bounded-part sample is outside box(m)"
        assert np.all(q.c + M_LEVEL * sd <= hi + tol) and np.all(q.c - M_LEVEL * sd >= lo - tol), "box(m) misses m sigma"

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31))


def check_stack_and_batch(set_type: SetType, examples: int = 15) -> None:
    """``stack`` adds a trailing batch axis; batched queries equal per-element queries."""

    def body(p: Parts, seed: int) -> None:
        rng = np.random.default_rng(seed)
        parts = [Parts(p.c + k, p.G[..., : max(0, p.G.shape[-1] - k)], p.S) for k in range(3)]
        sets = [_wrap(set_type, q) for q in parts]
        stacked = type(sets[0]).stack(sets)
        l = rng.normal(size=p.dim)
        h = np.asarray(stacked.support(l, M_LEVEL))
        for k, s in enumerate(sets):
            np.testing.assert_allclose(h[..., k], np.broadcast_to(s.support(l, M_LEVEL), h[..., k].shape), rtol=1e-12, atol=1e-12)

    _run(body, examples, prob_zonotope_parts(batch_shapes=((), (2,))), st.integers(0, 2**31))


def check_gaussian_coverage(set_type: SetType, examples: int = 1) -> None:
    """Monte Carlo: ``c + Gβ + N(0, Σ)`` (β a fixed vertex; G = 0 for non-bound-sound types) falls in
    the level-3 set with probability >= erf(3/√2). 20,000 draws per dimension d = 1..3; the check fails
    when the miss count exceeds the binomial quantile at 1 − 1e-6, so the false-alarm rate is <= 3e-6."""
    rng = np.random.default_rng(12345)
    p = math.erf(M_LEVEL / math.sqrt(2))
    n = 20000
    for d in (1, 2, 3):
        A = rng.normal(size=(d, d))
        S = A @ A.T
        G = rng.normal(size=(d, 3)) if _sound(set_type) else np.zeros((d, 0))
        s = set_type.wrap(np.zeros(d), G, S, m=M_LEVEL)
        beta = np.sign(rng.normal(size=G.shape[-1]))
        x = G @ beta + rng.multivariate_normal(np.zeros(d), S, size=n)
        misses = int(np.sum(~np.asarray(s.contains(x, M_LEVEL))))
        limit = binom.ppf(1 - 1e-6, n, 1 - p)
        assert misses <= limit, f"d={d}: {misses} of {n} Gaussian draws outside the level-3 set (limit {limit})"


def check_bad_input(set_type: SetType, examples: int = 1) -> None:
    """Wrong shapes, NaN and non-PSD covariances raise ``InputError``."""
    bad = [
        (np.zeros(2), np.zeros((3, 1)), None),
        (np.zeros(2), None, np.zeros((3, 3))),
        (np.array([np.nan, 0.0]), None, None),
        (np.zeros(2), None, np.array([[1.0, 0.0], [0.0, -1.0]])),
        (np.zeros(2), None, np.array([[1.0, 2.0], [0.0, 1.0]])),
    ]
    for c, G, S in bad:
        try:
            set_type.wrap(c, G, S, m=M_LEVEL)
        except InputError:
            continue
        raise AssertionError(f"wrap accepted bad input c={c}, G={None if G is None else G.shape}, Σ={S}")


SET_CHECKS: tuple[Callable[..., None], ...] = (
    check_radius, check_from_parts, check_support, check_contains, check_linear_map, check_minkowski_sum,
    check_reduce, check_project, check_box, check_stack_and_batch, check_gaussian_coverage, check_bad_input,
)


def set_type_checks(set_type: SetType, examples: int | None = None) -> Iterator[tuple[str, Callable[[], None]]]:
    """``(name, check)`` pairs for ``pytest.mark.parametrize``; each ``check()`` raises on failure."""
    for fn in SET_CHECKS:
        if examples is None:
            yield fn.__name__, (lambda fn=fn: fn(set_type))
        else:
            yield fn.__name__, (lambda fn=fn: fn(set_type, examples))


def check_set_type(set_type: SetType, examples: int | None = None) -> None:
    """Run every set-type check (raises ``AssertionError`` on the first failure)."""
    for _, check in set_type_checks(set_type, examples):
        check()


# ---------------------------------------------------------------------------------------------------
# collision checker checks
# ---------------------------------------------------------------------------------------------------
def _default_set_type() -> SetType:
    from safeguard_reference.sets import ProbZonotopeType

    return ProbZonotopeType()


def _signed_distance(obs: Any, p: np.ndarray) -> np.ndarray:
    """Signed distance ``(...)`` from points ``(..., d)`` to a static obstacle (negative inside)."""
    if isinstance(obs, Disk):
        return np.linalg.norm(p - obs.center, axis=-1) - obs.radius
    if isinstance(obs, Box):
        q = np.abs(p - obs.center) - obs.half_sizes
        outside = np.linalg.norm(np.clip(q, 0, None), axis=-1)
        return outside + np.minimum(np.max(q, axis=-1), 0.0)
    N, b = obs.halfspaces()
    slack = p @ N.T - b
    depth = np.max(slack, axis=-1)
    v = obs.vertices
    e = np.roll(v, -1, axis=0) - v
    rel = p[..., None, :] - v
    t = np.clip(np.einsum("...fd,fd->...f", rel, e) / np.einsum("fd,fd->f", e, e), 0, 1)
    dist = np.min(np.linalg.norm(rel - t[..., None] * e, axis=-1), axis=-1)
    return np.where(depth <= 0, depth, dist)


def _support_points_2d(c, G, E, f, K):
    th = np.linspace(0, 2 * np.pi, K, endpoint=False)
    L = np.stack([np.cos(th), np.sin(th)], -1)
    x = c[..., None, :] + np.einsum("...dg,...kg->...kd", G, np.sign(np.einsum("kd,...dg->...kg", L, G)))
    EL = np.einsum("...de,kd->...ke", E, L)
    nEL = np.linalg.norm(EL, axis=-1, keepdims=True)
    x = x + np.einsum("...de,...ke->...kd", E, EL / np.where(nEL > 0, nEL, 1.0)) + f * L
    return x, L


def _min_obstacle(obs: Any, L: np.ndarray) -> np.ndarray:
    if isinstance(obs, Disk):
        return L @ obs.center - obs.radius * np.linalg.norm(L, axis=-1)
    if isinstance(obs, Box):
        return L @ obs.center - np.abs(L) @ obs.half_sizes
    return np.min(L @ obs.vertices.T, axis=-1)


def brute_force_2d(s: ProbabilisticSet, obstacles: Sequence[Any], m: float, footprint: float,
                   K: int = 1440) -> tuple[np.ndarray, np.ndarray]:
    """Dense-sampling ground truth: ``(surely_hit, surely_free)`` each ``bool (...)``.

    surely_hit: a boundary point of the set (``K`` support points, footprint included) is inside an
    obstacle by more than ``δ``, or an obstacle's centre lies inside the sampled inner polygon by ``δ``.
    surely_free: some direction among ``K`` and the obstacles' normals separates with margin ``δ``
    (``δ = 1e-5 × scale``). Neither: a near-touching case; no claim."""
    c, G, E = (np.asarray(a, float) for a in s.confidence_parts(m))
    x, L = _support_points_2d(c, G, E, footprint, K)
    scale = 1 + np.abs(c).sum(-1) + np.abs(G).sum((-2, -1)) + np.abs(E).sum((-2, -1)) + footprint
    hit = np.zeros(c.shape[:-1], bool)
    free = np.ones(c.shape[:-1], bool)
    for obs in obstacles:
        sc = scale + np.abs(_obstacle_anchor(obs)).sum()
        delta = 1e-5 * sc
        hit |= np.any(_signed_distance(obs, x) < -delta[..., None], axis=-1)
        # obstacle centre inside the inner polygon (support points are CCW)
        o = _obstacle_anchor(obs)
        e = np.roll(x, -1, axis=-2) - x
        rel = o - x
        cross = (e[..., 0] * rel[..., 1] - e[..., 1] * rel[..., 0]) / np.maximum(np.linalg.norm(e, axis=-1), 1e-300)
        hit |= np.all(cross > delta[..., None], axis=-1)
        dirs = L
        if not isinstance(obs, Disk):
            N = obs.halfspaces()[0]
            dirs = np.concatenate([L, -N])
        hS = (np.einsum("kd,...d->...k", dirs, c) + np.sum(np.abs(np.einsum("kd,...dg->...kg", dirs, G)), -1)
              + np.linalg.norm(np.einsum("kd,...de->...ke", dirs, E), axis=-1) + footprint)
        free &= np.any(_min_obstacle(obs, dirs) - hS > delta[..., None], axis=-1)
    return hit, free


def _obstacle_anchor(obs: Any) -> np.ndarray:
    if isinstance(obs, (Box, Disk)):
        return obs.center
    return obs.vertices.mean(axis=0)


def check_checker_sound_2d(checker: CollisionChecker, set_type: SetType | None = None, examples: int = 40) -> None:
    """Never a false "disjoint" against dense sampling; if ``checker.exact``, also "disjoint" whenever a
    separating direction with margin exists."""
    st_ = set_type or _default_set_type()
    exact = bool(getattr(checker, "exact", False))

    def body(case: Any) -> None:
        p, obs, f = case
        s = _wrap(st_, p)
        res = np.asarray(checker.disjoint(s, obs, M_LEVEL, footprint=f))
        assert res.shape == p.c.shape[:-1]
        hit, free = brute_force_2d(s, obs, M_LEVEL, f)
        assert not np.any(res & hit), f"false 'disjoint' at {np.argwhere(res & hit).tolist()}"
        if exact:
            assert np.all(res[free]), f"exact checker missed a separation at {np.argwhere(free & ~res).tolist()}"

    _run(body, examples, checker_cases(d=2))


def check_checker_sound_3d(checker: CollisionChecker, set_type: SetType | None = None, examples: int = 20) -> None:
    """3-D: no sampled point of the level set (grown by the footprint) inside an obstacle is called disjoint."""
    st_ = set_type or _default_set_type()

    def body(case: Any, seed: int) -> None:
        p, obs, f = case
        s = _wrap(st_, p)
        res = np.asarray(checker.disjoint(s, obs, M_LEVEL, footprint=f))
        rng = np.random.default_rng(seed)
        pts = sample_level_set(exact_parts(s), M_LEVEL, 400, rng)
        u = rng.normal(size=pts.shape)
        pts = pts + f * u / np.linalg.norm(u, axis=-1, keepdims=True)
        hit = np.zeros(res.shape, bool)
        for o in obs:
            hit |= np.any(_signed_distance(o, pts) < -1e-9, axis=0)
        assert not np.any(res & hit), "false 'disjoint' in 3-D"

    _run(body, examples, checker_cases(d=3), st.integers(0, 2**31))


def check_checker_batch_and_moving(checker: CollisionChecker, set_type: SetType | None = None, examples: int = 10) -> None:
    """Batched results equal per-step results; a ``Moving`` obstacle equals its static shape per step."""
    st_ = set_type or _default_set_type()

    def body(case: Any) -> None:
        p, obs, f = case
        s = _wrap(st_, p)
        T = p.c.shape[-2]
        base = obs[0]
        shapes = [base, Disk(_obstacle_anchor(base) + 0.3, 0.4)]
        mv = Moving(lambda k: shapes[k % 2], dim=2)
        ti = np.arange(T) + 1
        got = np.asarray(checker.disjoint(s, [mv], M_LEVEL, time_indices=ti, footprint=f))
        for t in range(T):
            single = np.asarray(checker.disjoint(_wrap(st_, Parts(p.c[:, t:t + 1], p.G[:, t:t + 1], p.S[:, t:t + 1])),
                                                 [shapes[(t + 1) % 2]], M_LEVEL, footprint=f))
            np.testing.assert_array_equal(got[:, t], single[:, 0])

    _run(body, examples, checker_cases(d=2))


def check_checker_bad_input(checker: CollisionChecker, set_type: SetType | None = None, examples: int = 1) -> None:
    """Wrong shapes, NaN, non-PSD covariance, negative footprint and wrong obstacle dimension raise ``InputError``."""
    st_ = set_type or _default_set_type()
    good = st_.wrap(np.zeros((2, 3, 2)), np.ones((2, 3, 2, 1)) * 0.1, np.eye(2) * 0.01)
    box = Box([3.0, 0.0], [0.5, 0.5])
    calls = [
        lambda: checker.disjoint(good, [box], M_LEVEL, footprint=-1.0),
        lambda: checker.disjoint(good, [box], float("nan")),
        lambda: checker.disjoint(good, [box], M_LEVEL, time_indices=np.arange(5)),
        lambda: checker.disjoint(good, [Box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])], M_LEVEL),
        lambda: checker.disjoint(st_.wrap(np.zeros(2)), [box], M_LEVEL),
        lambda: checker.disjoint(good, ["not an obstacle"], M_LEVEL),
    ]
    try:
        from safeguard_reference.sets import ProbZonotope

        calls.append(lambda: checker.disjoint(ProbZonotope(np.zeros((1, 2)), np.zeros((1, 2, 0)),
                                                           np.array([[[1.0, 0.0], [0.0, -1.0]]])), [box], M_LEVEL))
        calls.append(lambda: checker.disjoint(ProbZonotope(np.array([[np.nan, 0.0]]), np.zeros((1, 2, 0)),
                                                           np.zeros((1, 2, 2))), [box], M_LEVEL))
    except ImportError:
        pass
    for i, call in enumerate(calls):
        try:
            call()
        except InputError:
            continue
        raise AssertionError(f"bad input #{i} was accepted")


def check_checker_against_reference(checker: CollisionChecker, reference: CollisionChecker,
                                    set_type: SetType | None = None, examples: int = 20) -> None:
    """``checker`` is never less conservative than ``reference``: checker disjoint ⇒ reference disjoint."""
    st_ = set_type or _default_set_type()

    def body(case: Any) -> None:
        p, obs, f = case
        s = _wrap(st_, p)
        a = np.asarray(checker.disjoint(s, obs, M_LEVEL, footprint=f))
        b = np.asarray(reference.disjoint(s, obs, M_LEVEL, footprint=f))
        assert not np.any(a & ~b), "checker says disjoint where the reference does not"

    _run(body, examples, checker_cases(d=2))


def collision_checker_checks(checker: CollisionChecker, reference_checker: CollisionChecker | None = None,
                             set_type: SetType | None = None,
                             examples: int | None = None) -> Iterator[tuple[str, Callable[[], None]]]:
    """``(name, check)`` pairs for a collision checker (add ``reference_checker`` to compare conservatism)."""
    fns: list[Callable[..., None]] = [check_checker_sound_2d, check_checker_sound_3d,
                                      check_checker_batch_and_moving, check_checker_bad_input]
    for fn in fns:
        kw = {} if examples is None else {"examples": examples}
        yield fn.__name__, (lambda fn=fn, kw=kw: fn(checker, set_type, **kw))
    if reference_checker is not None:
        kw = {} if examples is None else {"examples": examples}
        yield "check_checker_against_reference", (
            lambda kw=kw: check_checker_against_reference(checker, reference_checker, set_type, **kw))


def check_collision_checker(checker: CollisionChecker, reference_checker: CollisionChecker | None = None,
                            set_type: SetType | None = None, examples: int | None = None) -> None:
    """Run every collision-checker check."""
    for _, check in collision_checker_checks(checker, reference_checker, set_type, examples):
        check()
