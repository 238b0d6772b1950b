"""The ``lqr`` controller's finite horizon (``horizon = "finite"``) against independent oracles.

* The optimum itself: the finite-horizon LQR problem written as one least-squares problem in the stacked inputs
  (the "condensed" QP: ``x = Φ x_j + Γ u``, minimise ``xᵀQ̄x + uᵀR̄u`` with numpy's ``lstsq``), solved from every
  start step ``j``. Its optimal first input is ``u_j = −K_j x_j`` for every ``x_j``, so ``K_j`` is read off the
  solution for the unit start states. No Riccati recursion in the oracle.
* The terminal cost: python-control's ``control.dare`` (on the controllable subspace when the pair is not
  stabilizable, as in tests/test_lqr_oracle.py).
* A derivation: with a constant ``(A, B)`` the Riccati difference recursion converges to the DARE solution, so
  ``K_0`` of a long horizon from ``P_N = 0`` is the DARE gain (``control.dlqr``); from ``P_N`` = the DARE solution
  every ``K_k`` is the DARE gain (the fixed point).
* Along references: a per-candidate Python loop written here (Joseph form, ``np.linalg.solve``) with the
  terminal DARE from ``control.dare``.
"""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.linalg
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from safeguard_reference.lqr import (
    CONTROLLABILITY_RTOL,
    HORIZONS,
    LQR,
    TERMINAL_BITS,
    _unique_rows,
    dare_cost,
    dare_gain,
    riccati_gains,
    terminal_pair,
)

from safeguard_core import InputError, SafeguardError, Session, load_scenario
from safeguard_core.analysis.reach import reach
from safeguard_core.contract.kinds import Reference
from safeguard_core.contract.references import make_references
from safeguard_core.testing.systems import LinearDynamics


def random_pd(rng: np.random.Generator, n: int, floor: float = 0.0) -> np.ndarray:
    M = rng.normal(size=(n, n))
    return M @ M.T / n + floor * np.eye(n)


def random_system(rng: np.random.Generator, batch: tuple[int, ...], N: int, n: int, m: int):
    """Time-varying ``A (..., N, n, n)`` with spectral radii in [0.5, 1.2] and ``B (..., N, n, m)``."""
    A = rng.normal(size=batch + (N, n, n))
    rho = np.max(np.abs(np.linalg.eigvals(A)), axis=-1)
    A = A / np.maximum(rho, 1e-3)[..., None, None] * rng.uniform(0.5, 1.2, size=batch + (N, 1, 1))
    return A, rng.normal(size=batch + (N, n, m))


def condensed_gains(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, PN: np.ndarray) -> np.ndarray:
    """``K_j`` for j = 0 … N−1 of one candidate (``A (N, n, n)``, ``B (N, n, m)``) as the least-squares optimum.

    From step ``j`` with ``T = N − j`` steps: ``x_{j+t} = Φ_t x_j + Σ_{s<t} Γ_{t,s} u_{j+s}`` (t = 1 … T). The cost
    ``Σ_{t<T} x_{j+t}ᵀQx_{j+t} + x_NᵀP_N x_N + Σ u ᵀRu`` is ``|W (Φ x_j + Γ u)|² + |R^{1/2} u|²`` (``W`` = the blocks
    of Q's and P_N's square roots; ``x_j``'s own cost does not depend on ``u``): a linear least-squares problem."""
    N, n, m = A.shape[0], A.shape[-1], B.shape[-1]
    sq = lambda M: scipy.linalg.sqrtm(M).real  # noqa: E731  (PSD square roots, symmetric)
    Wq, Wp, Wr = sq(Q), sq(PN), np.linalg.cholesky(R).T
    K = np.empty((N, m, n))
    for j in range(N):
        T = N - j
        Phi = np.zeros((T, n, n))  # Φ_t for t = 1 … T
        Gam = np.zeros((T, n, T * m))
        Pt, Gt = np.eye(n), np.zeros((n, T * m))
        for t in range(T):
            Ak, Bk = A[j + t], B[j + t]
            Pt, Gt = Ak @ Pt, Ak @ Gt
            Gt[:, t * m : (t + 1) * m] += Bk
            Phi[t], Gam[t] = Pt, Gt
        W = [Wq] * (T - 1) + [Wp]
        rows_u = np.vstack([W[t] @ Gam[t] for t in range(T)] + [np.kron(np.eye(T), Wr)])
        rows_x = np.vstack([W[t] @ Phi[t] for t in range(T)] + [np.zeros((T * m, n))])
        U, *_ = np.linalg.lstsq(rows_u, -rows_x, rcond=None)  # u*(x_j) = U x_j, one column per unit x_j
        K[j] = -U[:m]
    return K


#: ``(n_x, n_u)`` drawn (each size is one compiled specialization of the kernel, about a second to compile once)
SIZES = [(1, 1), (2, 1), (3, 2), (4, 2)]


@settings(max_examples=30)
@given(
    seed=st.integers(0, 2**31 - 1),
    sizes=st.sampled_from(SIZES),
    N=st.integers(1, 6),
    batch=st.sampled_from([(), (1,), (3,), (2, 2)]),
    share_A=st.booleans(),
    shared_PN=st.booleans(),
)
def test_riccati_gains_are_the_least_squares_optimum(seed, sizes, N, batch, share_A, shared_PN):
    n, m = sizes
    rng = np.random.default_rng(seed)
    A, B = random_system(rng, batch, N, n, m)
    if share_A:  # one time-varying A for every candidate (broadcast), B per candidate
        A = A[(0,) * len(batch)] if batch else A
    Q, R = random_pd(rng, n), random_pd(rng, m, floor=0.1)
    PN = (
        random_pd(rng, n)
        if shared_PN
        else np.stack([random_pd(rng, n) for _ in range(int(np.prod(batch)))]).reshape(batch + (n, n))
    )
    K = riccati_gains(A, B, Q, R, PN)
    assert K.shape == batch + (N, m, n) and K.dtype == np.float64
    Ab, PNb = np.broadcast_to(A, batch + (N, n, n)), np.broadcast_to(PN, batch + (n, n))
    for idx in np.ndindex(*batch):
        Ko = condensed_gains(Ab[idx], B[idx], Q, R, PNb[idx])
        np.testing.assert_allclose(K[idx], Ko, rtol=0, atol=1e-8 * max(1.0, np.max(np.abs(Ko))), err_msg=str(idx))


def test_riccati_gains_one_candidate_and_its_row_of_a_batch_are_equal():
    """Each candidate is computed by itself (the kernel's thread split and the batch do not change a bit)."""
    rng = np.random.default_rng(7)
    A, B = random_system(rng, (200,), 9, 4, 2)
    Q, R, PN = random_pd(rng, 4), random_pd(rng, 2, 0.1), random_pd(rng, 4)
    K = riccati_gains(A, B, Q, R, PN)
    for i in (0, 77, 199):
        np.testing.assert_array_equal(riccati_gains(A[i], B[i], Q, R, PN), K[i])


@settings(max_examples=20)
@given(seed=st.integers(0, 2**31 - 1), sizes=st.sampled_from(SIZES))
def test_long_horizon_with_a_constant_pair_converges_to_the_dare_gain(seed, sizes):
    """Derivation: with constant ``(A, B)`` the recursion from ``P_N = 0`` converges to the stabilizing DARE solution
    (geometrically, at the closed loop's rate), so ``K_0`` of a long horizon is the DARE gain; and the DARE solution
    is its fixed point, so from ``P_N`` = DARE solution every gain is the DARE gain."""
    n, m = sizes
    rng = np.random.default_rng(seed)
    A, B = random_system(rng, (), 1, n, m)
    A, B = A[0], B[0]
    Q, R = random_pd(rng, n, floor=0.1), random_pd(rng, m, floor=0.1)
    Kd, S, E = control.dlqr(A, B, Q, R)
    assume(np.max(np.abs(E)) < 0.9)  # converges within the horizon (0.9^800 ≈ 1e-37)
    N = 400
    K = riccati_gains(np.broadcast_to(A, (N, n, n)), np.broadcast_to(B, (N, n, m)), Q, R, np.zeros((n, n)))
    scale = max(1.0, np.max(np.abs(Kd)))
    np.testing.assert_allclose(K[0], Kd, rtol=0, atol=1e-8 * scale)
    assert np.max(np.abs(K[-1] - Kd)) > 1e-6 * scale  # one step from P_N = 0 is not yet the DARE gain
    np.testing.assert_allclose(dare_gain(A, B, Q, R), Kd, rtol=0, atol=1e-8 * scale)
    Kf = riccati_gains(np.broadcast_to(A, (20, n, n)), np.broadcast_to(B, (20, n, m)), Q, R, dare_cost(A, B, Q, R))
    np.testing.assert_allclose(Kf, np.broadcast_to(Kd, (20, m, n)), rtol=0, atol=1e-8 * scale)


@settings(max_examples=20)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 5), m=st.integers(1, 3))
def test_terminal_cost_is_control_dare(seed, n, m):
    rng = np.random.default_rng(seed)
    A, B = random_system(rng, (), 1, n, m)
    A, B = A[0], B[0]
    Q, R = random_pd(rng, n, floor=0.1), random_pd(rng, m, floor=0.1)
    X, _, _ = control.dare(A, B, Q, R)
    np.testing.assert_allclose(dare_cost(A, B, Q, R), X, rtol=0, atol=1e-8 * max(1.0, np.max(np.abs(X))))


def reduced_oracle(A, B, Q, R):
    """``V X Vᵀ`` with ``X`` from ``control.dare`` of the system restricted to an orthonormal basis ``V`` of the
    controllable subspace (decided with the plugin's documented threshold)."""
    U, s, _ = np.linalg.svd(control.ctrb(A, B))
    V = U[:, : int(np.sum(s > CONTROLLABILITY_RTOL * s[0]))]
    Qv = V.T @ Q @ V
    X, _, _ = control.dare(V.T @ A @ V, V.T @ B, 0.5 * (Qv + Qv.T), R)
    return V @ X @ V.T


@pytest.fixture(scope="module")
def rover():
    return load_scenario().build(Session(), kinds=("dynamics", "sensor", "estimator", "controller", "set_type"))


def test_terminal_cost_on_an_uncontrollable_pair_is_the_subspace_dare(rover):
    """The rover at rest (its lateral position cannot be steered) at several headings: the DARE on the
    controllable subspace, zero cost on the uncontrollable direction."""
    dyn, ctrl = rover.dynamics, rover.controller
    for th in (0.0, 0.7, -2.5):
        A, B = dyn.jacobians(np.array([1.0, 2.0, th, 0.0]), np.zeros(2))
        P = dare_cost(A, B, ctrl.Q, ctrl.R)
        Po = reduced_oracle(A, B, ctrl.Q, ctrl.R)
        np.testing.assert_allclose(P, Po, rtol=0, atol=1e-9 * np.max(np.abs(Po)))
        lateral = np.array([-np.sin(th), np.cos(th), 0.0, 0.0])
        np.testing.assert_allclose(P @ lateral, 0.0, atol=1e-9 * np.max(np.abs(Po)))


def loop_oracle(dyn, ref: Reference, Q, R) -> np.ndarray:
    """One candidate, written out: terminal cost from control.dare (or its subspace form) at ``(x̃_N, ũ_{N−1})``,
    then ``K = (R + BᵀPB)⁻¹BᵀPA`` and the Joseph form ``P ← Q + KᵀRK + (A − BK)ᵀP(A − BK)`` backwards."""
    A, B = dyn.jacobians(ref.x[:-1], ref.u)
    AN, BN = dyn.jacobians(ref.x[-1], ref.u[-1])
    P = reduced_oracle(AN, BN, Q, R)
    K = np.empty((ref.n_steps, dyn.n_u, dyn.n_x))
    for k in range(ref.n_steps - 1, -1, -1):
        K[k] = np.linalg.solve(R + B[k].T @ P @ B[k], B[k].T @ P @ A[k])
        Acl = A[k] - B[k] @ K[k]
        P = Q + K[k].T @ R @ K[k] + Acl.T @ P @ Acl
    return K


def nonlinear_system(seed: int, n: int = 4, n_u: int = 2) -> LinearDynamics:
    """``f = Ax + Bu + ε sin(x)``: Jacobians ``A + ε diag(cos x)`` that vary along every reference."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    A = M / max(np.abs(np.linalg.eigvals(M))) * 0.95
    return LinearDynamics(
        A, rng.normal(size=(n, n_u)), 1e-4 * np.eye(n), nonlinearity=0.3, segment_steps=8, fail_safe_steps=5
    )


def test_finite_gains_along_references_equal_a_per_candidate_loop():
    dyn = nonlinear_system(3)
    ctrl = LQR(Q=[1.0, 2.0, 0.5, 1.0], R=[1.0, 3.0], dynamics=dyn, horizon="finite")
    assert ctrl.horizon == "finite" and not ctrl.fast
    rng = np.random.default_rng(4)
    refs = make_references(dyn, rng.normal(size=(6, 4)), rng.uniform(-1, 1, (6, 2)))
    A, _ = dyn.jacobians(refs.x[:, :-1], refs.u)
    assert len(np.unique(A.reshape(-1, 16), axis=0)) == A.shape[0] * A.shape[1]  # every point differs
    K = ctrl.gains(refs)
    assert K.shape == (6, refs.n_steps, 2, 4)
    for i in range(6):
        Ko = loop_oracle(dyn, refs[i], ctrl.Q, ctrl.R)
        np.testing.assert_allclose(K[i], Ko, rtol=0, atol=1e-9 * np.max(np.abs(Ko)))
        np.testing.assert_array_equal(ctrl.gains(refs[i]), K[i])
    # the finite horizon looks ahead: its gains are not the pointwise DARE gains
    Kp = LQR(Q=ctrl.Q, R=ctrl.R, dynamics=dyn).gains(refs)
    assert np.max(np.abs(Kp - K)) > 1e-3


def test_the_rover_braking_to_rest_takes_the_subspace_terminal_cost(rover):
    """On the rover (tails end at rest: the terminal pair is not stabilizable) the finite horizon equals the
    per-candidate loop, and reach runs with it (finite sets)."""
    dyn = rover.dynamics
    ctrl = LQR(dynamics=dyn, horizon="finite")
    assert not ctrl.fast  # the table path is for the pointwise gains only
    rng = np.random.default_rng(11)
    x0 = np.stack([rng.uniform(-5, 5, 4), rng.uniform(-3, 3, 4), rng.uniform(-3, 3, 4), np.zeros(4)], -1)
    refs = make_references(dyn, x0, rng.uniform(dyn.param_low, dyn.param_high, (4, 2)))
    assert np.all(refs.x[:, -1, 3] == 0.0)
    K = ctrl.gains(refs)
    for i in range(4):
        Ko = loop_oracle(dyn, refs[i], ctrl.Q, ctrl.R)
        np.testing.assert_allclose(K[i], Ko, rtol=0, atol=1e-9 * np.max(np.abs(Ko)))
    res = reach(refs, dyn, rover.sensor, rover.estimator, ctrl, rover.set_type, 3.0, P0=rover.estimator.P0)
    c, G, S = res.position.parts()
    assert np.all(np.isfinite(G)) and np.all(np.isfinite(S)) and np.max(S) < 1.0


def test_identical_terminal_pairs_share_one_dare(monkeypatch):
    """References that differ everywhere but in their final point cost one DARE; three distinct final points
    three; the same batch again none (remembered)."""
    dyn = nonlinear_system(5)
    calls = []
    dare = scipy.linalg.solve_discrete_are
    monkeypatch.setattr(scipy.linalg, "solve_discrete_are", lambda *a, **k: calls.append(1) or dare(*a, **k))
    rng = np.random.default_rng(6)
    x, u = rng.normal(size=(300, 11, 4)), rng.normal(size=(300, 10, 2))
    x[:, -1], u[:, -1] = [0.1, 0.2, 0.3, 0.4], [0.5, -0.5]
    ctrl = LQR(Q=np.eye(4), R=np.eye(2), dynamics=dyn, horizon="finite")
    K = ctrl.gains(Reference(x, u, 0.1, 6))
    assert len(calls) == 1 and K.shape == (300, 10, 2, 4)
    x[100:200, -1, 0], x[200:, -1, 0] = 0.7, -1.3  # (not ±0.7: the Jacobian reads cos x)
    ctrl = LQR(Q=np.eye(4), R=np.eye(2), dynamics=dyn, horizon="finite")
    K3 = ctrl.gains(Reference(x, u, 0.1, 6))
    assert len(calls) == 4
    np.testing.assert_array_equal(K3[:100], K[:100])
    assert np.max(np.abs(K3[150, -1] - K[150, -1])) > 1e-6  # the last gains see the other terminal cost
    np.testing.assert_array_equal(ctrl.gains(Reference(x, u, 0.1, 6)), K3)
    assert len(calls) == 4


def test_terminal_pairs_equal_up_to_rounding_share_one_dare(monkeypatch):
    """Final states that differ only by rounding residue (a roll of 1e-32, a thrust some ulps off: what an exact
    stop leaves behind) share one rounded terminal pair; the rounding is per pair (not per batch), moves an entry
    by at most 2^−40 of the pair's largest one, and keeps pairs apart that differ by more than that."""
    rng = np.random.default_rng(8)
    A, B = rng.normal(size=(4, 4)), rng.normal(size=(4, 2))
    scale = max(np.max(np.abs(A)), np.max(np.abs(B)))
    jitter = np.stack([A + rng.normal(size=(4, 4)) * scale * 1e-15 for _ in range(50)] + [A * (1 + 1e-16)])
    q = terminal_pair(jitter, np.broadcast_to(B, (51, 4, 2)))
    assert len(np.unique(q, axis=0)) <= 2  # a residue straddling a grid point may split a group in two, no more
    np.testing.assert_allclose(q[:, :16].reshape(-1, 4, 4), jitter, rtol=0, atol=scale * 2.0**-TERMINAL_BITS)
    np.testing.assert_array_equal(terminal_pair(jitter[7:8], B[None]), q[7:8])  # the same alone as in a batch
    far = terminal_pair(np.stack([A, A + scale * 1e-9]), np.stack([B, B]))
    assert not np.array_equal(far[0], far[1])
    zeros = terminal_pair(np.stack([np.zeros((4, 4)), -np.zeros((4, 4))]), np.stack([B, B]))
    assert zeros[0].tobytes() == zeros[1].tobytes()
    # through the controller: a batch whose final states agree up to rounding costs one DARE
    dyn = nonlinear_system(5)
    calls = []
    dare = scipy.linalg.solve_discrete_are
    monkeypatch.setattr(scipy.linalg, "solve_discrete_are", lambda *a, **k: calls.append(1) or dare(*a, **k))
    x, u = rng.normal(size=(40, 6, 4)), rng.normal(size=(40, 5, 2))
    x[:, -1] = [0.1, 0.2, 0.3, 0.4] + rng.normal(size=(40, 4)) * 1e-17
    u[:, -1] = 0.5
    assert len(np.unique(x[:, -1], axis=0)) > 1
    ctrl = LQR(Q=np.eye(4), R=np.eye(2), dynamics=dyn, horizon="finite")
    K = ctrl.gains(Reference(x, u, 0.1, 3))
    assert len(calls) <= 2
    for i in (0, 39):
        Ko = loop_oracle(dyn, Reference(x[i], u[i], 0.1, 3), ctrl.Q, ctrl.R)
        np.testing.assert_allclose(K[i], Ko, rtol=0, atol=1e-9 * np.max(np.abs(Ko)))


def test_unique_rows_groups_exactly_even_when_the_hash_collides():
    rng = np.random.default_rng(9)
    base = rng.normal(size=(5, 12))
    rows = base[rng.integers(0, 5, 200)]
    uniq, inverse = _unique_rows(rows)
    assert len(uniq) == len({r.tobytes() for r in rows}) and np.array_equal(uniq[inverse], rows)
    # two different rows with the same hash: (x + m₁t, y − m₀t) against (x, y) in the bits of two entries
    mult = np.random.default_rng(0x5AFE).integers(1, 2**63, size=2, dtype=np.uint64) | np.uint64(1)
    a = np.array([[1.0, 2.0]])
    for t in range(1, 1000):
        step = mult[::-1] * np.full(2, t, dtype=np.uint64)  # array arithmetic wraps modulo 2^64 silently
        bits = (
            a.view(np.uint64) + np.array([[1, 0]], dtype=np.uint64) * step - np.array([[0, 1]], dtype=np.uint64) * step
        )
        b = bits.view(np.float64)
        if np.all(np.isfinite(b)):
            break
    rows = np.concatenate([a, b, a])
    assert (rows.view(np.uint64) * mult).sum(axis=1, dtype=np.uint64)[0] == (b.view(np.uint64) * mult).sum(
        dtype=np.uint64
    )
    uniq, inverse = _unique_rows(rows)
    assert len(uniq) == 2 and np.array_equal(uniq[inverse], rows)


def test_pointwise_stays_the_default_and_unknown_horizons_are_refused(rover):
    dyn = rover.dynamics
    ctrl = LQR(dynamics=dyn)
    assert ctrl.horizon == "pointwise" and ctrl.fast and HORIZONS == ("pointwise", "finite")
    assert "horizon='pointwise'" in repr(ctrl)
    for bad, shown in (("infinite", "'infinite'"), (3, "3"), (None, "None"), ("Finite", "'Finite'")):
        with pytest.raises(InputError) as err:
            LQR(dynamics=dyn, horizon=bad)
        assert str(err.value) == f"horizon: expected one of pointwise, finite, got {shown}"


def test_a_reference_without_steps_has_no_gains(rover):
    dyn = rover.dynamics
    ctrl = LQR(dynamics=dyn, horizon="finite")
    ref = Reference(np.zeros((3, 1, 4)), np.zeros((3, 0, 2)), dyn.dt, 0)
    assert ctrl.gains(ref).shape == (3, 0, 2, 4)
    assert riccati_gains(np.zeros((0, 4, 4)), np.zeros((0, 4, 2)), ctrl.Q, ctrl.R, np.eye(4)).shape == (0, 2, 4)


def test_riccati_gains_refuses_mismatched_shapes_and_reports_overflow():
    with pytest.raises(InputError, match="riccati_gains: expected A"):
        riccati_gains(np.zeros((5, 3, 3)), np.zeros((4, 3, 1)), np.eye(3), np.eye(1), np.eye(3))
    with pytest.raises(InputError, match="riccati_gains: expected A"):
        riccati_gains(np.zeros((5, 3, 3)), np.zeros((5, 3, 1)), np.eye(2), np.eye(1), np.eye(3))
    # a cost-to-go that overflows: R + BᵀPB is not finite any more
    A = np.broadcast_to(1e80 * np.eye(2), (6, 2, 2))
    with pytest.raises(SafeguardError, match="lost positive definiteness of R"):
        riccati_gains(A, np.broadcast_to(np.ones((2, 1)), (6, 2, 1)), np.eye(2), np.eye(1), np.eye(2))


def test_the_scenario_key_reaches_the_controller():
    """``[controller] horizon = "finite"`` (a TOML section) builds the finite-horizon controller; the default
    scenario's controller stays pointwise."""
    from safeguard_core.scenarios.scenario import scenario_from_dict

    scenario = scenario_from_dict({"controller": {"plugin": "lqr", "horizon": "finite"}})
    assert scenario.build(Session(), kinds=("dynamics", "controller")).controller.horizon == "finite"
    assert load_scenario().build(Session(), kinds=("dynamics", "controller")).controller.horizon == "pointwise"


def test_python_body_of_the_compiled_riccati_equals_compiled_and_least_squares(monkeypatch):
    """The compiled backward Riccati recursion run as Python (``.py_func``, traced by coverage; ``small_linalg``'s
    Cholesky in Python too) equals the compiled kernel and the condensed least-squares optimum."""
    from safeguard_reference import lqr as lqr_module

    rng = np.random.default_rng(17)
    A, B = random_system(rng, (2,), 4, 3, 2)
    Q, R, PN = random_pd(rng, 3), random_pd(rng, 2, floor=0.1), random_pd(rng, 3)
    compiled = riccati_gains(A, B, Q, R, PN)
    kernel = lqr_module._compiled_riccati().py_func
    calls = []

    def python(*args):
        calls.append(1)
        return kernel(*args)

    monkeypatch.setattr(lqr_module, "_compiled_riccati", lambda: python)
    K = riccati_gains(A, B, Q, R, PN)
    assert calls
    np.testing.assert_allclose(K, compiled, rtol=1e-12, atol=1e-14)
    for i in range(2):
        Ko = condensed_gains(A[i], B[i], Q, R, PN)
        np.testing.assert_allclose(K[i], Ko, rtol=0, atol=1e-8 * max(1.0, np.max(np.abs(Ko))))
