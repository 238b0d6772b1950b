"""The ``ukf`` estimator: an unscented Kalman filter with the over-bounded measurement covariance ``R̂``.

The algorithm is filterpy's ``UnscentedKalmanFilter`` (predict + update, filterpy >= 2.0) with
``MerweScaledSigmaPoints(n, α, β, κ)``, batched over leading dimensions. Per step, from ``(x̂, P)`` and input ``u``:

1. sigma points ``χ_i = x̂ + s_i``: ``s_0 = 0``, ``s_i = ±`` row ``i`` of ``U`` with ``UᵀU = (n+λ)P``,
   ``λ = α²(n+κ) − n`` (``U`` the symmetric square root, by ``eigh`` with eigenvalues clipped at 0: a singular
   ``P`` is fine);
2. ``Y_i = f(χ_i, u)``; ``x̄ = Y_0 + Σ w_i (Y_i ⊖ Y_0)``, ``P̄ = Σ w^c_i (Y_i ⊖ x̄)(Y_i ⊖ x̄)ᵀ + Q``;
3. sigma points redrawn about the prediction, ``χ'_i = x̄ + s'_i`` (``s'`` from ``(n+λ)P̄``: this is what carries
   ``Q`` into the gain; filterpy 1.4.5 did not redraw and its UKF then differed from the Kalman filter on
   linear systems, filterpy issue #172, fixed by PR #192);
4. ``Z_i = h(χ'_i)``; ``ẑ = Z_0 + Σ w_i (Z_i ⊖ Z_0)``, ``P_zz = Σ w^c_i (Z_i ⊖ ẑ)(Z_i ⊖ ẑ)ᵀ + R̂(x̄)``,
   ``P_xz = Σ w^c_i (χ'_i ⊖ x̄)(Z_i ⊖ ẑ)ᵀ``;
5. ``K = P_xz P_zz⁻¹``, ``x̂ ← x̄ + K (z ⊖ ẑ)``, ``P ← P̄ − K P_zz Kᵀ`` (symmetrized).

``⊖`` is ``dynamics.difference`` for states and ``sensor.difference`` for measurements (both wrap their angle
components), and the means are taken relative to the centre point, so headings near ±π average correctly.

``gains`` runs the same recursion along a reference (sigma points about ``x̃_k`` with covariance ``P_k``, input
``ũ_k``): ``L[k] = K`` and ``P[k+1]`` are exactly what ``step(x̃_k, P_k, ũ_k, z)`` applies (one shared function).
``error_model`` reports the sigma-point spread and ``Σ|w_i|`` (README.md has the derivation).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from safeguard_core.contract.checks import (
    as_array,
    as_covariance,
    as_positive_scalar,
    check_covariance,
    check_filter_noise,
    is_number,
)
from safeguard_core.contract.errors import InputError, SafeguardError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import Dynamics, ErrorModel, Estimator, Reference, Sensor
from safeguard_core.planning.runtime import RuntimeFilter

__all__ = ["UKF", "RuntimeUKF", "merwe_weights", "symmetric_sqrt"]


def _mT(a: np.ndarray) -> np.ndarray:
    return np.swapaxes(a, -1, -2)


def symmetric_sqrt(M: np.ndarray) -> np.ndarray:
    """The symmetric PSD square root ``U = V diag(√max(w, 0)) Vᵀ`` of symmetric ``M (..., n, n)`` (batched
    ``eigh``): ``UᵀU = U² = M`` for PSD ``M``, also when ``M`` is singular; negative rounding-level eigenvalues
    are clipped to 0. Only the lower triangle of ``M`` is read (``eigh``). A matrix with a NaN or infinity (a
    diverged rollout) gets a NaN root instead of stopping the whole batch (``eigh`` raises on any such entry)."""
    M = np.asarray(M, dtype=float)
    bad = ~np.isfinite(M).all(axis=(-2, -1))
    if bad.any():
        M = np.where(bad[..., None, None], 0.0, M)
    w, V = np.linalg.eigh(M)
    U = (V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]) @ _mT(V)
    return np.where(bad[..., None, None], np.nan, U) if bad.any() else U


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Van der Merwe's scaled weights ``(w_m, w_c, n+λ)`` for ``2n+1`` points, ``λ = α²(n+κ) − n``:
    ``w_0 = λ/(n+λ)``, ``w^c_0 = w_0 + 1 − α² + β``, ``w_i = w^c_i = 1/(2(n+λ))``; ``Σ w_m = 1``."""
    lam = alpha * alpha * (n + kappa) - n
    c = n + lam
    wm = np.full(2 * n + 1, 0.5 / c)
    wc = wm.copy()
    wm[0] = lam / c
    wc[0] = lam / c + (1.0 - alpha * alpha + beta)
    return wm, wc, c


def _finite_scalar(name: str, value: Any) -> float:
    if not is_number(value) and not (isinstance(value, np.ndarray) and value.shape == ()):
        raise InputError(f"{name}: expected a finite number, got {value!r}")
    return float(as_array(name, value, ()))


class UKF(Estimator):
    """Unscented Kalman filter (Merwe scaled sigma points ``α, β, κ``) with ``R̂`` over-bounding the bias
    (``m``-sigma, at the predicted mean); ``P0`` is the initial covariance (PSD, may be singular)."""

    def __init__(
        self,
        P0: Any = (1e-4, 1e-4, 1e-5, 0.0),
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 0.0,
        *,
        dynamics: Dynamics,
        sensor: Sensor,
        m: float = 3.0,
    ) -> None:
        if dynamics is None or sensor is None:
            raise InputError("ukf: needs the dynamics and sensor components (dependencies dynamics=, sensor=)")
        self.dynamics = dynamics
        self.sensor = sensor
        self.m = as_positive_scalar("m", m)
        self.n_x = n = int(dynamics.n_x)
        self.n_z = int(sensor.n_z)
        check_filter_noise(sensor)
        self.alpha = as_positive_scalar("alpha", alpha)
        self.beta = _finite_scalar("beta", beta)
        self.kappa = _finite_scalar("kappa", kappa)
        if not n + self.kappa > 0:  # n + λ = α²(n + κ) scales the covariance the points spread
            raise InputError(
                f"kappa: expected n_x + kappa > 0 (the sigma points spread (n+λ)P with n+λ = "
                f"alpha²·(n_x + kappa)), got kappa = {self.kappa:g} with n_x = {n}"
            )
        c = self.alpha * self.alpha * (n + self.kappa)  # n + λ; 0 when α² underflows (merwe_weights divides by it)
        # filterpy forms λ = α²(n + κ) − n and then divides by n + λ: for a tiny α that sum is lost to rounding
        # (α = 1e-150: λ = −n exactly, a division by zero), so the spread must survive it
        kept = n + (c - n)
        if not (c > 0 and kept > 0 and abs(kept - c) <= 1e-6 * c):
            raise InputError(
                f"alpha, kappa: expected a sigma-point spread n + λ = alpha²·(n_x + kappa) that survives rounding in "
                f"double precision (it is {c:.3g}, computed as {kept:.3g}; alpha >= about 1e-5), got alpha = "
                f"{self.alpha:g}"
            )
        self.wm, self.wc, self.c = merwe_weights(n, self.alpha, self.beta, self.kappa) if c > 0 else (None, None, c)
        if not (self.c > 0 and np.all(np.isfinite(self.wm)) and np.all(np.isfinite(self.wc))):
            raise InputError(
                f"alpha, kappa: the sigma-point weights are not finite (alpha = {self.alpha:g}, "
                f"kappa = {self.kappa:g}, n + λ = {self.c:g})"
            )
        self.lam = self.c - n
        self.weight = float(np.sum(np.abs(self.wm)))  # Σ|w_i| >= Σ w_i = 1 (ErrorModel.weight)
        self.P0 = np.array(as_covariance("P0", P0, n))  # own copy, validated once
        self.P0.setflags(write=False)
        self._valid_P0: set[tuple[tuple[int, ...], bytes]] = set()
        self.Q = np.asarray(dynamics.Q, dtype=float)

    def __repr__(self) -> str:
        return (
            f"UKF(alpha={self.alpha:g}, beta={self.beta:g}, kappa={self.kappa:g}, m={self.m}, "
            f"dynamics={self.dynamics!r}, sensor={self.sensor!r})"
        )

    # -- the shared recursion ---------------------------------------------------------------------
    def _points(self, center: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sigma points ``(..., 2n+1, n)`` about ``center (..., n)`` and their offsets ``s (..., 2n+1, n)``:
        ``s_0 = 0``, ``s_{1..n} = U``, ``s_{n+1..2n} = −U`` (rows of the symmetric root of ``(n+λ)P``)."""
        U = symmetric_sqrt(self.c * P)
        n = self.n_x
        s = np.zeros(U.shape[:-2] + (2 * n + 1, n))
        s[..., 1 : n + 1, :] = U
        s[..., n + 1 :, :] = -U
        return center[..., None, :] + s, s

    def _predict(self, x: np.ndarray, P: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Steps 1-2: ``(x̄, P̄)`` from ``x (..., n)``, ``P (..., n, n)``, ``u (..., n_u)``."""
        dyn = self.dynamics
        chi, _ = self._points(x, P)
        Y = np.asarray(dyn.step(chi, u[..., None, :]), dtype=float)
        x_bar = Y[..., 0, :] + np.einsum("i,...ij->...j", self.wm, dyn.difference(Y, Y[..., :1, :]))
        d = dyn.difference(Y, x_bar[..., None, :])
        P_bar = _mT(d * self.wc[:, None]) @ d + self.Q
        return x_bar, 0.5 * (P_bar + _mT(P_bar))

    def _filter(
        self, x: np.ndarray, P: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The whole step but the measurement: ``(x̄, ẑ, K, P⁺, P̄)``; ``x̂⁺ = x̄ + K (z ⊖ ẑ)``."""
        sen = self.sensor
        x_bar, P_bar = self._predict(x, P, u)
        chi, _ = self._points(x_bar, P_bar)  # redrawn about the prediction (filterpy >= 2.0)
        Z = np.asarray(sen.h(chi), dtype=float)
        z_hat = Z[..., 0, :] + np.einsum("i,...ij->...j", self.wm, sen.difference(Z, Z[..., :1, :]))
        dz = sen.difference(Z, z_hat[..., None, :])
        dx = self.dynamics.difference(chi, x_bar[..., None, :])
        dzw = dz * self.wc[:, None]
        S = _mT(dzw) @ dz + sen.overbounded_R(x_bar, self.m)
        Pxz = _mT(dx) @ dzw
        try:
            K = _mT(np.linalg.solve(S, _mT(Pxz)))  # S symmetric: K = Pxz S⁻¹
        except np.linalg.LinAlgError:
            raise SafeguardError("ukf: the innovation covariance P_zz + R̂ is singular") from None
        P_new = P_bar - K @ S @ _mT(K)
        return x_bar, z_hat, K, 0.5 * (P_new + _mT(P_new)), P_bar

    # -- runtime ----------------------------------------------------------------------------------
    def step(self, x_hat: np.ndarray, P: np.ndarray, u: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One predict + correct, batched: ``x̂ (..., n_x), P (..., n_x, n_x), u (..., n_u), z (..., n_z)``."""
        x_hat = np.asarray(x_hat, dtype=float)
        P = np.asarray(P, dtype=float)
        u = np.asarray(u, dtype=float)
        z = np.asarray(z, dtype=float)
        batch = np.broadcast_shapes(x_hat.shape[:-1], P.shape[:-2], u.shape[:-1], z.shape[:-1])
        x_hat = np.broadcast_to(x_hat, batch + x_hat.shape[-1:])
        P = np.broadcast_to(P, batch + P.shape[-2:])
        x_bar, z_hat, K, P_new, _ = self._filter(x_hat, P, u)
        innov = self.sensor.difference(z, z_hat)
        return x_bar + np.einsum("...ij,...j->...i", K, innov), P_new

    # -- analysis ---------------------------------------------------------------------------------
    def _checked_P0(self, P0: Any, batch: tuple[int, ...]) -> np.ndarray:
        if P0 is self.P0:
            return P0
        P0 = np.asarray(P0, dtype=float)
        n = self.n_x
        if P0.ndim < 2 or P0.shape[-2:] != (n, n):
            raise InputError(f"P0: expected shape ({n}, {n}) or (..., {n}, {n}), got shape {P0.shape}")
        try:
            np.broadcast_shapes(P0.shape[:-2], batch)
        except ValueError:
            raise InputError(f"P0: batch shape {P0.shape[:-2]} does not broadcast to the reference's {batch}") from None
        key = (P0.shape, P0.tobytes())
        if key not in self._valid_P0:  # Algorithm 1 analyses every candidate of a segment from the same P0
            check_covariance("P0", P0)
            if len(self._valid_P0) >= 64:
                self._valid_P0.clear()
            self._valid_P0.add(key)
        return P0

    def gains(self, reference: Reference, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``L (..., N, n_x, n_z)`` (``L[k]`` used at step ``k+1``) and ``P (..., N+1, n_x, n_x)``, ``P[0] = P0``.

        The runtime recursion along the reference: at step ``k`` the sigma points are spread about ``x̃_k`` with
        covariance ``P_k`` and pushed through ``f(·, ũ_k)``, redrawn about the prediction and pushed through ``h``;
        ``R̂`` at the predicted mean. Batched over candidates, a loop over time only."""
        xr, ur = np.asarray(reference.x, dtype=float), np.asarray(reference.u, dtype=float)
        batch, N = reference.batch_shape, reference.n_steps
        n, nz = self.n_x, self.n_z
        P0 = self._checked_P0(P0, batch)
        L = np.empty(batch + (N, n, nz))
        Ps = np.empty(batch + (N + 1, n, n))
        P = np.broadcast_to(P0, batch + (n, n))
        Ps[..., 0, :, :] = P
        bar_var = np.empty(batch + (N, n))  # diag P̄_k, which error_model needs next: kept, not recomputed
        for k in range(N):
            _, _, K, P, P_bar = self._filter(xr[..., k, :], P, ur[..., k, :])
            L[..., k, :, :] = K
            Ps[..., k + 1, :, :] = P
            bar_var[..., k, :] = np.diagonal(P_bar, axis1=-2, axis2=-1)
        self._last_gains = (Ps, bar_var)  # read by error_model when it is handed this very P (reach does)
        return L, Ps

    def error_model(self, reference: Reference, L: np.ndarray, P: np.ndarray) -> ErrorModel:
        """Kalman-form error dynamics with the sigma points' spreads and ``Σ|w_i|``.

        ``spread[k] = √((n+λ)·diag P_k)`` bounds every offset of the points about ``x̃_k`` (rows of a root ``U`` of
        ``(n+λ)P_k``: ``Σ_i U_ij² = (n+λ)P_jj`` bounds ``max_i |U_ij|`` for any square root);
        ``measurement_spread[k] = √((n+λ)·diag P̄_k)`` those redrawn about the prediction for the update (filterpy
        2's UKF redraws). ``diag P̄_k`` is the one ``gains`` kept when ``P`` is the array it returned, else recomputed
        along the reference for all steps at once. ``weight = Σ|w_i|``
        (1 for the default ``α = 1, κ = 0``)."""
        batch, N, n = reference.batch_shape, reference.n_steps, self.n_x
        last = getattr(self, "_last_gains", None)
        P_in = P
        P = np.asarray(P, dtype=float)
        Pk = np.broadcast_to(P[..., :N, :, :], batch + (N, n, n))
        if last is not None and last[0] is P_in and last[1].shape == batch + (N, n):
            bar_var = last[1]  # this P is what gains just returned: its P̄ diagonals are known
        else:
            xr, ur = np.asarray(reference.x, dtype=float), np.asarray(reference.u, dtype=float)
            bar_var = np.diagonal(self._predict(xr[..., :N, :], Pk, ur)[1], axis1=-2, axis2=-1)

        def radius(var: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(np.sqrt(self.c * np.clip(var, 0.0, None)))

        return ErrorModel(
            spread=radius(np.diagonal(Pk, axis1=-2, axis2=-1)), measurement_spread=radius(bar_var), weight=self.weight
        )


class RuntimeUKF(RuntimeFilter):
    """One robot, one step per call: ``RuntimeUKF(ukf, x0, P0).update(u, z) -> x̂``
    (``safeguard_core.planning.runtime.RuntimeFilter``)."""

    def __init__(self, ukf: UKF, x0: Any, P0: Any | None = None) -> None:
        super().__init__(ukf, x0, P0, n_u=ukf.dynamics.n_u, n_z=ukf.n_z)
        self.ukf = ukf


@hookimpl
def safeguard_register_estimators(register) -> None:
    """Register the unscented Kalman filter."""
    register("ukf", UKF)
