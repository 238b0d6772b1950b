"""The ``beacons`` range-bearing sensor, the kit's ``check_sensor``, and the ``rover-beacons`` scenario.

Expected values are written out by hand from the numbers in each test; the remainder-bound oracles are brute-force
sampling of the box (uniform points plus corners) with range, bearing and Jacobian computed here with ``math`` and
plain numpy, not with the sensor's code."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from safeguard_reference.beacons import DEFAULT_BEACONS, SAFETY, BeaconSensor
from safeguard_reference.sensor import PoseSensor

from safeguard_core import InputError, Session
from safeguard_core.contract.kinds import Sensor
from safeguard_core.testing import check_sensor

BEACONS = [[3.0, 4.0], [-2.0, 1.0], [0.5, -3.0]]
ANALYSIS = ("dynamics", "sensor", "estimator", "controller", "set_type")


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def _h(beacons: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Oracle ``h`` for points ``x (k, n_x)``: ``(k, n_b, 2)`` range and wrapped bearing, plain numpy."""
    d = np.asarray(beacons)[None, :, :] - x[:, None, :2]
    return np.stack(
        [np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2), _wrap(np.arctan2(d[..., 1], d[..., 0]) - x[:, None, 2])], -1
    )


def _C(beacons: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Oracle Jacobian ``(n_b, 2, n_x)`` at one state ``x`` away from every beacon."""
    out = np.zeros((len(beacons), 2, x.shape[-1]))
    for j, (bx, by) in enumerate(beacons):
        a, b = bx - x[0], by - x[1]
        r2 = a * a + b * b
        out[j, 0, :2] = [-a / math.sqrt(r2), -b / math.sqrt(r2)]
        out[j, 1, :3] = [b / r2, -a / r2, -1.0]
    return out


def _sampled_error(
    beacons: np.ndarray, x: np.ndarray, dx: np.ndarray, C: np.ndarray, n: int = 400, seed: int = 0
) -> np.ndarray:
    """``max |h(x+δ) ⊖ h(x) − C δ|`` over ``n`` uniform points and the corners of ``|δ| <= dx``: ``(n_b, 2)``."""
    rng = np.random.default_rng(seed)
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=x.shape[-1])))
    d = np.concatenate([rng.uniform(-1, 1, (n, x.shape[-1])), corners]) * dx
    diff = _h(beacons, x + d) - _h(beacons, x[None])
    diff[..., 1] = _wrap(diff[..., 1])
    lin = np.einsum("jkn,pn->pjk", C, d)
    return np.abs(diff - lin).max(axis=0)


# -- model ------------------------------------------------------------------------------------------------------------
def test_defaults_and_interface():
    sen = BeaconSensor()
    assert isinstance(sen, Sensor) and sen.n_z == 2 * len(DEFAULT_BEACONS) and sen.angle_dims == (1, 3, 5)
    np.testing.assert_array_equal(np.diag(sen.R), [0.01, 0.0004] * 3)
    assert np.count_nonzero(sen.R - np.diag(np.diag(sen.R))) == 0
    np.testing.assert_array_equal(sen.bias_bound(np.zeros(4)), [0.1, 0.03] * 3)


def test_h_range_and_wrapped_bearing_by_hand():
    sen = BeaconSensor(beacons=[[3.0, 4.0], [-1.0, 0.0]])
    z = sen.h(np.array([0.0, 0.0, 1.0, 0.7]))
    # beacon (3, 4): r = 5, φ = atan2(4, 3) − 1 = 0.927295218 − 1; beacon (−1, 0): φ = π − 1
    np.testing.assert_allclose(z, [5.0, 0.9272952180016122 - 1.0, 1.0, math.pi - 1.0], rtol=1e-14)
    # heading −0.1: the bearing to (−1, 0) is π + 0.1, wrapped to −π + 0.1
    z = sen.h(np.array([0.0, 0.0, -0.1, 0.0]))
    np.testing.assert_allclose(z[3], -math.pi + 0.1, rtol=1e-14)
    assert np.all((z[1::2] >= -math.pi) & (z[1::2] < math.pi))


def test_jacobian_by_hand():
    sen = BeaconSensor(beacons=[[3.0, 4.0]])
    C = sen.jacobian(np.array([0.0, 0.0, 0.3, 1.0]))
    # ∂r/∂p = −(3, 4)/5; ∂φ/∂p = (4, −3)/25, ∂φ/∂θ = −1; nothing in v
    np.testing.assert_allclose(C, [[-0.6, -0.8, 0.0, 0.0], [0.16, -0.12, -1.0, 0.0]], rtol=1e-14)


def test_jacobian_against_oracle_and_central_differences():
    rng = np.random.default_rng(4)
    sen = BeaconSensor(beacons=BEACONS)
    X = np.c_[rng.uniform(-6, 6, (50, 2)), rng.uniform(-4, 4, 50), rng.uniform(0, 1, 50)]
    C = sen.jacobian(X)
    for i in range(50):
        np.testing.assert_allclose(C[i].reshape(3, 2, 4), _C(np.array(BEACONS), X[i]), rtol=1e-12, atol=1e-15)
    # central differences of the oracle h, wrapped: dims 0-2 only, v has none
    for k in range(4):
        e = np.zeros(4)
        e[k] = 1e-6
        d = _h(BEACONS, X + e) - _h(BEACONS, X - e)
        d[..., 1] = _wrap(d[..., 1])
        np.testing.assert_allclose(C[..., k], d.reshape(50, 6) / 2e-6, rtol=1e-5, atol=1e-7)


def test_jacobian_at_a_beacon_is_finite_and_zero_in_position():
    sen = BeaconSensor(beacons=[[1.0, 2.0]])
    C = sen.jacobian(np.array([1.0, 2.0, 0.5, 0.0]))
    np.testing.assert_array_equal(C, [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0]])


def test_difference_wraps_bearings_only():
    sen = BeaconSensor(beacons=[[1.0, 0.0], [0.0, 1.0]])
    d = sen.difference(np.array([1.0, 3.1, 7.0, -3.0]), np.array([0.5, -3.1, 0.0, 3.0]))
    np.testing.assert_allclose(d, [0.5, 6.2 - 2 * math.pi, 7.0, -6.0 + 2 * math.pi], rtol=1e-14)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_batching(batch):
    rng = np.random.default_rng(2)
    sen = BeaconSensor(beacons=BEACONS)
    x = rng.normal(size=batch + (4,)) * 3
    dx = rng.uniform(0, 0.3, batch + (4,))
    assert sen.h(x).shape == batch + (6,)
    assert sen.jacobian(x).shape == batch + (6, 4)
    assert sen.bias_bound(x).shape == batch + (6,)
    assert sen.overbounded_R(x, 3.0).shape == batch + (6, 6)
    assert sen.remainder_bound(x, dx).shape == batch + (6,)
    assert sen.remainder_bound(x, np.full(4, 0.1)).shape == batch + (6,)
    flat_x, flat_dx = x.reshape(-1, 4), dx.reshape(-1, 4)
    rows = np.stack([sen.remainder_bound(a, b) for a, b in zip(flat_x, flat_dx)])
    np.testing.assert_array_equal(sen.remainder_bound(x, dx).reshape(-1, 6), rows)


def test_noise_and_bias_per_beacon_and_overbounded_R():
    sen = BeaconSensor(
        beacons=[[0.0, 5.0], [5.0, 0.0]], R=[[0.04, 0.0009], [0.01, 0.0004]], bias_bound=[[0.3, 0.03], [0.0, 0.06]]
    )
    np.testing.assert_array_equal(np.diag(sen.R), [0.04, 0.0009, 0.01, 0.0004])
    np.testing.assert_array_equal(sen.bias_bound(np.zeros((2, 4)))[1], [0.3, 0.03, 0.0, 0.06])
    # R̂_ii = ((b_i + 3 sd_i)/3)²: ((0.3 + 0.6)/3)², ((0.03 + 0.09)/3)², (0.3/3)², ((0.06 + 0.06)/3)²
    np.testing.assert_allclose(np.diag(sen.overbounded_R(np.zeros(4), 3.0)), [0.09, 0.0016, 0.01, 0.0016], rtol=1e-12)


# -- the remainder bound ----------------------------------------------------------------------------------------------
def test_range_bound_is_tight_for_a_box_across_the_line_of_sight():
    """Robot at (5, 0), beacon at the origin, box along y only: the exact remainder is √(25 + a²) − 5, the bound
    ½a²/5 (ρ_min = 5): equal to second order."""
    sen = BeaconSensor(beacons=[[0.0, 0.0]])
    a = 0.1
    bound = sen.remainder_bound(np.array([5.0, 0.0, 0.0, 0.0]), np.array([0.0, a, 0.0, 0.0]))
    exact = math.sqrt(25 + a * a) - 5
    assert exact <= bound[0] <= 1.001 * exact
    np.testing.assert_allclose(bound[0], 0.5 * a * a / 5 * SAFETY, rtol=1e-14)


def test_bearing_bound_is_close_for_a_box_at_45_degrees():
    """Beacon at (3, 3) from the origin, box along x only: the Hessian's eigen-direction; bound within 10 %."""
    sen = BeaconSensor(beacons=[[3.0, 3.0]])
    x, dx = np.array([0.0, 0.0, 0.0, 0.0]), np.array([0.05, 0.0, 0.0, 0.0])
    bound = sen.remainder_bound(x, dx)[1]
    worst = _sampled_error(np.array([[3.0, 3.0]]), x, dx, _C(np.array([[3.0, 3.0]]), x), n=2000)[0, 1]
    assert worst <= bound <= 1.1 * worst


def test_bound_at_and_around_a_beacon_falls_back_soundly():
    """A box containing the beacon: range 1-Lipschitz fallback ``D + s_r``, bearing ``π + s_φ`` (finite)."""
    sen = BeaconSensor(beacons=[[0.0, 0.0]])
    x = np.array([0.1, 0.0, 0.0, 0.0])
    dx = np.array([0.3, 0.2, 0.05, 0.0])
    bound = sen.remainder_bound(x, dx)
    D = math.hypot(0.3, 0.2)
    # s_r = |∇r|·dx = 0.3 (the beacon is straight along −x); s_φ = |∇φ|·dx + dθ = 0.2/0.1 + 0.05
    np.testing.assert_allclose(bound, [(D + 0.3) * SAFETY, (math.pi + 2.05) * SAFETY], rtol=1e-14)
    worst = _sampled_error(np.array([[0.0, 0.0]]), x, dx, _C(np.array([[0.0, 0.0]]), x), n=4000)
    assert np.all(worst[0] <= bound)
    # at the beacon itself (C has zero position columns there)
    at = sen.remainder_bound(np.array([0.0, 0.0, 0.0, 0.0]), dx)
    np.testing.assert_allclose(at, [D * SAFETY, (math.pi + 0.05) * SAFETY], rtol=1e-14)


def test_bearing_uses_pi_fallback_when_the_box_may_wrap():
    """Beacon 1 m ahead. A tall position box: Lagrange's bound applies. A heading box of ±3 rad: the bearing may
    wrap around (Lagrange's ½D²/ρ_min² = 0.125 would be unsound there), so the bound is ``π + s_φ``."""
    b = np.array([[1.0, 0.0]])
    sen = BeaconSensor(beacons=b)
    x, dx = np.array([0.0, 0.0, 3.0, 0.0]), np.array([0.05, 0.9, 0.0, 0.0])
    # s_φ = (|b| dx + |a| dy)/ρ² = 0.9; ρ_min = 0.95: ½D²/ρ_min² = 0.450 < π − 0.9
    np.testing.assert_allclose(sen.remainder_bound(x, dx)[1], 0.5 * (0.05**2 + 0.81) / 0.95**2 * SAFETY, rtol=1e-12)
    x, dx = np.zeros(4), np.array([0.0, 0.5, 3.0, 0.0])
    bound = sen.remainder_bound(x, dx)[1]
    np.testing.assert_allclose(bound, (math.pi + 3.5) * SAFETY, rtol=1e-14)  # s_φ = 0.5 + 3
    worst = _sampled_error(b, x, dx, _C(b, x), n=4000)[0, 1]
    assert 6.0 < worst <= bound  # e.g. δ = (0, −0.5, −3): atan(0.5) + 3 wraps to −2.82, C δ = 3.5


@settings(max_examples=150)
@given(
    beacon=st.tuples(st.floats(-6, 6), st.floats(-6, 6)),
    angle=st.floats(-math.pi, math.pi),
    log_rho=st.floats(-3, 1),
    theta=st.floats(-7, 7),
    log_box=st.floats(-3, 0.5),
    log_th=st.floats(-3, 0.7),
    shape=st.tuples(*[st.floats(0, 1)] * 4),
    v=st.floats(-1, 1),
    seed=st.integers(0, 2**16),
)
def test_remainder_bound_is_sound_by_sampling(beacon, angle, log_rho, theta, log_box, log_th, shape, v, seed):
    """Random beacon, state at distance ρ ∈ [1e-3, 10] in any direction, heading beyond ±π, position half-widths up
    to 3ρ (boxes far from, near and around the beacon), heading half-widths up to 5 rad (the bearing may wrap):
    no sampled error exceeds the bound, which is finite."""
    rho = 10.0**log_rho
    b = np.array([beacon])
    x = np.array([beacon[0] + rho * math.cos(angle), beacon[1] + rho * math.sin(angle), theta, v])
    dx = np.array(shape) * [rho * 10.0**log_box, rho * 10.0**log_box, 10.0**log_th, 1.0]
    sen = BeaconSensor(beacons=b)
    bound = sen.remainder_bound(x, dx).reshape(1, 2)
    assert np.all(np.isfinite(bound)) and np.all(bound >= 0)
    worst = _sampled_error(b, x, dx, _C(b, x), n=300, seed=seed)
    tol = 1e-12 * (1 + np.abs(_h(b, x[None])[0]) + np.abs(_C(b, x)) @ dx)
    assert np.all(worst <= bound + tol), (worst, bound)


# -- the kit ----------------------------------------------------------------------------------------------------------
def _states(seed: int, n: int = 60) -> np.ndarray:
    """Rover states across the world, some near a beacon and some whose bearing to a beacon is near ±π."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-8, 8, (n, 2)), rng.uniform(-4, 4, n), rng.uniform(-0.5, 0.5, n)]
    X[:5, :2] = np.array(DEFAULT_BEACONS[0]) + rng.normal(scale=0.3, size=(5, 2))
    X[5:10, :2] = np.array(DEFAULT_BEACONS[1]) + [[2.0, 0.0]] + rng.normal(scale=0.2, size=(5, 2)) * [1, 0]
    X[5:10, 2] = 1e-7 * rng.normal(size=5)  # beacon 1 straight behind: bearing ±π up to 1e-7
    return X


def test_kit_passes_for_beacons_and_pose():
    for seed in range(3):
        check_sensor(BeaconSensor(), _states(seed), seed=seed)
        check_sensor(
            BeaconSensor(beacons=BEACONS, R=[[0.04, 0.001], [0.01, 0.0], [0.09, 0.002]]),
            _states(seed),
            seed=seed,
            box_scale=(1e-2, 5.0),
        )
    check_sensor(
        PoseSensor(bias_regions=[{"center": [0.0, 0.0], "half_sizes": [3.0, 2.0], "bias_bound": [0.3, 0.3, 0.02]}]),
        _states(0),
    )


class Shrunk(BeaconSensor):
    """The bound × 0.9."""

    def remainder_bound(self, x, dx):
        return 0.9 * super().remainder_bound(x, dx)


class IgnoresY(BeaconSensor):
    """A dropped Hessian term: the ``δ_y`` terms of the quadratic form (the bound of a box without y extent)."""

    def remainder_bound(self, x, dx):
        dx = np.array(dx, dtype=float)
        dx[..., 1] = 0.0
        return super().remainder_bound(x, dx)


class NoWrapFallback(BeaconSensor):
    """Lagrange's bearing bound even where the box may wrap the bearing around."""

    def remainder_bound(self, x, dx):
        out = super().remainder_bound(x, dx)
        a, b, _ = self._offsets(x)
        dx = np.abs(dx)
        rho_min = np.hypot(np.maximum(np.abs(a) - dx[..., 0:1], 0), np.maximum(np.abs(b) - dx[..., 1:2], 0))
        with np.errstate(divide="ignore"):
            out[..., 1::2] = 0.5 * (dx[..., 0:1] ** 2 + dx[..., 1:2] ** 2) / rho_min**2
        return out


class FlippedJacobian(BeaconSensor):
    """The bearing's heading derivative with the wrong sign."""

    def jacobian(self, x):
        C = super().jacobian(x).copy()
        C[..., 1::2, 2] *= -1
        return C


class UnwrappedDifference(BeaconSensor):
    """An innovation that does not wrap the bearings."""

    def difference(self, a, b):
        return np.asarray(a, dtype=float) - b


@pytest.mark.parametrize(
    "broken,kw,match",
    [
        (Shrunk, {}, "remainder_bound is not sound"),
        (IgnoresY, {}, "remainder_bound is not sound"),
        (NoWrapFallback, {"box_scale": (0.1, 8.0)}, "remainder_bound is not sound"),
        (FlippedJacobian, {}, "jacobian: column 2"),
        (UnwrappedDifference, {}, "jacobian: column"),
    ],
)
def test_kit_catches_broken_sensors(broken, kw, match):
    """The test of the test: each deliberately broken variant fails ``check_sensor`` (seed 0; the states include some
    near a beacon and some with a bearing at ±π), at the default box sizes except the wrap-around variant, which
    needs heading boxes beyond ±π (``box_scale`` up to 8)."""
    with pytest.raises(AssertionError, match=match):
        check_sensor(broken(), _states(0), **kw)


# -- bad input --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw,message",
    [
        ({"beacons": []}, "beacons: expected at least one beacon position [x, y], got none"),
        ({"beacons": [1.0, 2.0]}, "beacons: expected a list of [x, y] positions, shape (n, 2), got shape (2,)"),
        (
            {"beacons": [[1.0, 2.0, 3.0]]},
            "beacons: expected a list of [x, y] positions, shape (n, 2), got shape (1, 3)",
        ),
        ({"beacons": "here"}, "beacons: expected numbers, got 'here'"),
        ({"beacons": [[0.0, 1.0]] * 1001}, "beacons: expected at most 1000 beacons, got 1001"),
        (
            {"R": [0.01, 0.001, 0.01]},
            "R: expected one [range, bearing] pair for every beacon, shape (2,), or one per "
            "beacon, shape (3, 2), got shape (3,)",
        ),
        (
            {"R": [[0.01, 0.001], [0.01, -0.001], [0.01, 0.001]]},
            "R: expected non-negative variances, got [0.01, -0.001] for beacon 1",
        ),
        ({"bias_bound": [0.1, -0.01]}, "bias_bound: expected non-negative bounds, got [0.1, -0.01] for beacon 0"),
        ({"bias_bound": [0.1, float("nan")]}, "bias_bound: expected finite numbers, got NaN or infinity in [0.1, nan]"),
    ],
)
def test_bad_parameters_get_one_line(kw, message):
    with pytest.raises(InputError) as exc:
        BeaconSensor(**kw)
    assert str(exc.value) == message


def test_bad_states_and_dynamics():
    sen = BeaconSensor()
    with pytest.raises(
        InputError,
        match=r"^beacons: expected states \(\.\.\., n_x\) with n_x >= 3 \(x, y, θ first\), "
        r"got shape \(5, 2\)$",
    ):
        sen.h(np.zeros((5, 2)))
    from safeguard_core.testing import LinearDynamics

    dyn = LinearDynamics(
        np.eye(3),
        np.eye(3),
        Q=[1e-4] * 3,
        dt=0.1,
        position_dims=(0, 1),
        segment_steps=2,
        fail_safe_steps=1,
        param_limit=1.0,
    )
    with pytest.raises(InputError) as exc:
        BeaconSensor(dynamics=dyn)
    assert str(exc.value) == (
        "expected dynamics whose state starts (x, y, θ) (position_dims (0, 1), 2 in "
        "angle_dims), got n_x = 3, position_dims = (0, 1), angle_dims = ()"
    )


# -- the scenario -----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scenario():
    from safeguard_core.scenarios.files import resolve_scenario

    session = Session()
    sc = resolve_scenario("rover-beacons", session=session)
    return sc, sc.build(session, kinds=ANALYSIS), session


def test_scenario_is_registered_and_builds(scenario):
    sc, stack, session = scenario
    entry = session.scenarios["rover-beacons"]
    assert entry.distribution == "safeguard-core" and "beacons" in entry.description
    assert sc.name == "rover-beacons" and sc.plugin("sensor") == "beacons"
    assert type(stack.sensor) is BeaconSensor and stack.sensor.n_beacons == 3
    assert sc.plugin("dynamics") == "dubins" and sc.plugin("estimator") == "ekf"  # the rest is the rover's
    assert stack.estimator.sensor is stack.sensor
    start = np.array(sc.world.start, dtype=float)
    dist = np.hypot(*(stack.sensor.beacons - start[:2]).T)
    assert np.all(dist > 2.0)  # no beacon at the start


def test_scenario_sweep_scales_noise_and_bias(scenario):
    sc, _, session = scenario
    scaled = sc.scaled_uncertainty(1, 2, 3, session=session).build(session, kinds=("dynamics", "sensor"))
    base = sc.build(session, kinds=("dynamics", "sensor"))
    np.testing.assert_allclose(scaled.sensor.R, 2 * base.sensor.R, rtol=1e-15)
    np.testing.assert_allclose(
        scaled.sensor.bias_bound(np.zeros(4)), 3 * base.sensor.bias_bound(np.zeros(4)), rtol=1e-15
    )


def test_kit_on_the_scenario_sensor_along_a_plan(scenario):
    """``check_sensor`` at states of the rover's own segments from the scenario start."""
    sc, stack, _ = scenario
    rng = np.random.default_rng(5)
    from safeguard_core.contract.references import make_references

    refs = make_references(
        stack.dynamics,
        np.broadcast_to(np.array(sc.world.start, float), (20, 4)),
        rng.uniform(stack.dynamics.param_low, stack.dynamics.param_high, (20, 2)),
    )
    check_sensor(stack.sensor, refs.x.reshape(-1, 4)[::7])


def test_reach_along_a_reference_is_sound(scenario):
    """Monte Carlo soundness of reach on rover-beacons along the scenario's reference, every bias model
    (``check_reach_soundness``: per-step coverage of the state and position sets >= p = erf(3/√2); one-sided
    binomial, Bonferroni over the 52 tests; false-alarm rate <= 1e-3 per bias model, so <= 4e-3 here; the kit sizes
    the rollouts, 1,765, for power 0.9 against one step covering p − 0.01, checked below)."""
    from safeguard_core.analysis import stats
    from safeguard_core.analysis.coverage import nominal_probability
    from safeguard_core.contract.references import make_references
    from safeguard_core.testing import check_reach_soundness, sized_rollouts

    sc, s, _ = scenario
    ref = make_references(s.dynamics, np.array(sc.world.start, float), np.array(sc.simulation["reference_params"]))
    n = sized_rollouts(sc.m, 1e-3, 2 * (ref.n_steps + 1))
    assert n == 1765 and stats.power(n, nominal_probability(sc.m), 1e-3, 0.01, 52) >= 0.9
    check_reach_soundness(
        ref, s.dynamics, s.sensor, s.estimator, s.controller, s.set_type, sc.m, s.estimator.P0, seed=3
    )


def test_the_gaussian_set_type_is_caught_unsound_under_corner_bias(scenario):
    """The ``gaussian`` set type turns each bias generator into a covariance (right for a random bias, wrong for
    a worst-case one): under ``corners`` bias (every rollout's bias at a corner of its box) validate must reject it.
    Measured with 10,000 rollouts: min state coverage 0.9927 against 0.9973 (p ≈ 2e-13). Power: with 10,000
    rollouts, alpha 1e-3 and 52 tests, a step whose true coverage is 0.9928 (a 0.45-point shortfall) is rejected
    with probability 0.994 (asserted below), and the sound type's false-alarm rate is at most 1e-3; fixed seed, so
    deterministic."""
    from safeguard_core.analysis import stats
    from safeguard_core.analysis.coverage import nominal_probability
    from safeguard_core.simulation.validate import validate_scenario
    from safeguard_core.contract.registry import Session

    sc, _, _ = scenario
    session = Session()
    kinds = ("dynamics", "sensor", "estimator", "controller", "set_type")
    gauss = sc.with_component("set_type", "gaussian").build(session, kinds)
    p = nominal_probability(sc.m)
    assert stats.power(10_000, p, 1e-3, 0.0045, 52) > 0.99
    rep = validate_scenario(gauss, 10_000, "corners", 0, 1e-3, sc.linearization)
    assert not rep["passed"] and rep["min_coverage"] < 0.9945, rep["min_coverage"]
    # the same draws with the sound probzonotope type pass
    assert validate_scenario(sc.build(session, kinds), 10_000, "corners", 0, 1e-3, sc.linearization)["passed"]
