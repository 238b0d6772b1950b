"""python-control's ``dlqr`` as the independent oracle of the reference LQR plugin (next to scipy's DARE).

The plugin computes ``K_k`` at each reference point by its own route: Chebyshev tables of the body-frame gain
rotated by the heading (``gains``, the fast path), or a preconditioned DARE per point (``gains_exact``); at
speeds where the rover's lateral position is uncontrollable (``|v|`` up to the stop speed, about 9e-5 m/s) it
solves the DARE on the controllable subspace and puts zero gain on the lateral direction. The oracle here:
``control.ctrb`` and an SVD decide the controllable subspace with the plugin's documented threshold; on a
controllable pair ``control.dlqr(A, B, Q, R)``, otherwise ``control.dlqr`` of the system restricted to an
orthonormal basis ``V`` of that subspace, ``K = K_V Vᵀ``. ``dlqr``'s Riccati solution is checked against the
DARE itself (residual), and the plugin's closed loop against ``dlqr``'s closed-loop eigenvalues.

(Without slycot python-control solves the DARE with scipy; the gain formula, the subspace reduction and the
plugin's tables, rotation and preconditioning are what is compared independently.) About 0.5 s single-core.
"""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.linalg
from safeguard_reference.lqr import CONTROLLABILITY_RTOL, LQR

from safeguard_core import Session, load_scenario
from safeguard_core.contract.kinds import Reference
from safeguard_core.contract.references import make_references

DESIGN_K = np.array([[0, 0.397, 1.108, 0], [0.510, 0, 0, 3.799]])  # DESIGN §6 at θ = 0, v = 0.5


@pytest.fixture(scope="module")
def stack():
    return load_scenario().build(Session(), kinds=("dynamics", "controller"))


def oracle(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, bool]:
    """``(K, controllable)`` from ``control.dlqr`` (on the controllable subspace when the pair is not)."""
    U, s, _ = np.linalg.svd(control.ctrb(A, B))
    rank = int(np.sum(s > CONTROLLABILITY_RTOL * s[0]))
    if rank == A.shape[0]:
        K, S, E = control.dlqr(A, B, Q, R)
        # S solves the DARE AᵀSA − S − AᵀSB(R + BᵀSB)⁻¹BᵀSA + Q = 0 and K is its gain
        G = np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
        resid = A.T @ S @ A - S - A.T @ S @ B @ G + Q
        assert np.max(np.abs(resid)) < 1e-8 * max(1.0, np.max(np.abs(S)))
        np.testing.assert_allclose(K, G, atol=1e-9 * max(1.0, np.max(np.abs(K))))
        assert np.all(np.abs(E) < 1)
        return K, True
    V = U[:, :rank]
    Qv = V.T @ Q @ V
    Kv, _, E = control.dlqr(V.T @ A @ V, V.T @ B, 0.5 * (Qv + Qv.T), R)
    assert np.all(np.abs(E) < 1)
    return Kv @ V.T, False


def tolerance(v: float, controllable: bool) -> float:
    """dlqr (scipy's DARE without preconditioning) loses digits like 1/|v| at slow speeds: measured 3.6e-8 just
    above the stop speed, 5e-10 at 1e-3 m/s, 1e-14 at 0.5 m/s. On the subspace it is accurate to 1e-14."""
    return 1e-10 + (1e-11 / abs(v) if controllable else 0.0)


def check_points(ctrl: LQR, x: np.ndarray, u: np.ndarray, K: np.ndarray) -> dict[str, int]:
    """Every point's plugin gain equals the oracle's; returns how many points were (not) controllable."""
    dyn = ctrl.dynamics
    counts = {"controllable": 0, "stopped": 0}
    for xk, uk, Kk in zip(x.reshape(-1, dyn.n_x), u.reshape(-1, dyn.n_u), K.reshape(-1, dyn.n_u, dyn.n_x)):
        A, B = dyn.jacobians(xk, uk)
        Ko, ok = oracle(A, B, ctrl.Q, ctrl.R)
        counts["controllable" if ok else "stopped"] += 1
        np.testing.assert_allclose(Kk, Ko, rtol=0, atol=tolerance(xk[3], ok), err_msg=f"x = {xk}")
        eig = np.sort(np.abs(np.linalg.eigvals(A - B @ Kk)))
        if ok:
            assert eig[-1] < 1
        else:  # the uncontrollable lateral mode stays at 1, the rest is stabilized
            assert eig[-1] == pytest.approx(1.0, abs=1e-9) and eig[-2] < 1
    return counts


def test_design_check_value_by_control_dlqr(stack):
    """DESIGN §6: K ≈ [[0, 0.397, 1.108, 0], [0.510, 0, 0, 3.799]] at θ = 0, v = 0.5, by dlqr, by scipy's DARE
    and by the plugin (its table along a reference through that state and its per-point DARE)."""
    dyn, ctrl = stack.dynamics, stack.controller
    x = np.array([0.0, 0.0, 0.0, 0.5])
    A, B = dyn.jacobians(x, np.zeros(2))
    K, _, _ = control.dlqr(A, B, ctrl.Q, ctrl.R)
    np.testing.assert_allclose(K, DESIGN_K, atol=6e-4)
    P = scipy.linalg.solve_discrete_are(A, B, ctrl.Q, ctrl.R)
    np.testing.assert_allclose(np.linalg.solve(ctrl.R + B.T @ P @ B, B.T @ P @ A), K, atol=1e-12)
    ref = make_references(dyn, x, np.array([0.0, 0.5]))  # holds θ = 0, v = 0.5 through the segment
    assert ctrl.fast
    for gains in (ctrl.gains(ref), ctrl.gains_exact(ref)):
        np.testing.assert_allclose(gains[: ref.segment_end], np.broadcast_to(K, (ref.segment_end, 2, 4)), atol=1e-11)
    np.testing.assert_allclose(ctrl.gain_at(x, np.zeros(2)), K, atol=1e-11)


def test_gains_along_references_match_control_dlqr(stack):
    """Random references from rest (the planned case) and from moving starts (some faster than the tables),
    segment plus braking tail down to standstill: table gains and per-point DARE gains equal dlqr's at every
    point, including the stopped points at the end of each tail."""
    dyn, ctrl = stack.dynamics, stack.controller
    rng = np.random.default_rng(19)
    n = 8
    x0 = np.stack(
        [rng.uniform(-7, 7, n), rng.uniform(-4, 4, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.5, 0.5, n)], -1
    )
    x0[:3, 3] = 0.0
    x0[3:5, 3] = [0.7, -0.65]  # beyond the tables: the DARE fallback
    refs = make_references(dyn, x0, rng.uniform(-0.5, 0.5, (n, 2)))
    xs, us = refs.x[:, :-1], refs.u
    counts = check_points(ctrl, xs, us, ctrl.gains(refs))
    check_points(ctrl, xs, us, ctrl.gains_exact(refs))
    assert counts["controllable"] > 100 and counts["stopped"] >= n, counts  # both kinds of point were compared


def test_slow_and_stopped_speeds_match_the_subspace_oracle(stack):
    """Speeds around the stop speed on both sides (at rest, 1e-12, 1e-6, just below and just above the
    threshold, 1e-3, 1e-2) at random headings, as one-step references through both gain paths."""
    dyn, ctrl = stack.dynamics, stack.controller
    stop = ctrl.table["stop_speeds"][1]
    speeds = np.array([0.0, 1e-12, 1e-6, 0.5 * stop, 0.999 * stop, 1.001 * stop, 2 * stop, 1e-3, 1e-2])
    speeds = np.concatenate([speeds, -speeds[1:]])
    th = np.random.default_rng(3).uniform(-np.pi, np.pi, speeds.size)
    x = np.stack([np.zeros_like(th), np.zeros_like(th), th, speeds], -1)
    ref = Reference(np.stack([x, x], axis=1), np.zeros((speeds.size, 1, 2)), dyn.dt, 1)
    counts = check_points(ctrl, x, np.zeros((speeds.size, 2)), ctrl.gains(ref))
    check_points(ctrl, x, np.zeros((speeds.size, 2)), ctrl.gains_exact(ref))
    assert counts == {"controllable": 8, "stopped": 9}


def test_non_rotation_invariant_weights_take_the_dare_and_match_dlqr(stack):
    """Anisotropic position weights: no table (not rotation invariant); the per-point DARE equals dlqr."""
    dyn = stack.dynamics
    ctrl = LQR(Q=[1.0, 2.0, 5.0, 50.0], R=[5.0, 1.0], dynamics=dyn)
    assert not ctrl.fast
    ref = make_references(dyn, np.array([1.0, -2.0, 0.4, 0.0]), np.array([0.2, 0.3]))
    counts = check_points(ctrl, ref.x[:-1], ref.u, ctrl.gains(ref))
    assert counts["controllable"] >= 20 and counts["stopped"] >= 1
