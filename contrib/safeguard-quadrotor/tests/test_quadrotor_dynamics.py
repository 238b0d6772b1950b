"""The ``quadrotor`` dynamics: the conformance kit's contract, the physics by derivation, and the references."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.references import check_at_rest, make_references
from safeguard_core.testing import check_dynamics

import safeguard_quadrotor.dynamics as qd
from safeguard_quadrotor.dynamics import GRAVITY, Quadrotor


def test_conformance_kit():
    """Jacobians, sound remainder (compiled kernel equal), tails at rest: the kit's whole contract, one line."""
    check_dynamics(Quadrotor())


def test_conformance_kit_other_parameters():
    check_dynamics(
        Quadrotor(dt=0.05, segment_steps=30, fail_safe_steps=40, tau_attitude=0.3, speed_limits=(2, 2, 1)), seed=3
    )


@pytest.mark.parametrize("mutation", ["no_thrust_cross_term", "no_cross_angle_terms", "radius_0.9"])
def test_kit_catches_a_broken_remainder(monkeypatch, mutation):
    """Break the bound on purpose: the kit must reject it (the test of the test)."""
    original = qd._accel_remainder

    def broken(phi, th, psi, T, dphi, dth, dpsi, dT):
        if mutation == "no_thrust_cross_term":
            return original(phi, th, psi, T, dphi, dth, dpsi, 0.0 * dT)
        if mutation == "no_cross_angle_terms":  # evaluate each angle's box alone and add: misses cross terms
            a = original(phi, th, psi, T, dphi, 0 * dth, 0 * dpsi, dT)
            b = original(phi, th, psi, T, 0 * dphi, dth, 0 * dpsi, 0 * dT)
            c = original(phi, th, psi, T, 0 * dphi, 0 * dth, dpsi, 0 * dT)
            return tuple(0.5 * (x + y + z) for x, y, z in zip(a, b, c))
        return tuple(0.9 * r for r in original(phi, th, psi, T, dphi, dth, dpsi, dT))

    monkeypatch.setattr(qd, "_accel_remainder", broken)
    dyn = Quadrotor()
    monkeypatch.setattr(Quadrotor, "remainder_kernel", None)  # the Python bound alone
    with pytest.raises(AssertionError, match="remainder_bound is not sound"):
        check_dynamics(dyn, examples=60)


@given(
    st.floats(-0.6, 0.6),
    st.floats(-0.6, 0.6),
    st.floats(-math.pi, math.pi),
    st.floats(2.0, 20.0),
    st.floats(1e-4, 0.3),
    st.floats(1e-4, 0.3),
    st.floats(1e-4, 0.3),
    st.floats(1e-4, 3.0),
)
def test_remainder_sound_and_useful(phi, th, psi, T, dphi, dth, dpsi, dT):
    """Soundness against brute force (corners and random points of the box), and tightness: the bound is
    within a factor of 4 of the sampled worst error for boxes this size (a loose-but-sound bound would pass
    the kit yet make every set huge)."""
    dyn = Quadrotor()
    x = dyn.hover([0.0, 0.0, 1.0])
    x[6:10] = [phi, th, psi, T]
    u = np.array([GRAVITY, 0.0, 0.0, 0.0])
    dx = np.zeros(10)
    dx[6:10] = [dphi, dth, dpsi, dT]
    bound = dyn.remainder_bound(x, u, dx, np.zeros(4))
    rng = np.random.default_rng(0)
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * 4)).reshape(4, -1).T
    unit = np.concatenate([corners, rng.uniform(-1, 1, (3000, 4))])
    d = np.zeros((unit.shape[0], 10))
    d[:, 6:10] = unit * dx[6:10]
    A, _ = dyn.jacobians(x, u)
    err = np.abs(dyn.step(x + d, u) - dyn.step(x, u) - d @ A.T).max(axis=0)
    assert np.all(err <= bound + 1e-12), (err, bound)
    assert np.all(bound[6:] == 0.0)
    worst = err[3:6].max()
    assert bound[3:6].max() <= 4.0 * worst + 1e-12, (bound[3:6], err[3:6])


def test_physics_by_derivation():
    """Hover holds still; free fall (T = 0) loses g·dt of vertical speed and ½g·dt² of height per step; a pure
    pitch θ at thrust T accelerates along +x by T·sin θ (ZYX Euler, yaw 0)."""
    dyn = Quadrotor()
    dt = dyn.dt
    x = dyn.hover([1.0, 2.0, 1.5], yaw=0.7)
    u = np.array([GRAVITY, 0.0, 0.0, 0.7])
    np.testing.assert_allclose(dyn.step(x, u), x, atol=1e-15)
    fall = x.copy()
    fall[9] = 0.0
    nxt = dyn.step(fall, np.array([0.0, 0.0, 0.0, 0.7]))
    np.testing.assert_allclose(nxt[[2, 5]], [1.5 - 0.5 * GRAVITY * dt * dt, -GRAVITY * dt], atol=1e-15)
    tilt = dyn.hover([0.0, 0.0, 1.0])
    tilt[7], tilt[9] = 0.2, 12.0
    a = dyn.acceleration(tilt)
    np.testing.assert_allclose(a, [12.0 * math.sin(0.2), 0.0, 12.0 * math.cos(0.2) - GRAVITY], atol=1e-14)
    # lags: one step moves roll by (1 − e^{−dt/τ}) of the command's distance
    r = dyn.step(dyn.hover([0, 0, 1.0]), np.array([GRAVITY, 0.1, 0.0, 0.0]))
    assert r[6] == pytest.approx(0.1 * (1 - math.exp(-dt / dyn.tau_attitude)), rel=1e-12)


def test_references_track_the_desired_velocity_smoothly():
    dyn = Quadrotor()
    rng = np.random.default_rng(1)
    params = rng.uniform(dyn.param_low, dyn.param_high, (200, 3))
    x0 = dyn.hover([0.0, 0.0, 1.5])
    ref = make_references(dyn, x0[None], params)
    K = dyn.segment_steps
    # the desired velocity is reached exactly at the segment end, with zero acceleration (smooth joins)
    np.testing.assert_allclose(ref.x[:, K, 3:6], params, atol=1e-9)
    np.testing.assert_allclose(dyn.acceleration(ref.x[:, K]), 0.0, atol=1e-9)
    # every state follows step; the tail ends at rest; tilt and thrust limits hold along the way
    np.testing.assert_allclose(dyn.step(ref.x[:, :-1], ref.u), ref.x[:, 1:], atol=1e-12)
    for i in range(0, 200, 20):
        check_at_rest(dyn, ref.x[i, -1], "tail end")
    tilt = np.arccos(np.clip(np.cos(ref.x[..., 6]) * np.cos(ref.x[..., 7]), -1, 1))
    assert tilt.max() <= dyn.tilt_limit + 1e-12
    assert 0 < ref.x[..., 9].min() and ref.x[..., 9].max() <= dyn.thrust_limit
    # acceleration changes by small steps (no jumps): at most 0.5 m/s^2 per step for these limits
    acc = dyn.acceleration(ref.x)
    assert np.abs(np.diff(acc, axis=1)).max() < 0.5


def test_fail_safe_from_aggressive_states_ends_at_rest():
    """Even where the tilt limit clips the braking profile, the exact stop ends the tail at rest."""
    dyn = Quadrotor()
    rng = np.random.default_rng(2)
    x = dyn.hover(rng.uniform(-1, 1, (50, 3)))
    x[:, 3:6] = rng.uniform(-1.5, 1.5, (50, 3))
    x[:, 6:8] = rng.uniform(-0.3, 0.3, (50, 2))
    x[:, 9] = rng.uniform(7.0, 13.0, 50)
    fx, fu = dyn.fail_safe(x)
    np.testing.assert_allclose(dyn.step(fx[:, :-1], fu), fx[:, 1:], atol=1e-12)
    for i in range(50):
        check_at_rest(dyn, fx[i, -1], "tail end")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(speed_limits=(1.0, -1.0, 0.5)), "speed_limits: expected 3 positive numbers"),
        (dict(speed_limits=(1.0, 1.0)), "speed_limits: expected 3 positive numbers"),
        (dict(tilt_limit_deg=75.0), "tilt_limit_deg: expected a tilt limit in"),
        (dict(thrust_to_weight=0.9), "thrust_to_weight: expected more than 1"),
        (dict(vertical_accel_limit=20.0), "vertical_accel_limit: expected at most"),
        (dict(fail_safe_steps=3), r"fail_safe_steps: expected an integer in \[4,"),
        (dict(segment_steps=1), r"segment_steps: expected an integer in \[2,"),
        (dict(Q=[1.0] * 9), "Q"),
        (dict(dt=0.0), "dt"),
    ],
)
def test_bad_parameters_are_one_line_errors(kwargs, match):
    with pytest.raises(InputError, match=match) as info:
        Quadrotor(**kwargs)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("angle", [1e10, 1e15, 1e16, 1e18, -3e17, 1e100])
def test_interval_cos_sin_maxima_sound_at_huge_angles(angle):
    """``a − π·rint(a/π)`` loses the angle for large |a| (float π); the interval maxima must still bound
    |cos| and |sin| at the point itself (a start yaw of 1e16 is an accepted scenario value)."""
    C, S = qd._max_abs_cos_sin(np.float64(angle), np.float64(0.0))
    assert C >= abs(math.cos(angle)) and S >= abs(math.sin(angle)), (C, S)


def test_remainder_sound_at_a_huge_yaw():
    dyn = Quadrotor()
    x = dyn.hover([0.0, 0.0, 1.5])
    x[6:10] = [0.3, -0.2, 1e16, 12.0]
    dx = np.zeros(10)
    dx[6:10] = [0.05, 0.05, 0.05, 1.0]
    u = np.zeros(4)
    bound = dyn.remainder_bound(x, u, dx, np.zeros(4))
    kernel, params = dyn.remainder_kernel
    compiled = np.zeros((1, 2, 10))
    kernel(x[None], u[None], np.stack([dx, dx])[None], np.zeros((1, 4)), params, compiled)
    np.testing.assert_array_equal(compiled[0, 0], bound)
    # brute force at the same yaw reduced exactly (x + δ at 1e16 would round δ away): f is 2π-periodic in yaw
    y = x.copy()
    y[8] = math.atan2(math.sin(x[8]), math.cos(x[8]))
    A, _ = dyn.jacobians(y, u)
    rng = np.random.default_rng(0)
    d = rng.uniform(-1.0, 1.0, (4000, 10)) * dx
    d[:16, 6:10] = np.sign(d[:16, 6:10]) * dx[6:10]
    err = np.abs(dyn.step(y + d, u) - dyn.step(y, u) - d @ A.T)
    assert np.all(err[:, :6] <= bound[:6] + 1e-12)


def test_fail_safe_length_keeps_the_tilt_and_thrust_limits():
    """The shortest accepted tail brakes the fastest segment end within the tilt limit (a derivation-free check on
    the rolled-out states); one step shorter is refused with a one-line error."""
    base = Quadrotor()
    F = base.braking_steps()
    assert 4 <= F <= base.fail_safe_steps
    dyn = Quadrotor(fail_safe_steps=F)
    x0 = dyn.hover([0.0, 0.0, 1.5])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * dyn.param_high
    ref = make_references(dyn, x0[None], corners)
    tail = ref.x[:, dyn.segment_steps :]
    tilt = np.arccos(np.clip(np.cos(tail[..., 6]) * np.cos(tail[..., 7]), -1, 1))
    assert tilt.max() <= dyn.tilt_limit + 1e-9 and tail[..., 9].max() <= dyn.thrust_limit
    for i in range(len(corners)):
        check_at_rest(dyn, ref.x[i, -1], "tail end")
    with pytest.raises(InputError, match=f"fail_safe_steps: expected at least {F} to brake") as info:
        Quadrotor(fail_safe_steps=F - 1)
    assert "\n" not in str(info.value)
