"""Bounded ellipsoids beside ``G`` and ``E`` (``ProbabilisticSet.confidence_shapes``): the outer bound of a sum of
ellipsoids, the interface's derived defaults, and both checkers on sums of ellipsoids against a brute-force
support-function oracle (the distance of two convex sets is ``max_l −h_O(−l) − h_S(l)`` over unit ``l``)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import safeguard_reference.checkers as checkers_module
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.kinds import ConfidenceShapes, ProbabilisticSet, outer_ellipsoid, sqrt_psd
from safeguard_core.contract.registry import Session
from safeguard_core.contract.world import Box, Disk

SESSION = Session()
EXACT = SESSION.build("collision_checker", "exact")
FCL = SESSION.build("collision_checker", "fcl")


class EllipsoidSum(ProbabilisticSet):
    """Test-only set type: ``c ⊕ Z(0, G) ⊕ Ell(F_1) ⊕ … ⊕ Ell(F_k) ⊕ Ell(E)`` at every level (only what the
    checkers and the derived defaults read)."""

    kind = "ellipsoid-sum"

    def __init__(self, c, G, F, E):
        self.c, self.G, self.F, self.E = (np.asarray(a, dtype=float) for a in (c, G, F, E))

    @classmethod
    def from_parts(cls, center, generators=None, covariance=None, **options):
        raise NotImplementedError

    @property
    def dim(self):
        return self.c.shape[-1]

    @property
    def center(self):
        return self.c

    def confidence_shapes(self, m):
        return ConfidenceShapes(self.c, self.G, self.F, self.E)

    def support(self, direction, m):
        l = np.asarray(direction, dtype=float)
        z = np.abs(np.einsum("...d,...dg->...g", l, self.G)).sum(-1)
        e = np.linalg.norm(np.einsum("...d,...kde->...ke", l, self.F), axis=-1).sum(-1)
        g = np.linalg.norm(np.einsum("...d,...de->...e", l, self.E), axis=-1)
        return np.einsum("...d,...d->...", l, self.c) + z + e + g

    def linear_map(self, M):
        raise NotImplementedError

    def minkowski_sum(self, other):
        raise NotImplementedError

    def translate(self, v):
        raise NotImplementedError

    def reduce(self, order):
        raise NotImplementedError

    def project(self, dims):
        raise NotImplementedError

    def contains(self, points, m):
        raise NotImplementedError


def _directions(d: int, n: int) -> np.ndarray:
    if d == 2:
        a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        return np.stack([np.cos(a), np.sin(a)], -1)
    i = np.arange(n) + 0.5  # Fibonacci sphere
    z = 1 - 2 * i / n
    phi = np.pi * (1 + math.sqrt(5)) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def _separation(c, G, F, E, obstacle, footprint, dirs) -> np.ndarray:
    """Brute force: ``max_l −h_O(−l) − h_S(l) − footprint`` over the listed unit directions, per set (``c (n, d)``):
    a lower bound of the signed separation (> 0: disjoint), within ``O(δ²)`` of it for a scan step ``δ``."""
    if isinstance(obstacle, Box):
        h_obs = -dirs @ obstacle.center + np.abs(dirs) @ obstacle.half_sizes  # h_O(−l)
    else:
        h_obs = -dirs @ obstacle.center + obstacle.radius
    out = np.empty(c.shape[0])
    for s in range(0, c.shape[0], 64):  # 64 sets at a time: (64, k, d, D) stays small
        b = slice(s, s + 64)
        h_set = (
            c[b] @ dirs.T
            + np.abs(np.swapaxes(G[b], -1, -2) @ dirs.T).sum(-2)
            + np.linalg.norm(np.swapaxes(F[b], -1, -2) @ dirs.T, axis=-2).sum(-2)
            + np.linalg.norm(np.swapaxes(E[b], -1, -2) @ dirs.T, axis=-2)
        )  # (64, D)
        out[b] = np.max(-h_obs - h_set, axis=-1)
    return out - footprint


def _random_sums(rng, n, d, k):
    """``n`` sets with ``k`` bounded ellipsoids (random, some flat), a few generators and a Gaussian part, placed
    about an obstacle at the origin so that many touch it within a few percent."""
    F = rng.normal(size=(n, k, d, d)) * rng.uniform(0.05, 0.6, size=(n, k, 1, 1))
    F[:, 0, :, -1] *= rng.uniform(0, 1, size=(n, 1)) < 0.3  # some flat ellipsoids
    G = rng.normal(size=(n, d, 2)) * 0.1
    E = rng.normal(size=(n, d, d)) * 0.2
    u = rng.normal(size=(n, d))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    c = u * rng.uniform(0.5, 3.0, size=(n, 1))
    return c, G, F, E


def _obstacles(d):
    return [Box(np.zeros(d), np.full(d, 0.5)), Disk(np.zeros(d), 0.7)]


def _checked(checker, c, G, F, E, obstacle, footprint):
    sets = EllipsoidSum(c[:, None], G[:, None], F[:, None], E[:, None])
    return checker.disjoint(sets, [obstacle], 3.0, footprint=footprint)[:, 0]


# 2-D: 1,000 sets × 2 obstacles × 2 footprints; 3-D: 300 × 2 × 2. The oracle's scan (12,000 angles in 2-D, 40,000
# sphere points in 3-D) bounds the true separation φ within 1e-6 (2-D) and 2e-3·scale (3-D) from below.
SIZES = {2: (1000, 12000, 1e-6, 2e-3), 3: (300, 40000, 5e-3, 2e-2)}


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("seed", [0, 1])
def test_exact_on_sums_of_ellipsoids_is_sound_and_exact_against_a_support_scan(d, seed):
    """``exact`` never calls a hit set disjoint (φ_scan <= −tol proves a hit, as φ <= φ_scan + tol) and clears every
    set the scan proves disjoint by a margin (its own direction scan over the weights is exact up to ``O(δ²)``)."""
    n, n_dirs, tol, margin = SIZES[d]
    rng = np.random.default_rng(seed)
    dirs = _directions(d, n_dirs)
    c, G, F, E = _random_sums(rng, n, d, k=2)
    cleared_by_refinement = 0
    for obstacle in _obstacles(d):
        for footprint in (0.0, 0.15):
            phi = _separation(c, G, F, E, obstacle, footprint, dirs)
            free = _checked(EXACT, c, G, F, E, obstacle, footprint)
            assert not np.any(free & (phi < -tol)), f"false 'disjoint': φ_scan {phi[free].min():.3g}"
            missed = ~free & (phi > margin)
            assert not np.any(missed), f"missed clearance: φ_scan {phi[missed].max():.3g}"
            # the refinement is exercised: sets the trace-minimal outer ellipsoid alone would not clear
            every = np.concatenate([F, E[:, None]], 1)
            Q = outer_ellipsoid(every @ np.swapaxes(every, -1, -2))
            one = EllipsoidSum(c[:, None], G[:, None], np.zeros((n, 1, 0, d, d)), sqrt_psd(Q)[:, None])
            coarse = EXACT.disjoint(one, [obstacle], 3.0, footprint=footprint)[:, 0]
            assert not np.any(coarse & ~free)  # the outer ellipsoid is sound: what it clears, the sum clears
            cleared_by_refinement += int(np.sum(free & ~coarse))
    assert cleared_by_refinement >= 10


@pytest.mark.parametrize("d", [2, 3])
def test_fcl_on_sums_of_ellipsoids_is_sound(d):
    n = {2: 400, 3: 150}[d]
    rng = np.random.default_rng(7)
    dirs = _directions(d, SIZES[d][1])
    c, G, F, E = _random_sums(rng, n, d, k=2)
    for obstacle in _obstacles(d):
        phi = _separation(c, G, F, E, obstacle, 0.1, dirs)
        free = _checked(FCL, c, G, F, E, obstacle, 0.1)
        assert not np.any(free & (phi < -SIZES[d][2]))
        assert np.sum(free) >= 0.5 * np.sum(phi > 0.3)  # and not the trivial "nothing is free"


def test_a_checker_that_drops_a_bounded_ellipsoid_is_caught(monkeypatch):
    """Break the checker on purpose — its outer bound forgets the first bounded ellipsoid — and the oracle of the
    test above sees false 'disjoint' answers."""
    real = checkers_module.outer_ellipsoid

    def forgetful(shapes, weights=None):
        return real(shapes[..., 1:, :, :], None if weights is None else np.asarray(weights)[..., 1:])

    monkeypatch.setattr(checkers_module, "outer_ellipsoid", forgetful)
    rng = np.random.default_rng(0)
    c, G, F, E = _random_sums(rng, 1000, 2, k=2)
    phi = _separation(c, G, F, E, Box(np.zeros(2), np.full(2, 0.5)), 0.0, _directions(2, 12000))
    free = _checked(EXACT, c, G, F, E, Box(np.zeros(2), np.full(2, 0.5)), 0.0)
    assert np.sum(free & (phi < -1e-6)) >= 10


@settings(max_examples=60, deadline=None, database=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(1, 4),
    d=st.integers(1, 4),
    weighted=st.booleans(),
)
def test_outer_ellipsoid_holds_the_sum_and_touches_it_at_the_best_weights(seed, k, d, weighted):
    """For any weights the outer ellipsoid's support ``√(lᵀQl)`` bounds the sum's ``Σ_j √(lᵀQ_j l)`` (derivation:
    the support of a Minkowski sum is the sum of supports); at ``w_j ∝ √(lᵀQ_j l)`` it equals it in ``l``."""
    rng = np.random.default_rng(seed)
    F = rng.normal(size=(k, d, d)) * rng.uniform(0, 2, size=(k, 1, 1))
    if k > 1:
        F[0] = 0.0  # a zero ellipsoid takes no weight
    Q = F @ np.swapaxes(F, -1, -2)
    l = rng.normal(size=(50, d))
    exact = np.sqrt(np.einsum("ni,kij,nj->nk", l, Q, l)).sum(-1)
    w = rng.uniform(0.01, 1.0, size=k) if weighted else None
    outer = np.sqrt(np.einsum("ni,ij,nj->n", l, outer_ellipsoid(Q, w), l))
    assert np.all(outer >= exact * (1 - 1e-9) - 1e-12)
    best = np.sqrt(np.einsum("i,kij,j->k", l[0], Q, l[0]))
    touching = outer_ellipsoid(Q, best)
    assert math.isclose(math.sqrt(l[0] @ touching @ l[0]), exact[0], rel_tol=1e-6, abs_tol=1e-9)


def test_derived_defaults_hold_the_sum():
    """``confidence_parts`` (one folded outer ellipsoid), ``confidence_enclosure`` (boxes) and ``sample_bounded``
    (points of the bounded part) of a type that only implements ``confidence_shapes``, against its support."""
    rng = np.random.default_rng(3)
    c, G, F, E = _random_sums(rng, 30, 3, k=3)
    s = EllipsoidSum(c, G, F, E)
    l = _directions(3, 400)
    h = np.stack([s.support(np.broadcast_to(x, c.shape), 3.0) for x in l])  # (D, n)
    cp, Gp, Ep = s.confidence_parts(3.0)
    folded = EllipsoidSum(cp, Gp, np.zeros((30, 0, 3, 3)), Ep)
    h_folded = np.stack([folded.support(np.broadcast_to(x, c.shape), 3.0) for x in l])
    assert np.all(h_folded >= h - 1e-9) and np.any(h_folded > h * 1.01)
    ce, Ge = s.confidence_enclosure(3.0)
    h_box = l @ ce.T + np.abs(np.einsum("Dd,ndg->Dng", l, Ge)).sum(-1)
    assert np.all(h_box >= h - 1e-9)
    pts = s.sample_bounded(rng, 200)  # (200, 30, 3): inside c ⊕ Z ⊕ ΣEll(F) (no Gaussian part)
    bounded = EllipsoidSum(c, G, F, np.zeros_like(E))
    hb = np.stack([bounded.support(np.broadcast_to(x, c.shape), 3.0) for x in l])
    assert np.all(np.einsum("Dd,pnd->Dpn", l, pts) <= hb[:, None] + 1e-9)
    # the first half are extreme: every ellipsoid term on its sphere, so they reach beyond the half-size set
    half = EllipsoidSum(c, G, F * 0.5, np.zeros_like(E))
    hh = np.stack([half.support(np.broadcast_to(x, c.shape), 3.0) for x in l])
    assert np.any(np.einsum("Dd,pnd->Dpn", l, pts[:100]) > hh[:, None])


def test_a_set_type_must_describe_its_set():
    with pytest.raises(TypeError, match="implements confidence_shapes or confidence_parts"):

        class Nothing(EllipsoidSum):  # noqa: F841  (defining it is the test)
            confidence_shapes = ProbabilisticSet.confidence_shapes


@pytest.mark.parametrize(
    "F, E, message",
    [
        (np.zeros((1, 1, 2, 3)), np.eye(2)[None, None], "bounded ellipsoids of shape"),
        (np.full((1, 1, 1, 2, 2), np.nan), np.eye(2)[None, None], "NaN or infinity in the bounded ellipsoids"),
        (np.zeros((3, 1, 1, 2, 2)), np.zeros((2, 1, 2, 2)), "do not broadcast"),
    ],
)
def test_bad_bounded_ellipsoids_get_one_line_errors(F, E, message):
    sets = EllipsoidSum(np.zeros((1, 1, 2)), np.zeros((1, 1, 2, 0)), F, E)
    with pytest.raises(InputError, match=message) as err:
        EXACT.disjoint(sets, [Box(np.ones(2) * 5, np.ones(2))], 3.0)
    assert "\n" not in str(err.value)


def test_confidence_enclosure_broadcasts_shared_bounded_ellipsoids():
    """Bounded ellipsoids shared by the whole batch (``F (1, k, d, d)`` beside ``E (n, d, d)``): the boxed enclosure
    has the batch's shape and holds every set (support comparison in 200 directions)."""
    rng = np.random.default_rng(4)
    F = rng.normal(size=(1, 2, 2, 2)) * 0.3
    E = rng.normal(size=(3, 2, 2)) * 0.2
    s = EllipsoidSum(rng.normal(size=(3, 2)), np.zeros((3, 2, 0)), F, E)
    c, G = s.confidence_enclosure(3.0)
    assert G.shape == (3, 2, 6)
    for l in rng.normal(size=(200, 2)):
        h_box = c @ l + np.abs(np.einsum("ndg,d->ng", G, l)).sum(-1)
        assert np.all(h_box >= s.support(np.broadcast_to(l, (3, 2)), 3.0) - 1e-12)


def test_the_kits_level_set_samples_and_support_points_take_shared_bounded_ellipsoids():
    """``safeguard_core.testing.sets.support_point`` attains the support (derived: the sum of the parts' supports)
    and ``sample_confidence_set`` stays below it, for bounded ellipsoids shared by the batch (``F (1, k, d, d)``)."""
    from safeguard_core.testing.sets import sample_confidence_set, support_point

    rng = np.random.default_rng(6)
    s = EllipsoidSum(
        rng.normal(size=(3, 2)),
        rng.normal(size=(3, 2, 1)) * 0.1,
        rng.normal(size=(1, 2, 2, 2)) * 0.3,
        rng.normal(size=(3, 2, 2)) * 0.2,
    )
    l = rng.normal(size=(3, 2))
    h = s.support(l, 3.0)
    np.testing.assert_allclose(np.einsum("nd,nd->n", support_point(s, l, 3.0), l), h, rtol=1e-12)
    pts = sample_confidence_set(s, 3.0, 200, rng)
    assert pts.shape == (200, 3, 2) and np.all(np.einsum("pnd,nd->pn", pts, l) <= h + 1e-12)
