"""Conformance checks for set types and collision checkers (like scikit-learn's ``check_estimator``).

Use them on your own plugin::

    from safeguard_core.testing import set_type_checks, check_set_type

    @pytest.mark.parametrize("name, check", list(set_type_checks(MySetType())))
    def test_my_set_type(name, check):
        check()

Semantics checked. A set stands for the random vector ``x = b + w``: ``b`` any point of its bounded (worst-case)
part, ``w`` its zero-mean Gaussian part, which the set itself samples (``sample_bounded``, ``sample_gaussian``;
generic defaults for zonotope data ``c + Gβ`` and ``E = r Σ^{1/2}``). Each operation is judged by
:mod:`safeguard_core.testing.oracle` against the true image of its *inputs'* random vectors, never against data
read back from the result: the result's level-``m`` set must hold every pushed bounded point (extreme points and
random ones; a hard check) and, for a fixed bounded point, the pushed Gaussian draws with probability at least
``erf(m/√2)`` (pooled Monte Carlo, false-alarm rate 1e-6 per check, power in :func:`check_gaussian_coverage`).
``from_parts`` is judged by the data it was given, ``c + Gβ + N(0, Σ)``. A set type declares ``sound_for_bounded``
(class attribute of its set class):

* True: the oracle checks ``from_parts``, ``linear_map``, ``map_add``, ``translate``, ``minkowski_sum``,
  ``reduce`` and ``project`` as above;
* False (e.g. ``gaussian``): where bounded data enters (``from_parts``/``map_add``/``minkowski_sum`` with
  generators) the type only has to match the mean and the covariance ``Σ + G Gᵀ/3`` of the uniform-β model; its
  Gaussian part is still checked by :func:`check_gaussian_coverage`.

Every check takes a ``seed`` (the same seed gives the same examples and draws) and hypothesis keeps no example
database: a kit run writes nothing into the user's tree and does not replay an earlier run's failures.

Collision checkers (``collision_checker_checks``) are compared with a brute-force oracle that shares nothing
with any checker: explicit points ``c + Gβ + E u`` of the level-``m`` set (boundary points, chord points, the
centre) tested by the obstacles' own point geometry, and obstacle points tested inside triangles of set
points (:func:`brute_force_2d`, :func:`brute_force_3d`). :func:`check_checker_brute_force` runs it on
thousands of random near-touching sets per vectorized ``disjoint`` call (``n_sets``, default 24,000 in 2-D and
6,000 in 3-D, about 4 s and 1.5 s for the reference ``exact`` checker). In 3-D the point witnesses only prove
collisions; :func:`check_checker_gauge_3d` adds an exact oracle for both answers: the gauge of the obstacle centre
with respect to the set ⊕ footprint ⊕ obstacle shape, bracketed by an exact support-function ratio from below and
a linear program over an inscribed polytope from above (:func:`gauge_bounds_3d`), on sets placed within 1e-5 … 1e-2
of touching. The kit uses only the checker and the set type it is given (without one, the registered
``probzonotope`` through a ``Session``; no plugin import).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

import numpy as np
from hypothesis import given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from scipy.stats import chi2

from ..contract.errors import InputError
from ..contract.kinds import CollisionChecker, ProbabilisticSet, SetType, every_ellipsoid
from ..contract.world import Box, Disk, Moving, Obstacle, Polygon
from . import oracle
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


def sample_confidence_set(s: ProbabilisticSet, m: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points ``(n, ..., d)`` of the set's own level-``m`` set ``c ⊕ Z(0, G) ⊕ Σ_j Ell(F_j) ⊕ Ell(E)``
    (:meth:`~safeguard_core.contract.kinds.ProbabilisticSet.confidence_shapes`, every part as the type labels it):
    the first half with ``β`` at box vertices and every ellipsoid term on its sphere, the rest inside."""
    c, G, F, E = (np.asarray(a, dtype=float) for a in s.confidence_shapes(m))
    d = c.shape[-1]
    every = every_ellipsoid(F, E)
    batch = np.broadcast_shapes(c.shape[:-1], G.shape[:-2], every.shape[:-3])
    half = n // 2
    beta = rng.uniform(-1, 1, size=(n,) + batch + (G.shape[-1],))
    beta[:half] = np.sign(beta[:half])
    u = rng.normal(size=(n,) + batch + (every.shape[-3], d))
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-300)
    u[half:] *= rng.uniform(0, 1, size=(n - half,) + batch + (every.shape[-3], 1)) ** (1.0 / d)
    return c + np.einsum("...dg,n...g->n...d", G, beta) + np.einsum("...kde,n...ke->n...d", every, u)


def support_point(s: ProbabilisticSet, l: np.ndarray, m: float) -> np.ndarray:
    """A point ``(..., d)`` of the level-``m`` set maximising ``lᵀx``, from its own parts: ``c + G sign(Gᵀl) +
    Σ_j F_j F_jᵀl / |F_jᵀl|`` over every ellipsoid (bounded ones and the Gaussian ``E``)."""
    c, G, F, E = (np.asarray(a, dtype=float) for a in s.confidence_shapes(m))
    every = every_ellipsoid(F, E)
    x = c + np.einsum("...dg,...g->...d", G, np.sign(np.einsum("...dg,...d->...g", G, l)))
    Fl = np.einsum("...kde,...d->...ke", every, l)
    n = np.linalg.norm(Fl, axis=-1, keepdims=True)
    return x + np.einsum("...kde,...ke->...d", every, Fl / np.where(n > 0, n, 1.0))


def _assert_contains(s: ProbabilisticSet, pts: np.ndarray, m: float, what: str) -> None:
    c = np.asarray(s.center)
    inner = c + (pts - c) * (1 - SHRINK)
    ok = np.asarray(s.contains(inner, m))
    if not np.all(ok):
        raise AssertionError(f"{what}: {int(np.sum(~ok))} of {ok.size} sampled points are not contained")


def _align(a: np.ndarray, like: np.ndarray) -> np.ndarray:
    """Samples ``a (n, ..., d)`` shaped to pair with ``like (n, ..., d)``: missing batch axes inserted after the sample
    axis (numpy would align them from the right), then broadcast."""
    a = a.reshape(a.shape[:1] + (1,) * (like.ndim - a.ndim) + a.shape[1:])
    return np.broadcast_to(a, np.broadcast_shapes(a.shape, like.shape))


def _no_bounded_misses(s: ProbabilisticSet, img: oracle.Image, what: str) -> None:
    """Every bounded image point is in the level-``M_LEVEL`` result (at once, so hypothesis shrinks the example)."""
    out = oracle.bounded_misses(s, img, M_LEVEL)
    if out:
        raise AssertionError(f"{what}: {out} of {img.bounded[..., 0].size} bounded image points are not contained")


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


def _run(fn: Callable[..., None], examples: int, *strategies: Any, seed: int = 0) -> None:
    """``fn`` over ``examples`` hypothesis examples, reproducibly: a fixed ``seed`` and no example database (the kit
    writes nothing into the user's tree and does not replay failures of earlier runs)."""
    test = settings(max_examples=examples, deadline=None, database=None)(given(*strategies)(fn))
    hypothesis_seed(seed)(test)()


# ---------------------------------------------------------------------------------------------------
# set type checks
# ---------------------------------------------------------------------------------------------------
def check_radius(set_type: SetType, examples: int = 10, seed: int = 0) -> None:
    """A unit Gaussian's level-m set has support ``√χ²_d⁻¹(erf(m/√2))`` in every unit direction."""
    for d in (1, 2, 3):
        s = set_type.wrap(np.zeros(d), None, np.eye(d), m=M_LEVEL)
        for i in range(d):
            e = np.eye(d)[i]
            np.testing.assert_allclose(s.support(e, M_LEVEL), level_radius(M_LEVEL, d), rtol=1e-9)


def check_from_parts(set_type: SetType, examples: int = 30, seed: int = 0) -> None:
    """The wrapped set holds the random vector ``c + Gβ + N(0, Σ)`` of the data it was built from (the oracle
    samples the data, not the set); not-bound-sound types must match its mean and covariance instead."""
    tally = oracle.Tally("from_parts", M_LEVEL)

    def body(p: Parts, draw_seed: int) -> None:
        s = _wrap(set_type, p)
        assert s.dim == p.dim
        if _sound(set_type):
            img = oracle.image_of_parts(p.c, p.G, p.S, np.random.default_rng(draw_seed))
            _no_bounded_misses(s, img, "from_parts")
            tally.add(s, img, "from_parts")
        else:
            _check_moments(s, p, "from_parts")

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31), seed=seed)
    tally.verdict()


def check_support(set_type: SetType, examples: int = 30, seed: int = 0) -> None:
    """``support`` bounds every sample and is attained (its support point is contained)."""

    def body(p: Parts, seed: int) -> None:
        rng = np.random.default_rng(seed)
        s = _wrap(set_type, p)
        l = rng.normal(size=np.shape(s.center))
        h = np.asarray(s.support(l, M_LEVEL))
        pts = sample_confidence_set(s, M_LEVEL, 128, rng)
        proj = np.einsum("n...d,...d->n...", pts, l)
        scale = 1 + np.abs(h)
        assert np.all(proj <= h + 1e-9 * scale), "a sample exceeds the support function"
        x = support_point(s, l, M_LEVEL)
        np.testing.assert_allclose(np.einsum("...d,...d->...", x, l), h, rtol=1e-8, atol=1e-9)
        _assert_contains(s, x[None], M_LEVEL, "support point")

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31), seed=seed)


def check_contains(set_type: SetType, examples: int = 30, seed: int = 0) -> None:
    """``contains`` accepts samples and rejects points beyond a supporting hyperplane."""

    def body(p: Parts, seed: int) -> None:
        rng = np.random.default_rng(seed)
        s = _wrap(set_type, p)
        _assert_contains(s, sample_confidence_set(s, M_LEVEL, 64, rng), M_LEVEL, "contains(samples)")
        c = np.asarray(s.center)
        l = rng.normal(size=c.shape)
        h = np.asarray(s.support(l, M_LEVEL))
        delta = 1e-3 * (1 + np.abs(h))
        out = c + l * ((h - np.einsum("...d,...d->...", l, c) + delta) / np.sum(l * l, -1))[..., None]
        assert not np.any(s.contains(out, M_LEVEL)), "a point beyond the support hyperplane is contained"

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31), seed=seed)


def check_linear_map(set_type: SetType, examples: int = 30, seed: int = 0) -> None:
    """``linear_map`` and ``map_add``: the result holds the image of the input's own random vector (its
    ``sample_bounded``/``sample_gaussian``), plus, for ``map_add``, the entering ``Gβ + N(0, Σ)``."""
    maps, fused_tally = oracle.Tally("linear_map", M_LEVEL), oracle.Tally("map_add", M_LEVEL)

    def body(p: Parts, data: Any, draw_seed: int) -> None:
        rng = np.random.default_rng(draw_seed)
        s = _wrap(set_type, p)
        M = data.draw(linear_maps(p.dim))
        img = s.linear_map(M)
        d2 = M.shape[0]
        Gn = rng.normal(size=(d2, 2)) * 0.3
        A = rng.normal(size=(d2, d2)) * 0.2
        Sn = A @ A.T
        fused = s.map_add(M, Gn, Sn)
        if _sound(set_type):
            x = oracle.image_of(s, rng).map(lambda v: np.einsum("ij,...j->...i", M, v))
            _no_bounded_misses(img, x, "linear_map")
            maps.add(img, x, "linear_map")
            entering = oracle.image_of_parts(np.zeros(d2), Gn, Sn, rng, nb=x.bounded.shape[0], ng=x.gaussian.shape[0])
            y = oracle.Image(
                x.bounded + _align(entering.bounded, x.bounded), x.gaussian + _align(entering.gaussian, x.gaussian)
            )
            _no_bounded_misses(fused, y, "map_add")
            fused_tally.add(fused, y, "map_add")
        else:
            q = exact_parts(s)
            ex = Parts(np.einsum("ij,...j->...i", M, q.c), M @ q.G, M @ q.S @ M.T)
            _assert_contains(img, sample_level_set(ex, M_LEVEL, 48, rng), M_LEVEL, "linear_map")
            _check_moments(
                fused,
                Parts(ex.c, np.concatenate([ex.G, np.broadcast_to(Gn, ex.G.shape[:-2] + Gn.shape)], -1), ex.S + Sn),
                "map_add",
            )
        again = fused.map_add(np.eye(d2))  # ping-pong reuse must not corrupt the previous result
        np.testing.assert_allclose(
            np.asarray(again.support(np.ones(d2), M_LEVEL)),
            np.asarray(fused.support(np.ones(d2), M_LEVEL)),
            rtol=1e-9,
            atol=1e-12,
        )

    _run(body, examples, prob_zonotope_parts(dims=(1, 2, 3)), st.data(), st.integers(0, 2**31), seed=seed)
    maps.verdict()
    fused_tally.verdict()


def check_minkowski_sum(set_type: SetType, examples: int = 30, seed: int = 0) -> None:
    """``minkowski_sum`` (and ``translate``): the sum holds ``x_a + x_b`` of the operands' own independent random
    vectors (extreme points paired with extreme points: every vertex sum of two zonotopes is such a pair)."""
    sums, moves = oracle.Tally("minkowski_sum", M_LEVEL), oracle.Tally("translate", M_LEVEL)

    def body(p: Parts, draw_seed: int) -> None:
        rng = np.random.default_rng(draw_seed)
        a = _wrap(set_type, p)
        q = Parts(
            rng.normal(size=p.c.shape), rng.normal(size=p.c.shape + (2,)) * 0.2, np.eye(p.dim) * rng.uniform(0, 0.2)
        )
        b = _wrap(set_type, q)
        ssum = a.minkowski_sum(b)
        v = rng.normal(size=p.dim)
        moved = a.translate(v)
        if _sound(set_type):
            xa, xb = oracle.image_of(a, rng), oracle.image_of(b, rng)
            x = oracle.Image(
                xa.bounded + _align(xb.bounded, xa.bounded), xa.gaussian + _align(xb.gaussian, xa.gaussian)
            )
            _no_bounded_misses(ssum, x, "minkowski_sum")
            sums.add(ssum, x, "minkowski_sum")
            y = xa.map(lambda u: u + v, lambda u: u)
            _no_bounded_misses(moved, y, "translate")
            moves.add(moved, y, "translate")
        else:
            _check_moments(
                ssum,
                Parts(
                    p.c + q.c,
                    np.concatenate(
                        [
                            np.broadcast_to(p.G, p.c.shape + p.G.shape[-1:]),
                            np.broadcast_to(q.G, q.c.shape + q.G.shape[-1:]),
                        ],
                        -1,
                    ),
                    p.S + q.S,
                ),
                "minkowski_sum",
            )

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31), seed=seed)
    sums.verdict()
    moves.verdict()


def check_reduce(set_type: SetType, examples: int = 30, seed: int = 0) -> None:
    """``reduce(order)`` keeps at most ``floor(order·d)`` generators and holds the original set's random vector. The
    reduced set is a sum of four wrapped operands, as reach builds them step by step, so a type that keeps each
    operand's bounded part as its own piece (an ellipsoid per sum) has something to reduce."""
    tally = oracle.Tally("reduce", M_LEVEL)

    def body(p: Parts, order: float, draw_seed: int) -> None:
        rng = np.random.default_rng(draw_seed)
        s = _wrap(set_type, p)
        for _ in range(3):
            q = Parts(np.zeros(p.c.shape), rng.normal(size=p.c.shape + (2,)) * 0.3, np.zeros(p.S.shape))
            s = s.minkowski_sum(_wrap(set_type, q))
        x = oracle.image_of(s, rng) if _sound(set_type) else None
        red = s.reduce(order)
        g = red.n_generators
        assert g <= math.floor(order * p.dim + 1e-9), f"{g} generators after reduce({order})"
        if x is not None:
            _no_bounded_misses(red, x, "reduce")
            tally.add(red, x, "reduce")
        else:
            _assert_contains(red, sample_level_set(exact_parts(s), M_LEVEL, 64, rng), M_LEVEL, "reduce")

    _run(
        body,
        examples,
        prob_zonotope_parts(max_generators=12),
        st.sampled_from([1.0, 1.5, 2.0]),
        st.integers(0, 2**31),
        seed=seed,
    )
    tally.verdict()


def check_project(set_type: SetType, examples: int = 30, seed: int = 0) -> None:
    """``project(dims)`` holds the projection of the set's own random vector (the level-m claim in the projected
    dimension: a smaller χ² radius than the full set's, which the projection may use)."""
    tally = oracle.Tally("project", M_LEVEL)

    def body(p: Parts, data: Any, draw_seed: int) -> None:
        rng = np.random.default_rng(draw_seed)
        s = _wrap(set_type, p)
        dims = data.draw(st.lists(st.integers(0, p.dim - 1), min_size=1, max_size=p.dim, unique=True))
        pr = s.project(dims)
        assert pr.dim == len(dims)
        idx = np.array(dims)
        if _sound(set_type):
            x = oracle.image_of(s, rng).map(lambda u: u[..., idx])
            _no_bounded_misses(pr, x, "project")
            tally.add(pr, x, "project")
        else:
            q = exact_parts(s)
            ex = Parts(q.c[..., idx], q.G[..., idx, :], q.S[..., idx[:, None], idx])
            _assert_contains(pr, sample_level_set(ex, M_LEVEL, 48, rng), M_LEVEL, "project")

    _run(body, examples, prob_zonotope_parts(), st.data(), st.integers(0, 2**31), seed=seed)
    tally.verdict()


def check_box(set_type: SetType, examples: int = 20, seed: int = 0) -> None:
    """``box(m)`` holds every sample of the bounded part plus the per-coordinate m-sigma interval."""

    def body(p: Parts, seed: int) -> None:
        s = _wrap(set_type, p)
        lo, hi = s.box(M_LEVEL)
        pts = s.sample_bounded(np.random.default_rng(seed), 64)  # the type's own bounded part, extremes first
        c, _, _, E = s.confidence_shapes(1.0)  # the Gaussian part: E = r Σ^{1/2}
        r1 = level_radius(1.0, s.dim)
        sd = np.sqrt(np.clip(np.einsum("...ij,...ij->...i", E, E), 0, None)) / r1
        tol = 1e-9 * (1 + np.abs(hi) + np.abs(lo))
        assert np.all(pts >= lo - tol) and np.all(pts <= hi + tol), "a bounded-part sample is outside box(m)"
        # the m-sigma interval about the bounded part's extremes in each coordinate (box's claim per coordinate)
        pad = M_LEVEL * sd
        assert np.all(pts.max(0) + pad <= hi + tol) and np.all(pts.min(0) - pad >= lo - tol), "box(m) misses m sigma"
        assert np.all(np.asarray(c) + pad <= hi + tol) and np.all(np.asarray(c) - pad >= lo - tol), (
            "box(m) misses m sigma"
        )

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31), seed=seed)


def check_stack_and_batch(set_type: SetType, examples: int = 15, seed: int = 0) -> None:
    """``stack`` adds a trailing batch axis; batched queries equal per-element queries."""

    def body(p: Parts, seed: int) -> None:
        rng = np.random.default_rng(seed)
        parts = [Parts(p.c + k, p.G[..., : max(0, p.G.shape[-1] - k)], p.S) for k in range(3)]
        sets = [_wrap(set_type, q) for q in parts]
        stacked = type(sets[0]).stack(sets)
        l = rng.normal(size=p.dim)
        h = np.asarray(stacked.support(l, M_LEVEL))
        for k, s in enumerate(sets):
            np.testing.assert_allclose(
                h[..., k], np.broadcast_to(s.support(l, M_LEVEL), h[..., k].shape), rtol=1e-12, atol=1e-12
            )

    _run(body, examples, prob_zonotope_parts(batch_shapes=((), (2,))), st.integers(0, 2**31), seed=seed)


def check_gaussian_coverage(set_type: SetType, examples: int = 1, seed: int = 0) -> None:
    """Monte Carlo, with power: every operation on purely Gaussian inputs (``G = 0``, ``d = 1..3``, where the Gaussian
    part alone decides) holds ``N(0, Σ)``'s image with probability >= erf(3/√2), pooled over the dimensions:
    60,000 draws per operation. The false-alarm rate is ``oracle.ALPHA`` = 1e-6 per operation; the power
    (``oracle.power``) against a miss rate 1.5× the nominal 0.27 % is 0.86, against 2× 1 − 5e-9 (a χ² radius
    ×0.9 in 2-D misses 0.83 %, 3.1×: power 1 − 1e-16). Bound-sound types only check the Gaussian part here; the bounded
    part is each operation's own check."""
    rng = np.random.default_rng(12345 + seed)
    n = 20000
    tallies = {
        name: oracle.Tally(f"gaussian coverage of {name}", M_LEVEL)
        for name in ("from_parts", "linear_map", "map_add", "minkowski_sum", "project", "reduce")
    }
    for d in (1, 2, 3):
        A = rng.normal(size=(d, d))
        S = A @ A.T
        s = set_type.wrap(np.zeros(d), None, S, m=M_LEVEL)
        x = oracle.image_of_parts(np.zeros(d), np.zeros((d, 0)), S, rng, nb=1, ng=n)
        tallies["from_parts"].add(s, x, f"d={d}")
        M = rng.normal(size=(d, d))
        tallies["linear_map"].add(s.linear_map(M), x.map(lambda v: v @ M.T), f"d={d}")
        B = rng.normal(size=(d, d)) * 0.5
        Sn = B @ B.T
        entering = oracle.image_of_parts(np.zeros(d), np.zeros((d, 0)), Sn, rng, nb=1, ng=n)
        y = oracle.Image(x.bounded @ M.T, x.gaussian @ M.T + entering.gaussian)
        tallies["map_add"].add(s.map_add(M, None, Sn), y, f"d={d}")
        other = set_type.wrap(np.zeros(d), None, Sn, m=M_LEVEL)
        tallies["minkowski_sum"].add(
            s.minkowski_sum(other), oracle.Image(x.bounded, x.gaussian + entering.gaussian), f"d={d}"
        )
        dims = list(range(0, d, 2)) or [0]
        tallies["project"].add(s.project(dims), x.map(lambda v: v[..., dims]), f"d={d}")
        tallies["reduce"].add(s.reduce(1.0), x, f"d={d}")
    for t in tallies.values():
        t.verdict()


def check_bad_input(set_type: SetType, examples: int = 1, seed: int = 0) -> None:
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


def check_relevel(set_type: SetType, examples: int = 20, seed: int = 0) -> None:
    """``relevel(levels, m)`` (optional; the risk bound's fast path): centres are kept and the level-``m`` support of
    the result equals each set's own level-``levels`` support in random directions. A type without it (``relevel``
    answers None) passes: the risk bound then asks the checker at every level itself."""

    def body(p: Parts, seed: int) -> None:
        rng = np.random.default_rng(seed)
        s = _wrap(set_type, p)
        batch = np.shape(s.center)[:-1]
        levels = rng.uniform(0.05, 8.0, size=batch)
        out = s.relevel(levels, M_LEVEL)
        if out is None:
            return
        assert isinstance(out, ProbabilisticSet), f"relevel: expected a ProbabilisticSet, got {type(out).__name__}"
        np.testing.assert_array_equal(np.asarray(out.center), np.asarray(s.center), err_msg="relevel moved centres")
        for _ in range(4):
            l = rng.normal(size=np.shape(s.center))
            want = np.empty(batch)
            for idx in np.ndindex(*batch):  # each set at its own level, by the set's own support function
                want[idx] = np.asarray(s.support(l, float(levels[idx])))[idx]
            np.testing.assert_allclose(
                np.asarray(out.support(l, M_LEVEL)),
                want,
                rtol=1e-9,
                atol=1e-9,
                err_msg="relevel: the level-m support differs from the own level's",
            )

    _run(body, examples, prob_zonotope_parts(), st.integers(0, 2**31), seed=seed)


def check_interval_sets(set_type: SetType, examples: int = 20, seed: int = 0) -> None:
    """Time-interval sets (``safeguard_core.analysis.intervals.interval_sets``: the type's own ``interval_sets`` or
    the generic hull of ``parts``/``like`` types): for step sets of this type along a short random motion (each
    step's generators carried on a little, as reach's are) and random chord deviations ``δ``, every point of the hull
    of two consecutive level-m sets grown by ``δ`` — the sets' own points (``confidence_shapes``, box vertices and
    ellipsoid spheres included), random convex combinations, offsets of length ``<= δ`` — is ``contains``-ed by the
    interval set. A type that supports neither is refused in one line (continuous checks then need
    ``[safeguard] continuous = false``)."""
    from ..analysis.intervals import interval_sets

    rng = np.random.default_rng(seed)
    for _ in range(examples):
        d, g, T = int(rng.choice([2, 3])), int(rng.integers(0, 6)), 3
        c = np.cumsum(rng.normal(size=(T, d)) * rng.choice([0.01, 0.3]), axis=0)
        G = np.empty((T, d, g))
        G[0] = rng.normal(size=(d, g)) * 0.1
        for k in range(1, T):
            G[k] = G[k - 1] + rng.normal(size=(d, g)) * 0.02
        A = rng.normal(size=(T, d, d)) * 10.0 ** rng.uniform(-2, -0.5)
        S = A @ np.swapaxes(A, -1, -2)
        sets = set_type.wrap(c, G, S, m=M_LEVEL)
        delta = rng.uniform(0.0, 0.05, T - 1) * (rng.random(T - 1) < 0.7)
        try:
            inter = interval_sets(sets, delta)
        except InputError as exc:
            assert "continuous = false" in str(exc) and "\n" not in str(exc), f"interval_sets: {exc}"
            return
        n = 64
        pts = sample_confidence_set(sets, M_LEVEL, n, rng)  # (n, T, d)
        for k in range(T - 1):
            s = rng.uniform(0.0, 1.0, (n, 1))
            s[: n // 4], s[n // 4 : n // 2] = 0.0, 1.0
            e = rng.normal(size=(n, d))
            e *= (delta[k] * rng.uniform(0, 1, (n, 1)) ** (1 / d)) / np.maximum(
                np.linalg.norm(e, axis=1, keepdims=True), 1e-300
            )
            q = (1 - s) * pts[:, k] + s * pts[rng.permutation(n), k + 1] + e
            inside = np.asarray(inter.contains(q[:, None, :], M_LEVEL))[:, k]
            assert inside.all(), (
                f"interval_sets: {int(np.count_nonzero(~inside))} of {n} points of the hull of steps {k} and {k + 1} "
                f"(grown by {delta[k]:.3g}) outside interval {k} ({d}-D, {g} generators)"
            )


SET_CHECKS: tuple[Callable[..., None], ...] = (
    check_radius,
    check_from_parts,
    check_support,
    check_contains,
    check_linear_map,
    check_minkowski_sum,
    check_reduce,
    check_project,
    check_box,
    check_stack_and_batch,
    check_gaussian_coverage,
    check_bad_input,
    check_relevel,
    check_interval_sets,
)


def set_type_checks(
    set_type: SetType, examples: int | None = None, seed: int = 0
) -> Iterator[tuple[str, Callable[[], None]]]:
    """``(name, check)`` pairs for ``pytest.mark.parametrize``; each ``check()`` raises on failure. The same
    ``seed`` gives the same examples and draws (no hypothesis database is read or written)."""
    for fn in SET_CHECKS:
        if examples is None:
            yield fn.__name__, functools.partial(fn, set_type, seed=seed)
        else:
            yield fn.__name__, functools.partial(fn, set_type, examples, seed=seed)


def check_set_type(set_type: SetType, examples: int | None = None, seed: int = 0) -> None:
    """Run every set-type check (raises ``AssertionError`` on the first failure)."""
    for _, check in set_type_checks(set_type, examples, seed):
        check()


# ---------------------------------------------------------------------------------------------------
# collision checker checks
# ---------------------------------------------------------------------------------------------------
def _set_type(set_type: SetType | None) -> SetType:
    """The caller's set type, or the registered ``probzonotope`` found through a ``Session`` (the kit imports no
    plugin; pass ``set_type`` when the reference plugins are not installed)."""
    if set_type is not None:
        return set_type
    from ..contract.registry import Session

    return Session().build("set_type", "probzonotope")


# --- brute-force oracles: explicit points of the set, tested by the obstacles' own geometry ---------
#
# A witness is an explicit point ``p = c + Gβ + E u`` (``|β|∞ <= 1``, ``|u|₂ <= 1``) of the level-m set
# ``S``, or a convex combination of such points (``S`` is convex). ``S ⊕ D_f`` meets an obstacle ``O`` iff
# ``dist(p, O) <= f`` for some ``p ∈ S``; a witness with signed distance ``< f − δ`` proves "not disjoint".
# Nothing here calls a collision checker or shares its geometry: no Minkowski polygons, no whitening, no
# direction search over a continuum.
ORACLE_DIRECTIONS_2D = 256
ORACLE_CHORD_POINTS = 2
ORACLE_DIRECTIONS_3D = 400
ORACLE_INTERIOR_3D = 64
ORACLE_MARGIN = 1e-6


def _signed_distance(obs: Any, p: np.ndarray) -> np.ndarray:
    """Signed distance ``(...)`` from points ``(..., d)`` to a static obstacle (negative inside)."""
    if isinstance(obs, Disk):
        return np.linalg.norm(p - obs.center, axis=-1) - obs.radius
    if isinstance(obs, Box):
        q = np.abs(p - obs.center) - obs.half_sizes
        outside = np.linalg.norm(np.clip(q, 0, None), axis=-1)
        return outside + np.minimum(np.max(q, axis=-1), 0.0)
    N, b = obs.halfspaces()
    depth = np.max(p @ N.T - b, axis=-1)
    return np.where(depth <= 0, depth, _polygon_distance(obs, p))


def _polygon_distance(obs: Any, p: np.ndarray) -> np.ndarray:
    """Distance ``(...)`` from points ``(..., 2)`` to the boundary of a convex polygon (its edges)."""
    v = _ccw_outline(obs)
    e = np.roll(v, -1, axis=0) - v
    rel = p[..., None, :] - v
    t = np.clip(np.einsum("...fd,fd->...f", rel, e) / np.einsum("fd,fd->f", e, e), 0, 1)
    return np.min(np.linalg.norm(rel - t[..., None] * e, axis=-1), axis=-1)


def _closer_than(obs: Any, p: np.ndarray, thr: np.ndarray) -> np.ndarray:
    """``signed_distance(obs, p) < thr`` for points ``(..., d)``, ``thr`` broadcast to ``(...)``; for polygons the
    edge distances are formed only for points outside by less than ``thr`` (the rest is decided by halfspaces)."""
    if not isinstance(obs, Polygon):
        return _signed_distance(obs, p) < thr
    N, b = obs.halfspaces()
    mx = np.max(p @ N.T - b, axis=-1)
    thr = np.broadcast_to(thr, mx.shape)
    out = mx < np.minimum(thr, 0.0)
    near = (mx >= 0) & (mx < thr)
    if np.any(near):
        out[near] = _polygon_distance(obs, p[near]) < thr[near]
    return out | ((mx < 0) & (thr > 0))


def _obstacle_anchor(obs: Any) -> np.ndarray:
    if isinstance(obs, (Box, Disk)):
        return obs.center
    return obs.vertices.mean(axis=0)


def _ccw_outline(obs: Any) -> np.ndarray:
    """CCW vertices ``(n, 2)`` of a 2-D box or polygon."""
    if isinstance(obs, Box):
        return obs.center + obs.half_sizes * np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    return np.asarray(obs.vertices, float)


def _obstacle_inner_points_2d(obs: Any, depth: float) -> np.ndarray:
    """Points ``(M, 2)`` of a 2-D obstacle at depth ``>= depth`` inside it (a disk: its centre, which the
    caller tests against ``S ⊕ D_{f+ρ}``): the anchor, and the vertices and edge midpoints pulled towards it.
    Depth is concave on a convex body, so ``p + τ(a − p)`` from a boundary point ``p`` is ``>= τ·depth(a)``
    deep."""
    a = _obstacle_anchor(obs)
    if isinstance(obs, Disk):
        return a[None]
    v = _ccw_outline(obs)
    ring = np.concatenate([v, 0.5 * (v + np.roll(v, -1, axis=0))])
    da = -float(_signed_distance(obs, a))
    tau = min(1.0, 2.0 * depth / da) if da > 0 else 1.0
    return np.concatenate([a[None], ring + tau * (a - ring)])


def _directions_2d(K: int) -> np.ndarray:
    th = 2 * np.pi * np.arange(K) / K
    return np.stack([np.cos(th), np.sin(th)], -1)


def _directions_3d(K: int) -> np.ndarray:
    """Fibonacci sphere: ``K`` nearly uniform unit vectors."""
    i = np.arange(K) + 0.5
    z = 1 - 2 * i / K
    r = np.sqrt(1 - z * z)
    ph = np.pi * (1 + math.sqrt(5)) * i
    return np.stack([r * np.cos(ph), r * np.sin(ph), z], -1)


def _extreme_points(c: np.ndarray, G: np.ndarray, E: np.ndarray, L: np.ndarray) -> np.ndarray:
    """``(n, K, d)``: for each direction ``l``, the point ``c + Gβ + Σ_j E_j u_j`` with β the vertex ``sign(Gᵀl)`` and
    ``u_j`` the unit vector ``E_jᵀl/|E_jᵀl|`` (a boundary point of ``S``, the sum of every part's support point;
    ``u_j = 0`` where ``E_jᵀl = 0``). ``E (n, J, d, d)``: every ellipsoid, bounded ones and the Gaussian one."""
    beta = np.sign(L @ G)  # (n, K, g)
    u = L @ E  # (n, J, K, d): rows l_kᵀ E_j
    nu = np.linalg.norm(u, axis=-1, keepdims=True)
    u = np.divide(u, nu, out=np.zeros_like(u), where=nu > 0)
    return c[:, None, :] + beta @ np.swapaxes(G, -1, -2) + np.sum(u @ np.swapaxes(E, -1, -2), axis=1)


def _flat_parts(s: ProbabilisticSet, m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, ...]]:
    """``(c (n, d), G (n, d, g), E (n, J, d, d), batch)``: the level-``m`` set's own parts (``confidence_shapes``),
    flat over the batch; ``E`` stacks every ellipsoid, the bounded ones first and the Gaussian one last."""
    c, G, F, E = (np.asarray(a, float) for a in s.confidence_shapes(m))
    batch = np.broadcast_shapes(c.shape[:-1], G.shape[:-2], F.shape[:-3], E.shape[:-2])
    d, g = c.shape[-1], G.shape[-1]
    n = int(np.prod(batch, dtype=int))
    every = np.broadcast_to(every_ellipsoid(F, E), batch + (F.shape[-3] + 1, d, d))
    return (
        np.broadcast_to(c, batch + (d,)).reshape(n, d),
        np.broadcast_to(G, batch + (d, g)).reshape(n, d, g),
        every.reshape((n,) + every.shape[-3:]),
        batch,
    )


def _one_ellipsoid(E: np.ndarray, what: str) -> np.ndarray:
    """The single ellipsoid ``(n, d, d)`` of sets without bounded ellipsoids (the gauge oracle's linear programs
    take one); sets with bounded ellipsoids are refused in one line."""
    if E.shape[1] > 1 and np.any(E[:, :-1]):
        raise NotImplementedError(
            f"{what}: expected sets c + Gβ + Eu (one ellipsoid), got sets with {E.shape[1] - 1} bounded ellipsoid(s); "
            "brute_force_2d / brute_force_3d handle sums of ellipsoids"
        )
    return E[:, -1]


def _scale(c: np.ndarray, G: np.ndarray, E: np.ndarray, footprint: float) -> np.ndarray:
    return 1 + np.abs(c).sum(-1) + np.abs(G).sum((-2, -1)) + np.abs(E).sum((-3, -2, -1)) + footprint


def _hits_2d(c, G, E, obs, f, K, J, margin):
    """``(hit (n,), free (n,))`` against one static obstacle; flat batch ``n``."""
    L = _directions_2d(K)
    x = _extreme_points(c, G, E, L)  # CCW boundary points of S
    delta = margin * (_scale(c, G, E, f) + np.abs(_obstacle_anchor(obs)).sum())
    # (a) points of S on its boundary polygon (vertices and chord points): within f − δ of the obstacle
    t = (np.arange(1, J + 1) / (J + 1))[None, None, :, None]
    chords = x[:, :, None, :] + t * (np.roll(x, -1, axis=1) - x)[:, :, None, :]
    pts = np.concatenate([x, chords.reshape(x.shape[0], -1, 2), c[:, None, :]], axis=1)
    hit = np.any(_closer_than(obs, pts, (f - delta)[:, None]), axis=-1)
    # (b) points of the obstacle (depth >= 2δ; a disk's centre) inside a triangle (c, y_k, y_{k+1}) of points
    # of S ⊕ D_R, y_k = x_k + R l_k, R = f (+ ρ): barycentric coordinates >= −1e-9 (so within 2e-9 of the
    # triangle's diameter of it, far below δ); slivers (angle at c below 1e-6) are skipped.
    rest = np.flatnonzero(~hit)
    if rest.size:
        R = f + (obs.radius if isinstance(obs, Disk) else 0.0)
        A = x[rest] + R * L - c[rest, None, :]  # (r, K, 2)
        Bv = np.roll(A, -1, axis=1)
        area2 = A[..., 0] * Bv[..., 1] - A[..., 1] * Bv[..., 0]
        good = area2 > 1e-6 * np.linalg.norm(A, axis=-1) * np.linalg.norm(Bv, axis=-1)
        area2 = np.where(good, area2, 1.0)[..., None]
        q = _obstacle_inner_points_2d(obs, float(np.max(delta)))[None] - c[rest, None, :]  # (r, M, 2)
        la = (q[:, None, :, 0] * Bv[..., None, 1] - q[:, None, :, 1] * Bv[..., None, 0]) / area2  # (r, K, M)
        lb = (A[..., None, 0] * q[:, None, :, 1] - A[..., None, 1] * q[:, None, :, 0]) / area2
        tol = -1e-9
        inside = (la >= tol) & (lb >= tol) & (1.0 - la - lb >= tol) & good[..., None]
        hit[rest] = np.any(inside, axis=(1, 2))
    # surely free: a direction (of K, or an obstacle face normal) separating S ⊕ D_f from O by more than δ
    free = np.zeros_like(hit)
    rest = np.flatnonzero(~hit)
    if rest.size:
        if isinstance(obs, Disk):
            dirs = L
            lo = dirs @ obs.center - obs.radius
        else:
            dirs = np.concatenate([L, -obs.halfspaces()[0]])
            lo = np.min(dirs @ _ccw_outline(obs).T, axis=-1)
        cr, Gr, Er = c[rest], G[rest], E[rest]
        hS = cr @ dirs.T + np.sum(np.abs(dirs @ Gr), -1) + np.linalg.norm(dirs @ Er, axis=-1).sum(axis=1) + f
        free[rest] = np.any(lo[None, :] - hS > delta[rest, None], axis=-1)
    return hit, free


def brute_force_2d(
    s: ProbabilisticSet,
    obstacles: Sequence[Any],
    m: float,
    footprint: float,
    K: int = ORACLE_DIRECTIONS_2D,
    J: int = ORACLE_CHORD_POINTS,
    margin: float = ORACLE_MARGIN,
    chunk: int = 1024,
) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth by explicit points: ``(surely_hit, surely_free)``, each ``bool`` of the set's batch shape.

    surely_hit (a witness proves it): a point of the level-``m`` set ``S`` — one of the ``K`` boundary points
    ``c + G sign(Gᵀl) + E Eᵀl/|Eᵀl|``, ``J`` points on each chord between neighbours, or ``c`` — has signed
    distance ``< footprint − δ`` to an obstacle (its own point geometry); or a point at depth ``>= 2δ`` inside
    an obstacle (anchor, pulled-in vertices and edge midpoints; a disk's centre against ``S ⊕ D_{f+ρ}``) lies
    strictly inside the polygon of those boundary points grown by the footprint.
    surely_free: one of the ``K`` directions or an obstacle's face normals separates ``S ⊕ D_f`` from every
    obstacle by more than ``δ`` (exact support functions). ``δ = margin × scale`` (``1 + |c|₁ + |G|₁ + |E|₁ +
    footprint + |anchor|₁``). Neither: a near-touching case; no claim. Vectorized over the batch (``chunk``
    sets at a time); ``obstacles`` are static (resolve ``Moving`` with ``at(k)`` first)."""
    c, G, E, batch = _flat_parts(s, m)
    if c.shape[-1] != 2:
        raise InputError(f"brute_force_2d: expected 2-D sets, got dimension {c.shape[-1]}")
    n = c.shape[0]
    hit, free = np.zeros(n, bool), np.ones(n, bool)
    for i in range(0, n, chunk):
        sl = slice(i, i + chunk)
        fr = np.ones(c[sl].shape[0], bool)
        for obs in obstacles:
            h, f_ = _hits_2d(c[sl], G[sl], E[sl], obs, float(footprint), K, J, margin)
            hit[sl] |= h
            fr &= f_
        free[sl] = fr
    return hit.reshape(batch), free.reshape(batch)


def brute_force_3d(
    s: ProbabilisticSet,
    obstacles: Sequence[Any],
    m: float,
    footprint: float,
    K: int = ORACLE_DIRECTIONS_3D,
    interior: int = ORACLE_INTERIOR_3D,
    margin: float = ORACLE_MARGIN,
    seed: int = 0,
    chunk: int = 512,
) -> np.ndarray:
    """3-D ground truth by explicit points: ``surely_hit bool (batch)``. Witnesses: ``K`` boundary points
    (Fibonacci directions, as in :func:`brute_force_2d`), ``interior`` points ``c + Gβ + E u`` (β at random
    vertices, ``u`` uniform in the ball) and ``c``; one with signed distance ``< footprint − δ`` to an obstacle
    proves "not disjoint"."""
    c, G, E, batch = _flat_parts(s, m)
    if c.shape[-1] != 3:
        raise InputError(f"brute_force_3d: expected 3-D sets, got dimension {c.shape[-1]}")
    n = c.shape[0]
    L = _directions_3d(K)
    rng = np.random.default_rng(seed)
    hit = np.zeros(n, bool)
    for i in range(0, n, chunk):
        sl = slice(i, i + chunk)
        cc, GG, EE = c[sl], G[sl], E[sl]
        b = cc.shape[0]
        beta = np.sign(rng.uniform(-1, 1, (b, interior, GG.shape[-1])))
        u = rng.normal(size=(b, interior, EE.shape[1], EE.shape[-1]))  # one unit-ball point per ellipsoid
        u *= rng.uniform(0, 1, (b, interior, EE.shape[1], 1)) ** (1 / 3) / np.linalg.norm(u, axis=-1, keepdims=True)
        inner = cc[:, None, :] + np.einsum("ndg,nkg->nkd", GG, beta) + np.einsum("njde,nkje->nkd", EE, u)
        pts = np.concatenate([_extreme_points(cc, GG, EE, L), inner, cc[:, None, :]], axis=1)
        for obs in obstacles:
            delta = margin * (_scale(cc, GG, EE, footprint) + np.abs(_obstacle_anchor(obs)).sum())
            hit[sl] |= np.any(_closer_than(obs, pts, (footprint - delta)[:, None]), axis=-1)
    return hit.reshape(batch)


def check_checker_sound_2d(checker: CollisionChecker, set_type: SetType | None = None, examples: int = 40) -> None:
    """Never a false "disjoint" against dense sampling; if ``checker.exact``, also "disjoint" whenever a
    separating direction with margin exists."""
    st_ = _set_type(set_type)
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
    st_ = _set_type(set_type)

    def body(case: Any, seed: int) -> None:
        p, obs, f = case
        s = _wrap(st_, p)
        res = np.asarray(checker.disjoint(s, obs, M_LEVEL, footprint=f))
        rng = np.random.default_rng(seed)
        pts = sample_confidence_set(s, M_LEVEL, 400, rng)
        u = rng.normal(size=pts.shape)
        pts = pts + f * u / np.linalg.norm(u, axis=-1, keepdims=True)
        hit = np.zeros(res.shape, bool)
        for o in obs:
            hit |= np.any(_signed_distance(o, pts) < -1e-9, axis=0)
        assert not np.any(res & hit), "false 'disjoint' in 3-D"

    _run(body, examples, checker_cases(d=3), st.integers(0, 2**31))


# --- batched brute-force checks: thousands of random sets per checker call -------------------------
@dataclass(frozen=True)
class OracleCounts:
    """Outcome of a batched brute-force comparison (see :func:`checker_oracle_counts`)."""

    sets: int
    surely_hit: int  # sets a witness point proves colliding
    surely_free: int  # sets a direction separates by more than δ (2-D only)
    false_disjoint: int  # "disjoint" although a witness proves a collision: unsound
    missed_separation: int  # exact checkers: "not disjoint" although surely free
    examples: tuple[str, ...] = ()  # a few of the false answers, for the error message

    def assert_clean(self, oracle: str) -> "OracleCounts":
        """Raise ``AssertionError`` naming ``oracle`` if any answer was unsound or (exact checkers) missed."""
        if self.false_disjoint or self.missed_separation:
            raise AssertionError(
                f"{oracle} on {self.sets} sets: {self.false_disjoint} false 'disjoint' "
                f"(of {self.surely_hit} surely hit), {self.missed_separation} missed separations "
                f"(of {self.surely_free} surely free); e.g. " + "; ".join(self.examples)
            )
        return self


def _disjoint_answer(
    checker: CollisionChecker, sets: ProbabilisticSet, obstacles: Sequence[Any], shape: tuple[int, ...], **kw: Any
) -> np.ndarray:
    """``checker.disjoint`` at ``M_LEVEL``, which must answer a bool array of the sets' batch ``shape``."""
    res = np.asarray(checker.disjoint(sets, obstacles, M_LEVEL, **kw))
    if res.shape != shape:
        raise AssertionError(f"disjoint returned shape {res.shape} for sets of batch shape {shape}")
    if res.dtype != np.bool_:
        raise AssertionError(f"disjoint returned dtype {res.dtype}, expected bool")
    return res


class _Tally:
    """Running :class:`OracleCounts` of a checker's answers against an oracle's surely-hit / surely-free sets."""

    def __init__(self, exact: bool) -> None:
        self.exact = exact
        self.sets = self.hits = self.frees = self.false_disjoint = self.missed = 0
        self.examples: list[str] = []

    def add(self, res: np.ndarray, hit: np.ndarray, free: np.ndarray, describe: Callable[[int], str]) -> None:
        """One call's flat answers; ``describe(j)`` names set ``j`` for the first few wrong answers."""
        bad = res & hit
        missed = (free & ~res) if self.exact else np.zeros_like(bad)
        for j in np.flatnonzero(bad | missed)[: max(0, 5 - len(self.examples))]:
            self.examples.append(f"{describe(int(j))}{'false disjoint' if bad[j] else 'missed separation'}")
        self.sets += res.size
        self.hits += int(hit.sum())
        self.frees += int(free.sum())
        self.false_disjoint += int(bad.sum())
        self.missed += int(missed.sum())

    def counts(self) -> OracleCounts:
        return OracleCounts(self.sets, self.hits, self.frees, self.false_disjoint, self.missed, tuple(self.examples))


def _random_obstacle(rng: np.random.Generator, d: int, kind: str) -> Any:
    centre = rng.normal(size=d) * 0.3
    if kind == "box":
        return Box(centre, rng.uniform(0.1, 1.0, size=d))
    if kind == "disk":
        return Disk(centre, float(rng.uniform(0.1, 1.0)))
    n = int(rng.integers(3, 8))
    ang = np.sort(rng.uniform(0, 2 * np.pi, size=n))
    return Polygon(centre + np.stack([np.cos(ang), np.sin(ang)], 1) * rng.uniform(0.3, 1.0, size=n)[:, None])


def _obstacle_extent(obs: Any, l: np.ndarray) -> np.ndarray:
    """``max_{o ∈ O} lᵀ(o − anchor)`` for unit directions ``l (n, d)``."""
    if isinstance(obs, Disk):
        return np.full(l.shape[0], obs.radius)
    if isinstance(obs, Box):
        return np.abs(l) @ obs.half_sizes
    return np.max(l @ (obs.vertices - _obstacle_anchor(obs)).T, axis=-1)


def random_sets_near(
    rng: np.random.Generator,
    n: int,
    obstacles: Sequence[Any],
    footprint: float,
    d: int = 2,
    max_generators: int = 5,
    m: float = M_LEVEL,
) -> Parts:
    """``n`` random ``Z(c, G, Σ)`` (flat batch) around ``obstacles``: 0..``max_generators`` generators and a
    covariance of any rank on independent scales. Half are placed touching a random obstacle along a random
    direction up to a random gap of ±60 % of the set's extent there (near-touching, shallow and deep overlaps);
    half have their centre normal around an obstacle (misses, centres inside, large sets)."""
    g = rng.integers(0, max_generators + 1, n)
    G = rng.normal(size=(n, d, max_generators)) * rng.choice([0.02, 0.2, 0.5], n)[:, None, None]
    G *= np.arange(max_generators)[None, None, :] < g[:, None, None]
    A = rng.normal(size=(n, d, d)) * rng.choice([0.02, 0.1, 0.3], n)[:, None, None]
    A *= np.arange(d)[None, None, :] < rng.integers(0, d + 1, n)[:, None, None]
    S = A @ np.swapaxes(A, -1, -2)
    which = rng.integers(0, len(obstacles), n)
    anchor = np.stack([_obstacle_anchor(o) for o in obstacles])[which]
    l = rng.normal(size=(n, d))
    l /= np.linalg.norm(l, axis=-1, keepdims=True)
    ext = np.zeros(n)
    for i, o in enumerate(obstacles):
        sel = which == i
        ext[sel] = _obstacle_extent(o, l[sel])
    own = np.sum(np.abs(np.einsum("nd,ndg->ng", l, G)), -1) + level_radius(m, d) * np.sqrt(
        np.einsum("nd,nde,ne->n", l, S, l)
    )
    gap = rng.uniform(-0.6, 0.6, n) * (own + footprint + 0.05)
    c = anchor + l * (ext + own + footprint + gap)[:, None]
    loose = rng.random(n) < 0.5
    c[loose] = anchor[loose] + rng.normal(size=(int(loose.sum()), d)) * 1.2
    return Parts(c, G, S)


def _configs(rng: np.random.Generator, d: int, calls: int) -> list[tuple[list[Any], float]]:
    kinds = ("box", "disk", "polygon") if d == 2 else ("box", "disk")
    out = []
    for i in range(calls):
        obs = [_random_obstacle(rng, d, kinds[i % len(kinds)])]
        if i % 4 == 3:
            obs.append(_random_obstacle(rng, d, kinds[(i + 1) % len(kinds)]))
        out.append((obs, (0.0, 0.05, 0.2)[(i // len(kinds)) % 3]))
    return out


def checker_oracle_counts(
    checker: CollisionChecker,
    set_type: SetType,
    n_sets: int = 24000,
    *,
    d: int = 2,
    seed: int = 0,
    per_call: int = 1000,
    moving_shapes: int = 6,
    margin: float = ORACLE_MARGIN,
) -> OracleCounts:
    """Compare ``checker`` with the brute-force oracle (:func:`brute_force_2d` / :func:`brute_force_3d`) on
    ``n_sets`` random sets (:func:`random_sets_near`), ``per_call`` sets per ``disjoint`` call (one vectorized call
    per obstacle configuration: 1–2 boxes, disks, polygons; footprint 0, 0.05 or 0.2). The last call uses
    ``moving_shapes`` shapes as one ``Moving`` obstacle over a time axis (the time-indexed path), unless
    ``moving_shapes`` is 0. Only ``set_type`` (to wrap the data) and ``checker`` are used."""
    rng = np.random.default_rng(seed)
    exact = bool(getattr(checker, "exact", False)) and d == 2
    calls = max(1, -(-int(n_sets) // int(per_call)))
    configs = _configs(rng, d, calls)
    tally = _Tally(exact)

    def oracle(p: Parts, obs: Sequence[Any], f: float) -> tuple[np.ndarray, np.ndarray]:
        s = set_type.wrap(p.c[None], p.G[None], p.S[None], m=M_LEVEL)
        if d == 2:
            h, fr = brute_force_2d(s, obs, M_LEVEL, f, margin=margin)
            return h[0], fr[0]
        return brute_force_3d(s, obs, M_LEVEL, f, margin=margin, seed=int(rng.integers(2**31)))[0], np.zeros(
            p.c.shape[0], bool
        )

    for i, (obs, f) in enumerate(configs):
        n = min(int(per_call), int(n_sets) - tally.sets)
        if n <= 0:
            break
        moving = moving_shapes > 0 and i == len(configs) - 1 and len(configs) > 1
        if moving:
            shapes = [
                _random_obstacle(rng, d, ("box", "disk", "polygon")[k % (3 if d == 2 else 2)])
                for k in range(moving_shapes)
            ]
            T = len(shapes)
            B = max(1, n // T)
            n = B * T
            ti = np.arange(T) + 7  # time indices differ from positions
            p = random_sets_near(rng, n, shapes, f, d)
            p = Parts(p.c.reshape(B, T, d), p.G.reshape(B, T, d, -1), p.S.reshape(B, T, d, d))

            def shape_at(k: int, shapes: list[Obstacle] = shapes) -> Obstacle:
                return shapes[(k - 7) % T]

            mv = Moving(shape_at, dim=d)
            res = _disjoint_answer(
                checker, set_type.wrap(p.c, p.G, p.S, m=M_LEVEL), [mv], (B, T), time_indices=ti, footprint=f
            )
            hit: np.ndarray = np.zeros((B, T), bool)
            free: np.ndarray = np.zeros((B, T), bool)
            for t in range(T):
                hit[:, t], free[:, t] = oracle(Parts(p.c[:, t], p.G[:, t], p.S[:, t]), [shapes[t]], f)
            res, hit, free = res.ravel(), hit.ravel(), free.ravel()
            what = f"moving obstacle ({T} shapes), footprint {f}"
        else:
            p = random_sets_near(rng, n, obs, f, d)
            res = _disjoint_answer(
                checker, set_type.wrap(p.c[None], p.G[None], p.S[None], m=M_LEVEL), obs, (1, n), footprint=f
            )[0]
            hit, free = oracle(p, obs, f)
            what = f"{', '.join(type(o).__name__ for o in obs)}, footprint {f}"
        centres = p.c.reshape(-1, d)

        def describe(j: int, i: int = i, what: str = what, centres: np.ndarray = centres) -> str:
            return f"call {i} ({what}): set {j} centre {np.round(centres[j], 4).tolist()} "

        tally.add(res, hit, free, describe)
    return tally.counts()


def check_checker_brute_force(
    checker: CollisionChecker, set_type: SetType | None = None, n_sets: int = 24000, *, d: int = 2, seed: int = 0
) -> OracleCounts:
    """Batched soundness (and, for ``checker.exact`` in 2-D, exactness) against the brute-force oracle on
    ``n_sets`` random near-touching sets: no false "disjoint" ever; an exact checker says "disjoint" whenever
    a direction separates by more than δ. Deterministic for a given ``seed``. Returns the counts."""
    counts = checker_oracle_counts(checker, _set_type(set_type), n_sets, d=d, seed=seed)
    counts.assert_clean(f"{d}-D brute force")
    return counts


# --- an exact 3-D oracle: the gauge of the obstacle centre, bracketed by a dual and a primal bound --
#
# ``S ⊕ D_f`` (``S = c + Gβ ⊕ {E u : |u| <= 1}``) meets a box ``o + diag(h) β'`` or a ball ``o ⊕ D_ρ`` iff
# ``x = o − c`` lies in ``K = Z(0, G) ⊕ E·B ⊕ f·B ⊕ (Z(0, diag h) | ρ·B)`` (``B`` the unit ball; every summand is
# centrally symmetric), i.e. iff the gauge ``γ(x) = min{t >= 0 : x ∈ tK}`` is at most 1. ``γ`` is positively
# homogeneous (``γ(τx) = τγ(x)``), so it also tells how far a set is from touching.
# Lower bound (dual): any direction ``l`` gives ``γ(x) >= lᵀx / h_K(l)`` with the exact support function
# ``h_K(l) = |Gᵀl|₁ + |Eᵀl|₂ + f|l| + (Σ_j h_j|l_j| | ρ|l|)``; the ratio is quasi-concave (its super-level sets are
# convex cones), so a batched pattern search on the gnomonic chart around the best of a few start directions
# finds a good start direction. Upper bound (primal): a linear program (``scipy.optimize.linprog``, HiGHS)
# ``max{y : y x ∈ K_in}`` over ``K_in ⊆ K``, each ball replaced by the polytope of ~370 unit vectors, uniform plus
# rings refined at its support point in the current direction; its solution, checked by the residual ``r`` of
# ``y x = point of K_in + r`` absorbed by subadditivity (``γ(r) <= |r| / (inradius of the box or ball ⊕ footprint)``
# or ``√(rᵀ(EEᵀ)⁻¹r)``), bounds ``γ`` from above; its equality multipliers are a better direction, whose exact
# ratio bounds it from below; at most ``GAUGE_LP_ROUNDS`` rounds. Nothing here calls a checker or shares its geometry
# (no whitening, no GJK).
GAUGE_MARGIN = 1e-6
GAUGE_SETS_3D = 400
GAUGE_LP_ROUNDS = 6


def _gauge_support(L: np.ndarray, G: np.ndarray, E: np.ndarray, f: float, obs: Any) -> np.ndarray:
    """``h_K(l)`` for directions ``L (n, k, 3)`` (see above); ``G (n, 3, g)``, ``E (n, 3, e)``."""
    nl = np.linalg.norm(L, axis=-1)
    h = np.abs(L @ G).sum(-1) + np.linalg.norm(L @ E, axis=-1) + f * nl
    if isinstance(obs, Box):
        return h + np.abs(L) @ obs.half_sizes
    return h + obs.radius * nl


def _gauge_ratio(L: np.ndarray, x: np.ndarray, G: np.ndarray, E: np.ndarray, f: float, obs: Any) -> np.ndarray:
    """``lᵀx / h_K(l)`` (``+inf`` where ``h_K(l) = 0 < lᵀx``: ``x`` outside the span of a flat ``K``)."""
    num = np.einsum("nkd,nd->nk", L, x)
    den = _gauge_support(L, G, E, f, obs)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = num / den
    return np.where(den > 0, r, np.where(num > 0, np.inf, 0.0))


def _chart_basis(l: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(n, 3)`` orthogonal to each unit ``l (n, 3)`` and to each other."""
    ax = np.eye(3)[np.argmin(np.abs(l), axis=-1)]
    a1 = np.cross(l, ax)
    a1 /= np.linalg.norm(a1, axis=-1, keepdims=True)
    return a1, np.cross(l, a1)


def _gauge_dual(x, G, E, f, obs, rng, iters: int = 600) -> tuple[np.ndarray, np.ndarray]:
    """Batched ``(lower bound (n,), its direction (n, 3))`` by pattern search on the gnomonic chart."""
    n = x.shape[0]
    nx = np.linalg.norm(x, axis=-1, keepdims=True)
    starts = [np.divide(x, nx, out=np.zeros_like(x), where=nx > 0)]
    starts += [np.eye(3)[j] * np.where(x[:, j : j + 1] < 0, -1.0, 1.0) for j in range(3)]
    starts += [rng.normal(size=(n, 3)) for _ in range(4)]
    S = np.stack([np.broadcast_to(a, (n, 3)) for a in starts], axis=1)
    S = S / np.maximum(np.linalg.norm(S, axis=-1, keepdims=True), 1e-300)
    vals = _gauge_ratio(S, x, G, E, f, obs)
    j = np.argmax(vals, axis=1)
    best, l0 = vals[np.arange(n), j], S[np.arange(n), j]
    step = np.full(n, 0.2)
    live = np.isfinite(best)
    K = 8
    for it in range(iters):
        if it % 25 == 0:  # re-centre the chart on the current direction
            a1, a2 = _chart_basis(l0)
        if not np.any(live):
            break
        th = 2 * np.pi * (np.arange(K)[None, :] + rng.uniform(size=(n, 1))) / K
        cand = l0[:, None, :] + step[:, None, None] * (
            np.cos(th)[..., None] * a1[:, None, :] + np.sin(th)[..., None] * a2[:, None, :]
        )
        cand /= np.linalg.norm(cand, axis=-1, keepdims=True)
        v = _gauge_ratio(cand, x, G, E, f, obs)
        k = np.argmax(v, axis=1)
        vk = v[np.arange(n), k]
        up = live & (vk > best)
        best = np.where(up, vk, best)
        l0 = np.where(up[:, None], cand[np.arange(n), k], l0)
        step = np.where(up, np.minimum(step * 1.5, 0.5), step * 0.6)
        live &= step > 1e-15
    return np.maximum(best, 0.0), l0


def _ring_directions(u: np.ndarray, fib: np.ndarray) -> np.ndarray:
    """Unit vectors ``(M, 3)`` for an inscribed polytope of the unit ball that is fine around the unit ``u``:
    ``fib`` (nearly uniform) plus rings of 12 at angles ``10^{-k/2}``, ``k = 1 … 14``, around ``u`` and ``u`` itself."""
    a1, a2 = _chart_basis(u[None])
    ang = 2 * np.pi * np.arange(12) / 12
    rings = [u[None]]
    for k in range(1, 15):
        rad = 10.0 ** (-k / 2)
        rings.append(u + rad * (np.cos(ang)[:, None] * a1 + np.sin(ang)[:, None] * a2))
    D = np.concatenate([fib, *rings])
    return D / np.linalg.norm(D, axis=-1, keepdims=True)


def _gauge_lp(x, G, E3, f, obs, l, fib) -> tuple[float, float, np.ndarray | None]:
    """``(lower, upper, direction)`` for one set from one LP: ``γ_in(x) = 1 / max{y : y x ∈ K_in}`` where ``K_in ⊆ K``
    replaces each ball by the polytope of ``_ring_directions`` refined at its support point in direction
    ``l`` (so ``γ(x) <= γ_in(x)``; the LP's multipliers give a new direction, whose exact ratio bounds from below)."""
    from scipy.optimize import linprog

    box = isinstance(obs, Box)
    H = np.diag(obs.half_sizes) if box else np.zeros((3, 0))
    Rb = f + (0.0 if box else float(obs.radius))
    ln = l / np.linalg.norm(l)
    eu = E3.T @ ln
    ne = float(np.linalg.norm(eu))
    DE = _ring_directions(eu / ne if ne > 0 else ln, fib)
    DR = _ring_directions(ln, fib) if Rb > 0 else np.zeros((0, 3))
    blocks = [G, H, E3 @ DE.T, Rb * DR.T]
    A = np.concatenate([-x[:, None]] + blocks, axis=1)  # y x = Gβ + Hβ' + E D μ + R D ν
    nz, nh, nm, nr = G.shape[1], H.shape[1], DE.shape[0], DR.shape[0]
    cost = np.zeros(A.shape[1])
    cost[0] = -1.0
    ub_rows = np.zeros((2, A.shape[1]))
    ub_rows[0, 1 + nz + nh : 1 + nz + nh + nm] = 1.0
    ub_rows[1, 1 + nz + nh + nm :] = 1.0
    bounds = [(0.0, 1e12)] + [(-1.0, 1.0)] * (nz + nh) + [(0.0, None)] * (nm + nr)
    for method in ("highs-ds", "highs-ipm"):  # the dual simplex; interior point if it reports trouble
        res = linprog(
            cost,
            A_ub=ub_rows,
            b_ub=np.ones(2),
            A_eq=A,
            b_eq=np.zeros(3),
            bounds=bounds,
            method=method,
            options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10},
        )
        if res.status == 0 and res.x is not None:
            break
    else:
        return 0.0, math.inf, None
    z = res.x
    y = z[0]
    beta = np.clip(z[1 : 1 + nz + nh], -1.0, 1.0)
    mu = np.clip(z[1 + nz + nh : 1 + nz + nh + nm], 0.0, None)
    nu = np.clip(z[1 + nz + nh + nm :], 0.0, None)
    mu /= max(1.0, mu.sum())
    nu /= max(1.0, nu.sum())
    point = np.concatenate([G, H], axis=1) @ beta + E3 @ (DE.T @ mu) + Rb * (DR.T @ nu)
    hi = math.inf
    if y > 0:
        r = y * x - point  # x = (point + r) / y and γ(point) <= 1
        nr_ = float(np.linalg.norm(r))
        inner = (float(np.min(obs.half_sizes)) if box else float(obs.radius)) + f
        QE = E3 @ E3.T
        w = np.linalg.eigvalsh(QE)
        cands = [0.0 if nr_ == 0 else (nr_ / inner if inner > 0 else math.inf)]
        if w[0] > 1e-12 * max(w[-1], 1e-300) and w[0] > 0:
            cands.append(math.sqrt(max(float(r @ np.linalg.solve(QE, r)), 0.0)))
        hi = (1.0 + min(cands)) / y
    lam = getattr(res, "eqlin", None)
    d = None if lam is None else np.asarray(lam.marginals, float)
    lo = 0.0
    if d is not None and np.any(d):
        for dd in (d, -d):
            lo = max(lo, float(_gauge_ratio(dd[None, None], x[None], G[None], E3[None], f, obs)[0, 0]))
        d = d if d @ x > 0 else -d
    return lo, hi, d


def gauge_bounds_3d(
    s: ProbabilisticSet, obstacle: Any, m: float, footprint: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Independent bracket ``(lo, hi)`` (each of the set's batch shape) of the gauge ``γ`` of one static 3-D
    ``Box`` or ball (``Disk``) with respect to the level-``m`` set grown by ``footprint`` (see the comment above):
    the set meets the obstacle iff ``γ <= 1``; ``hi < 1`` proves a collision, ``lo > 1`` a separation."""
    c, G, Es, batch = _flat_parts(s, m)
    if c.shape[-1] != 3:
        raise InputError(f"gauge_bounds_3d: expected 3-D sets, got dimension {c.shape[-1]}")
    E = _one_ellipsoid(Es, "gauge_bounds_3d")
    if not isinstance(obstacle, (Box, Disk)) or obstacle.dim != 3:
        raise InputError(f"gauge_bounds_3d: expected a 3-D Box or Disk, got {obstacle!r}")
    E3 = _sqrtm(E @ np.swapaxes(E, -1, -2))  # the same ellipsoid with a 3 x 3 factor
    x = np.asarray(obstacle.center, float) - c
    f = float(footprint)
    lo, l = _gauge_dual(x, G, E3, f, obstacle, np.random.default_rng(seed))
    hi = np.full(lo.shape, math.inf)
    fib = _directions_3d(200)
    for i in range(c.shape[0]):
        if not np.any(x[i]):
            lo[i] = hi[i] = 0.0
            continue
        if not np.isfinite(lo[i]):
            continue
        d = l[i]
        for _ in range(GAUGE_LP_ROUNDS):  # LP rounds, each refined at the last round's direction
            a, b_, d_new = _gauge_lp(x[i], G[i], E3[i], f, obstacle, d, fib)
            lo[i], hi[i] = max(lo[i], a), min(hi[i], b_)
            if d_new is None or hi[i] - lo[i] <= 1e-10 * lo[i]:
                break
            d = d_new
    return lo.reshape(batch), hi.reshape(batch)


def checker_gauge_counts(
    checker: CollisionChecker,
    set_type: SetType,
    n_sets: int = GAUGE_SETS_3D,
    *,
    seed: int = 0,
    per_call: int = 50,
    margin: float = GAUGE_MARGIN,
) -> OracleCounts:
    """Compare a checker's 3-D answers with :func:`gauge_bounds_3d` on ``n_sets`` random sets around one box or
    ball per call (footprint 0, 0.05 or 0.2; 0..3, 8, 60 or 120 generators; covariances of every rank): half as
    :func:`random_sets_near` draws them, half moved along ``o − c`` to gauge ``1 ± ε`` (``ε`` from 1e-5 to 1e-2:
    near-touching). ``surely_hit``: ``hi < 1 − margin``; ``surely_free``: ``lo > 1 + margin``; a false
    "disjoint" is one on a surely hit set, a missed separation (counted for ``checker.exact``) a "not disjoint"
    on a surely free one."""
    rng = np.random.default_rng(seed)
    tally = _Tally(bool(getattr(checker, "exact", False)))
    i = 0
    while tally.sets < n_sets:
        n = min(int(per_call), int(n_sets) - tally.sets)
        centre = rng.normal(size=3) * 0.3
        obs = Box(centre, rng.uniform(0.1, 1.0, size=3)) if i % 2 == 0 else Disk(centre, float(rng.uniform(0.1, 1.0)))
        f = (0.0, 0.05, 0.2)[(i // 2) % 3]
        g = (3, 8, 60, 120)[(i // 6) % 4]
        p = random_sets_near(rng, n, [obs], f, 3, max_generators=g)
        s = set_type.wrap(p.c[None], p.G[None], p.S[None], m=M_LEVEL)
        cf, Gf, Es, _ = _flat_parts(s, M_LEVEL)
        Ef = _one_ellipsoid(Es, "checker_gauge_counts")
        x = obs.center - cf
        lo, _ = _gauge_dual(x, Gf, Ef, f, obs, rng)
        move = (np.arange(n) % 2 == 0) & np.isfinite(lo) & (lo > 0)
        eps = rng.choice([-1e-2, -1e-4, -1e-5, 1e-5, 1e-4, 1e-2], n)
        c = p.c.copy()
        c[move] = obs.center - x[move] * ((1 + eps[move]) / lo[move])[:, None]
        s = set_type.wrap(c[None], p.G[None], p.S[None], m=M_LEVEL)
        res = _disjoint_answer(checker, s, [obs], (1, n), footprint=f)[0]
        glo, ghi = gauge_bounds_3d(s, obs, M_LEVEL, f, seed=int(rng.integers(2**31)))

        def describe(
            j: int,
            i: int = i,
            obs: Box | Disk = obs,
            f: float = f,
            g: int = g,
            c: np.ndarray = c,
            glo: np.ndarray = glo,
            ghi: np.ndarray = ghi,
        ) -> str:
            return (
                f"call {i} ({type(obs).__name__}, footprint {f}, <= {g} generators): set {j} centre "
                f"{np.round(c[j], 6).tolist()} gauge in [{glo[0, j]:.9g}, {ghi[0, j]:.9g}]: "
            )

        tally.add(res, ghi[0] < 1 - margin, glo[0] > 1 + margin, describe)
        i += 1
    return tally.counts()


def check_checker_gauge_3d(
    checker: CollisionChecker,
    set_type: SetType | None = None,
    n_sets: int = GAUGE_SETS_3D,
    *,
    seed: int = 0,
    margin: float = GAUGE_MARGIN,
) -> OracleCounts:
    """3-D soundness (and, for ``checker.exact``, exactness) against the exact gauge oracle
    (:func:`gauge_bounds_3d`, :func:`checker_gauge_counts`): never "disjoint" where the oracle proves a
    collision by more than ``margin``; an exact checker says "disjoint" wherever it proves a separation by more
    than ``margin``. Deterministic for a given ``seed``. Returns the counts."""
    counts = checker_gauge_counts(checker, _set_type(set_type), n_sets, seed=seed, margin=margin)
    counts.assert_clean("3-D gauge oracle")
    return counts


def check_checker_batch_and_moving(
    checker: CollisionChecker, set_type: SetType | None = None, examples: int = 10
) -> None:
    """Batched results equal per-step results; a ``Moving`` obstacle equals its static shape per step."""
    st_ = _set_type(set_type)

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
            single = np.asarray(
                checker.disjoint(
                    _wrap(st_, Parts(p.c[:, t : t + 1], p.G[:, t : t + 1], p.S[:, t : t + 1])),
                    [shapes[(t + 1) % 2]],
                    M_LEVEL,
                    footprint=f,
                )
            )
            np.testing.assert_array_equal(got[:, t], single[:, 0])

    _run(body, examples, checker_cases(d=2))


def check_checker_answer_type(checker: CollisionChecker, set_type: SetType | None = None, examples: int = 1) -> None:
    """The answer is exactly what the safeguard accepts (``safety.checked_answer``): a plain ``numpy.ndarray``
    of dtype bool with the sets' batch shape, for a batch ``(B, T)``, one reference ``(T,)`` and a deeper batch.
    Anything else (floats, a list, a subclass, a broadcastable row) is a fault there, so the safeguard would
    only ever execute the fail-safe with this checker."""
    from ..analysis.safety import checked_answer

    st_ = _set_type(set_type)
    box = Box(np.array([3.0, 0.0]), np.array([0.5, 0.5]))
    for batch in ((4, 3), (3,), (2, 2, 3)):
        sets = st_.wrap(np.zeros(batch + (2,)), np.full(batch + (2, 1), 0.1), np.eye(2) * 0.01)
        got = checker.disjoint(sets, [box], M_LEVEL)
        try:
            checked_answer(got, batch, f"{type(checker).__name__}.disjoint")
        except Exception as exc:  # noqa: BLE001 - reported as the contract failure it is
            raise AssertionError(str(exc)) from None


def check_checker_bad_input(checker: CollisionChecker, set_type: SetType | None = None, examples: int = 1) -> None:
    """Wrong shapes, NaN, non-PSD covariance, negative footprint and wrong obstacle dimension raise ``InputError``."""
    st_ = _set_type(set_type)
    good = st_.wrap(np.zeros((2, 3, 2)), np.ones((2, 3, 2, 1)) * 0.1, np.eye(2) * 0.01)
    box = Box(np.array([3.0, 0.0]), np.array([0.5, 0.5]))
    calls = [
        lambda: checker.disjoint(good, [box], M_LEVEL, footprint=-1.0),
        lambda: checker.disjoint(good, [box], float("nan")),
        lambda: checker.disjoint(good, [box], M_LEVEL, time_indices=np.arange(5)),
        lambda: checker.disjoint(good, [Box(np.zeros(3), np.ones(3))], M_LEVEL),
        lambda: checker.disjoint(st_.wrap(np.zeros(2)), [box], M_LEVEL),
        lambda: checker.disjoint(good, ["not an obstacle"], M_LEVEL),  # type: ignore[list-item]  # the bad input
    ]
    # Corrupt data inside an already built set (the raw constructor of sets like ``ProbZonotope(c, G, Σ)``
    # skips validation): the checker must not trust it. Skipped for set classes without such a constructor.
    raw: Callable[..., ProbabilisticSet] = type(good)  # its constructor, if it takes raw (c, G, Σ)
    for c, G, S in (
        (np.zeros((1, 2)), np.zeros((1, 2, 0)), np.array([[[1.0, 0.0], [0.0, -1.0]]])),
        (np.array([[np.nan, 0.0]]), np.zeros((1, 2, 0)), np.zeros((1, 2, 2))),
    ):
        try:
            bad_set = raw(c, G, S)
        except Exception:  # noqa: BLE001 - no raw constructor: nothing to corrupt
            continue
        calls.append(functools.partial(checker.disjoint, bad_set, [box], M_LEVEL))
    for i, call in enumerate(calls):
        try:
            call()
        except InputError:
            continue
        raise AssertionError(f"bad input #{i} was accepted")


def check_checker_against_reference(
    checker: CollisionChecker, reference: CollisionChecker, set_type: SetType | None = None, examples: int = 20
) -> None:
    """``checker`` is never less conservative than ``reference``: checker disjoint ⇒ reference disjoint."""
    st_ = _set_type(set_type)

    def body(case: Any) -> None:
        p, obs, f = case
        s = _wrap(st_, p)
        a = np.asarray(checker.disjoint(s, obs, M_LEVEL, footprint=f))
        b = np.asarray(reference.disjoint(s, obs, M_LEVEL, footprint=f))
        assert not np.any(a & ~b), "checker says disjoint where the reference does not"

    _run(body, examples, checker_cases(d=2))


BRUTE_FORCE_SETS_2D = 24000
BRUTE_FORCE_SETS_3D = 6000


def collision_checker_checks(
    checker: CollisionChecker,
    reference_checker: CollisionChecker | None = None,
    set_type: SetType | None = None,
    examples: int | None = None,
    *,
    n_sets: int = BRUTE_FORCE_SETS_2D,
    n_sets_3d: int = BRUTE_FORCE_SETS_3D,
    n_gauge_3d: int = GAUGE_SETS_3D,
    seed: int = 0,
) -> Iterator[tuple[str, Callable[[], object]]]:
    """``(name, check)`` pairs for a collision checker (add ``reference_checker`` to compare conservatism).

    ``examples`` sizes the hypothesis-driven checks; ``n_sets`` / ``n_sets_3d`` the batched brute-force checks
    (:func:`check_checker_brute_force`); ``n_gauge_3d`` the 3-D check against the exact gauge oracle
    (:func:`check_checker_gauge_3d`, about 8 s for 400 sets, nearly all of it the oracle's linear programs). The
    defaults catch, on the reference ``exact`` checker, a ``min`` turned ``max`` in its direction search and its ellipse
    term scaled by 0.9 (tests/test_checkers.py reports
    the counts); a slow checker (one call per set, like ``fcl``) may pass fewer and say so."""
    fns: list[Callable[..., None]] = [
        check_checker_answer_type,
        check_checker_sound_2d,
        check_checker_sound_3d,
        check_checker_batch_and_moving,
        check_checker_bad_input,
    ]
    for fn in fns:
        kw = {} if examples is None else {"examples": examples}
        yield fn.__name__, functools.partial(fn, checker, set_type, **kw)
    if n_sets > 0:
        yield (
            "check_checker_brute_force_2d",
            (lambda: check_checker_brute_force(checker, set_type, n_sets, d=2, seed=seed)),
        )
    if n_sets_3d > 0:
        yield (
            "check_checker_brute_force_3d",
            (lambda: check_checker_brute_force(checker, set_type, n_sets_3d, d=3, seed=seed)),
        )
    if n_gauge_3d > 0:
        yield "check_checker_gauge_3d", (lambda: check_checker_gauge_3d(checker, set_type, n_gauge_3d, seed=seed))
    if reference_checker is not None:
        kw = {} if examples is None else {"examples": examples}
        yield (
            "check_checker_against_reference",
            functools.partial(check_checker_against_reference, checker, reference_checker, set_type, **kw),
        )


def check_collision_checker(
    checker: CollisionChecker,
    reference_checker: CollisionChecker | None = None,
    set_type: SetType | None = None,
    examples: int | None = None,
    *,
    n_sets: int = BRUTE_FORCE_SETS_2D,
    n_sets_3d: int = BRUTE_FORCE_SETS_3D,
) -> None:
    """Run every collision-checker check."""
    for _, check in collision_checker_checks(
        checker, reference_checker, set_type, examples, n_sets=n_sets, n_sets_3d=n_sets_3d
    ):
        check()
