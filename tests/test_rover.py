"""The reference rover stack: dubins dynamics, pose sensor, EKF, LQR (DESIGN §6 check values included)."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from hypothesis import given
from hypothesis import strategies as st
from safeguard_reference.dynamics import Dubins
from safeguard_reference.ekf import EKF, RuntimeEKF
from safeguard_reference.lqr import LQR, dare_gain
from safeguard_reference.sensor import PoseSensor

from safeguard_core import InputError, ScenarioError, Session, load_scenario
from safeguard_core.contract.references import make_references

KINDS = ("dynamics", "sensor", "estimator", "controller")


@pytest.fixture(scope="module")
def stack():
    return load_scenario().build(Session(), kinds=KINDS)


def _random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack(
        [rng.uniform(-7, 7, n), rng.uniform(-4, 4, n), rng.uniform(-4, 4, n), rng.uniform(-0.6, 0.6, n)], -1
    )


# -- DESIGN §6 check values ----------------------------------------------------------------------


def test_reference_check_values(stack):
    ref = make_references(stack.dynamics, np.array([-5.0, 0, 0, 0]), np.array([0.2, 0.5]))
    assert ref.x.shape == (26, 4) and ref.u.shape == (25, 2)
    assert ref.segment_end == 15 and stack.dynamics.fail_safe_steps == 10
    np.testing.assert_allclose(ref.x[15], [-4.1233, 0.3429, 0.6, 0.5], atol=5e-5)
    assert abs(ref.x[-1, 3]) < 1e-12  # braked to a stop


def test_lqr_check_value(stack):
    K = stack.controller.gain_at(np.array([0.0, 0.0, 0.0, 0.5]), np.zeros(2))
    np.testing.assert_allclose(K, [[0, 0.397, 1.108, 0], [0.510, 0, 0, 3.799]], atol=6e-4)
    ref = make_references(stack.dynamics, np.array([0.0, 0.0, 0.0, 0.5]), np.array([0.0, 0.5]))
    np.testing.assert_allclose(stack.controller.gains(ref)[3], K, atol=1e-10)


# -- dynamics ---------------------------------------------------------------------------------------


def test_segment_and_fail_safe_semantics(stack):
    dyn = stack.dynamics
    rng = np.random.default_rng(3)
    x0 = _random_states(rng, 40)
    x0[:, 3] = rng.uniform(-0.5, 0.5, 40)
    params = rng.uniform(-0.5, 0.5, (40, 2))
    ref = make_references(dyn, x0, params)
    assert ref.x.shape == (40, 26, 4) and ref.batch_shape == (40,)
    u = ref.u
    np.testing.assert_array_equal(u[:, :15, 0], np.repeat(params[:, :1], 15, axis=1))
    assert np.all(np.abs(u[..., 1]) <= dyn.accel_limit + 1e-15)
    np.testing.assert_array_equal(u[:, 15:, 0], 0.0)
    # each state follows from the previous by the model
    np.testing.assert_allclose(ref.x[:, 1:], dyn.step(ref.x[:, :-1], u), atol=1e-14)
    assert np.all(np.abs(ref.x[:, -1, 3]) < 1e-12)
    # once stopped the tail holds still
    xs, us = dyn.fail_safe(np.array([1.0, 2.0, 0.3, 0.0]))
    np.testing.assert_allclose(xs, np.broadcast_to([1.0, 2.0, 0.3, 0.0], (11, 4)), atol=0)
    longer = Dubins(fail_safe_steps=12)
    assert make_references(longer, x0[0], params[0]).x.shape == (28, 4)
    # broadcasting x0 (4,) against params (3, 5, 2)
    assert make_references(dyn, x0[0], params[:15].reshape(3, 5, 2)).x.shape == (3, 5, 26, 4)


def test_jacobians_match_finite_differences(stack):
    dyn = stack.dynamics
    rng = np.random.default_rng(0)
    x, u = _random_states(rng, 50), rng.uniform(-1, 1, (50, 2))
    A, B = dyn.jacobians(x, u)
    h = 1e-6
    for i in range(4):
        e = np.zeros(4)
        e[i] = h
        np.testing.assert_allclose(A[..., :, i], (dyn.step(x + e, u) - dyn.step(x - e, u)) / (2 * h), atol=1e-8)
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        np.testing.assert_allclose(B[..., :, i], (dyn.step(x, u + e) - dyn.step(x, u - e)) / (2 * h), atol=1e-8)


@given(
    th=st.floats(-7.0, 7.0),
    v=st.floats(-1.0, 1.0),
    dth=st.floats(0.0, 2.0),
    dv=st.floats(0.0, 0.6),
    dpos=st.floats(0.0, 1.0),
    du=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31),
)
def test_remainder_bound_holds_on_random_boxes(th, v, dth, dv, dpos, du, seed):
    """Sampled points (and the box corners) never exceed the bound; round-off allowance 1e-12."""
    dyn = Dubins()
    x = np.array([0.3, -1.2, th, v])
    u = np.array([0.1, -0.2])
    dx = np.array([dpos, dpos, dth, dv])
    dU = np.array([du, du])
    rng = np.random.default_rng(seed)
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * 6, indexing="ij")).reshape(6, -1).T
    unit = np.concatenate([rng.uniform(-1, 1, (400, 6)), signs])
    delta_x, delta_u = unit[:, :4] * dx, unit[:, 4:] * dU
    A, B = dyn.jacobians(x, u)
    resid = np.abs(dyn.step(x + delta_x, u + delta_u) - dyn.step(x, u) - delta_x @ A.T - delta_u @ B.T)
    bound = dyn.remainder_bound(x, u, dx, dU)
    assert np.all(resid <= bound + 1e-12), (resid.max(axis=0), bound)


def test_remainder_bound_is_tight_for_small_heading_boxes():
    """Around θ = 0 with only a heading interval the x-bound is the true worst case to leading order."""
    dyn = Dubins()
    x, u = np.array([0.0, 0.0, 0.0, 0.5]), np.zeros(2)
    dx = np.array([0.0, 0.0, 1e-2, 0.0])
    bound = dyn.remainder_bound(x, u, dx, np.zeros(2))
    A, B = dyn.jacobians(x, u)
    d = np.array([0.0, 0.0, 1e-2, 0.0])
    worst = np.abs(dyn.step(x + d, u) - dyn.step(x, u) - A @ d)
    assert 0.99 * bound[0] <= worst[0] <= bound[0]
    np.testing.assert_array_equal(dyn.remainder_bound(x, u, np.array([1.0, 1.0, 0.0, 0.0]), np.ones(2)), 0.0)


def test_difference_wraps_heading(stack):
    d = stack.dynamics.difference(np.array([0.0, 0.0, np.pi - 0.1, 0.0]), np.array([0.0, 0.0, -np.pi + 0.1, 0.0]))
    np.testing.assert_allclose(d, [0, 0, -0.2, 0], atol=1e-12)
    assert stack.dynamics.angle_dims == (2,) and stack.dynamics.position_dims == (0, 1)
    np.testing.assert_array_equal(stack.dynamics.param_low, [-0.5, -0.5])


# -- sensor -----------------------------------------------------------------------------------------


def test_pose_sensor_model_and_bias_regions():
    sen = PoseSensor(
        R=[0.01, 0.01, 0.001],
        bias_bound=[0.1, 0.1, 0.0],
        bias_regions=[
            {"center": [0.0, 0.0], "half_sizes": [1.0, 1.0], "bias_bound": [0.3, 0.2, 0.01]},
            {"center": [1.0, 0.0], "half_sizes": [0.5, 0.5], "bias_bound": [0.05, 0.4, 0.0]},
        ],
    )
    x = np.array([[5.0, 5.0, 0.1, 0.2], [-0.5, 0.0, 0.1, 0.2], [0.9, 0.1, 0.0, 0.0]])
    np.testing.assert_array_equal(sen.h(x), x[:, :3])
    np.testing.assert_array_equal(sen.jacobian(x), np.broadcast_to(np.eye(3, 4), (3, 3, 4)))
    np.testing.assert_allclose(sen.bias_bound(x), [[0.1, 0.1, 0.0], [0.3, 0.2, 0.01], [0.3, 0.4, 0.01]])
    Rh = sen.overbounded_R(x, 3.0)
    expect = ((sen.bias_bound(x) + 3 * np.sqrt([0.01, 0.01, 0.001])) / 3) ** 2
    np.testing.assert_allclose(np.diagonal(Rh, axis1=-2, axis2=-1), expect)
    assert np.all(Rh - np.diagonal(Rh, axis1=-2, axis2=-1)[..., None] * np.eye(3) == 0)
    np.testing.assert_allclose(sen.difference(np.array([0, 0, 3.1]), np.array([0, 0, -3.1])), [0, 0, 6.2 - 2 * np.pi])


@pytest.mark.parametrize(
    "kind, change, key",
    [
        ("dynamics", {"Q": [[1e-4, 2e-4, 0, 0], [2e-4, 1e-4, 0, 0], [0, 0, 1e-4, 0], [0, 0, 0, 1e-4]]}, "Q"),
        ("dynamics", {"Q": [1e-4, 1e-4, 1e-4]}, "Q"),
        ("dynamics", {"param_limits": [0.5, -0.5]}, "param_limits"),
        ("dynamics", {"dt": -0.2}, "dt"),
        ("dynamics", {"fail_safe_steps": 5}, "fail_safe_steps"),
        ("sensor", {"bias_bound": [0.1, -0.1, 0.0]}, "bias_bound"),
        ("sensor", {"R": [[0.01, 0.0], [0.0, 0.01]]}, "R"),
        ("sensor", {"R": [0.01, -0.01, 0.001]}, "R"),
        (
            "sensor",
            {"bias_regions": [{"center": [0, 0], "half_sizes": [1, 1], "bias_bound": [0.1, -1, 0]}]},
            "bias_regions",
        ),
        ("estimator", {"P0": [1e-4, 1e-4, 1e-5]}, "P0"),
        ("controller", {"R": [5.0, 0.0]}, "R"),
        ("controller", {"Q": [1.0, -1.0, 5.0, 50.0]}, "Q"),
    ],
)
def test_bad_scenario_values_are_rejected_naming_the_key(kind, change, key):
    scenario = load_scenario().with_params(kind, **change)
    with pytest.raises(InputError) as info:
        scenario.build(Session(), kinds=KINDS)
    msg = str(info.value)
    assert f"[{kind}]" in msg and key in msg and "\n" not in msg


def test_unknown_scenario_key_is_a_scenario_error():
    with pytest.raises(ScenarioError, match="bias_bnd"):
        load_scenario().with_params("sensor", bias_bnd=[0, 0, 0]).build(Session(), kinds=KINDS)


# -- EKF --------------------------------------------------------------------------------------------


class _FilterpyEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear prediction ``x ← f(x, u)`` (filterpy's default is ``F x + B u``)."""

    def __init__(self, dynamics):
        super().__init__(dim_x=dynamics.n_x, dim_z=3)
        self.dynamics = dynamics

    def predict_x(self, u=0):
        self.x = self.dynamics.step(self.x, u)


def _noisy_run(stack, rng, n_steps=25):
    dyn, sen = stack.dynamics, stack.sensor
    ref = make_references(dyn, np.array([-5.0, 0.2, 0.4, 0.0]), np.array([0.3, 0.45]))
    x = ref.x[0] + rng.normal(0, 0.02, 4)
    us, zs = [], []
    for k in range(n_steps):
        u = ref.u[k] + rng.normal(0, 0.05, 2)
        x = dyn.step(x, u) + rng.multivariate_normal(np.zeros(4), dyn.Q)
        zs.append(sen.h(x) + rng.normal(0, 0.1, 3) * [1, 1, 0.3] + [0.08, -0.05, 0.0])
        us.append(u)
    return ref, np.array(us), np.array(zs)


@pytest.mark.parametrize("path", ["step", "step_generic"])
def test_ekf_matches_filterpy_step_by_step(stack, path):
    ekf, dyn, sen = stack.estimator, stack.dynamics, stack.sensor
    rng = np.random.default_rng(11)
    ref, us, zs = _noisy_run(stack, rng)
    fp = _FilterpyEKF(dyn)
    fp.x = ref.x[0].copy()
    fp.P = ekf.P0 + np.diag([1e-3, 2e-3, 1e-3, 1e-3])
    fp.Q = dyn.Q
    x, P = fp.x.copy(), fp.P.copy()
    step = getattr(ekf, path)
    for u, z in zip(us, zs):
        fp.F = dyn.jacobians(fp.x, u)[0]
        fp.predict(u=u)
        fp.update(z, HJacobian=sen.jacobian, Hx=sen.h, R=sen.overbounded_R(fp.x, ekf.m), residual=sen.difference)
        x, P = step(x, P, u, z)
        np.testing.assert_allclose(x, fp.x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(P, fp.P, rtol=0, atol=1e-10)


def test_ekf_batched_step_equals_single_steps_and_runtime_wrapper(stack):
    ekf = stack.estimator
    rng = np.random.default_rng(5)
    n = 30
    x = _random_states(rng, n)
    M = rng.normal(size=(n, 4, 4)) * 0.05
    P = M @ np.swapaxes(M, -1, -2) + 1e-4 * np.eye(4)
    u, z = rng.uniform(-0.5, 0.5, (n, 2)), x[:, :3] + rng.normal(0, 0.1, (n, 3))
    xb, Pb = ekf.step(x, P, u, z)
    xg, Pg = ekf.step_generic(x, P, u, z)
    np.testing.assert_allclose(xb, xg, atol=1e-12)
    np.testing.assert_allclose(Pb, Pg, atol=1e-12)
    for i in range(n):
        r = RuntimeEKF(ekf, x[i], P[i])
        np.testing.assert_allclose(r.update(u[i], z[i]), xb[i], atol=1e-12)
        np.testing.assert_allclose(r.P, Pb[i], atol=1e-12)
    with pytest.raises(InputError):
        RuntimeEKF(ekf, x[0]).update(u, z)  # a batch is not one robot


def test_ekf_analysis_gains_match_filterpy_along_reference(stack):
    """``gains``: A at (x̃_k, ũ_k), C and R̂ at x̃_{k+1}; batched over candidates equals one at a time."""
    ekf, dyn, sen = stack.estimator, stack.dynamics, stack.sensor
    rng = np.random.default_rng(2)
    refs = make_references(dyn, np.array([-6.0, 0.5, 0.2, 0.1]), rng.uniform(-0.5, 0.5, (6, 2)))
    L, P = ekf.gains(refs, ekf.P0)
    assert L.shape == (6, 25, 4, 3) and P.shape == (6, 26, 4, 4)
    for c in (0, 5):
        ref = refs[c]
        fp = _FilterpyEKF(dyn)
        fp.P = ekf.P0.copy()
        fp.Q = dyn.Q
        for k in range(ref.n_steps):
            fp.x = ref.x[k].copy()
            fp.F = dyn.jacobians(ref.x[k], ref.u[k])[0]
            fp.predict(u=ref.u[k])
            fp.update(sen.h(ref.x[k + 1]), HJacobian=sen.jacobian, Hx=sen.h, R=sen.overbounded_R(ref.x[k + 1], ekf.m))
            np.testing.assert_allclose(L[c, k], fp.K, atol=1e-10)
            np.testing.assert_allclose(P[c, k + 1], fp.P, atol=1e-10)
        L1, P1 = ekf.gains(ref, ekf.P0)
        np.testing.assert_allclose(L1, L[c], atol=1e-14)


# -- LQR --------------------------------------------------------------------------------------------


def test_lqr_fast_path_equals_per_point_dare_on_random_references(stack):
    ctrl, dyn = stack.controller, stack.dynamics
    assert ctrl.fast
    rng = np.random.default_rng(7)
    n = 16
    x0 = _random_states(rng, n)
    x0[:, 3] = rng.uniform(-0.5, 0.5, n)
    x0[:4, 3] = 0.0  # starting at rest, as every planned run does
    x0[4:6, 3] = [0.7, -0.65]  # faster than the tables cover: the DARE fallback
    refs = make_references(dyn, x0, rng.uniform(-0.5, 0.5, (n, 2)))
    Kf = ctrl.gains(refs)
    Ke = ctrl.gains_exact(refs)
    assert Kf.shape == (n, 25, 2, 4)
    np.testing.assert_allclose(Kf, Ke, rtol=0, atol=1e-8)
    # the table's own verification against the DARE
    assert all(p["ok"] and p["verified_error"] < 1e-9 for p in ctrl.table["pieces"])


def test_lqr_gains_are_stabilizing_and_handle_standstill(stack):
    ctrl, dyn = stack.controller, stack.dynamics
    for v in (0.5, 0.05, -0.3):
        A, B = dyn.jacobians(np.array([0, 0, 0.7, v]), np.zeros(2))
        K = ctrl.gain_at(np.array([0, 0, 0.7, v]), np.zeros(2))
        assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1
    # v = 0: the lateral direction is uncontrollable; it gets zero gain, the rest is stabilized.
    th = 0.7
    A, B = dyn.jacobians(np.array([0, 0, th, 0.0]), np.zeros(2))
    K = ctrl.gain_at(np.array([0, 0, th, 0.0]), np.zeros(2))
    lateral = np.array([-np.sin(th), np.cos(th), 0, 0])
    np.testing.assert_allclose(K @ lateral, 0.0, atol=1e-12)
    eig = np.sort(np.abs(np.linalg.eigvals(A - B @ K)))
    assert eig[-1] == pytest.approx(1.0, abs=1e-12) and eig[-2] < 1
    assert np.all(np.isfinite(K))


def test_lqr_without_fast_path_uses_the_dare(stack):
    dyn = stack.dynamics
    ctrl = LQR(Q=[1.0, 2.0, 5.0, 50.0], R=[5.0, 1.0], dynamics=dyn)  # anisotropic: not rotation invariant
    assert not ctrl.fast
    ref = make_references(dyn, np.array([0.0, 0.0, 0.4, 0.0]), np.array([0.2, 0.3]))
    K = ctrl.gains(ref)
    A, B = dyn.jacobians(ref.x[7], ref.u[7])
    np.testing.assert_allclose(K[7], dare_gain(A, B, ctrl.Q, ctrl.R), atol=1e-14)
    # and the gain is the DARE's: K = (R + BᵀPB)⁻¹BᵀPA with P from scipy
    import scipy.linalg

    Pd = scipy.linalg.solve_discrete_are(A, B, ctrl.Q, ctrl.R)
    np.testing.assert_allclose(K[7], np.linalg.solve(ctrl.R + B.T @ Pd @ B, B.T @ Pd @ A), atol=1e-9)


def test_components_need_their_dependencies():
    with pytest.raises(InputError, match="dynamics"):
        LQR(dynamics=None)
    with pytest.raises(InputError, match="sensor"):
        EKF(dynamics=Dubins(), sensor=None)


def test_ekf_rover_kernel_with_bias_regions_matches_generic_path():
    """R̂ is evaluated at the predicted state; regions make it differ between rollouts."""
    sen = PoseSensor(bias_regions=[{"center": [0.0, 0.0], "half_sizes": [2.0, 3.0], "bias_bound": [0.4, 0.2, 0.05]}])
    ekf = EKF(dynamics=Dubins(), sensor=sen, m=3.0)
    rng = np.random.default_rng(8)
    x = _random_states(rng, 200) * [0.5, 1, 1, 1]
    P = np.broadcast_to(np.diag([1e-3, 2e-3, 1e-3, 1e-3]), (200, 4, 4)).copy()
    u, z = rng.uniform(-0.5, 0.5, (200, 2)), x[:, :3] + rng.normal(0, 0.1, (200, 3))
    bar = Dubins().step(x, u)
    inside = np.all(np.abs(bar[:, :2]) <= [2.0, 3.0], axis=1)
    assert inside.any() and (~inside).any()
    xa, Pa = ekf.step(x, P, u, z)
    xg, Pg = ekf.step_generic(x, P, u, z)
    np.testing.assert_allclose(xa, xg, atol=1e-12)
    np.testing.assert_allclose(Pa, Pg, atol=1e-12)


def test_ekf_gains_reject_a_bad_P0_every_time():
    """gains() remembers valid P0s by content; an invalid one is rejected on every call."""
    stack = load_scenario().build(Session(), ("dynamics", "sensor", "estimator"))
    ref = make_references(stack.dynamics, np.array([-5.0, 0.0, 0.0, 0.0]), np.array([0.2, 0.5]))
    good = np.diag([1e-4, 1e-4, 1e-5, 1e-6])
    L1, _ = stack.estimator.gains(ref, good)
    L2, _ = stack.estimator.gains(ref, good.copy())
    np.testing.assert_array_equal(L1, L2)
    bad = good.copy()
    bad[0, 0] = -1e-3
    for _ in range(2):
        with pytest.raises(InputError, match="P0"):
            stack.estimator.gains(ref, bad)


# -- Monte Carlo soundness, sized by power (safeguard_core.analysis.stats) -----------------------------------
#
# Each test below rejects when some step's covered count c has P(Bin(n, p) <= c) < alpha / tests (one-sided
# binomial, Bonferroni over its steps and set families); p = erf(3/√2). False-alarm rate <= alpha = 1e-3 for
# sound sets; power = P(Bin(n, p − 0.01) <= c*), the probability to reject when one step covers only p − 0.01.
# Every test asserts the power it states, so the docstrings cannot drift from the sizes. Seeds are fixed:
# each test is deterministic; a failure means the property failed for these rollouts.

from safeguard_core.analysis import stats  # noqa: E402
from safeguard_core.analysis.coverage import nominal_probability  # noqa: E402
from safeguard_core.scenarios.scenario import ANALYSIS_KINDS  # noqa: E402
from safeguard_core.simulation.validate import validate_scenario  # noqa: E402
from safeguard_core.testing.soundness import plan_coverage  # noqa: E402

ALPHA = 1e-3
P_NOMINAL = nominal_probability(3.0)


@pytest.fixture(scope="module")
def analysis():
    return load_scenario().build(Session(), ANALYSIS_KINDS)


def _assert_power(n, tests, at_least):
    assert stats.false_alarm_rate(n, P_NOMINAL, ALPHA, tests) <= ALPHA
    assert stats.power(n, P_NOMINAL, ALPHA, 0.01, tests) >= at_least


@pytest.fixture
def compiled_calls(monkeypatch):
    """Counts calls of reach's compiled fast path (the loop Algorithm 1 runs for the probabilistic zonotope)."""
    import safeguard_core.analysis.reach as reach_mod

    calls = []
    inner = reach_mod._reach_compiled

    def spy(*args, **kwargs):
        calls.append(args[2].B)  # candidates in the call
        return inner(*args, **kwargs)

    monkeypatch.setattr(reach_mod, "_reach_compiled", spy)
    return calls


N_COMPILED = 12000


def test_rover_position_sets_sound_through_the_compiled_path(analysis, compiled_calls):
    """DESIGN §6 reference (x₀ = (−5, 0, 0, 0), kω = 0.2, kv = 0.5), worst-case ("corners") bias: the position
    sets exactly as Algorithm 1 computes them (reach with position sets only → the compiled kernel; the spy
    proves it ran) cover 12,000 rollouts at every one of the 26 steps. False-alarm rate <= 1e-3 (Bonferroni
    bound 8.1e-4); power 1.000 against a one-step coverage of p − 0.01 (1.000 at p − 0.005, 0.91 at
    p − 0.003). About 0.5 s single-core."""
    s = analysis
    rep = plan_coverage(
        s.dynamics,
        s.sensor,
        s.estimator,
        s.controller,
        s.set_type,
        s.scenario.m,
        s.estimator.P0,
        np.array([-5.0, 0.0, 0.0, 0.0]),
        np.array([[0.2, 0.5]]),
        bias_model="corners",
        n_rollouts=N_COMPILED,
        seed=7,
        alpha=ALPHA,
        linearization="gaussian",
    )
    assert compiled_calls == [1], "the analysis did not take reach's compiled path"
    assert rep.tests == 26 and rep.rollouts == N_COMPILED
    _assert_power(N_COMPILED, rep.tests, 0.999)
    assert stats.power(N_COMPILED, P_NOMINAL, ALPHA, 0.003, rep.tests) >= 0.9
    assert rep.passed, (rep.worst_step, rep.min_coverage, rep.min_p_value)


N_LONG = 12000
LONG_PARAMS = np.array(
    [[0.2, 0.5], [-0.3, 0.4], [0.1, 0.5], [0.3, 0.3], [-0.2, 0.5], [0.0, 0.4], [-0.1, 0.5], [0.25, 0.35]]
)


def test_rover_eight_segment_plan_sound_with_girard_reductions(analysis, compiled_calls):
    """Eight segments chained as Algorithm 1 chains them (each from the previous segment's end set; 131 steps
    of executed reference), corners bias: generators grow by 2 a step, pass the limit order·2n = 128 after
    64 steps and Girard reduces them (the end-set counts drop), three times in this run; the position sets
    still cover 12,000 rollouts at every step. False-alarm rate <= 1e-3 (Bonferroni bound 6.1e-4); power 1.000
    against a one-step coverage of p − 0.01 (1.000 at p − 0.005, 0.83 at p − 0.003). About 2.5 s single-core."""
    s = analysis
    limit = s.set_type.order * 2 * s.dynamics.n_x
    rep = plan_coverage(
        s.dynamics,
        s.sensor,
        s.estimator,
        s.controller,
        s.set_type,
        s.scenario.m,
        s.estimator.P0,
        np.array([-7.0, 0.0, 0.0, 0.0]),
        LONG_PARAMS,
        bias_model="corners",
        n_rollouts=N_LONG,
        seed=8,
        alpha=ALPHA,
        linearization="gaussian",
    )
    assert compiled_calls == [1] * len(LONG_PARAMS)
    g = np.array(rep.end_generators)
    assert g.max() <= limit and np.any(np.diff(g) < 0), g  # reductions happened and kept the count bounded
    assert np.any(g[:-1] + 2 * 15 > limit), g  # the count reached the limit before a reduction
    assert rep.tests == 15 * len(LONG_PARAMS) + 11
    _assert_power(N_LONG, rep.tests, 0.999)
    assert stats.power(N_LONG, P_NOMINAL, ALPHA, 0.003, rep.tests) >= 0.8
    assert rep.passed, (rep.worst_step, rep.min_coverage, rep.min_p_value)


N_GENERIC = 4000


@pytest.mark.parametrize("b", [1, 3])
def test_rover_state_and_position_sets_sound_under_worst_case_bias(b):
    """The scenario's reference with bias bound ×b, corners bias, state and position sets (reach's generic
    loop: keep=("state",)) at 26 steps each: 52 tests on 4,000 rollouts. False-alarm rate <= 1e-3 (Bonferroni
    bound 4.6e-4); power 1.000 against a one-step coverage of p − 0.01 (0.72 at p − 0.005). About 1.5 s each
    single-core. (tests/test_reach.py's 27-scenario sweep uses 1,000 rollouts: power 0.50 there.)"""
    stack = load_scenario().scaled_uncertainty(1, 1, b).build(Session(), ANALYSIS_KINDS)
    res = validate_scenario(
        stack, N_GENERIC, "corners", seed=40 + b, alpha=ALPHA, linearization=stack.scenario.linearization
    )
    _assert_power(N_GENERIC, 52, 0.999)
    assert res["passed"], (res["min_coverage"], res["worst"], res["min_p_value"])
