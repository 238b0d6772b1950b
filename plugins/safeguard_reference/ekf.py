"""The ``ekf`` estimator: the paper's EKF, Eqn (3), with the over-bounded measurement covariance ``R̂``.

Runtime ``step`` (batched over rollouts; Jacobians at the estimate) drives the simulator; ``gains`` is the
analysis along a reference (Jacobians at the reference) that Eqn (13) needs; ``RuntimeEKF`` is the
one-robot, one-step-per-call wrapper a real robot runs.

Per step: ``x̄ = f(x̂, u)``, ``P̄ = A P Aᵀ + Q`` (``A`` at ``(x̂, u)``), ``S = C P̄ Cᵀ + R̂`` (``C``, ``R̂`` at ``x̄``),
``L = P̄ Cᵀ S⁻¹``, ``x̂ ← x̄ + L·(z ⊖ h(x̄))``, ``P ← P̄ − L C P̄``. For the rover stack (``dubins`` + ``pose``) a
closed-form compiled kernel on the 10 unique entries of ``P`` replaces the generic batched matrix products (same
arithmetic as one loop over candidates and steps); any other dynamics/sensor pair takes the generic path. The
analysis ``gains`` of the generic path run as one compiled loop over candidates and steps too
(``_compiled_generic_gains``, any ``n_x``, ``n_z``: the ``S⁻¹`` by a Cholesky factorization); ``gains_generic``
is the same recursion in plain batched numpy (the reference the tests compare it with).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from safeguard_core.analysis.threads import for_each_range
from safeguard_core.contract.checks import as_covariance, as_positive_scalar, check_covariance, check_filter_noise
from safeguard_core.contract.errors import InputError, SafeguardError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import Dynamics, Estimator, Reference, Sensor, wrap_angle
from safeguard_core.planning.runtime import RuntimeFilter

from .dynamics import Dubins
from .sensor import PoseSensor

__all__ = ["EKF", "RuntimeEKF"]


def _mT(a: np.ndarray) -> np.ndarray:
    return np.swapaxes(a, -1, -2)


def solve_spd(S: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``S⁻¹ B`` for a batch of symmetric positive definite ``S (..., n, n)``; ``B (..., n, k)``.

    Closed-form cofactor inverses for ``n <= 3`` (no LAPACK call per matrix), ``np.linalg.solve`` above.
    """
    n = S.shape[-1]
    if n == 1:
        return B / S[..., 0:1, 0:1]
    if n == 2:
        a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
        inv = np.empty(S.shape)
        det = a * d - b * b
        inv[..., 0, 0], inv[..., 0, 1], inv[..., 1, 0], inv[..., 1, 1] = d / det, -b / det, -b / det, a / det
        return inv @ B
    if n == 3:
        return _inv3_sym(S) @ B
    return np.linalg.solve(S, B)


def sym3_inverse(a, b, c, d, e, f):
    """Entries ``(i00, i01, i02, i11, i12, i22)`` of the inverse of the symmetric 3x3 matrix
    ``[[a, b, c], [b, d, e], [c, e, f]]`` by cofactors; works on floats and on arrays alike."""
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    r = 1.0 / (a * c00 + b * c01 + c * c02)
    return c00 * r, c01 * r, c02 * r, c11 * r, c12 * r, c22 * r


def _inv3_sym(S: np.ndarray) -> np.ndarray:
    """Inverse of symmetric 3x3 matrices ``(..., 3, 3)``."""
    i00, i01, i02, i11, i12, i22 = sym3_inverse(
        S[..., 0, 0], S[..., 0, 1], S[..., 0, 2], S[..., 1, 1], S[..., 1, 2], S[..., 2, 2]
    )
    inv = np.empty(S.shape)
    inv[..., 0, 0] = i00
    inv[..., 0, 1] = inv[..., 1, 0] = i01
    inv[..., 0, 2] = inv[..., 2, 0] = i02
    inv[..., 1, 1] = i11
    inv[..., 1, 2] = inv[..., 2, 1] = i12
    inv[..., 2, 2] = i22
    return inv


class EKF(Estimator):
    """Extended Kalman filter with ``R̂`` over-bounding the bias (``m``-sigma); ``P0`` is the initial covariance."""

    def __init__(
        self, P0: Any = (1e-4, 1e-4, 1e-5, 0.0), *, dynamics: Dynamics, sensor: Sensor, m: float = 3.0
    ) -> None:
        if dynamics is None or sensor is None:
            raise InputError("ekf: needs the dynamics and sensor components (dependencies dynamics=, sensor=)")
        self.dynamics = dynamics
        self.sensor = sensor
        self.m = as_positive_scalar("m", m)
        self.n_x = int(dynamics.n_x)
        self.n_z = int(sensor.n_z)
        self.P0 = np.array(as_covariance("P0", P0, self.n_x))  # own copy, validated once: gains() trusts it
        self.P0.setflags(write=False)
        self._valid_P0: set[tuple[tuple[int, ...], bytes]] = set()  # contents of P0s already validated
        self.Q = np.asarray(dynamics.Q, dtype=float)
        self._rover = type(dynamics) is Dubins and type(sensor) is PoseSensor
        check_filter_noise(sensor)

    def __repr__(self) -> str:
        return f"EKF(m={self.m}, dynamics={self.dynamics!r}, sensor={self.sensor!r})"

    # -- runtime ----------------------------------------------------------------------------------
    def step(self, x_hat: np.ndarray, P: np.ndarray, u: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One predict + correct, batched: ``x̂ (..., n_x), P (..., n_x, n_x), u (..., n_u), z (..., n_z)``."""
        x_hat = np.asarray(x_hat, dtype=float)
        P = np.asarray(P, dtype=float)
        u = np.asarray(u, dtype=float)
        z = np.asarray(z, dtype=float)
        if self._rover:
            return self._step_rover(x_hat, P, u, z)
        return self.step_generic(x_hat, P, u, z)

    def step_generic(
        self, x_hat: np.ndarray, P: np.ndarray, u: np.ndarray, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The plain matrix form of :meth:`step` for any dynamics/sensor pair."""
        dyn, sen = self.dynamics, self.sensor
        A, _ = dyn.jacobians(x_hat, u)
        x_bar = dyn.step(x_hat, u)
        P_bar = A @ P @ _mT(A) + self.Q
        C = sen.jacobian(x_bar)
        PCt = P_bar @ _mT(C)
        S = C @ PCt + sen.overbounded_R(x_bar, self.m)
        L = _mT(solve_spd(S, _mT(PCt)))
        innov = sen.difference(z, sen.h(x_bar))
        x_new = x_bar + np.einsum("...ij,...j->...i", L, innov)
        P_new = P_bar - L @ _mT(PCt)
        return x_new, 0.5 * (P_new + _mT(P_new))

    def _step_rover(
        self, x_hat: np.ndarray, P: np.ndarray, u: np.ndarray, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Closed-form :meth:`step` for ``dubins`` + ``pose`` on the 10 unique entries of the symmetric ``P``.

        ``A = I + E`` with ``E`` nonzero only in rows 0-1, columns 2-3; ``C = [I₃ 0]``; ``R̂ = diag(r)``. With
        ``P̄ = [[P̄₃, c], [cᵀ, p₃₃]]`` and ``S = P̄₃ + R̂``: ``L = [I − R̂S⁻¹; cᵀS⁻¹]``, so
        ``P = [[R̂ − R̂S⁻¹R̂, R̂S⁻¹c], [·, p₃₃ − cᵀS⁻¹c]]`` and ``x̂ = x̄ + [y − R̂S⁻¹y; cᵀS⁻¹y]`` (``y`` the innovation).
        """
        sen, dt, Q = self.sensor, self.dynamics.dt, self.Q
        batch = np.broadcast_shapes(x_hat.shape[:-1], P.shape[:-2], u.shape[:-1], z.shape[:-1])
        th, v = x_hat[..., 2], x_hat[..., 3]
        cs, sn = np.cos(th), np.sin(th)
        dv = dt * v  # same rounding as Dubins.step
        a02, a03, a12, a13 = -dv * sn, dt * cs, dv * cs, dt * sn
        p = [[P[..., i, j] for j in range(4)] for i in range(4)]
        # G = rows 0, 1 of A P (rows 2, 3 of A P are those of P).
        g0 = [p[0][j] + a02 * p[2][j] + a03 * p[3][j] for j in range(4)]
        g1 = [p[1][j] + a12 * p[2][j] + a13 * p[3][j] for j in range(4)]

        def q(i: int, j: int, val: np.ndarray) -> np.ndarray:
            return val + Q[i, j] if Q[i, j] != 0.0 else val

        # P̄ = G Aᵀ + Q, upper triangle.
        b00 = q(0, 0, g0[0] + a02 * g0[2] + a03 * g0[3])
        b01 = q(0, 1, g0[1] + a12 * g0[2] + a13 * g0[3])
        b11 = q(1, 1, g1[1] + a12 * g1[2] + a13 * g1[3])
        b02, b12, b22 = q(0, 2, g0[2]), q(1, 2, g1[2]), q(2, 2, p[2][2])
        c0, c1, c2, b33 = q(0, 3, g0[3]), q(1, 3, g1[3]), q(2, 3, p[2][3]), q(3, 3, p[3][3])
        # R̂(x̄): the bias bound is evaluated at the predicted state.
        if sen.bias_regions:
            xp = np.empty((2,) + batch)
            xp[0] = x_hat[..., 0] + dv * cs
            xp[1] = x_hat[..., 1] + dv * sn
            sd = np.moveaxis((sen.bias_bound(np.moveaxis(xp, 0, -1)) + self.m * sen._sd) / self.m, -1, 0)
        else:  # state-independent bound: three constants
            sd = (sen.bias_bound_default + self.m * sen._sd) / self.m
        r0, r1, r2 = sd[0] ** 2, sd[1] ** 2, sd[2] ** 2
        s00, s11, s22 = b00 + r0, b11 + r1, b22 + r2
        i00, i01, i02, i11, i12, i22 = sym3_inverse(s00, b01, b02, s11, b12, s22)  # S⁻¹
        # x̄ and the innovation y = z ⊖ h(x̄).
        xb = np.empty((4,) + batch)
        xb[0] = x_hat[..., 0] + dv * cs
        xb[1] = x_hat[..., 1] + dv * sn
        xb[2] = th + dt * u[..., 0]
        xb[3] = v + dt * u[..., 1]
        y0 = z[..., 0] - xb[0]
        y1 = z[..., 1] - xb[1]
        y2 = wrap_angle(z[..., 2] - xb[2])
        w0 = i00 * c0 + i01 * c1 + i02 * c2  # w = S⁻¹ c (= L[3]ᵀ)
        w1 = i01 * c0 + i11 * c1 + i12 * c2
        w2 = i02 * c0 + i12 * c1 + i22 * c2
        e0 = i00 * y0 + i01 * y1 + i02 * y2  # S⁻¹ y
        e1 = i01 * y0 + i11 * y1 + i12 * y2
        e2 = i02 * y0 + i12 * y1 + i22 * y2
        xn = np.empty((4,) + batch)
        xn[0] = xb[0] + y0 - r0 * e0
        xn[1] = xb[1] + y1 - r1 * e1
        xn[2] = xb[2] + y2 - r2 * e2
        xn[3] = xb[3] + w0 * y0 + w1 * y1 + w2 * y2
        Pn = np.empty((4, 4) + batch)
        Pn[0, 0] = r0 - r0 * r0 * i00
        Pn[1, 1] = r1 - r1 * r1 * i11
        Pn[2, 2] = r2 - r2 * r2 * i22
        Pn[0, 1] = Pn[1, 0] = -(r0 * r1) * i01
        Pn[0, 2] = Pn[2, 0] = -(r0 * r2) * i02
        Pn[1, 2] = Pn[2, 1] = -(r1 * r2) * i12
        Pn[0, 3] = Pn[3, 0] = r0 * w0
        Pn[1, 3] = Pn[3, 1] = r1 * w1
        Pn[2, 3] = Pn[3, 2] = r2 * w2
        Pn[3, 3] = b33 - (c0 * w0 + c1 * w1 + c2 * w2)
        return np.moveaxis(xn, 0, -1), np.moveaxis(Pn, (0, 1), (-2, -1))

    # -- analysis ---------------------------------------------------------------------------------
    def gains(self, reference: Reference, P0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``L (..., N, n_x, n_z)`` (``L[k]`` used at step ``k+1``) and ``P (..., N+1, n_x, n_x)`` along the reference.

        ``A_k`` at ``(x̃_k, ũ_k)``, ``C_{k+1}`` and ``R̂_{k+1}`` at ``x̃_{k+1}``; batched over candidates, loop over time.
        """
        if P0 is None or P0 is self.P0:
            P0 = self.P0  # validated at construction
        else:
            P0 = np.asarray(P0, dtype=float)
            key = (P0.shape, P0.tobytes())
            if key not in self._valid_P0:  # Algorithm 1 analyses every candidate of a segment from the same P0
                check_covariance("P0", P0)
                if len(self._valid_P0) >= 64:
                    self._valid_P0.clear()
                self._valid_P0.add(key)
        if self._rover:
            return self._gains_rover(reference, P0)
        return self._gains_compiled(reference, P0)

    def gains_generic(self, reference: Reference, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The plain matrix form of :meth:`gains` for any dynamics/sensor pair."""
        dyn, sen = self.dynamics, self.sensor
        xr, ur = reference.x, reference.u
        batch, N = reference.batch_shape, reference.n_steps
        A, _ = dyn.jacobians(xr[..., :-1, :], ur)
        C = sen.jacobian(xr[..., 1:, :])
        Rh = sen.overbounded_R(xr[..., 1:, :], self.m)
        n, nz = self.n_x, self.n_z
        L = np.empty(batch + (N, n, nz))
        Ps = np.empty(batch + (N + 1, n, n))
        P = np.broadcast_to(P0, batch + (n, n))
        Ps[..., 0, :, :] = P
        for k in range(N):
            Ak, Ck = A[..., k, :, :], C[..., k, :, :]
            P_bar = Ak @ P @ _mT(Ak) + self.Q
            PCt = P_bar @ _mT(Ck)
            S = Ck @ PCt + Rh[..., k, :, :]
            Lk = _mT(solve_spd(S, _mT(PCt)))
            P = P_bar - Lk @ _mT(PCt)
            P = 0.5 * (P + _mT(P))
            L[..., k, :, :] = Lk
            Ps[..., k + 1, :, :] = P
        return L, Ps

    def _overbounded_R(self, x: np.ndarray) -> np.ndarray:
        """``R̂`` at the states ``x (..., n_x)``: ``(1, n_z, n_z)`` when the sensor keeps the base class's ``R̂`` (which
        reads the state only through ``bias_bound``) and the bias bound is the same at every state (then ``R̂`` is
        too: computed once), else ``overbounded_R`` at every state, ``(..., n_z, n_z)``."""
        sen = self.sensor
        if type(sen).overbounded_R is Sensor.overbounded_R and x.size:
            b = np.asarray(sen.bias_bound(x))
            flat = b.reshape(-1, b.shape[-1]) if b.ndim > 1 and b.shape[-1] else None
            if flat is not None and (all(st == 0 for st in b.strides[:-1]) or (flat == flat[0]).all()):
                return sen.overbounded_R(x.reshape(-1, x.shape[-1])[:1], self.m)
        return sen.overbounded_R(x, self.m)

    def _gains_compiled(self, reference: Reference, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`gains_generic` as one compiled loop over candidates and steps (``_compiled_generic_gains``),
        split over threads. A sensor Jacobian or ``R̂`` that is the same at every step is passed once."""
        dyn, sen = self.dynamics, self.sensor
        xr, ur = reference.x, reference.u
        batch, N = reference.batch_shape, reference.n_steps
        n, nz = self.n_x, self.n_z
        count = math.prod(batch)
        lead = batch + (N,)
        L = np.empty((count, N, n, nz))
        Ps = np.empty((count, N + 1, n, n))
        if count == 0:
            return L.reshape(batch + (N, n, nz)), Ps.reshape(batch + (N + 1, n, n))

        def flat(a: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
            """``a`` as writable C-contiguous ``(count, N, ·, ·)`` (one compiled specialization), or ``(1, 1, ·, ·)``
            when every candidate and step holds the same view of one matrix."""
            a = np.asarray(a, dtype=float)
            if math.prod(a.shape[:-2]) == 1 or all(st == 0 for st in a.strides[:-2]):
                return np.require(a[(0,) * (a.ndim - 2)], float, ["C", "W"])[None, None]
            if a.shape != lead + tail:
                a = np.broadcast_to(a, lead + tail)  # a read-only view: np.require copies it
            return np.require(a, float, ["C", "W"]).reshape((count, N) + tail)

        if N:
            A, _ = dyn.jacobians(xr[..., :-1, :], ur)
            Af = flat(A, (n, n))
            if Af.shape[0] == 1 and count > 1:  # the kernel reads A per candidate and step
                Af = np.require(np.broadcast_to(Af, (count, N, n, n)), float, ["C", "W"])
            Cf = flat(sen.jacobian(xr[..., 1:, :]), (nz, n))
            Rf = flat(self._overbounded_R(xr[..., 1:, :]), (nz, nz))
        else:
            Af, Cf, Rf = np.zeros((count, 0, n, n)), np.zeros((1, 1, nz, n)), np.zeros((1, 1, nz, nz))
        P0 = np.asarray(P0, dtype=float)
        if P0.ndim == 2:
            P0f = np.require(P0, float, ["C", "W"])[None]
        else:
            P0f = np.require(np.broadcast_to(P0, batch + (n, n)), float, ["C", "W"]).reshape(count, n, n)
        failed = np.zeros(count, dtype=np.bool_)
        for_each_range(
            count,
            _compiled_generic_gains(),
            ((0,) * n, (0,) * nz),
            Af,
            Cf,
            Rf,
            np.require(self.Q, float, ["C", "W"]),
            P0f,
            L,
            Ps,
            failed,
        )
        if failed.any():
            raise SafeguardError(
                f"ekf: the innovation covariance C P̄ Cᵀ + R̂ is not numerically positive definite in "
                f"{int(failed.sum())} of {count} reference(s)"
            )
        return L.reshape(batch + (N, n, nz)), Ps.reshape(batch + (N + 1, n, n))

    def _gains_rover(self, reference: Reference, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closed-form :meth:`gains` for ``dubins`` + ``pose`` (same formulas as :meth:`gains_generic`:
        ``P̄ = A P Aᵀ + Q``, ``L = P̄Cᵀ S⁻¹``, ``P = P̄ − L C P̄`` with ``C = [I₃ 0]``), on the 10 unique entries of
        ``P``, compiled (``_compiled_rover_gains``). Outputs are candidate-major ``(..., N, ·, ·)`` memory."""
        xr = reference.x
        batch, N = reference.batch_shape, reference.n_steps
        B = math.prod(batch)
        dt, Q, m, sen = self.dynamics.dt, self.Q, self.m, self.sensor
        th, v = xr[..., :-1, 2], xr[..., :-1, 3]  # (..., N)
        cs, sn = np.cos(th), np.sin(th)
        # A = I + E: E[0, 2], E[0, 3], E[1, 2], E[1, 3] (same rounding as Dubins.jacobians).
        coef = np.stack([-dt * v * sn, dt * cs, dt * v * cs, dt * sn], axis=-1).reshape(B, N, 4)
        sd = (sen.bias_bound(xr[..., 1:, :]) + m * sen._sd) / m  # R̂ at x̃_{k+1}: (..., N, 3)
        # writable C-contiguous float64 throughout: one compiled specialization
        rr = np.require(np.broadcast_to(sd * sd, batch + (N, 3)), float, ["C", "W"]).reshape(B, N, 3)
        P0b = np.require(np.broadcast_to(P0, batch + (4, 4)), float, ["C", "W"]).reshape(B, 4, 4)
        L = np.empty((B, N, 4, 3))
        Ps = np.empty((B, N + 1, 4, 4))
        for_each_range(B, _compiled_rover_gains(), coef, rr, P0b, np.require(Q, float, ["C", "W"]), L, Ps)
        return L.reshape(batch + (N, 4, 3)), Ps.reshape(batch + (N + 1, 4, 4))


@functools.lru_cache(maxsize=1)
def _compiled_rover_gains():
    """The rover EKF recursion as one compiled loop over candidates and steps (compiled on first use, cached on
    disk): ``f(lo, hi, coef (B, N, 4), rr (B, N, 3), P0 (B, 4, 4), Q (4, 4), L (B, N, 4, 3), P (B, N+1, 4, 4))``
    for candidates ``lo … hi−1`` (it releases the GIL: shares run in threads), with ``coef = [A02, A03, A12, A13]``
    (``A = I + E``) and ``rr`` the diagonal of ``R̂`` at each step."""
    from numba import njit
    from numba.extending import register_jitable

    # sym3_inverse stays a plain Python function (the numpy paths call it on arrays) and becomes callable from
    # compiled code too; referenced as a module global, it keeps the disk cache valid (a dispatcher captured by
    # this closure did not: 3.6 s of recompilation per process)
    register_jitable(sym3_inverse)

    @njit(cache=True, nogil=True)
    def rover_gains(lo, hi, coef, rr, P0, Q, Lout, Pout):
        N = coef.shape[1]
        q00, q01, q02, q03 = Q[0, 0], Q[0, 1], Q[0, 2], Q[0, 3]
        q11, q12, q13, q22, q23, q33 = Q[1, 1], Q[1, 2], Q[1, 3], Q[2, 2], Q[2, 3], Q[3, 3]
        for b in range(lo, hi):
            P = P0[b]
            p00, p01, p02, p03, p11 = P[0, 0], P[0, 1], P[0, 2], P[0, 3], P[1, 1]
            p12, p13, p22, p23, p33 = P[1, 2], P[1, 3], P[2, 2], P[2, 3], P[3, 3]
            Pout[b, 0] = P
            for k in range(N):
                a02, a03, a12, a13 = coef[b, k, 0], coef[b, k, 1], coef[b, k, 2], coef[b, k, 3]
                r0, r1, r2 = rr[b, k, 0], rr[b, k, 1], rr[b, k, 2]
                # rows 0, 1 of A P (rows 2, 3 are those of P)
                g00 = p00 + a02 * p02 + a03 * p03
                g01 = p01 + a02 * p12 + a03 * p13
                g02 = p02 + a02 * p22 + a03 * p23
                g03 = p03 + a02 * p23 + a03 * p33
                g11 = p11 + a12 * p12 + a13 * p13
                g12 = p12 + a12 * p22 + a13 * p23
                g13 = p13 + a12 * p23 + a13 * p33
                # P̄ = (A P) Aᵀ + Q (upper triangle)
                b00 = g00 + a02 * g02 + a03 * g03 + q00
                b01 = g01 + a12 * g02 + a13 * g03 + q01
                b11 = g11 + a12 * g12 + a13 * g13 + q11
                b02, b03 = g02 + q02, g03 + q03
                b12, b13 = g12 + q12, g13 + q13
                b22, b23, b33 = p22 + q22, p23 + q23, p33 + q33
                i00, i01, i02, i11, i12, i22 = sym3_inverse(b00 + r0, b01, b02, b11 + r1, b12, b22 + r2)  # S⁻¹
                # L = P̄Cᵀ S⁻¹ (P̄Cᵀ = columns 0..2 of P̄)
                Lk = Lout[b, k]
                Lk[0, 0] = l00 = b00 * i00 + b01 * i01 + b02 * i02
                Lk[0, 1] = l01 = b00 * i01 + b01 * i11 + b02 * i12
                Lk[0, 2] = l02 = b00 * i02 + b01 * i12 + b02 * i22
                Lk[1, 0] = b01 * i00 + b11 * i01 + b12 * i02
                Lk[1, 1] = l11 = b01 * i01 + b11 * i11 + b12 * i12
                Lk[1, 2] = l12 = b01 * i02 + b11 * i12 + b12 * i22
                Lk[2, 0] = b02 * i00 + b12 * i01 + b22 * i02
                Lk[2, 1] = b02 * i01 + b12 * i11 + b22 * i12
                Lk[2, 2] = l22 = b02 * i02 + b12 * i12 + b22 * i22
                Lk[3, 0] = l30 = b03 * i00 + b13 * i01 + b23 * i02
                Lk[3, 1] = l31 = b03 * i01 + b13 * i11 + b23 * i12
                Lk[3, 2] = l32 = b03 * i02 + b13 * i12 + b23 * i22
                # P = P̄ − L C P̄. With S = P̄₃ + R̂ its rows 0..2 are (I − P̄₃S⁻¹)[P̄₃, c] = R̂S⁻¹[P̄₃, c], i.e.
                # P_ij = l_ij r_j (i, j < 3) and P_i3 = r_i l_3i: no cancellation.
                p00, p01, p02, p03 = l00 * r0, l01 * r1, l02 * r2, r0 * l30
                p11, p12, p13 = l11 * r1, l12 * r2, r1 * l31
                p22, p23 = l22 * r2, r2 * l32
                p33 = b33 - (l30 * b03 + l31 * b13 + l32 * b23)
                Pk = Pout[b, k + 1]
                Pk[0, 0], Pk[0, 1], Pk[0, 2], Pk[0, 3] = p00, p01, p02, p03
                Pk[1, 0], Pk[1, 1], Pk[1, 2], Pk[1, 3] = p01, p11, p12, p13
                Pk[2, 0], Pk[2, 1], Pk[2, 2], Pk[2, 3] = p02, p12, p22, p23
                Pk[3, 0], Pk[3, 1], Pk[3, 2], Pk[3, 3] = p03, p13, p23, p33

    return rover_gains


@functools.lru_cache(maxsize=1)
def _compiled_generic_gains():
    """The analysis EKF recursion (:meth:`EKF.gains_generic`) as one compiled loop over candidates and steps
    (compiled on first use, cached on disk): ``f(lo, hi, dims, A (C, N, n, n), Cm, Rh, Q (n, n), P0, L (C, N, n, n_z),
    P (C, N+1, n, n), failed (C,))`` for candidates ``lo … hi−1`` (it releases the GIL: shares run in threads).
    ``Cm (·, ·, n_z, n)`` and ``Rh (·, ·, n_z, n_z)`` are per candidate and step, or ``(1, 1, ·, ·)`` when constant;
    ``P0 (·, n, n)`` per candidate or ``(1, n, n)``. ``dims = ((0,)·n, (0,)·n_z)``: the sizes are compile-time
    constants (their tuple lengths), so the small matrix loops unroll (one specialization per system size).

    Per step: ``P̄ = A P Aᵀ + Q``, ``PCt = P̄ Cᵀ``, ``S = C PCt + R̂ = LLᵀ`` (Cholesky), ``L = PCt S⁻¹`` (two triangular
    solves per row), ``P = P̄ − L PCtᵀ``; symmetric matrices as their upper triangle, mirrored."""
    from numba import njit

    from .small_linalg import cholesky_lower, cholesky_solve, jitted

    jitted()

    @njit(cache=True, nogil=True, fastmath={"contract"})
    def generic_gains(lo, hi, dims, A, Cm, Rh, Q, P0, Lout, Pout, failed):
        n, nz = len(dims[0]), len(dims[1])
        N = A.shape[1]
        const_C = Cm.shape[0] == 1 and Cm.shape[1] == 1
        const_R = Rh.shape[0] == 1 and Rh.shape[1] == 1
        AP, Pb = np.empty((n, n)), np.empty((n, n))
        PCt, S = np.empty((n, nz)), np.empty((nz, nz))
        for c in range(lo, hi):
            P = Pout[c, 0]
            Pi = P0[0] if P0.shape[0] == 1 else P0[c]
            for i in range(n):
                for j in range(n):
                    P[i, j] = Pi[i, j]
            for k in range(N):
                Ak = A[c, k]
                Ck = Cm[0, 0] if const_C else Cm[c, k]
                Rk = Rh[0, 0] if const_R else Rh[c, k]
                for i in range(n):
                    for j in range(n):
                        s = 0.0
                        for l in range(n):
                            s += Ak[i, l] * P[l, j]
                        AP[i, j] = s
                for i in range(n):
                    for j in range(i, n):
                        s = Q[i, j]
                        for l in range(n):
                            s += AP[i, l] * Ak[j, l]
                        Pb[i, j] = s
                        Pb[j, i] = s
                for i in range(n):
                    for j in range(nz):
                        s = 0.0
                        for l in range(n):
                            s += Pb[i, l] * Ck[j, l]
                        PCt[i, j] = s
                for i in range(nz):
                    for j in range(i, nz):
                        s = Rk[i, j]
                        for l in range(n):
                            s += Ck[i, l] * PCt[l, j]
                        S[i, j] = s
                        S[j, i] = s
                ok = cholesky_lower(S, nz)
                if not ok:
                    failed[c] = True
                    break
                Lk = Lout[c, k]
                for r in range(n):  # row r of L solves S Lᵣᵀ = PCtᵣᵀ
                    cholesky_solve(S, nz, PCt[r], Lk[r])
                P = Pout[c, k + 1]
                for i in range(n):
                    for j in range(i, n):
                        s = Pb[i, j]
                        for l in range(nz):
                            s -= Lk[i, l] * PCt[j, l]
                        P[i, j] = s
                        P[j, i] = s

    return generic_gains


class RuntimeEKF(RuntimeFilter):
    """One robot, one step per call: ``RuntimeEKF(ekf, x0, P0).update(u, z) -> x̂``
    (``safeguard_core.planning.runtime.RuntimeFilter``)."""

    def __init__(self, ekf: EKF, x0: Any, P0: Any | None = None) -> None:
        super().__init__(ekf, x0, P0, n_u=ekf.dynamics.n_u, n_z=ekf.n_z)
        self.ekf = ekf


@hookimpl
def safeguard_register_estimators(register) -> None:
    """Register the reference EKF."""
    register("ekf", EKF)
