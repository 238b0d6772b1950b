"""The ``gnss-imu`` sensor: measurement model, region-dependent bias bound, the paper's R̂, innovation wrapping,
input errors, the sweep declaration, and Monte Carlo soundness of the reach sets it feeds (conformance kit).

Expected values are written out by hand from the numbers in each test, not recomputed with the sensor's code."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.kinds import Sensor

from safeguard_quadrotor.sensor import DEFAULT_BIAS_BOUND, DEFAULT_R, GnssImuSensor

DEFAULT = [0.05, 0.05, 0.05, 0.005, 0.005, 0.01]
A_BOUND = [0.2, 0.1, 0.3, 0.0, 0.02, 0.03]
B_BOUND = [0.1, 0.4, 0.1, 0.01, 0.0, 0.05]
# region A: x in [-1, 1], y in [-1, 1], z in [0, 2]; region B: x in [0.5, 2.5], y in [-1, 1], z in [0, 2]
REGIONS = [
    {"center": [0.0, 0.0, 1.0], "half_sizes": [1.0, 1.0, 1.0], "bias_bound": A_BOUND},
    {"center": [1.5, 0.0, 1.0], "half_sizes": [1.0, 1.0, 1.0], "bias_bound": B_BOUND},
]


def state(p=(0.0, 0.0, 1.0), v=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), T=9.81):
    return np.array([*p, *v, *rpy, T], dtype=float)


@pytest.fixture
def sensor():
    return GnssImuSensor(bias_regions=REGIONS)


# -- model ------------------------------------------------------------------------------------------------------------
def test_defaults_are_the_documented_numbers():
    sen = GnssImuSensor()
    np.testing.assert_allclose(np.diag(sen.R), [0.0025, 0.0025, 0.005625, 1e-4, 1e-4, 4e-4])
    assert np.count_nonzero(sen.R - np.diag(np.diag(sen.R))) == 0
    np.testing.assert_array_equal(sen.bias_bound(state()), DEFAULT)
    np.testing.assert_allclose(DEFAULT_R, np.diag(sen.R))
    np.testing.assert_array_equal(DEFAULT_BIAS_BOUND, DEFAULT)
    assert sen.n_z == 6 and isinstance(sen, Sensor)


def test_h_selects_position_and_attitude():
    sen = GnssImuSensor()
    x = state(p=(1.0, -2.0, 0.5), v=(0.3, 0.2, 0.1), rpy=(0.05, -0.1, 2.5), T=10.0)
    np.testing.assert_array_equal(sen.h(x), [1.0, -2.0, 0.5, 0.05, -0.1, 2.5])


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_batching_shapes_and_constant_read_only_jacobian(sensor, batch):
    rng = np.random.default_rng(1)
    x = rng.normal(size=batch + (10,))
    assert sensor.h(x).shape == batch + (6,)
    C = sensor.jacobian(x)
    assert C.shape == batch + (6, 10) and not C.flags.writeable
    expect = np.zeros((6, 10))
    for row, col in enumerate((0, 1, 2, 6, 7, 8)):
        expect[row, col] = 1.0
    np.testing.assert_array_equal(C, np.broadcast_to(expect, batch + (6, 10)))
    np.testing.assert_allclose(np.einsum("...ij,...j->...i", C, x), sensor.h(x))  # h is linear: h = C x
    assert sensor.bias_bound(x).shape == batch + (6,)
    assert sensor.overbounded_R(x, 3.0).shape == batch + (6, 6)
    assert sensor.remainder_bound(x, np.abs(x)).shape == batch + (6,)
    assert not np.any(sensor.remainder_bound(x, np.abs(x)))  # linear h: no linearization error
    with pytest.raises(ValueError):
        C[..., 0, 0] = 2.0


def test_h_follows_the_injected_dynamics_layout():
    class Dyn:
        position_dims, angle_dims = (1, 2, 3), (5, 6, 7)

    sen = GnssImuSensor(dynamics=Dyn())
    x = np.arange(10.0)
    np.testing.assert_array_equal(sen.h(x), [1, 2, 3, 5, 6, 7])
    np.testing.assert_array_equal(sen.jacobian(x) @ x, [1, 2, 3, 5, 6, 7])


# -- bias bound --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "p, expect",
    [
        ((5.0, 0.0, 1.0), DEFAULT),  # outside both
        ((-0.5, 0.5, 1.5), A_BOUND),  # inside A only
        ((2.0, -0.5, 0.5), B_BOUND),  # inside B only
        ((0.8, 0.0, 1.0), [0.2, 0.4, 0.3, 0.01, 0.02, 0.05]),  # inside both: elementwise max
        ((1.0, 1.0, 2.0), [0.2, 0.4, 0.3, 0.01, 0.02, 0.05]),  # on both boundaries (boxes are closed)
        ((0.0, 0.0, 2.01), DEFAULT),  # just above both
        ((0.0, 0.0, -0.01), DEFAULT),  # just below both
    ],
)
def test_bias_bound_inside_outside_and_overlapping_regions(sensor, p, expect):
    np.testing.assert_allclose(sensor.bias_bound(state(p=p)), expect)


def test_a_region_replaces_the_default_also_when_quieter():
    """Like the reference pose sensor: inside a region its bound applies, even where it is below the default."""
    quiet = [0.01, 0.01, 0.01, 0.0, 0.0, 0.0]
    sen = GnssImuSensor(bias_regions=[{"center": [0, 0, 1], "half_sizes": [1, 1, 1], "bias_bound": quiet}])
    np.testing.assert_allclose(sen.bias_bound(state(p=(0.5, 0.5, 1.0))), quiet)
    np.testing.assert_allclose(sen.bias_bound(state(p=(1.5, 0.5, 1.0))), DEFAULT)


def test_bias_bound_depends_on_position_only(sensor):
    """Velocity, attitude and thrust do not move a state into or out of a region."""
    a = sensor.bias_bound(state(p=(0.8, 0.0, 1.0)))
    b = sensor.bias_bound(state(p=(0.8, 0.0, 1.0), v=(9, 9, 9), rpy=(3, 3, 3), T=0.0))
    np.testing.assert_array_equal(a, b)


def test_batched_bias_bound_matches_one_state_at_a_time(sensor):
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.uniform([-2, -1.5, -0.5], [3, 1.5, 2.5], (4, 6, 3)), rng.normal(size=(4, 6, 7))], -1)
    batched = sensor.bias_bound(x)
    single = np.array([[sensor.bias_bound(x[i, j]) for j in range(6)] for i in range(4)])
    np.testing.assert_array_equal(batched, single)
    inside_a = np.all(np.abs(x[..., :3] - [0, 0, 1]) <= 1, -1)
    assert inside_a.any() and (~inside_a).any()  # the draw exercises both cases


# -- R̂ ----------------------------------------------------------------------------------------------------------------
def test_overbounded_R_is_the_papers_formula_by_hand():
    """R̂_ii = ((b̄_i + m√R_ii)/m)² with m = 3: numbers chosen so each entry is exact by hand."""
    R = [0.0025, 0.0025, 0.0025, 1e-4, 1e-4, 4e-4]  # sd 0.05, 0.05, 0.05, 0.01, 0.01, 0.02
    b_out = [0.15, 0.0, 0.3, 0.03, 0.0, 0.06]
    b_in = [0.45, 0.15, 0.0, 0.0, 0.03, 0.0]
    sen = GnssImuSensor(
        R=R, bias_bound=b_out, bias_regions=[{"center": [0, 0, 1], "half_sizes": [1, 1, 1], "bias_bound": b_in}]
    )
    # outside: ((0.15 + 0.15)/3)² = 0.01, (0.15/3)² = 0.0025, ((0.3 + 0.15)/3)² = 0.0225,
    #          ((0.03 + 0.03)/3)² = 4e-4, (0.03/3)² = 1e-4, ((0.06 + 0.06)/3)² = 1.6e-3
    out = sen.overbounded_R(state(p=(3.0, 0.0, 1.0)), 3.0)
    np.testing.assert_allclose(np.diag(out), [0.01, 0.0025, 0.0225, 4e-4, 1e-4, 1.6e-3], rtol=1e-12)
    # inside: ((0.45 + 0.15)/3)² = 0.04, ((0.15 + 0.15)/3)² = 0.01, (0.15/3)² = 0.0025,
    #         (0.03/3)² = 1e-4, ((0.03 + 0.03)/3)² = 4e-4, (0.06/3)² = 4e-4
    inside = sen.overbounded_R(state(p=(0.0, 0.0, 1.0)), 3.0)
    np.testing.assert_allclose(np.diag(inside), [0.04, 0.01, 0.0025, 1e-4, 4e-4, 4e-4], rtol=1e-12)
    for M in (out, inside):
        assert np.count_nonzero(M - np.diag(np.diag(M))) == 0
    # m = 1 folds the whole bias in: (0.15 + 0.05)² = 0.04
    assert sen.overbounded_R(state(p=(3.0, 0.0, 1.0)), 1.0)[0, 0] == pytest.approx(0.04, rel=1e-12)


@given(st.integers(0, 2**32 - 1), st.floats(0.5, 5.0))
def test_fast_overbounded_R_equals_the_base_class_formula(seed, m):
    rng = np.random.default_rng(seed)
    sen = GnssImuSensor(
        R=rng.uniform(1e-4, 1e-2, 6),
        bias_bound=rng.uniform(0, 0.2, 6),
        bias_regions=[
            {
                "center": rng.uniform(-1, 1, 3),
                "half_sizes": rng.uniform(0.2, 1.5, 3),
                "bias_bound": rng.uniform(0, 0.5, 6),
            }
            for _ in range(int(rng.integers(0, 4)))
        ],
    )
    x = np.concatenate([rng.uniform(-2, 2, (7, 3)), rng.normal(size=(7, 7))], -1)
    np.testing.assert_allclose(sen.overbounded_R(x, m), Sensor.overbounded_R(sen, x, m), rtol=1e-13, atol=0)


# -- innovation --------------------------------------------------------------------------------------------------------
def test_difference_wraps_roll_pitch_and_yaw_but_not_position():
    sen = GnssImuSensor()
    a = np.array([7.0, -3.0, 2.0, 3.1, -3.1, 3.1])
    b = np.array([0.0, 3.5, -2.0, -3.1, 3.1, -3.1])
    np.testing.assert_allclose(
        sen.difference(a, b), [7.0, -6.5, 4.0, 6.2 - 2 * np.pi, 2 * np.pi - 6.2, 6.2 - 2 * np.pi], atol=1e-12
    )
    np.testing.assert_allclose(sen.difference(np.zeros((4, 6)), np.full(6, 0.1)), np.full((4, 6), -0.1))
    assert np.all(np.abs(sen.difference(np.full(6, 100.0), np.zeros(6))[3:]) <= np.pi)


# -- input errors ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"R": [0.01] * 5}, r"^R: expected shape \(6, 6\) or its diagonal \(6,\), got shape \(5,\)$"),
        ({"R": [0.01, 0.01, 0.01, 0.001, 0.001, 0.0]}, r"^R: expected a positive definite matrix"),
        ({"bias_bound": [0.1, -0.1, 0, 0, 0, 0]}, r"^bias_bound: expected non-negative entries, got"),
        ({"bias_bound": [0.1, 0.1, 0.1]}, r"^bias_bound: expected shape \(6,\), got shape \(3,\)$"),
        ({"bias_regions": {"center": [0, 0, 0]}}, r"^bias_regions: expected a list of tables"),
        (
            {"bias_regions": [{"center": [0, 0], "half_sizes": [1, 1, 1], "bias_bound": DEFAULT}]},
            r"^bias_regions\[0\] center: expected shape \(3,\), got shape \(2,\)$",
        ),
        (
            {"bias_regions": [{"center": [0, 0, 0], "half_sizes": [1, 1, 1], "bias_bound": [0.1] * 3}]},
            r"^bias_regions\[0\] bias_bound: expected shape \(6,\), got shape \(3,\)$",
        ),
        (
            {"bias_regions": [{"center": [0, 0, 0], "half_sizes": [1, -1, 1], "bias_bound": DEFAULT}]},
            r"^bias_regions\[0\] half_sizes: expected non-negative entries",
        ),
        (
            {"bias_regions": [{"center": [0, 0, 0], "bias_bound": DEFAULT, "radius": 1}]},
            r"^bias_regions\[0\]: expected keys center, half_sizes, bias_bound; "
            r"unknown \['radius'\], missing \['half_sizes'\]$",
        ),
        ({"bias_regions": ["region"]}, r"^bias_regions\[0\]: expected a table"),
    ],
)
def test_bad_parameters_are_one_line_naming_expected_and_got(kwargs, pattern):
    with pytest.raises(InputError, match=pattern) as info:
        GnssImuSensor(**kwargs)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("method", ["h", "jacobian", "bias_bound"])
def test_a_state_too_short_is_one_line_naming_expected_and_got(method):
    sen = GnssImuSensor()
    with pytest.raises(
        InputError,
        match=rf"^gnss-imu {method}: expected states of shape \(\.\.\., n_x\) with "
        rf"n_x >= 9 .*got shape \(3, 4\)$",
    ) as info:
        getattr(sen, method)(np.zeros((3, 4)))
    assert "\n" not in str(info.value)


def test_dynamics_without_three_angles_is_refused():
    class Rover:
        position_dims, angle_dims = (0, 1), (2,)

    with pytest.raises(
        InputError,
        match=r"^gnss-imu: expected dynamics with 3 position and 3 angle .* got "
        r"position_dims \[0, 1\] and angle_dims \[2\]$",
    ):
        GnssImuSensor(dynamics=Rover())


def test_bad_scenario_value_names_the_section_and_key():
    """Built through a Session (as a scenario builds it), the message gains the section."""
    from safeguard_core.contract.registry import Session

    from safeguard_quadrotor import sensor as module

    session = Session(autoload=False, plugins=[module])
    with pytest.raises(InputError, match=r"^\[sensor\] gnss-imu: bias_bound: expected non-negative entries"):
        session.build("sensor", "gnss-imu", {"bias_bound": [0.1, 0.1, -0.1, 0, 0, 0]})
    assert isinstance(session.build("sensor", "gnss-imu", {}), GnssImuSensor)


# -- the uncertainty sweep ---------------------------------------------------------------------------------------------
def test_the_sweep_scales_R_and_every_bias_bound():
    from safeguard_core.contract.registry import Session
    from safeguard_core.scenarios.scenario import scenario_from_dict

    from safeguard_quadrotor import sensor as module

    session = Session(autoload=False, plugins=[module])
    region = {
        "center": [0.0, 0.0, 1.5],
        "half_sizes": [3.0, 3.0, 1.5],
        "bias_bound": [0.15, 0.15, 0.15, 0.0, 0.0, 0.01],
    }
    sc = scenario_from_dict({"sensor": {"plugin": "gnss-imu", "bias_regions": [region]}})
    scaled = sc.scaled_uncertainty(1.0, 2.0, 3.0, session=session)
    params = scaled.params("sensor")
    np.testing.assert_allclose(params["R"], 2 * np.array(DEFAULT_R))  # the default, scaled
    np.testing.assert_allclose(params["bias_bound"], 3 * np.array(DEFAULT))
    np.testing.assert_allclose(params["bias_regions"][0]["bias_bound"], [0.45, 0.45, 0.45, 0.0, 0.0, 0.03])
    sen = session.build("sensor", "gnss-imu", params)
    np.testing.assert_allclose(sen.bias_bound(state(p=(0.0, 0.0, 1.0))), [0.45, 0.45, 0.45, 0.0, 0.0, 0.03])
    np.testing.assert_allclose(sen.bias_bound(state(p=(5.0, 0.0, 1.0))), [0.15, 0.15, 0.15, 0.015, 0.015, 0.03])
    np.testing.assert_allclose(np.diag(sen.R), 2 * np.array(DEFAULT_R))


# -- soundness of the reach sets the sensor feeds (safeguard_core.testing) ---------------------------------------------
def _linear_quadrotor_like():
    """A 10-state linear stand-in with the quadrotor's layout: per axis a double integrator (p, v) driven by an
    acceleration input, damped attitude and thrust states. Gains from the DARE."""
    from scipy.linalg import solve_discrete_are

    dt = 0.1
    A = np.eye(10)
    A[0:3, 3:6] = dt * np.eye(3)
    A[6:10, 6:10] = 0.95 * np.eye(4)
    B = np.zeros((10, 3))
    B[0:3] = 0.5 * dt * dt * np.eye(3)
    B[3:6] = dt * np.eye(3)
    P = solve_discrete_are(A, B, np.eye(10), np.eye(3))
    K = np.linalg.solve(np.eye(3) + B.T @ P @ B, B.T @ P @ A)
    return A, B, K


@pytest.mark.parametrize("bias_model", ["constant", "corners"])
def test_reach_sets_with_a_bias_region_contain_monte_carlo_rollouts(bias_model):
    """The reference EKF and probabilistic zonotope (found by name through a Session) with this sensor on a
    linear 10-state plant whose reference flies into a multipath region half-way: per-step coverage of the
    state and position sets must reach p = erf(3/√2) (one-sided binomial, Bonferroni over steps; false-alarm
    rate <= 1e-3 per bias model, power 0.9 against a one-point shortfall at one step: ``check_reach_soundness``)."""
    from safeguard_core.contract.kinds import Reference
    from safeguard_core.contract.registry import Session
    from safeguard_core.testing import ConstantGain, LinearDynamics, check_reach_soundness

    A, B, K = _linear_quadrotor_like()
    dyn = LinearDynamics(
        A,
        B,
        Q=[1e-5] * 3 + [1e-4] * 3 + [1e-6] * 4,
        dt=0.1,
        position_dims=(0, 1, 2),
        segment_steps=16,
        fail_safe_steps=4,
        param_limit=2.0,
    )
    sen = GnssImuSensor(
        bias_regions=[
            {"center": [1.0, 0.0, 1.0], "half_sizes": [0.5, 1.0, 1.0], "bias_bound": [0.2, 0.2, 0.15, 0.01, 0.01, 0.02]}
        ]
    )
    session = Session()
    P0 = np.diag([1e-4] * 3 + [1e-5] * 3 + [1e-5] * 3 + [0.0])
    est = session.build("estimator", "ekf", {"P0": P0}, dynamics=dyn, sensor=sen, m=3.0)
    sets = session.build("set_type", "probzonotope", {})
    x0 = state(p=(0.0, 0.0, 1.0), T=0.0)
    xs, us = dyn.segment(x0, np.array([0.5, 0.1, 0.0]))
    ref = Reference(xs, us, dyn.dt, dyn.segment_steps)
    inside = np.all(np.abs(xs[:, :3] - [1.0, 0.0, 1.0]) <= [0.5, 1.0, 1.0], -1)
    assert inside.any() and (~inside).any()  # the region changes the bound along the reference
    reports = check_reach_soundness(
        ref, dyn, sen, est, ConstantGain(K), sets, 3.0, P0, bias_models=(bias_model,), seed=11
    )
    assert reports[0].passed and reports[0].min_coverage > 0.99
