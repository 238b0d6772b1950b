"""The reference ``ekf``'s compiled generic analysis gains (any dynamics/sensor pair but the rover's) against its
plain batched numpy form ``gains_generic``, and ``gains_generic`` itself against a per-candidate loop written here
(``np.linalg.inv``, Joseph-form covariance update: a different algebra for the same filter)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from safeguard_reference.ekf import EKF

from safeguard_core import SafeguardError
from safeguard_core.contract.kinds import Reference
from safeguard_core.testing.systems import LinearDynamics, LinearSensor


class BentSensor(LinearSensor):
    """``h(x) = C x + ε sin(x₀)`` in every row (a Jacobian that varies with the state) and a bias bound that
    grows with ``|x₀|`` (``R̂`` varies too)."""

    def h(self, x):
        x = np.asarray(x)
        return x @ self.C.T + 0.2 * np.sin(x[..., :1])

    def jacobian(self, x):
        x = np.asarray(x)
        J = np.broadcast_to(self.C, x.shape[:-1] + self.C.shape).copy()
        J[..., :, 0] += 0.2 * np.cos(x[..., 0])[..., None]
        return J

    def bias_bound(self, x):
        return self._b * (1.0 + np.abs(np.asarray(x)[..., :1]))


class FullRhatSensor(LinearSensor):
    """A sensor with its own (non-diagonal) ``R̂``: the EKF must use it, not the base class's diagonal."""

    def overbounded_R(self, x, m):
        base = super().overbounded_R(x, m)
        nz = self.n_z
        return base + 0.3 * np.min(np.diagonal(base, axis1=-2, axis2=-1), axis=-1)[..., None, None] * (
            np.ones((nz, nz)) - np.eye(nz)
        ) / max(nz - 1, 1)


def loop_oracle(ekf: EKF, ref: Reference, P0: np.ndarray):
    dyn, sen = ekf.dynamics, ekf.sensor
    A, _ = dyn.jacobians(ref.x[:-1], ref.u)
    C = sen.jacobian(ref.x[1:])
    Rh = sen.overbounded_R(ref.x[1:], ekf.m)
    P, Ls, Ps = P0, [np.zeros((0, len(P0), sen.n_z))], [P0[None]]
    for k in range(ref.n_steps):
        Pb = A[k] @ P @ A[k].T + ekf.Q
        L = Pb @ C[k].T @ np.linalg.inv(C[k] @ Pb @ C[k].T + Rh[k])
        J = np.eye(len(P)) - L @ C[k]
        P = J @ Pb @ J.T + L @ Rh[k] @ L.T
        Ls.append(L[None])
        Ps.append(P[None])
    return np.concatenate(Ls), np.concatenate(Ps)


def system(seed: int, n: int, nz: int, sensor: str):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    A = M / max(np.abs(np.linalg.eigvals(M))) * rng.uniform(0.8, 1.05)
    dyn = LinearDynamics(
        A,
        rng.normal(size=(n, 2)),
        np.diag(rng.uniform(1e-4, 1e-3, n)),
        nonlinearity=0.2,
        segment_steps=6,
        fail_safe_steps=3,
    )
    C = rng.normal(size=(nz, n))
    cls = {"linear": LinearSensor, "bent": BentSensor, "full": FullRhatSensor}[sensor]
    sen = cls(C, np.diag(rng.uniform(1e-3, 1e-2, nz)), rng.uniform(0.0, 0.05, nz))
    ekf = EKF(P0=np.diag(rng.uniform(1e-4, 1e-2, n)), dynamics=dyn, sensor=sen)
    return ekf, rng


#: ``(n_x, n_z)`` drawn (each size is one compiled specialization of the kernel, about a second to compile once)
SIZES = [(1, 1), (2, 1), (3, 2), (5, 3)]


@settings(max_examples=30)
@given(
    seed=st.integers(0, 2**31 - 1),
    sizes=st.sampled_from(SIZES),
    sensor=st.sampled_from(["linear", "bent", "full"]),
    batch=st.sampled_from([(), (1,), (4,), (2, 3)]),
    batched_P0=st.booleans(),
    N=st.integers(0, 7),
)
def test_compiled_gains_equal_the_numpy_form(seed, sizes, sensor, batch, batched_P0, N):
    n, nz = sizes
    ekf, rng = system(seed, n, nz, sensor)
    x = rng.normal(size=batch + (N + 1, n))
    ref = Reference(x, rng.normal(size=batch + (N, 2)), 0.1, min(N, 3))
    P0 = ekf.P0
    if batched_P0:
        P0 = np.stack([ekf.P0 * s for s in rng.uniform(0.5, 2.0, int(np.prod(batch)))]).reshape(batch + (n, n))
    L, P = ekf.gains(ref, P0)
    Lg, Pg = ekf.gains_generic(ref, P0)
    assert L.shape == Lg.shape == batch + (N, n, nz) and P.shape == Pg.shape == batch + (N + 1, n, n)
    np.testing.assert_allclose(L, Lg, rtol=0, atol=1e-10 * max(1.0, np.max(np.abs(Lg), initial=0)))
    np.testing.assert_allclose(P, Pg, rtol=0, atol=1e-12 * max(1.0, np.max(np.abs(Pg), initial=0)))
    np.testing.assert_array_equal(P, np.swapaxes(P, -1, -2))  # symmetric by construction
    P0b = np.broadcast_to(P0, batch + (n, n))
    for idx in list(np.ndindex(*batch))[:2]:
        Lo, Po = loop_oracle(ekf, ref[idx], P0b[idx])
        np.testing.assert_allclose(
            Lg[idx], Lo.reshape(Lg[idx].shape), rtol=0, atol=1e-9 * max(1.0, np.abs(Lo).max(initial=0))
        )
        np.testing.assert_allclose(Pg[idx], Po, rtol=0, atol=1e-11 * max(1.0, np.abs(Po).max()))


def test_one_candidate_and_its_row_of_a_batch_are_equal():
    """Candidates are independent: the kernel's thread split and the batch size change no bit."""
    ekf, rng = system(1, 5, 3, "bent")
    x = rng.normal(size=(300, 12, 5))
    ref = Reference(x, rng.normal(size=(300, 11, 2)), 0.1, 5)
    L, P = ekf.gains(ref, ekf.P0)
    for i in (0, 150, 299):
        Li, Pi = ekf.gains(ref[i], ekf.P0)
        np.testing.assert_array_equal(Li, L[i])
        np.testing.assert_array_equal(Pi, P[i])


def test_an_overflowing_covariance_is_an_error_not_nan():
    ekf, rng = system(2, 3, 2, "linear")
    ref = Reference(np.zeros((2, 5, 3)), np.zeros((2, 4, 2)), 0.1, 2)
    ekf.dynamics.A[:] = 1e200 * np.eye(3)  # P̄ = A P Aᵀ overflows to inf at the first step
    with pytest.raises(SafeguardError, match="innovation covariance"):
        ekf.gains(ref, ekf.P0)


def test_python_bodies_of_the_compiled_gains_equal_compiled_and_the_numpy_form(monkeypatch):
    """The compiled EKF loops run as Python (``.py_func``, traced by coverage; with ``small_linalg``'s Cholesky and
    ``sym3_inverse`` in Python too): the generic kernel on a bent sensor, the rover's closed-form kernel on the
    rover; equal to the compiled loops and to ``gains_generic``."""
    from safeguard_reference import ekf as ekf_module

    from safeguard_core import Session, load_scenario
    from safeguard_core.scenarios.scenario import ANALYSIS_KINDS
    from safeguard_core.contract.references import make_references

    ekf, rng = system(4, 3, 2, "bent")
    ref = Reference(rng.normal(size=(2, 6, 3)), rng.normal(size=(2, 5, 2)), 0.1, 3)
    rover = load_scenario().build(Session(), ANALYSIS_KINDS)
    dyn = rover.dynamics
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(2, dyn.n_params))
    rref = make_references(dyn, np.broadcast_to(np.array([-5.0, 1.0, 0.4, 0.2]), (2, 4)), params)
    compiled = [ekf.gains(ref, ekf.P0), rover.estimator.gains(rref, rover.estimator.P0)]
    calls = []
    for name in ("_compiled_generic_gains", "_compiled_rover_gains"):
        kernel = getattr(ekf_module, name)().py_func

        def python(*args, _kernel=kernel, _name=name):
            calls.append(_name)
            return _kernel(*args)

        monkeypatch.setattr(ekf_module, name, lambda _python=python: _python)
    python = [ekf.gains(ref, ekf.P0), rover.estimator.gains(rref, rover.estimator.P0)]
    assert set(calls) == {"_compiled_generic_gains", "_compiled_rover_gains"}
    numpy = [ekf.gains_generic(ref, ekf.P0), rover.estimator.gains_generic(rref, rover.estimator.P0)]
    for (L, P), (Lc, Pc), (Lg, Pg) in zip(python, compiled, numpy):
        np.testing.assert_allclose(L, Lc, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(P, Pc, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(L, Lg, rtol=0, atol=1e-10 * max(1.0, np.max(np.abs(Lg))))
        np.testing.assert_allclose(P, Pg, rtol=0, atol=1e-12 * max(1.0, np.max(np.abs(Pg))))
