"""Collision checkers: the conformance suite for every registered checker, plus unit tests."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from safeguard_reference.sets import WHITENED_SLACK, minkowski_polygon_2d, point_polygon_sqdist, whitening
from scipy.optimize import lsq_linear

from safeguard_core.contract.errors import InputError
from safeguard_core.contract.registry import Session
from safeguard_core.contract.world import Box, Disk, Moving, Polygon
from safeguard_core.testing import (
    check_checker_brute_force,
    check_checker_gauge_3d,
    checker_gauge_counts,
    checker_oracle_counts,
    collision_checker_checks,
)
from safeguard_core.testing.sets import brute_force_2d, level_radius

SESSION = Session()
CHECKERS = sorted(SESSION.components["collision_checker"])
REFERENCE = SESSION.build("collision_checker", "exact")
PZ = SESSION.build("set_type", "probzonotope")


# Batched brute force (safeguard_core.testing.check_checker_brute_force): the exact checker gets the kit's
# default sizes (24,000 2-D sets, 6,000 3-D; about 4 s + 1.5 s single-core; 400 sets for the 3-D gauge oracle,
# about 8 s); fcl makes one python-fcl call per set and obstacle, so it gets 2,000 2-D sets (about 1.5 s), 200 3-D
# sets (about 2 s) and 100 gauge-oracle sets (about 3 s).
SIZES = {"fcl": {"examples": 12, "n_sets": 2000, "n_sets_3d": 200, "n_gauge_3d": 100}}
DEFAULT_SIZES = {"examples": 40}


def _cases():
    out = []
    for name in CHECKERS:
        chk = SESSION.build("collision_checker", name)
        ref = REFERENCE if name != "exact" else None
        for cname, fn in collision_checker_checks(chk, ref, set_type=PZ, **SIZES.get(name, DEFAULT_SIZES)):
            out.append((name, cname, fn))
    return out


CASES = _cases()


@pytest.mark.parametrize("checker_name, check_name, check", CASES, ids=[f"{a}-{b}" for a, b, _ in CASES])
def test_conformance(checker_name, check_name, check):
    check()


def test_reference_checkers_registered():
    assert {"exact", "fcl"} <= set(CHECKERS)


def test_exact_known_distances():
    """A unit-covariance set at distance D from a box edge: disjoint iff D > r (3.4394) + footprint."""
    box = Box([0.0, 0.0], [1.0, 1.0])
    D = np.array([3.43, 3.45, 3.5, 3.6, 5.0])
    c = np.stack([1.0 + D, np.zeros_like(D)], -1)[None]  # (1, 5, 2)
    s = PZ.wrap(c, None, np.eye(2))
    got = REFERENCE.disjoint(s, [box], 3.0)
    np.testing.assert_array_equal(got[0], D > 3.4394)
    got = REFERENCE.disjoint(s, [box], 3.0, footprint=0.1)
    np.testing.assert_array_equal(got[0], D > 3.5394)
    # a zonotope generator along x adds its length
    s2 = PZ.wrap(c, np.array([[0.2], [0.0]]), np.eye(2))
    np.testing.assert_array_equal(REFERENCE.disjoint(s2, [box], 3.0)[0], D > 3.6394)
    # corner: diagonal distance counts, not the coordinate distance
    cc = np.array([[[1 + 2.5, 1 + 2.5]]])
    assert REFERENCE.disjoint(PZ.wrap(cc, None, np.eye(2)), [box], 3.0)[0, 0]  # |(2.5,2.5)| = 3.54 > 3.44


def test_exact_disk_and_polygon():
    disk = Disk([0.0, 0.0], 1.0)
    c = np.array([[[1.5, 0.0], [1.4, 0.0]]])  # segment [1.05, 1.95] misses, [0.95, 1.85] hits
    s = PZ.wrap(c, np.array([[0.5], [0.0]]) * 0.9, np.zeros((2, 2)))  # pure zonotope: segment of half 0.45
    np.testing.assert_array_equal(REFERENCE.disjoint(s, [disk], 3.0)[0], [True, False])
    tri = Polygon([[0, 0], [2, 0], [0, 2]])
    p = np.array([[[1.2, 1.2], [1.02, 1.02]]])  # hypotenuse x + y = 2: distances 0.283 and 0.028
    s = PZ.wrap(p, None, np.eye(2) * (0.05 / 3.4394) ** 2)  # ellipse radius 0.05
    np.testing.assert_array_equal(REFERENCE.disjoint(s, [tri], 3.0)[0], [True, False])


def test_singular_covariance_and_point_sets():
    box = Box([0.0, 0.0], [1.0, 1.0])
    c = np.array([[[1.0 + 1e-6, 0.0], [1.0 - 1e-9, 0.0], [3.0, 0.0]]])
    s = PZ.wrap(c)
    np.testing.assert_array_equal(REFERENCE.disjoint(s, [box], 3.0)[0], [True, False, True])
    flat = PZ.wrap(np.array([[[2.0, 0.0]]]), None, np.diag([0.09, 0.0]))  # flat ellipse, half length 3.44*0.3
    assert not REFERENCE.disjoint(flat, [box], 3.0)[0, 0]
    flat_y = PZ.wrap(np.array([[[2.0, 0.0]]]), None, np.diag([0.0, 0.09]))
    assert REFERENCE.disjoint(flat_y, [box], 3.0)[0, 0]


def test_moving_and_time_indices():
    mv = Moving(lambda k: Box([float(k), 0.0], [0.2, 0.2]))
    c = np.zeros((3, 4, 2))
    c[..., 0] = np.arange(4)
    s = PZ.wrap(c, None, np.eye(2) * 1e-4)
    assert not REFERENCE.disjoint(s, [mv], 3.0).any()  # obstacle sits on every step
    assert REFERENCE.disjoint(s, [mv], 3.0, time_indices=np.arange(4) + 2).all()


def test_bad_inputs():
    s = PZ.wrap(np.zeros((2, 3, 2)))
    with pytest.raises(InputError, match="time_indices"):
        REFERENCE.disjoint(s, [Box([0, 0], [1, 1])], 3.0, time_indices=[0, 1])
    with pytest.raises(InputError, match="3-D obstacle"):
        REFERENCE.disjoint(PZ.wrap(np.zeros((1, 3))), [Box([0, 0], [1, 1])], 3.0)
    with pytest.raises(InputError, match="footprint"):
        REFERENCE.disjoint(s, [Box([0, 0], [1, 1])], 3.0, footprint=float("nan"))


# --- compiled 2-D exact checker against the numpy reference and an independent support-function oracle ---------
def _numpy_exact_2d(sets, obstacles, m, footprint):
    """The numpy implementation of the 2-D exact test (``checkers._exact_2d``), obstacle by obstacle."""
    from safeguard_reference import checkers as ck

    parts = ck._set_parts(sets, m)
    ti = np.arange(parts.batch[-1])
    free = np.ones(parts.c.shape[:2], dtype=bool)
    for grp in ck._groups(obstacles, 2, ti):
        V = grp.verts if grp.kind == "polygon" else grp.center[None, :]
        rho = 0.0 if grp.kind == "polygon" else grp.radius
        free &= ck._exact_2d(parts.c, parts.G, parts.Q, V, rho, footprint)
    return free.reshape(parts.batch)


def _dense_separation(c, G, E, obs, f, K=4096):
    """Independent oracle: ``max_l φ(l)`` over ``K`` directions, refined by a second grid of ``K`` around the best
    (``φ(l) = min_{o∈O} lᵀo − max_{s∈S⊕D_f} lᵀs``, support functions written out here; > 0 proves disjointness, and
    the true maximum exceeds the grid's by at most ``Lip·2π/K²``). ``c (n, 2)``, ``G (n, 2, g)``, ``E (n, 2, 2)``."""

    def phi(th):  # th (n, K)
        l = np.stack([np.cos(th), np.sin(th)], axis=-1)  # (n, K, 2)
        sup = np.einsum("nkd,nd->nk", l, c) + np.abs(np.einsum("nkd,ndg->nkg", l, G)).sum(-1)
        sup = sup + np.linalg.norm(np.einsum("nkd,nde->nke", l, E), axis=-1) + f
        if isinstance(obs, Disk):
            low = np.einsum("nkd,d->nk", l, obs.center) - obs.radius
        else:
            verts = (
                obs.vertices
                if isinstance(obs, Polygon)
                else obs.center + obs.half_sizes * np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
            )
            low = np.einsum("nkd,vd->nkv", l, verts).min(-1)
        return low - sup

    th = np.broadcast_to(np.linspace(0, 2 * np.pi, K, endpoint=False), (c.shape[0], K))
    v = phi(th)
    best = th[np.arange(c.shape[0]), np.argmax(v, axis=-1)]
    fine = best[:, None] + np.linspace(-2 * np.pi / K, 2 * np.pi / K, K)[None, :]
    return np.maximum(v.max(-1), phi(fine).max(-1))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    kind=st.sampled_from(["box", "polygon", "disk"]),
    g=st.sampled_from([0, 1, 3, 12]),
    cov=st.sampled_from(["full", "thin", "singular", "zero"]),
    footprint=st.sampled_from([0.0, 0.05]),
)
def test_exact_2d_compiled_agrees_with_numpy_and_a_dense_oracle(seed, kind, g, cov, footprint):
    """The compiled 2-D kernel (``exact2d``) answers as the numpy implementation it replaced (ties within 1e-7 of
    touching excepted) and is sound against a dense support-function scan: never "disjoint" where the scan proves
    a collision by more than its resolution, on sets moved along a random direction to 1 ± 1e-3, 1 ± 1e-7 of the
    touching distance, inside and far — boxes, polygons and disks, 0 .. 12 generators, full, thin, singular and
    zero covariances, with and without footprint."""
    rng = np.random.default_rng(seed)
    if kind == "box":
        obs = Box(rng.normal(size=2), rng.uniform(0.1, 1.0, size=2))
        anchor = obs.center
    elif kind == "polygon":
        ang = np.sort(rng.uniform(0, 2 * np.pi, size=int(rng.integers(3, 8))))
        obs = Polygon(rng.normal(size=2) + rng.uniform(0.3, 1.0) * np.stack([np.cos(ang), np.sin(ang)], -1))
        anchor = obs.vertices.mean(0)
    else:
        obs = Disk(rng.normal(size=2), float(rng.uniform(0.0, 0.8)))
        anchor = obs.center
    n = 16
    G = rng.normal(size=(n, 2, g)) * rng.uniform(0.01, 0.3)
    A = rng.normal(size=(n, 2, 2)) * 0.05
    S = A @ np.swapaxes(A, -1, -2)
    if cov == "thin":
        S = S + 1e-9 * np.eye(2) - (S @ np.array([[1.0], [0.0]]) @ np.array([[1.0, 0.0]]) @ S) / S[:, :1, :1]
    elif cov == "singular":
        u = rng.normal(size=(n, 2, 1))
        S = 0.01 * u @ np.swapaxes(u, -1, -2)
    elif cov == "zero":
        S = np.zeros((n, 2, 2))
    S = 0.5 * (S + np.swapaxes(S, -1, -2))
    u = rng.normal(size=(n, 2))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    # touching distance along u (bisection on the numpy reference), then points around it
    lo, hi = np.zeros(n), np.full(n, 8.0)
    for _ in range(45):
        mid = 0.5 * (lo + hi)
        free = _numpy_exact_2d(
            PZ.wrap((anchor + mid[:, None] * u)[:, None], G[:, None], S[:, None]), [obs], 3.0, footprint
        )[:, 0]
        lo, hi = np.where(free, lo, mid), np.where(free, mid, hi)
    factors = np.array([0.0, 0.5, 1 - 1e-3, 1 - 1e-7, 1 + 1e-7, 1 + 1e-3, 2.0])
    c = anchor + (hi[:, None] * factors)[..., None] * u[:, None, :]  # (n, 7, 2)
    sets = PZ.wrap(c, G[:, None], S[:, None])
    got = REFERENCE.disjoint(sets, [obs], 3.0, footprint=footprint)
    want = _numpy_exact_2d(sets, [obs], 3.0, footprint)
    cc, GG, E = (np.broadcast_to(a, c.shape[:2] + a.shape[2:]) for a in sets.confidence_parts(3.0))
    k = c.shape[0] * c.shape[1]
    sep = _dense_separation(
        cc.reshape(k, 2), GG.reshape(k, 2, GG.shape[-1]), E.reshape(k, 2, 2), obs, footprint
    ).reshape(c.shape[:2])
    scale = (
        1.0
        + np.abs(c).sum(-1)
        + np.abs(G).sum((-2, -1))[:, None]
        + 3.5 * np.sqrt(np.trace(S, axis1=-2, axis2=-1))[:, None]
    )
    assert (got.sum() >= n) and ((~got).sum() >= n)  # both answers occur in every example
    near = np.abs(sep) <= 1e-7 * scale
    assert np.all((got == want) | near), (
        f"compiled and numpy disagree away from touching: separations {sep[got != want]}"
    )
    assert not np.any(got & (sep < -1e-4 * scale)), (
        f"false 'disjoint' at separations {sep[got & (sep < -1e-4 * scale)]}"
    )
    assert np.all(got[sep > 1e-6 * scale]), f"missed separations {sep[(sep > 1e-6 * scale) & ~got]}"


def _touching_point_cases(seed, n=64):
    """``n`` sets next to a point obstacle (a disk of radius 0), 1 ∓ 1e-9 of the whitened test's touching distance:
    150 collinear generators of length ~65 and a covariance of condition 1e12, 600 away from the origin (the whitened
    polygon's vertices reach 1e7, so its round-off exceeds the whitened test's 1e-8 slack)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=2)
    G = d[None, :, None] * rng.normal(size=(n, 1, 150)) * 65.0
    u = rng.normal(size=(n, 2, 1))
    S = 4e3 * (u @ np.swapaxes(u, -1, -2) + 1e-12 * np.eye(2))
    v = rng.normal(size=(n, 2))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    obs = Disk(rng.normal(size=2) * 600, 0.0)
    lo, hi = np.zeros(n), np.full(n, 1e5)
    for _ in range(60):  # touching as the whitened distance alone sees it (sets.py's polygon geometry)
        mid = 0.5 * (lo + hi)
        c, GG, Q = (
            a[:, 0]
            for a in PZ.wrap((obs.center + mid[:, None] * v)[:, None], G[:, None], S[:, None]).confidence_shape(3.0)
        )
        W = whitening(Q, GG, c)
        verts, edges = minkowski_polygon_2d(np.einsum("nij,j->ni", W, obs.center)[:, None], W @ GG)
        d2, _ = point_polygon_sqdist(np.einsum("nij,nj->ni", W, c), verts, edges)
        free = d2 > 1.0 + WHITENED_SLACK
        lo, hi = np.where(free, lo, mid), np.where(free, mid, hi)
    c = obs.center + (hi[:, None] * np.array([1 - 1e-9, 1 + 1e-9]))[..., None] * v[:, None, :]
    return PZ.wrap(c, G[:, None], S[:, None]), obs


@pytest.mark.parametrize("seed", [3, 8])
def test_exact_2d_never_calls_a_set_disjoint_that_a_witness_point_proves_hit(seed):
    """Without a disk summand (a point robot) "disjoint" came from the whitened distance alone, ``d² > 1 + 1e-8``;
    with whitened coordinates near 1e7 (nearly singular covariance, many long generators) its round-off exceeds the
    slack, and sets the brute-force oracle proves hit (a point of the set strictly inside) were called disjoint.
    "disjoint" now needs a separating direction certified in the original coordinates, as with a disk summand."""
    sets, obs = _touching_point_cases(seed)
    got = REFERENCE.disjoint(sets, [obs], 3.0)
    hit, free = brute_force_2d(sets, [obs], 3.0, 0.0)
    assert hit.sum() >= 4, "the construction must put some sets provably over the obstacle"
    assert not np.any(got & hit), f"{int(np.sum(got & hit))} sets proved hit were called disjoint"
    assert np.all(got[free]), "a set the oracle proves free was called colliding"
    assert not np.any(_numpy_exact_2d(sets, [obs], 3.0, 0.0) & hit), "the numpy oracle decides alike"


def test_exact_2d_geometry_only_is_the_numpy_core():
    """``geometry_only`` (the compiled whitened test alone) answers as ``checkers._exact_2d_core``."""
    from safeguard_reference.checkers import _ccw_box, _exact_2d_core

    rng = np.random.default_rng(3)
    n, g = 4000, 6
    box = Box([0.2, -0.1], [0.7, 0.4])
    c = rng.normal(size=(n, 2)) * 1.5
    G = rng.normal(size=(n, 2, g)) * 0.1
    A = rng.normal(size=(n, 2, 2)) * 0.2
    Q = A @ np.swapaxes(A, -1, -2)
    got = REFERENCE.geometry_only(c, G, Q, box)
    want = _exact_2d_core(c, G, Q, np.broadcast_to(_ccw_box(box.center, box.half_sizes), (n, 4, 2)), np.zeros(n))
    assert 0.2 < got.mean() < 0.8
    np.testing.assert_array_equal(got, want)


def test_exact_2d_moving_mixed_shapes_and_many_obstacles():
    """The kernel's obstacle table: a ``Moving`` obstacle that is a box at even and a disk at odd time indices, a
    static triangle and a disk, time indices offset; the same answers as the numpy reference obstacle by obstacle."""
    rng = np.random.default_rng(5)
    mv = Moving(lambda k: Box([0.1 * k, 0.0], [0.3, 0.2]) if k % 2 == 0 else Disk([0.1 * k, 0.3], 0.25))
    obstacles = [mv, Polygon([[1, 1], [2, 1], [1.5, 2]]), Disk([-1.0, -1.0], 0.4)]
    c = rng.uniform(-2, 2.5, size=(50, 9, 2))
    G = rng.normal(size=(50, 9, 2, 3)) * 0.1
    S = np.eye(2) * 0.003
    sets = PZ.wrap(c, G, S)
    for ti, f in ((None, 0.0), (np.arange(9) + 3, 0.1)):
        got = REFERENCE.disjoint(sets, obstacles, 3.0, time_indices=ti, footprint=f)
        parts_free = np.ones(c.shape[:2], dtype=bool)
        for j, obs in enumerate(obstacles):
            steps = np.arange(9) if ti is None else ti
            for t in range(9):
                o = obs.at(int(steps[t])) if isinstance(obs, Moving) else obs
                parts_free[:, t] &= _numpy_exact_2d(PZ.wrap(c[:, t : t + 1], G[:, t : t + 1], S), [o], 3.0, f)[:, 0]
        assert 0.2 < got.mean() < 0.95
        np.testing.assert_array_equal(got, parts_free)


@pytest.mark.parametrize("dim", [2, 3])
def test_exact_errors_keep_their_order_when_the_kernel_tests_the_generators(dim, monkeypatch):
    """The 2-D kernel tests the generators for NaN/inf while it reads them; every other error re-tests them first,
    so the error is the one the full check raises in its order (centre, generators, covariance, ...)."""
    c, G, Q = np.zeros((1, 3, dim)), np.zeros((1, 3, dim, 2)), np.tile(np.eye(dim), (1, 3, 1, 1))
    Gn = G.copy()
    Gn[0, 2, 1, 1] = np.nan
    Qa = Q.copy()
    Qa[0, 0, 0, 1] = 0.5
    box = Box(np.zeros(dim), np.ones(dim))

    def check(parts, **kw):
        s = PZ.wrap(np.zeros((1, 3, dim)))
        monkeypatch.setattr(type(s), "confidence_shape", lambda self, m: parts)
        obstacles = kw.pop("obstacles", [box])
        return REFERENCE.disjoint(s, obstacles, 3.0, **kw)

    for parts, kw, match in [
        ((c, Gn, Q), {}, "in the generators"),
        ((c, Gn, Qa), {}, "in the generators"),
        ((c, G, Qa), {}, "symmetric"),
        ((c, Gn, Q), {"time_indices": [0]}, "in the generators"),
        ((c, Gn, Q), {"obstacles": []}, "in the generators"),
        ((c, G + np.inf, Q), {}, "in the generators"),
        ((c, Gn, Q), {"obstacles": [Box(np.zeros(5 - dim), np.ones(5 - dim))]}, "in the generators"),
        ((np.full_like(c, np.nan), Gn, Q), {}, "in the centre"),
        ((c, G, np.where(Q > 0, np.inf, Q)), {}, "in the covariance"),
    ]:
        with pytest.raises(InputError, match=match):
            check(parts, **kw)
    assert check((c + 5.0, G * 0.1, Q * 0.01)).all()
    huge = np.full((1, 3, dim, 2), 1e308)  # finite, but their hull sums overflow: no error
    check((c, huge, Q))


class _ShrunkEllipse:
    """A subtly unsound checker: the exact checker on the set with its ellipse shrunk by ``k`` (radius)."""

    exact = True

    def __init__(self, k):
        self.k = k

    def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
        c, G, E = sets.confidence_parts(m)
        S = (self.k / level_radius(m, c.shape[-1])) ** 2 * E @ np.swapaxes(E, -1, -2)
        return REFERENCE.disjoint(PZ.wrap(c, G, S), obstacles, m, time_indices=time_indices, footprint=footprint)


def test_brute_force_oracle_decides_almost_every_case_and_catches_a_one_percent_shrink():
    """The kit's batched oracle is not vacuous: on 6,000 random near-touching sets it proves a collision or a
    separation for all but ~1 % (the near-touching rest), and it catches an ellipse shrunk by 1 %
    (12 false "disjoint" with seed 0). About 3 s single-core."""
    counts = checker_oracle_counts(REFERENCE, PZ, 6000, seed=1)
    assert counts.false_disjoint == 0 and counts.missed_separation == 0, counts.examples
    assert counts.surely_hit > 0.3 * counts.sets and counts.surely_free > 0.5 * counts.sets
    assert counts.surely_hit + counts.surely_free > 0.99 * counts.sets
    with pytest.raises(AssertionError, match="false 'disjoint'"):
        check_checker_brute_force(_ShrunkEllipse(0.99), PZ, 6000, seed=0)


@pytest.mark.parametrize("answer", ["floats", "list", "row"])
def test_the_kit_catches_answers_the_safeguard_would_refuse(answer):
    """``check_checker_answer_type`` fails for the answers that ``safety.checked_answer`` treats as faults,
    and passes for the reference checker (the same kit, so a plugin author finds out before a robot does)."""
    from safeguard_core import Session
    from safeguard_core.testing.sets import check_checker_answer_type

    exact = Session().build("collision_checker", "exact", {})
    check_checker_answer_type(exact)

    class Bad:
        def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
            free = exact.disjoint(sets, obstacles, m, time_indices=time_indices, footprint=footprint)
            return {"floats": free.astype(float), "list": free.tolist(), "row": free.reshape(-1, free.shape[-1])[0]}[
                answer
            ]

    with pytest.raises(AssertionError, match="expected a boolean array"):
        check_checker_answer_type(Bad())


# --- 3-D exact checker ---------------------------------------------------------------------------------------
R3 = level_radius(3.0, 3)


def _whitened_box_distance(c, G, S, o, h) -> float:
    """Independent oracle (nonsingular Σ, no footprint): ``min_{|β|∞ <= 1} |Q^{-1/2}((c − o) + [G, diag h] β)|``
    with ``Q = r²Σ`` — exactly a bounded least-squares problem, solved by scipy's BVLS. The set meets the box iff
    it is <= 1."""
    w, V = np.linalg.eigh(R3**2 * S)
    W = (V / np.sqrt(w)) @ V.T
    M = W @ np.concatenate([G, np.diag(h)], axis=1)
    b = -W @ (c - o)
    return float(np.linalg.norm(M @ lsq_linear(M, b, bounds=(-1.0, 1.0), method="bvls", tol=1e-15).x - b))


def _touching_scale(c_dir, G, S, o, h) -> float:
    """``t*`` with distance 1 at ``o + t* u`` (the distance is convex and non-decreasing in ``t >= 0`` and 0 at
    ``t = 0``, so bisection finds it; relative accuracy 1e-8)."""
    lo, hi = 0.0, 1.0
    while _whitened_box_distance(o + hi * c_dir, G, S, o, h) <= 1.0:
        lo, hi = hi, 2 * hi
    while hi - lo > 1e-8 * hi:
        mid = 0.5 * (lo + hi)
        if _whitened_box_distance(o + mid * c_dir, G, S, o, h) <= 1.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


FACTORS = np.array([0.0, 0.5, 1 - 1e-2, 1 - 1e-5, 1 + 1e-5, 1 + 1e-2, 3.0])


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    g=st.sampled_from([0, 1, 3, 10, 60, 120]),
    gs=st.sampled_from([0.003, 0.02, 0.2]),
    cov=st.sampled_from([0.02, 0.1, 0.3]),
    cond=st.sampled_from([1e-1, 1e-4, 1e-8]),
)
def test_exact_3d_agrees_with_bounded_least_squares(seed, g, gs, cov, cond):
    """Against the BVLS whitened distance (an independent exact oracle): never "disjoint" at distance
    < 1 − 1e-6 and always "disjoint" at distance > 1 + 1e-6, on sets moved along a random direction to 1 ± 1e-5,
    1 ± 1e-2, inside and far (0 .. 120 generators, covariances down to condition number 1e-8)."""
    rng = np.random.default_rng(seed)
    o, h = rng.normal(size=3) * 0.3, rng.uniform(0.05, 1.0, size=3)
    n = 4
    G = rng.normal(size=(n, 3, g)) * gs
    A = rng.normal(size=(n, 3, 3)) * cov
    V = np.linalg.qr(A)[0]
    lam = cov**2 * np.stack([np.ones(n), rng.uniform(cond, 1.0, n), np.full(n, cond)], axis=-1)
    S = (V * lam[:, None, :]) @ np.swapaxes(V, -1, -2)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    t = np.array([_touching_scale(u[i], G[i], S[i], o, h) for i in range(n)])
    c = o + (t[:, None] * FACTORS[None, :])[..., None] * u[:, None, :]  # (n, 7, 3)
    box = Box(o, h)
    got = REFERENCE.disjoint(PZ.wrap(c, G[:, None], S[:, None]), [box], 3.0)
    dist = np.array(
        [[_whitened_box_distance(c[i, k], G[i], S[i], o, h) for k in range(len(FACTORS))] for i in range(n)]
    )
    hit, free = dist < 1 - 1e-6, dist > 1 + 1e-6
    assert hit.sum() >= 3 * n and free.sum() >= 3 * n  # both answers occur in every example
    assert not np.any(got & hit), f"false 'disjoint' at distances {dist[got & hit]}"
    assert np.all(got[free]), f"missed separations at distances {dist[free & ~got]}"


def _one(c, G=None, S=None):
    c = np.asarray(c, float)
    return PZ.wrap(
        c[None, None],
        None if G is None else np.asarray(G, float)[None, None],
        None if S is None else np.asarray(S, float)[None, None],
    )


@pytest.mark.parametrize("delta, free", [(1e-7, True), (0.0, False), (-1e-7, False)])
def test_exact_3d_degenerate_cases(delta, free):
    """Known geometry at the knife edge: ``delta > 0`` separates by ``delta`` (times a size), 0 touches, < 0
    overlaps — points, cubes and segments (face, edge, corner), a flat disk (singular Σ), 120 generators, a
    flat segment Σ, balls and footprints (curved)."""
    box = Box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    d = delta
    cases = [
        (_one([1 + d, 0.2, -0.3]), [box], 0.0),  # point at a face
        (_one([1 + d, 1 + d, 1 + d]), [box], 0.0),  # point at a corner
        (_one([1.5 + d, 0.0, 0.0], 0.5 * np.eye(3)), [box], 0.0),  # cube face to face
        (_one([1.5 + d, 1.5 + d, 1.5 + d], 0.5 * np.eye(3)), [box], 0.0),  # cube corner to corner
        # a segment along (1, −1, 0) through (1 + d, 1 + d, 0): separated by the edge direction (1, 1, 0) only
        (_one([1 + d, 1 + d, 0.0], [[0.7], [-0.7], [0.0]]), [box], 0.0),
        # 120 generators along x summing to 0.6, beside the face
        (_one([1.6 + d, 0.0, 0.3], np.r_[[np.full(120, 0.005)], np.zeros((2, 120))]), [box], 0.0),
        # flat disk (Σ singular, radius 0.4) parallel above the top face, and edge-on beside a side face
        (_one([0.3, 0.2, 1 + d], None, np.diag([0.16, 0.16, 0.0]) / R3**2), [box], 0.0),
        (_one([1.4 + d, 0.0, 0.0], None, np.diag([0.16, 0.16, 0.0]) / R3**2), [box], 0.0),
        # flat segment (rank-1 Σ, half length 0.5) pointing at the face, plus one generator across
        (_one([1.5 + d, 0.0, 0.0], [[0.0], [0.3], [0.0]], np.diag([0.25, 0.0, 0.0]) / R3**2), [box], 0.0),
        # sphere (radius 0.3) against a ball (radius 0.5): centres 0.8 + d apart; and with footprint 0.1
        (_one([0.8 + d, 0.0, 0.0], None, np.eye(3) * 0.09 / R3**2), [Disk([0.0, 0.0, 0.0], 0.5)], 0.0),
        (_one([0.9 + d, 0.0, 0.0], None, np.eye(3) * 0.09 / R3**2), [Disk([0.0, 0.0, 0.0], 0.5)], 0.1),
        # a point with footprint 0.2 at a corner of the box (the footprint ball meets the corner)
        (_one(np.ones(3) * (1 + (0.2 + d) / math.sqrt(3))), [box], 0.2),
    ]
    for i, (s, obs, f) in enumerate(cases):
        assert REFERENCE.disjoint(s, obs, 3.0, footprint=f)[0, 0] == free, f"case {i}"


def test_exact_3d_far_containing_and_contained():
    box = Box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    rng = np.random.default_rng(3)
    G = rng.normal(size=(3, 60)) * 0.05
    S = np.eye(3) * 0.01
    assert REFERENCE.disjoint(_one([50.0, -40.0, 30.0], G, S), [box], 3.0)[0, 0]  # far away
    assert not REFERENCE.disjoint(_one([0.1, 0.0, 0.0], G * 10, S * 100), [box], 3.0)[0, 0]  # set contains the box
    assert not REFERENCE.disjoint(_one([0.1, 0.0, 0.0], G * 0.01, S * 1e-4), [box], 3.0)[0, 0]  # box contains it
    # zero generators, zero covariance and a box of zero size: a point against a point
    assert not REFERENCE.disjoint(_one([0.5, 0.5, 0.5]), [Box([0.5, 0.5, 0.5], [0.0, 0.0, 0.0])], 3.0)[0, 0]
    assert REFERENCE.disjoint(_one([0.5, 0.5, 0.5 + 1e-8]), [Box([0.5, 0.5, 0.5], [0.0, 0.0, 0.0])], 3.0)[0, 0]


def test_exact_3d_batches_moving_obstacles_and_many_sets():
    """Batched answers equal one-by-one answers; a Moving obstacle equals its static shape per step."""
    rng = np.random.default_rng(5)
    B, T, g = 40, 6, 60
    c = rng.normal(size=(B, T, 3)) * 1.5
    G = rng.normal(size=(B, T, 3, g)) * 0.01
    A = rng.normal(size=(B, T, 3, 3)) * 0.1
    s = PZ.wrap(c, G, A @ np.swapaxes(A, -1, -2))
    shapes = [Box([0.0, 0.0, 0.0], [0.8, 0.6, 0.7]), Disk([0.3, 0.0, 0.2], 0.9)]
    mv = Moving(lambda k: shapes[k % 2], dim=3)
    got = REFERENCE.disjoint(s, [mv], 3.0, footprint=0.05)
    for t in range(T):
        alone = REFERENCE.disjoint(
            PZ.wrap(c[:, t : t + 1], G[:, t : t + 1], (A @ np.swapaxes(A, -1, -2))[:, t : t + 1]),
            [shapes[t % 2]],
            3.0,
            footprint=0.05,
        )
        np.testing.assert_array_equal(got[:, t], alone[:, 0])
    assert 0 < got.mean() < 1


def test_exact_3d_whitening_is_the_sets_whitening():
    """The kernel's compiled 3 x 3 whitening (Jacobi) is ``sets.whitening``: equal for well-conditioned Q; for
    singular Q the same eigenvalues (the raised floor of the null space up to its round-off) and both enlarge the
    ellipsoid: ``(WA)(WA)ᵀ ⪯ I`` for ``Q = AAᵀ`` (formed from ``WA``, which has no cancellation)."""
    from safeguard_reference.gjk3d import whiten3
    from safeguard_reference.sets import whitening

    rng = np.random.default_rng(7)
    n = 200
    A = rng.normal(size=(n, 3, 3))
    G = rng.normal(size=(n, 3, 5)) * 0.1
    c = rng.normal(size=(n, 3))
    Q = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(3)
    np.testing.assert_allclose(whiten3(Q, G, c), whitening(Q, G, c), rtol=1e-9, atol=1e-12)
    for rank in (0, 1, 2):
        Ar = A.copy()
        Ar[:, :, rank:] = 0.0
        Q = Ar @ np.swapaxes(Ar, -1, -2)
        W, Wref = whiten3(Q, G, c), whitening(Q, G, c)
        np.testing.assert_allclose(np.linalg.eigvalsh(W), np.linalg.eigvalsh(Wref), rtol=1e-2)
        WA = W @ Ar
        assert np.all(np.linalg.eigvalsh(WA @ np.swapaxes(WA, -1, -2)) <= 1 + 1e-9)


def test_gauge_oracle_decides_near_touching_sets_and_catches_a_one_percent_shrink_in_3d():
    """The kit's exact 3-D oracle is not vacuous: on 400 sets, half of them moved to gauge 1 ± 1e-5 … 1e-2 (near
    touching), it decides all but a few (a proof of collision or of separation by more than 1e-6), the exact
    checker agrees with every decided one, and an ellipse shrunk by 1 % gives false "disjoint" answers."""
    counts = checker_gauge_counts(REFERENCE, PZ, 400, seed=3)
    assert counts.false_disjoint == 0 and counts.missed_separation == 0, counts.examples
    assert counts.surely_hit > 0.25 * counts.sets and counts.surely_free > 0.5 * counts.sets
    assert counts.surely_hit + counts.surely_free > 0.98 * counts.sets
    with pytest.raises(AssertionError, match="false 'disjoint'"):
        check_checker_gauge_3d(_ShrunkEllipse(0.99), PZ, 400, seed=0)


def test_check_collision_checker_runs_every_check_in_order_and_stops_at_the_first_failure(monkeypatch):
    from safeguard_core.testing import sets as kit

    ran = []

    def fake(checker, reference_checker, set_type, examples, n_sets, n_sets_3d):
        assert (checker, reference_checker, examples, n_sets, n_sets_3d) == (REFERENCE, None, 3, 10, 5)

        def fail():
            ran.append("b")
            raise AssertionError("b failed")

        return iter([("a", lambda: ran.append("a")), ("b", fail), ("c", lambda: ran.append("c"))])

    monkeypatch.setattr(kit, "collision_checker_checks", fake)
    with pytest.raises(AssertionError, match="b failed"):
        kit.check_collision_checker(REFERENCE, None, PZ, 3, n_sets=10, n_sets_3d=5)
    assert ran == ["a", "b"]
