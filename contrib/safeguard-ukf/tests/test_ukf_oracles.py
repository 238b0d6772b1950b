"""The ukf against independent oracles: filterpy's UnscentedKalmanFilter (one filter per robot, the batched step on
all robots at once) and, on linear systems, the Kalman filter (closed form here, and the reference EKF)."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from hypothesis import given
from hypothesis import strategies as st
from safeguard_core.contract.kinds import wrap_angle
from safeguard_core.contract.references import make_references

TOL = 1e-10
SIGMA_PARAMS = [(1.0, 2.0, 0.0), (0.5, 2.0, 1.0), (0.3, 0.0, 0.5)]  # (alpha, beta, kappa)


def _sqrt(M):
    """Symmetric PSD square root by eigen-decomposition (eigenvalues clipped at 0): singular P0 allowed."""
    w, V = np.linalg.eigh(M)
    return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def filterpy_ukf(ukf, x0, P0):
    """filterpy's filter configured like ``ukf``: same sigma points (α, β, κ, square root), means relative to the
    centre sigma point through the components' ``difference`` (angle-safe), residuals by ``difference``."""
    dyn, sen = ukf.dynamics, ukf.sensor

    def x_mean(sigmas, Wm):
        return sigmas[0] + Wm @ dyn.difference(sigmas, sigmas[0])

    def z_mean(sigmas, Wm):
        return sigmas[0] + Wm @ sen.difference(sigmas, sigmas[0])

    points = MerweScaledSigmaPoints(dyn.n_x, ukf.alpha, ukf.beta, ukf.kappa, sqrt_method=_sqrt)
    fp = UnscentedKalmanFilter(
        dyn.n_x,
        sen.n_z,
        dyn.dt,
        hx=sen.h,
        fx=lambda x, dt, u: dyn.step(x, u),
        points=points,
        sqrt_fn=_sqrt,
        x_mean_fn=x_mean,
        z_mean_fn=z_mean,
        residual_x=dyn.difference,
        residual_z=sen.difference,
    )
    fp.x, fp.P, fp.Q = np.array(x0, float), np.array(P0, float), np.array(dyn.Q, float)
    return fp


def filterpy_step(fp, ukf, u, z):
    fp.predict(u=u)
    fp.update(z, R=ukf.sensor.overbounded_R(fp.x, ukf.m))  # R̂ at the predicted mean
    return fp.x, fp.P


def test_the_oracle_redraws_its_sigma_points_after_predict(rover):
    """What the oracle comparison relies on (filterpy >= 2.0): after ``predict`` the points that go through ``h``
    are drawn afresh from the predicted mean and covariance, not the propagated ones (filterpy issue #172)."""
    fp = filterpy_ukf(rover.ukf, [0.0, 0.0, 0.3, 0.4], np.diag([1e-3, 1e-3, 1e-3, 1e-3]))
    fp.predict(u=np.array([0.2, 0.1]))
    np.testing.assert_allclose(fp.sigmas_f, fp.points_fn.sigma_points(fp.x, fp.P), atol=1e-15)


def _random_covariances(rng, count, n, singular_every=3):
    M = rng.normal(size=(count, n, n)) * rng.uniform(0.005, 0.05, (count, 1, 1))
    P = M @ np.swapaxes(M, -1, -2)
    for i in range(0, count, singular_every):  # PSD-singular ones, like the rover's P0 (no variance in v)
        P[i, -1, :] = P[i, :, -1] = 0.0
    return P


def _compare_rollout(ukf, x0, P0, us, zs):
    """Batched ``step`` on all robots at once vs one filterpy filter per robot; the largest deviation."""
    count, T = us.shape[:2]
    fps = [filterpy_ukf(ukf, x0[i], P0[i]) for i in range(count)]
    x, P = x0.copy(), P0.copy()
    worst = 0.0
    for k in range(T):
        x, P = ukf.step(x, P, us[:, k], zs[:, k])
        for i, fp in enumerate(fps):
            xf, Pf = filterpy_step(fp, ukf, us[i, k], zs[i, k])
            worst = max(worst, float(np.max(np.abs(x[i] - xf))), float(np.max(np.abs(P[i] - Pf))))
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
    return worst


@pytest.mark.parametrize("alpha,beta,kappa", SIGMA_PARAMS)
def test_batched_step_matches_filterpy_per_robot_on_the_rover(session, rover, alpha, beta, kappa):
    """12 rovers, each with its own start, covariance (every third PSD-singular), inputs and measurements
    (headings reported wrapped to [−π, π), some robots driving through ±π): 25 batched steps equal filterpy's."""
    ukf = session.build(
        "estimator",
        "ukf",
        {"alpha": alpha, "beta": beta, "kappa": kappa},
        dynamics=rover.dynamics,
        sensor=rover.sensor,
        m=rover.m,
    )
    dyn, sen = rover.dynamics, rover.sensor
    rng = np.random.default_rng(7)
    count, T = 12, 25
    x_true = np.stack(
        [
            rng.uniform(-5, 5, count),
            rng.uniform(-3, 3, count),
            np.where(np.arange(count) % 2 == 0, np.pi - 0.05, rng.uniform(-3, 3, count)),
            rng.uniform(0.0, 0.5, count),
        ],
        -1,
    )
    P0 = _random_covariances(rng, count, 4)
    x0 = x_true + rng.normal(0, 0.02, (count, 4))
    us = np.stack([rng.uniform(-0.5, 0.5, (count, T)), rng.uniform(-0.25, 0.25, (count, T))], -1)
    zs = np.empty((count, T, 3))
    for k in range(T):
        x_true = dyn.step(x_true, us[:, k]) + rng.multivariate_normal(np.zeros(4), dyn.Q, count)
        zs[:, k] = sen.h(x_true) + rng.normal(0, 1, (count, 3)) * np.sqrt(np.diag(sen.R)) + [0.07, -0.04, 0.0]
    zs[..., 2] = wrap_angle(zs[..., 2])
    assert np.any(np.abs(zs[..., 2]) > 3.0)  # some measured headings sit near ±π
    assert _compare_rollout(ukf, x0, P0, us, zs) < TOL


@pytest.mark.parametrize("nonlinearity", [0.0, 0.3])
@pytest.mark.parametrize("alpha,beta,kappa", SIGMA_PARAMS)
def test_batched_step_matches_filterpy_per_robot_on_a_linear_system(linear, nonlinearity, alpha, beta, kappa):
    """The ``linear`` test system (and its ``ε·sin(x)`` nonlinear variant), 10 robots × 20 steps."""
    dyn, sen, ukf, _, params = linear(seed=5, n=3, nonlinearity=nonlinearity, alpha=alpha, beta=beta, kappa=kappa)
    rng = np.random.default_rng(1)
    count, T = 10, 20
    x0 = rng.normal(0, 0.5, (count, 3))
    P0 = _random_covariances(rng, count, 3)
    us = rng.normal(0, 0.3, (count, T, 2))
    zs = rng.normal(0, 0.5, (count, T, 3))
    assert _compare_rollout(ukf, x0, P0, us, zs) < TOL


def test_runtime_wrapper_and_single_robot_calls_equal_the_batch(rover):
    from safeguard_core import InputError

    from safeguard_ukf.ukf import RuntimeUKF

    ukf = rover.ukf
    rng = np.random.default_rng(5)
    n = 8
    x = np.stack([rng.uniform(-5, 5, n), rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(0, 0.5, n)], -1)
    P = _random_covariances(rng, n, 4)
    u, z = rng.uniform(-0.5, 0.5, (n, 2)), x[:, :3] + rng.normal(0, 0.1, (n, 3))
    xb, Pb = ukf.step(x, P, u, z)
    for i in range(n):
        r = RuntimeUKF(ukf, x[i], P[i])
        np.testing.assert_allclose(r.update(u[i], z[i]), xb[i], rtol=0, atol=1e-13)
        np.testing.assert_allclose(r.P, Pb[i], rtol=0, atol=1e-15)
    # broadcasting: one estimate and covariance against a batch of inputs and measurements
    x1, P1 = ukf.step(x[0], P[0], u, z)
    assert x1.shape == (n, 4) and P1.shape == (n, 4, 4)
    np.testing.assert_allclose(x1[3], ukf.step(x[0], P[0], u[3], z[3])[0], atol=1e-13)
    # a transposed (non-contiguous) batch, as the simulator passes it
    xt, Pt = ukf.step(np.asfortranarray(x), np.moveaxis(np.moveaxis(P, 0, -1).copy(), -1, 0), u, z)
    np.testing.assert_allclose(xt, xb, atol=1e-14)
    np.testing.assert_allclose(Pt, Pb, atol=1e-16)
    assert RuntimeUKF(ukf, x[0]).P.tolist() == ukf.P0.tolist()
    with pytest.raises(InputError, match="one u and one z"):
        RuntimeUKF(ukf, x[0]).update(u, z)  # a batch is not one robot


def test_a_diverged_robot_does_not_stop_the_batch(rover):
    """The simulator counts a non-finite state as a collision; the filter must carry NaN for that rollout (as the
    EKF does) and keep filtering the others."""
    ukf = rover.ukf
    rng = np.random.default_rng(2)
    x = np.stack([rng.uniform(-5, 5, 4), rng.uniform(-3, 3, 4), rng.uniform(-3, 3, 4), rng.uniform(0, 0.5, 4)], -1)
    P = _random_covariances(rng, 4, 4)
    u, z = rng.uniform(-0.5, 0.5, (4, 2)), x[:, :3] + rng.normal(0, 0.1, (4, 3))
    good_x, good_P = ukf.step(x, P, u, z)
    x[1, 2], P[2, 0, 0] = np.nan, np.inf
    xb, Pb = ukf.step(x, P, u, z)
    assert np.all(np.isnan(xb[1])) and np.all(np.isnan(xb[2])) and np.all(np.isnan(Pb[2]))
    np.testing.assert_array_equal(xb[[0, 3]], good_x[[0, 3]])
    np.testing.assert_array_equal(Pb[[0, 3]], good_P[[0, 3]])


# -- linear systems: the UKF is the Kalman filter ------------------------------------------------------


def _kalman_recursion(A, C, Q, Rh, P0):
    """The textbook Kalman filter covariance recursion: ``P̄ = A P Aᵀ + Q``, ``K = P̄Cᵀ(CP̄Cᵀ + R̂)⁻¹``,
    ``P = (I − KC) P̄``, one reference at a time."""
    P, Ks, Ps = P0, [], [P0]
    for _ in range(len(Rh)):
        Pb = A @ P @ A.T + Q
        K = Pb @ C.T @ np.linalg.inv(C @ Pb @ C.T + Rh[len(Ks)])
        P = (np.eye(len(A)) - K @ C) @ Pb
        Ks.append(K)
        Ps.append(P)
    return np.array(Ks), np.array(Ps)


@pytest.mark.parametrize("alpha,beta,kappa", SIGMA_PARAMS + [(0.1, 2.0, 0.0), (2.0, 2.0, -1.0)])
def test_linear_gains_are_the_kalman_filters_for_any_sigma_points(linear, alpha, beta, kappa):
    """On ``x⁺ = Ax + Bu``, ``z = Cx``: the ukf's analysis gains and covariances equal the Kalman filter's (closed
    form here) and the reference EKF's, whatever α, β, κ — the sigma points average linear maps exactly."""
    dyn, sen, ukf, ekf, params = linear(seed=11, n=3, alpha=alpha, beta=beta, kappa=kappa)
    rng = np.random.default_rng(0)
    refs = make_references(dyn, rng.normal(0, 0.5, (4, 3)), rng.uniform(-1, 1, (4, 2)))
    L, P = ukf.gains(refs, params["P0"])
    Le, Pe = ekf.gains(refs, params["P0"])
    scale_L, scale_P = np.abs(Le).max(), np.abs(Pe).max()
    np.testing.assert_allclose(L, Le, rtol=0, atol=1e-9 * scale_L)
    np.testing.assert_allclose(P, Pe, rtol=0, atol=1e-9 * scale_P)
    Rh = sen.overbounded_R(refs.x[0, 1:], 3.0)
    Lk, Pk = _kalman_recursion(params["A"], params["C"], params["Q"], Rh, params["P0"])
    np.testing.assert_allclose(L[0], Lk, rtol=0, atol=1e-9 * scale_L)
    np.testing.assert_allclose(P[0], Pk, rtol=0, atol=1e-9 * scale_P)


@given(
    seed=st.integers(0, 10_000),
    n=st.integers(2, 5),
    alpha=st.floats(0.2, 2.0),
    beta=st.floats(0.0, 3.0),
    kappa_offset=st.floats(0.5, 4.0),
)
def test_property_linear_gains_equal_the_ekfs(linear, seed, n, alpha, beta, kappa_offset):
    """Random stable linear loops of 2-5 states and random sigma-point parameters (``κ = κ_offset − n``, so
    ``n + κ > 0``): the ukf's gains and covariances are the EKF's (= the Kalman filter's)."""
    dyn, _, ukf, ekf, params = linear(seed=seed, n=n, alpha=alpha, beta=beta, kappa=kappa_offset - n)
    rng = np.random.default_rng(seed)
    refs = make_references(dyn, rng.normal(0, 0.5, (2, n)), rng.uniform(-1, 1, (2, 2)))
    L, P = ukf.gains(refs, params["P0"])
    Le, Pe = ekf.gains(refs, params["P0"])
    np.testing.assert_allclose(L, Le, rtol=0, atol=1e-8 * np.abs(Le).max())
    np.testing.assert_allclose(P, Pe, rtol=0, atol=1e-8 * np.abs(Pe).max())


def test_linear_step_is_the_kalman_filter_step(linear):
    """The runtime step on a linear system: the Kalman filter's mean and covariance, for random data."""
    dyn, sen, ukf, _, params = linear(seed=2, n=3, alpha=0.5, kappa=1.0)
    rng = np.random.default_rng(4)
    n = 20
    x, u, z = rng.normal(0, 1, (n, 3)), rng.normal(0, 1, (n, 2)), rng.normal(0, 1, (n, 3))
    P = _random_covariances(rng, n, 3)
    A, B, C, Q = params["A"], params["B"], params["C"], params["Q"]
    Rh = sen.overbounded_R(x, 3.0)
    xb = x @ A.T + u @ B.T
    Pb = A @ P @ A.T + Q
    K = Pb @ C.T @ np.linalg.inv(C @ Pb @ C.T + Rh)
    x_kf = xb + np.einsum("nij,nj->ni", K, z - xb @ C.T)
    P_kf = (np.eye(3) - K @ C) @ Pb
    xu, Pu = ukf.step(x, P, u, z)
    np.testing.assert_allclose(xu, x_kf, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Pu, P_kf, rtol=0, atol=1e-14)
