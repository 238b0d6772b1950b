"""Set types: the conformance suite for every registered set type, plus unit tests of the reference ones."""

import warnings

import numpy as np
import pytest

from safeguard_core.contract.errors import InputError, SafeguardError
from safeguard_core.contract.registry import Session
from safeguard_core.testing import set_type_checks
from safeguard_core.testing.sets import level_radius, sample_level_set
from safeguard_core.testing.strategies import Parts

SESSION = Session()
SET_TYPES = sorted(SESSION.components["set_type"])
CASES = [(n, name, chk) for n in SET_TYPES for name, chk in set_type_checks(SESSION.build("set_type", n), examples=25)]


@pytest.mark.parametrize("set_name, check_name, check", CASES, ids=[f"{a}-{b}" for a, b, _ in CASES])
def test_conformance(set_name, check_name, check):
    check()


def test_reference_types_registered():
    assert {"probzonotope", "zonotope", "gaussian"} <= set(SET_TYPES)


def _pz(**kw):
    return SESSION.build("set_type", "probzonotope", kw)


def test_radius_d2_m3():
    from safeguard_reference.sets import chi2_radius

    assert abs(chi2_radius(3.0, 2) - 3.4394) < 1e-4
    assert chi2_radius(3.0, 1) == 3.0
    s = _pz().wrap(np.zeros(2), None, np.eye(2))
    assert abs(float(s.support(np.array([1.0, 0.0]), 3.0)) - 3.4394) < 1e-4


def test_girard_reduction_count_and_box():
    rng = np.random.default_rng(0)
    G = rng.normal(size=(4, 8, 80))
    s = _pz().wrap(np.zeros((4, 8)), G)
    red = s.reduce(10)
    assert red.n_generators == 80  # 80 <= 10·8: nothing to do
    red = s.reduce(5)
    assert red.n_generators == 40  # 32 kept + 8 box generators
    kept = red.generators[..., :32]
    metric = np.abs(G).sum(-2) - np.abs(G).max(-2)
    # the kept generators are the 32 with the largest Girard metric
    want = np.sort(np.sort(metric, -1)[..., -32:], -1)
    got = np.sort(np.abs(kept).sum(-2) - np.abs(kept).max(-2), -1)
    np.testing.assert_allclose(got, want)
    boxpart = red.generators[..., 32:]
    assert np.allclose(boxpart, boxpart * np.eye(8))  # diagonal
    # the box of the reduced set is the same as the original's (Girard keeps the interval hull)
    np.testing.assert_allclose(red.box(3)[1], s.box(3)[1], rtol=1e-9)


@pytest.mark.parametrize("shape", [(8, 30), (3, 8, 30), (2, 2, 6, 13)])
def test_compiled_girard_equals_the_vectorised_formula(shape):
    """The compiled Girard kernel picks and orders the kept generators exactly as a stable argsort of the metric
    (ties included: duplicated and zero columns) and boxes the rest to the same sums."""
    rng = np.random.default_rng(sum(shape))
    G = rng.normal(size=shape)
    G[..., 3] = G[..., 5]  # an exact tie in the metric
    G[..., 7] = 0.0
    d, g = shape[-2:]
    order = 2.0
    target = int(order * d)
    keep = target - d
    red = _pz().wrap(np.zeros(shape[:-1]), G).reduce(order)
    metric = np.sum(np.abs(G), axis=-2) - np.max(np.abs(G), axis=-2)
    idx = np.argsort(metric, axis=-1, kind="stable")
    want_kept = np.take_along_axis(G, idx[..., g - keep :][..., None, :], axis=-1)
    want_box = np.sum(np.abs(np.take_along_axis(G, idx[..., : g - keep][..., None, :], axis=-1)), axis=-1)
    np.testing.assert_array_equal(red.generators[..., :keep], want_kept)
    box = red.generators[..., keep:]
    np.testing.assert_allclose(np.einsum("...ii->...i", box), want_box * (1 + 1e-12), rtol=1e-14)
    assert np.all(box[..., ~np.eye(d, dtype=bool)] == 0.0)


def test_pca_reduction_is_sound_and_counts():
    rng = np.random.default_rng(1)
    s = _pz(method="pca").wrap(np.zeros((3, 4)), rng.normal(size=(3, 4, 30)), np.eye(4) * 0.1)
    red = s.reduce(3)
    assert red.n_generators == 12
    pts = sample_level_set(Parts(np.zeros((3, 4)), s.generators, s.covariance), 3.0, 200, rng)
    assert np.all(red.contains(pts * (1 - 1e-7), 3.0))


def test_map_add_ping_pong_and_stale_detection():
    s = _pz().wrap(np.zeros((5, 3)), np.ones((5, 3, 2)) * 0.1, np.eye(3) * 0.01)
    M = np.eye(3) * 0.9
    a = s.map_add(M, np.eye(3) * 0.1, np.eye(3) * 1e-3)
    b = a.map_add(M, np.eye(3) * 0.1)
    c = b.map_add(M, np.eye(3) * 0.1)
    with pytest.raises(SafeguardError, match="stale"):
        a.generators  # its buffer now holds c
    kept = b.copy()
    d = c.map_add(M)  # reuses b's buffer
    np.testing.assert_allclose(kept.generators[..., :2], M @ (M @ s.generators))
    assert d.n_generators == c.n_generators
    with pytest.raises(SafeguardError, match="stale"):
        b.support(np.ones(3), 3.0)
    # the fused result equals the unfused one
    ref = s.linear_map(M).minkowski_sum(_pz().wrap(np.zeros((5, 3)), np.eye(3) * 0.1, np.eye(3) * 1e-3))
    a2 = s.map_add(M, np.eye(3) * 0.1, np.eye(3) * 1e-3)
    np.testing.assert_allclose(a2.generators, ref.generators)
    np.testing.assert_allclose(a2.covariance, ref.covariance)


def test_reduce_in_hot_loop_keeps_generators_bounded():
    s = _pz().wrap(np.zeros((10, 8)), None, np.eye(8) * 1e-2)
    M = np.eye(8) * 0.99
    for _ in range(40):
        s = s.map_add(M, np.eye(8)[:, :3] * 0.1, np.eye(8) * 1e-4).reduce(10)
        assert s.n_generators <= 80
    assert s.batch_shape == (10,)


def test_zonotope_encloses_gaussian_with_full_dim_radius():
    z = SESSION.build("set_type", "zonotope").wrap(np.zeros(4), None, np.eye(4))
    assert np.allclose(z.covariance, 0)
    np.testing.assert_allclose(z.generators, level_radius(3.0, 4) * np.eye(4), rtol=1e-9)
    # projected to 2-D it is larger than the probabilistic zonotope's 2-D set (conservative)
    pz = _pz().wrap(np.zeros(4), None, np.eye(4))
    assert z.project([0, 1]).support(np.array([1.0, 0]), 3) > pz.project([0, 1]).support(np.array([1.0, 0]), 3)


def test_gaussian_type_misses_worst_case_bias():
    """The gaussian type is unsound against a worst-case bias — by design, and detectably."""
    G = np.zeros((2, 10))
    G[0] = 0.1  # ten bias terms of 0.1 along x: worst case sum 1.0
    g = SESSION.build("set_type", "gaussian").wrap(np.zeros(2), G, np.eye(2) * 1e-4)
    np.testing.assert_allclose(g.covariance, np.diag([10 * 0.01 / 3 + 1e-4, 1e-4]))
    assert g.n_generators == 0
    # the bias extreme lies outside the gaussian set (radius 3.44·0.183 = 0.63), inside the probzonotope
    x = np.array([1.0, 0.0])
    assert not g.contains(x, 3.0)
    assert _pz().wrap(np.zeros(2), G, np.eye(2) * 1e-4).contains(x, 3.0)


def test_box_and_stack():
    s = _pz().wrap(np.array([1.0, 2.0]), np.array([[1.0, -1.0], [0.5, 0.0]]), np.diag([4.0, 1.0]))
    lo, hi = s.box(3.0)
    np.testing.assert_allclose(hi, [1 + 2 + 6, 2 + 0.5 + 3])
    np.testing.assert_allclose(lo, [1 - 2 - 6, 2 - 0.5 - 3])
    t = type(s).stack([s, s.project([0, 1]).reduce(1)])
    assert t.batch_shape == (2,) and t.n_generators == 2


@pytest.mark.parametrize(
    "args, match",
    [
        ((np.zeros(2), np.zeros((3, 2)), None), r"expected shape \(\.\.\., 2, g\)"),
        ((np.zeros(2), None, np.eye(3)), r"expected shape \(\.\.\., 2, 2\)"),
        ((np.array([0.0, np.nan]), None, None), "finite"),
        ((np.zeros(2), None, np.diag([1.0, -1.0])), "positive semi-definite"),
        ((np.zeros((3, 2)), None, np.zeros((4, 2, 2))), "do not broadcast"),
    ],
)
def test_bad_input_messages(args, match):
    with pytest.raises(InputError, match=match):
        _pz().wrap(*args)


def test_bad_factory_params():
    with pytest.raises(InputError):
        _pz(order=0.5)
    with pytest.raises(InputError):
        _pz(method="nope")


def test_contains_2d_matches_3d_solver_on_embedded_sets():
    """The closed-form 2-D containment and the iterative general-d one agree on a 2-D set embedded in 3-D."""
    rng = np.random.default_rng(3)
    c = rng.normal(size=2)
    G = rng.normal(size=(2, 4)) * 0.5
    S = np.array([[0.2, 0.05], [0.05, 0.1]])
    s2 = _pz().wrap(c, G, S)
    pts = c + rng.normal(size=(300, 2)) * 1.5
    in2 = s2.contains(pts, 3.0)
    # 3-D: third coordinate an independent Gaussian with the same 2-D radius along the slice z = 0 ...
    # use a thin third axis with radius chosen so that the z=0 slice is the 2-D set at the 3-D radius
    r2, r3 = level_radius(3.0, 2), level_radius(3.0, 3)
    S3 = np.zeros((3, 3))
    S3[:2, :2] = S * (r2 / r3) ** 2
    S3[2, 2] = 1.0
    G3 = np.vstack([G, np.zeros((1, 4))])
    s3 = _pz().wrap(np.r_[c, 0.0], G3, S3)
    in3 = s3.contains(np.c_[pts, np.zeros(len(pts))], 3.0)
    assert 0 < in2.sum() < len(pts)
    np.testing.assert_array_equal(in2, in3)


@pytest.mark.parametrize("d", [2, 4])
@pytest.mark.parametrize("layout", ["points-first", "points-last"])
def test_contains_many_points_per_set_equals_bvls(d, layout):
    """``contains`` groups points by the set they are tested against (validate: rollouts x steps against one
    set per step). Every decision equals scipy's BVLS on ``min_{|β|<=1} |W(y − c) − WGβ|`` for points drawn
    across the boundary, in both broadcast layouts."""
    from safeguard_reference.sets import ProbZonotope, whitening
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(d)
    T, R, g = 3, 400, 5
    c = rng.normal(size=(T, d))
    G = rng.normal(scale=0.3, size=(T, d, g))
    F = rng.normal(scale=0.2, size=(T, d, d))
    S = F @ np.swapaxes(F, -1, -2) + 0.01 * np.eye(d)
    s = ProbZonotope.from_parts(c, G, S)
    # points at random directions and radii around each set (inside, near and beyond the boundary)
    u = rng.normal(size=(R, T, d))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    scale = np.sum(np.abs(G), axis=-1).max(axis=-1) + 3.5 * np.sqrt(np.linalg.eigvalsh(S)[:, -1])
    pts = c + u * (rng.uniform(0.0, 1.3, size=(R, T, 1)) * scale[:, None])
    if layout == "points-last":  # sets (T, 1) against points (T, R, d)
        s = ProbZonotope.from_parts(c[:, None, :], G[:, None], S[:, None])
        pts = np.swapaxes(pts, 0, 1)
    got = s.contains(pts, 3.0)
    assert got.shape == pts.shape[:-1]
    cc, GG, QQ = s.confidence_shape(3.0)
    W = whitening(QQ, GG, cc)
    yw = np.einsum("...ij,...j->...i", W, pts - cc)
    WG = W @ GG
    flat_y = yw.reshape(-1, d)
    flat_A = np.broadcast_to(WG, yw.shape[:-1] + WG.shape[-2:]).reshape(-1, d, g)
    truth = np.array(
        [
            np.sum((y - A @ lsq_linear(A, y, bounds=(-1, 1), method="bvls", tol=1e-13).x) ** 2)
            for y, A in zip(flat_y, flat_A)
        ]
    ).reshape(got.shape)
    decided = np.abs(truth - 1.0) > 1e-6  # points on the boundary itself may go either way
    assert decided.mean() > 0.99 and 0.1 < got.mean() < 0.95
    np.testing.assert_array_equal(got[decided], truth[decided] <= 1.0)


def test_eigen_decompositions_take_non_finite_batch_entries_one_by_one():
    """A non-finite covariance (a diverged reach set) gives NaN in its own batch entry; LAPACK does not fail the
    whole batch ('Eigenvalues did not converge'), and the finite entries are exactly numpy's."""
    from safeguard_reference.sets import eigh_batch, eigvalsh_batch, sqrtm_psd, whitening

    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 8, 8))
    S = A @ np.swapaxes(A, -1, -2)
    S[1, 2, 2] = np.nan
    S[3] = np.inf
    w, V = eigh_batch(S)
    w0, V0 = np.linalg.eigh(S[[0, 2]])
    np.testing.assert_array_equal(w[[0, 2]], w0)
    np.testing.assert_array_equal(V[[0, 2]], V0)
    assert np.all(np.isnan(w[[1, 3]])) and np.all(np.isnan(V[[1, 3]]))
    np.testing.assert_array_equal(eigvalsh_batch(S)[[0, 2]], np.linalg.eigvalsh(S[[0, 2]]))
    assert np.all(np.isnan(eigvalsh_batch(S)[[1, 3]]))
    R = sqrtm_psd(S)
    np.testing.assert_allclose(R[0] @ R[0], S[0], rtol=1e-9, atol=1e-9)
    assert np.all(np.isnan(R[1]))
    W = whitening(S, None, np.zeros((4, 8)))
    assert np.all(np.isfinite(W[[0, 2]])) and not np.any(np.isfinite(W[[1, 3]]))


@pytest.mark.parametrize("set_name", SET_TYPES)
def test_non_finite_sets_contain_nothing_and_leave_the_batch_alone(set_name):
    """Every set type: entering a non-finite covariance or generator in one batch entry does not raise, and the
    level-m sets of the other entries are unchanged; points of a non-finite set (or non-finite points) are not
    contained (d = 2 polygon and d = 4 iterative paths)."""
    st = SESSION.build("set_type", set_name)
    rng = np.random.default_rng(1)
    for d in (2, 4):
        A = rng.normal(size=(3, d, d)) * 0.1
        s = st.wrap(np.zeros((3, d)), rng.normal(size=(3, d, 2)) * 0.1, A @ np.swapaxes(A, -1, -2))
        cov = np.broadcast_to(np.eye(d) * 1e-2, (3, d, d)).copy()
        cov[1, 0, 0] = np.inf
        gens = np.zeros((3, d, 1))
        gens[2, 0, 0] = np.nan
        with np.errstate(invalid="ignore", over="ignore"):
            t = s.map_add(np.broadcast_to(np.eye(d), (3, d, d)), gens, cov)
        alone = s[0].map_add(np.eye(d), gens[0], cov[0])
        for l in rng.normal(size=(5, d)):
            np.testing.assert_allclose(t.support(l, 3.0)[0], alone.support(l, 3.0), rtol=1e-12)
        pts = np.zeros((6, 3, d))  # the centre: inside every finite set
        pts[5, 0, 0] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            inside = t.contains(pts, 3.0)
        assert inside[:5, 0].all() and not inside[5, 0]
        assert not inside[:, 1].any() and not inside[:, 2].any()
