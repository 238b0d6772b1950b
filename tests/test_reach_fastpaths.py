"""The reach fast paths agree with the generic ones.

``reach`` runs its loop on the raw parts of a ``separable`` set (``ProbZonotope.parts``), takes interval hulls
from ``hull_radii`` and records per-step projections with ``project_into``/``like`` when a set offers them; the
generic path uses only the ``ProbabilisticSet`` interface. A set type that hides those optional methods
forces the generic path, and both must give the same sets. The closed-form EKF gains, the small-box
remainder bound and the compiled evaluation of the LQR table are checked against their generic forms.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from safeguard_reference.lqr import _compiled_table_gains
from safeguard_reference.sets import ProbZonotope, ProbZonotopeType

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.reach import initial_start, reach
from safeguard_core.scenarios.scenario import ANALYSIS_KINDS
from safeguard_core.contract.references import make_references
from safeguard_core.testing.soundness import linear_stack, stacks_parts
from safeguard_core.testing.systems import random_closed_loop

M = 3.0
TOL = 1e-10
HIDDEN = frozenset({"hull_radii", "project_into", "like", "parts", "separable"})


class HiddenZonotope(ProbZonotope):
    """A probabilistic zonotope without the optional fast methods (reach must take the generic path)."""

    kind = "hidden-probzonotope"
    __slots__ = ()

    def __getattribute__(self, name):
        if name in HIDDEN:
            raise AttributeError(name)
        return super().__getattribute__(name)


class HiddenType(ProbZonotopeType):
    set_class = HiddenZonotope


@pytest.fixture(scope="module")
def rover():
    return load_scenario().build(Session(), ANALYSIS_KINDS)


class OwnReduceZonotope(ProbZonotope):
    """A separable probabilistic zonotope with its own ``reduce`` (here: the same Girard, so the sets must agree):
    reach cannot reduce it inside the kernel and calls ``reduce`` between kernel calls."""

    kind = "own-reduce-probzonotope"
    __slots__ = ()

    def reduce(self, order, method=None):
        return super().reduce(order, method)


class OwnReduceType(ProbZonotopeType):
    set_class = OwnReduceZonotope


def parts(stack, set_type=None):
    return (stack.dynamics, stack.sensor, stack.estimator, stack.controller, set_type or stack.set_type)


def hidden(set_type) -> HiddenType:
    return HiddenType(order=set_type.order, method=set_type.method)


def assert_same(a, b, what=""):
    assert type(b) is HiddenZonotope and isinstance(a, ProbZonotope) and not isinstance(a, HiddenZonotope)
    assert a.separable and b.kind == "hidden-probzonotope"
    for name in ("center", "generators", "covariance"):
        x = np.asarray(getattr(a, name))
        y = np.asarray(getattr(b, name))
        assert x.shape == y.shape, (what, name, x.shape, y.shape)
        scale = max(1.0, float(np.max(np.abs(y)))) if y.size else 1.0
        np.testing.assert_allclose(x, y, rtol=TOL, atol=TOL * scale, err_msg=f"{what} {name}")


def compare(ref, stack, what, **kw):
    fast = reach(ref, *parts(stack), M, **kw)
    slow = reach(
        ref,
        *parts(stack, hidden(stack.set_type)),
        M,
        **{**kw, **({"start": _hide(kw["start"])} if "start" in kw else {})},
    )
    assert_same(fast.position, slow.position, what + " position")
    assert_same(fast.end.joint, slow.end.joint, what + " end")
    for name in ("state", "joint"):
        if getattr(fast, name) is not None:
            assert_same(getattr(fast, name), getattr(slow, name), f"{what} {name}")
    np.testing.assert_allclose(fast.P, slow.P, rtol=0, atol=0)
    return fast, slow


def _hide(start):
    from safeguard_core.analysis.reach import ReachStart

    c, G, S = start.joint.center, start.joint.generators, start.joint.covariance
    return ReachStart(HiddenZonotope(np.array(c), np.array(G), np.array(S), m=M), start.P)


@pytest.mark.parametrize("linearization", ["gaussian", "off", "zonotope"])
@pytest.mark.parametrize("batch", [None, 4, 30])
def test_rover_fast_loop_equals_generic(rover, linearization, batch):
    dyn = rover.dynamics
    rng = np.random.default_rng(3)
    if batch is None:
        ref = make_references(dyn, np.array([-5.0, 0.0, 0.3, 0.1]), np.array([0.2, 0.5]))
    else:
        params = rng.uniform(dyn.param_low, dyn.param_high, size=(batch, dyn.n_params))
        ref = make_references(dyn, np.broadcast_to(np.array([-5.0, 0.0, 0.0, 0.0]), (batch, 4)), params)
    compare(ref, rover, f"{linearization}/{batch}", P0=rover.estimator.P0, linearization=linearization)
    compare(
        ref,
        rover,
        f"{linearization}/{batch}/state",
        P0=rover.estimator.P0,
        linearization=linearization,
        keep=("state", "joint"),
    )


@pytest.mark.parametrize("batch", [None, 100])
def test_rover_chained_segments_with_reductions_equal_generic(rover, batch):
    """Small order: Girard reductions happen inside the segments; the chain carries the generic end sets."""
    dyn = rover.dynamics
    rng = np.random.default_rng(7)
    start = initial_start(rover.set_type, rover.estimator.P0, M, dyn.n_x)
    x = np.array([-5.0, 0.0, 0.0, 0.0])
    for s in range(3):
        params = np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.2, 0.5)])
        if batch is None:
            ref = make_references(dyn, x, params)
        else:
            spread = rng.uniform(-0.2, 0.2, size=(batch, 2))
            ref = make_references(dyn, np.broadcast_to(x, (batch, 4)), np.clip(params + spread, -0.5, 0.5))
        fast, _ = compare(ref, rover, f"segment {s}/{batch}", start=start, order=2.5)
        start = fast.end if batch is None else _first(fast.end)
        x = ref.x[ref.segment_end] if batch is None else ref.x[0, ref.segment_end]
    assert start.joint.n_generators <= 2.5 * 2 * dyn.n_x


def _first(end):
    """The end set of candidate 0 (a chain continues from one executed candidate)."""
    from safeguard_core.analysis.reach import ReachStart

    j = end.joint
    return ReachStart(
        j.like(np.array(j.center[0]), np.array(j.generators[0]), np.array(j.covariance[0])), np.array(end.P[0])
    )


@pytest.mark.parametrize("batch", [1, 6, 37])
def test_compiled_remainder_and_per_step_numpy_remainder_agree(rover, monkeypatch, batch):
    """The rover's compiled ``remainder_kernel`` (bounds inside the loop kernel) and its numpy ``remainder_bound``
    (one kernel call per step, the bound between calls) give the same sets, with in-segment reductions."""
    dyn = rover.dynamics
    rng = np.random.default_rng(12)
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(batch, dyn.n_params))
    ref = make_references(dyn, np.broadcast_to(np.array([-5.0, 0.5, 0.2, 0.1]), (batch, 4)), params)
    a = reach(ref, *parts(rover), M, P0=rover.estimator.P0, order=2.5)
    monkeypatch.setattr(type(dyn), "remainder_kernel", None)
    b = reach(ref, *parts(rover), M, P0=rover.estimator.P0, order=2.5)
    assert b.position.generators.shape == a.position.generators.shape
    for x, y in ((a.position, b.position), (a.end.joint, b.end.joint)):
        for name in ("center", "generators", "covariance"):
            np.testing.assert_allclose(getattr(x, name), getattr(y, name), rtol=1e-12, atol=1e-15)


def test_nonzero_centre_start_equals_generic(rover):
    dyn = rover.dynamics
    rng = np.random.default_rng(11)
    d = 2 * dyn.n_x
    G = rng.normal(scale=0.01, size=(d, 5))
    A = rng.normal(scale=0.01, size=(d, d))
    start = initial_start(rover.set_type, rover.estimator.P0, M, dyn.n_x)
    joint = rover.set_type.wrap(rng.normal(scale=0.01, size=d), G, A @ A.T + start.joint.covariance, m=M)
    from safeguard_core.analysis.reach import ReachStart

    st = ReachStart(joint, start.P)
    for batch in (3, 40):
        params = rng.uniform(dyn.param_low, dyn.param_high, size=(batch, dyn.n_params))
        ref = make_references(dyn, np.broadcast_to(np.array([-5.0, 0.0, 0.0, 0.2]), (batch, 4)), params)
        for lin in ("gaussian", "off"):
            compare(ref, rover, f"centre {lin}/{batch}", start=st, linearization=lin)


@pytest.mark.parametrize(
    "seed, correlated, unbiased", [(0, False, False), (1, False, True), (2, True, False), (3, True, True)]
)
def test_linear_system_fast_loop_equals_generic(seed, correlated, unbiased):
    """Also with non-diagonal Q and R, and with an unbiased sensor (no generators at all)."""
    params = random_closed_loop(np.random.default_rng(seed), nonlinearity=0.05 if correlated else 0.0)
    if unbiased:
        params["bias_bound"] = np.zeros_like(params["bias_bound"])
    if correlated:
        g = np.random.default_rng(100 + seed)
        n = params["A"].shape[0]
        F = g.normal(size=(n, n))
        params["Q"] = 1e-4 * (F @ F.T + 0.1 * np.eye(n))
        F = g.normal(size=(n, n))
        params["R"] = 1e-3 * (F @ F.T + 0.1 * np.eye(n))
    stack = linear_stack(params)
    dyn = stack["dynamics"]
    rng = np.random.default_rng(seed)
    refs = make_references(dyn, rng.normal(size=(12, dyn.n_x)), rng.uniform(-0.5, 0.5, size=(12, dyn.n_u)))
    set_type = stack["set_type"]
    P0 = stack["estimator"].P0
    for ref in (refs[:2], refs[0], refs):
        for lin in ("gaussian", "off"):
            a = reach(ref, *stacks_parts(stack), M, P0=P0, linearization=lin, order=3)
            st = list(stacks_parts(stack))
            st[-1] = hidden(set_type)
            b = reach(ref, *st, M, P0=P0, linearization=lin, order=3)
            assert_same(a.position, b.position, f"linear {lin} {ref.batch_shape}")
            assert_same(a.end.joint, b.end.joint, f"linear {lin} {ref.batch_shape} end")


def test_hull_radii_equal_box_of_the_set_and_of_the_sum(rover):
    rng = np.random.default_rng(5)
    n = 4
    d = 2 * n
    A = rng.normal(size=(6, d, d))
    S = ProbZonotope.from_parts(rng.normal(size=(6, d)), rng.normal(size=(6, d, 7)), A @ np.swapaxes(A, -1, -2))
    rad, rad_s = S.hull_radii(M, n)
    lo, hi = S.box(M)
    np.testing.assert_allclose(rad, np.maximum(np.abs(lo), np.abs(hi)), rtol=1e-13)
    lo, hi = S.linear_map(np.hstack([np.eye(n), np.eye(n)])).box(M)
    np.testing.assert_allclose(rad_s, np.maximum(np.abs(lo), np.abs(hi)), rtol=1e-13)


def test_ekf_closed_form_gains_equal_generic(rover):
    dyn, ekf = rover.dynamics, rover.estimator
    rng = np.random.default_rng(2)
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(5, dyn.n_params))
    refs = make_references(dyn, np.broadcast_to(np.array([-5.0, 1.0, 0.4, 0.2]), (5, 4)), params)
    for ref in (refs, refs[2]):
        L, P = ekf.gains(ref, ekf.P0)
        Lg, Pg = ekf.gains_generic(ref, ekf.P0)
        np.testing.assert_allclose(L, Lg, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(P, Pg, rtol=1e-10, atol=1e-14 * np.max(np.abs(Pg)))
    np.testing.assert_allclose(ekf.gains(refs[2], ekf.P0)[0], ekf.gains(refs, ekf.P0)[0][2], rtol=1e-13, atol=0)


def test_dubins_small_box_remainder_equals_vector_path(rover):
    dyn = rover.dynamics
    rng = np.random.default_rng(4)
    for _ in range(200):
        x = rng.normal(size=(1, 4)) * 4
        dx = np.abs(rng.normal(size=(2, 4))) * rng.choice([1e-3, 0.1, 1.0, 4.0])
        small = dyn.remainder_bound(x, np.zeros((1, 2)), dx, np.zeros((1, 2)))
        big = dyn.remainder_bound(np.repeat(x, 8, axis=0), np.zeros(2), np.tile(dx, (4, 1)), np.zeros(2))
        np.testing.assert_array_equal(small, big[:2])
    # shapes: scalar batch and broadcasting
    assert dyn.remainder_bound(np.zeros(4), np.zeros(2), np.ones(4), np.zeros(2)).shape == (4,)
    assert dyn.remainder_bound(np.zeros(4), np.zeros((2, 2)), np.ones(4), np.zeros(2)).shape == (2, 4)


def test_lqr_compiled_table_gains_equal_chebval_and_flag_the_rest(rover):
    """The compiled table evaluation equals numpy's ``chebval`` of the verified tables (moving and slow), rotated by
    θ, and flags for the DARE exactly the points the tables do not cover (at the stop speed, beyond the tables)."""
    table = rover.controller.table
    (neg, pos), (s_neg, s_pos) = table["pieces"], table["stop_speeds"]
    vmax = table["vmax"]
    rng = np.random.default_rng(3)
    v = np.concatenate(
        [
            rng.uniform(-vmax, vmax, 500),
            rng.uniform(-s_neg, s_pos, 50),
            [
                0.0,
                1e-12,
                -1e-12,
                1e-10,
                -1e-10,
                2e-10,
                s_pos,
                -s_neg,
                s_pos * 1.01,
                -s_neg * 1.01,
                s_pos * 0.5,
                vmax,
                -vmax,
                vmax * 1.5,
                -vmax * 1.5,
            ],
        ]
    )
    th = rng.uniform(-4, 4, v.size)
    K = np.empty((v.size, 2, 4))
    todo = np.empty(v.size, dtype=bool)
    slow_neg, slow_pos = table["slow"]
    assert slow_neg["ok"] and slow_pos["ok"], (slow_neg["verified_error"], slow_pos["verified_error"])
    _compiled_table_gains()(
        0,
        v.size,
        th,
        v,
        neg["coef"],
        pos["coef"],
        neg["lo"],
        pos["hi"],
        True,
        True,
        slow_neg["coef"],
        slow_pos["coef"],
        True,
        True,
        s_neg,
        s_pos,
        np.ascontiguousarray(table["stopped"]),
        K,
        todo,
    )
    stopped = np.where(v < 0, -v <= s_neg, v <= s_pos)
    at_stop_speed = (v == s_pos) | (v == -s_neg)
    expected_todo = at_stop_speed | (np.abs(v) > vmax)
    assert np.array_equal(todo, expected_todo)
    Kb = np.empty((v.size, 8))
    rest = stopped & (np.abs(v) <= 1e-10)
    slow = stopped & ~rest & ~todo
    for piece, sel in (
        (pos, (v > 0) & ~todo & ~stopped),
        (neg, (v < 0) & ~todo & ~stopped),
        (slow_pos, slow & (v > 0)),
        (slow_neg, slow & (v < 0)),
    ):
        t = (2.0 * v[sel] - (piece["hi"] + piece["lo"])) / (piece["hi"] - piece["lo"])
        Kb[sel] = np.polynomial.chebyshev.chebval(t, piece["coef"]).T
    Kb[rest] = table["stopped"].reshape(-1)
    Kb = Kb.reshape(-1, 2, 4)
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    expected = Kb.copy()
    expected[..., 0] = Kb[..., 0] * c - Kb[..., 1] * s
    expected[..., 1] = Kb[..., 0] * s + Kb[..., 1] * c
    np.testing.assert_allclose(K[~todo], expected[~todo], rtol=0, atol=1e-13)


def test_lqr_stop_speed_equals_the_per_point_controllability_test(rover):
    """The fast LQR path decides 'stopped' by one bisected speed; the exact path runs the SVD test per point."""
    lqr, dyn = rover.controller, rover.dynamics
    rng = np.random.default_rng(9)
    for sign, v_stop in zip((-1.0, 1.0), lqr.table["stop_speeds"]):
        assert 1e-6 < v_stop < 1e-3
        speeds = (
            np.concatenate(
                [v_stop * (1 + np.array([-1e-9, -1e-12, 0.0, 1e-12, 1e-9])), 10.0 ** rng.uniform(-9, -2, 200)]
            )
            * sign
        )
        z = np.zeros_like(speeds)
        A0, B0 = dyn.jacobians(np.stack([z, z, z, speeds], -1), np.zeros((speeds.size, 2)))
        expected = lqr._uncontrollable(A0, B0)
        got = np.abs(speeds) <= v_stop
        assert np.array_equal(got, expected), speeds[got != expected]


@settings(max_examples=25)
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.sampled_from([None, 1, 3, 9, 14]),
    order=st.sampled_from([2.0, 2.5, 4.0, 16.0]),
    lin=st.sampled_from(["gaussian", "off"]),
    nonlinearity=st.sampled_from([0.0, 0.1]),
    correlated=st.booleans(),
    centred=st.booleans(),
    compiled=st.booleans(),
    own_reduce=st.booleans(),
)
def test_fast_loop_equals_generic_on_random_systems(
    seed, batch, order, lin, nonlinearity, correlated, centred, compiled, own_reduce
):
    """Property: on random closed loops, single candidates and batches, reduction
    orders with and without in-segment reductions, both linearization modes, (non-)diagonal noise and
    (non-)zero start centres, the remainder bound inside the loop kernel or between its steps, and Girard
    reductions inside the kernel or by the set type's own ``reduce`` between kernel calls, the fast loop's
    position sets and end set equal the generic loop's."""
    rng = np.random.default_rng(seed)
    params = random_closed_loop(rng, nonlinearity=nonlinearity)
    params["compiled_remainder"] = compiled
    n = params["A"].shape[0]
    if correlated:
        F = rng.normal(size=(n, n))
        params["Q"] = 1e-4 * (F @ F.T + 0.1 * np.eye(n))
    stack = linear_stack(params)
    if own_reduce:
        stack["set_type"] = OwnReduceType(order=stack["set_type"].order)
    dyn = stack["dynamics"]
    shape = () if batch is None else (batch,)
    ref = make_references(dyn, rng.normal(size=shape + (n,)), rng.uniform(-0.5, 0.5, size=shape + (dyn.n_u,)))
    P0 = stack["estimator"].P0
    start = initial_start(stack["set_type"], P0, M, n)
    if centred:
        from safeguard_core.analysis.reach import ReachStart

        G = rng.normal(scale=0.01, size=(2 * n, 3))
        j = start.joint
        start = ReachStart(j.like(rng.normal(scale=0.01, size=2 * n), G, np.array(j.covariance)), start.P)
    a = reach(ref, *stacks_parts(stack), M, start=start, linearization=lin, order=order)
    st_ = list(stacks_parts(stack))
    st_[-1] = hidden(stack["set_type"])
    b = reach(ref, *st_, M, start=_hide(start), linearization=lin, order=order)
    assert_same(a.position, b.position, "position")
    assert_same(a.end.joint, b.end.joint, "end")


def test_results_do_not_depend_on_the_thread_count(rover, monkeypatch):
    """The compiled kernels split candidates over SAFEGUARD_THREADS threads; each candidate's arithmetic is the
    same, so the sets and gains are bit-identical for 1 and 3 threads (130 candidates: uneven shares)."""
    dyn = rover.dynamics
    rng = np.random.default_rng(21)
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(130, dyn.n_params))
    ref = make_references(dyn, np.broadcast_to(np.array([-5.0, 0.5, 0.2, 0.1]), (130, 4)), params)
    out = []
    for threads in ("1", "3"):
        monkeypatch.setenv("SAFEGUARD_THREADS", threads)
        out.append(reach(ref, *parts(rover), M, P0=rover.estimator.P0, order=2.5))
    a, b = out
    for x, y in ((a.position, b.position), (a.end.joint, b.end.joint)):
        for name in ("center", "generators", "covariance"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
    np.testing.assert_array_equal(a.P, b.P)


@pytest.mark.parametrize("value", ["0", "-2", "two"])
def test_bad_thread_count_is_a_clear_error(monkeypatch, value):
    from safeguard_core.analysis.threads import thread_count
    from safeguard_core.contract.errors import InputError

    monkeypatch.setenv("SAFEGUARD_THREADS", value)
    with pytest.raises(InputError, match=f"SAFEGUARD_THREADS: expected a positive integer, got '{value}'"):
        thread_count()


def test_lqr_slow_speed_gains_equal_the_reduced_dare(rover):
    """Speeds below the stop speed (braking tails end there) come from the verified slow table: equal to the DARE
    on the controllable subspace at random such speeds, both signs, to the tables' tolerance."""
    from safeguard_core.contract.kinds import Reference

    lqr = rover.controller
    s_neg, s_pos = lqr.table["stop_speeds"]
    rng = np.random.default_rng(8)
    v = np.concatenate([rng.uniform(1e-9, s_pos * 0.999, 20), -rng.uniform(1e-9, s_neg * 0.999, 20)])
    th = rng.uniform(-3, 3, v.size)
    x = np.zeros((v.size, 2, 4))
    x[:, :, 2], x[:, :, 3] = th[:, None], v[:, None]
    K = lqr.gains(Reference(x, np.zeros((v.size, 1, 2)), 0.2, 1))[:, 0]
    for i in range(v.size):
        np.testing.assert_allclose(K[i], lqr.gain_at(x[i, 0], np.zeros(2)), rtol=0, atol=lqr.table_tol)


class _ReadsOneDimAndDu:
    """Mixin: a remainder bound that reads ``dx`` on coordinate 0 only, and ``du`` (``du = |K| r_ê`` needs the
    hulls of every row even though ``remainder_dims`` names one)."""

    remainder_dims = (0,)
    remainder_uses_du = True

    def remainder_bound(self, x, u, dx, du):
        dx, du = np.asarray(dx), np.asarray(du)
        shape = np.broadcast_shapes(np.shape(x), dx.shape)
        out = np.zeros(shape)
        out[..., :] = 0.5 * abs(self.eps) * dx[..., :1] ** 2 + 0.05 * np.sum(du, axis=-1, keepdims=True)
        return out


@pytest.mark.parametrize("batch", [None, 7])
def test_partial_remainder_dims_with_du_equal_generic(batch):
    from safeguard_core.testing.systems import LinearDynamics

    params = random_closed_loop(np.random.default_rng(31), nonlinearity=0.1)
    stack = linear_stack(params)
    base = stack["dynamics"]
    dyn = type("ReadsOneDimAndDu", (_ReadsOneDimAndDu, LinearDynamics), {})(
        base.A, base.B, base.Q, nonlinearity=0.1, segment_steps=base.segment_steps, fail_safe_steps=base.fail_safe_steps
    )
    stack["dynamics"] = dyn
    rng = np.random.default_rng(5)
    shape = () if batch is None else (batch,)
    ref = make_references(dyn, rng.normal(size=shape + (dyn.n_x,)), rng.uniform(-0.5, 0.5, size=shape + (dyn.n_u,)))
    P0 = stack["estimator"].P0
    start = initial_start(stack["set_type"], P0, M, dyn.n_x)
    start = type(start)(
        start.joint.like(
            np.array(start.joint.center),
            rng.normal(scale=0.01, size=(2 * dyn.n_x, 4)),
            np.array(start.joint.covariance),
        ),
        start.P,
    )
    a = reach(ref, *stacks_parts(stack), M, start=start, order=3)
    st_ = list(stacks_parts(stack))
    st_[-1] = hidden(stack["set_type"])
    b = reach(ref, *st_, M, start=_hide(start), order=3)
    assert_same(a.position, b.position, "position")
    assert_same(a.end.joint, b.end.joint, "end")


class _BoxOnlyZonotope(ProbZonotope):
    """A separable set whose own ``reduce`` returns fewer generators than the order allows (only the box)."""

    kind = "box-only-probzonotope"
    __slots__ = ()

    def reduce(self, order, method=None):
        G = self.generators
        box = np.sum(np.abs(G), axis=-1) * (1.0 + 1e-12)
        return self._new(self._c, box[..., :, None] * np.eye(G.shape[-2]), self._S)


class _TooManyZonotope(ProbZonotope):
    kind = "too-many-probzonotope"
    __slots__ = ()

    def reduce(self, order, method=None):
        return self  # ignores the order: the fast loop's buffers cannot hold it


def test_own_reduce_returning_fewer_generators_is_padded_with_zero_generators(rover):
    """The fast loop's state after a reduction has the scheduled count: fewer generators are padded with zero
    columns (the same set). Its sets equal the generic loop's with a reduce that pads itself."""

    class BoxOnlyType(ProbZonotopeType):
        set_class = _BoxOnlyZonotope

    class HiddenPadded(HiddenZonotope):  # generic path, reduce padding itself
        kind = "hidden-padded-box"
        __slots__ = ()

        def reduce(self, order, method=None):
            G = self.generators
            d = G.shape[-2]
            out = np.zeros(G.shape[:-1] + (int(np.floor(order * d + 1e-9)),))
            out[..., :d] = np.sum(np.abs(G), axis=-1)[..., :, None] * (1.0 + 1e-12) * np.eye(d)
            return self._new(self._c, out, self._S)

    class HiddenPaddedType(ProbZonotopeType):
        set_class = HiddenPadded

    dyn = rover.dynamics
    rng = np.random.default_rng(13)
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(5, dyn.n_params))
    ref = make_references(dyn, np.broadcast_to(np.array([-5.0, 0.5, 0.2, 0.1]), (5, 4)), params)
    a = reach(ref, *parts(rover, BoxOnlyType(order=2.5)), M, P0=rover.estimator.P0)
    b = reach(ref, *parts(rover, HiddenPaddedType(order=2.5)), M, P0=rover.estimator.P0)
    assert a.position.separable and b.position.kind == "hidden-padded-box"
    for x, y in ((a.position, b.position), (a.end.joint, b.end.joint)):
        for name in ("center", "generators", "covariance"):
            np.testing.assert_allclose(getattr(x, name), getattr(y, name), rtol=TOL, atol=1e-14)


def test_own_reduce_returning_too_many_generators_is_a_clear_error(rover):
    from safeguard_core.contract.errors import SafeguardError

    class TooManyType(ProbZonotopeType):
        set_class = _TooManyZonotope

    dyn = rover.dynamics
    ref = make_references(dyn, np.broadcast_to(np.array([-5.0, 0.5, 0.2, 0.1]), (3, 4)), np.tile([0.1, 0.4], (3, 1)))
    with pytest.raises(SafeguardError, match=r"_TooManyZonotope.reduce\(1.25\): expected at most 10 generators"):
        reach(ref, *parts(rover, TooManyType(order=2.5)), M, P0=rover.estimator.P0)
