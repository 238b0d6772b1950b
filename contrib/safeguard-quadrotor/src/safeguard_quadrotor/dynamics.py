"""The ``quadrotor`` dynamics: a small quadrotor with its attitude loop, 10 states, as a safeguard-core plugin.

State ``x = [px, py, pz, vx, vy, vz, φ, θ, ψ, T]`` (world frame, z up; roll, pitch, yaw in rad, ZYX Euler angles;
``T`` the mass-normalised collective thrust in m/s²). Input ``u = [T_cmd, φ_cmd, θ_cmd, ψ_cmd]``: collective
thrust and attitude commands to the on-board attitude controller, modelled — as in the MPC model of Kamel et al.,
"Model Predictive Control for Trajectory Tracking of Unmanned Aerial Vehicles Using Robot Operating System"
(ROS: The Complete Reference, Vol. 2, Springer 2017), Sec. 3 — as first-order lags with time constants
``tau_attitude`` (roll, pitch), ``tau_yaw`` and ``tau_thrust`` (the motors). One step of ``dt`` holds the
acceleration ``a(x) = T·R(φ, θ, ψ) e₃ − g e₃`` (``R e₃ = [cψ sθ cφ + sψ sφ, sψ sθ cφ − cψ sφ, cθ cφ]``)::

    p⁺ = p + dt v + ½ dt² a(x)      v⁺ = v + dt a(x)
    φ⁺ = α φ + (1 − α) φ_cmd, …     (α = exp(−dt / τ): the lags discretised exactly)

Physical constants: a Crazyflie 2.x (Bitcraze): mass 0.027 kg and thrust-to-weight ratio 2.25 (the ``cf2x``
model of gym-pybullet-drones / safe-control-gym, ``cf2x.urdf``), tilt limit 20° and horizontal speed limit
1 m/s (the Crazyflie firmware's PID position controller, ``rLimit``/``pLimit`` and ``xyVelMax``). The mass only
enters through ``thrust_limit`` (``T`` is mass-normalised): ``T ≤ 2.25 g``.

Trajectory parameters (like RTD's quadrotor planner, Kousik et al. 2019): a desired 3-D velocity for a segment
of fixed duration. The reference acceleration follows ``a_k = a₀ h₀₀(k/K) + c·s(1 − s)`` — the state's own
acceleration at the start blended smoothly into a bell-shaped profile that reaches the desired velocity with
zero acceleration at the end of the segment (so consecutive segments join with continuous acceleration). The
attitude and thrust that produce ``a_{k+1}`` are found exactly (thrust vector ``a + g e₃``), and the commands
invert the lags (dead-beat), so every reference state follows ``step`` exactly. The fail-safe brakes to hover
along the same profile (target velocity 0) and ends with a two-step exact stop, so it ends at rest even when
the limits clipped the profile: at hover (``v = 0``, ``φ = θ = 0``, ``T = g``) the hover command holds it still.

Linearisation error: only ``a(x)`` is nonlinear (in ``φ, θ, ψ, T``); ``remainder_bound`` is its second-order
Lagrange remainder with every Hessian entry bounded over the box by interval maxima of ``|cos|`` and ``|sin|``
(``contrib/safeguard-quadrotor/README.md`` derives it), and ``remainder_kernel`` is the same bound compiled.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from safeguard_core.contract.checks import as_array, as_covariance, as_positive_scalar
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import Dynamics

__all__ = ["Quadrotor", "GRAVITY", "CRAZYFLIE"]

GRAVITY = 9.81
#: Crazyflie 2.x constants (see the module docstring for sources).
CRAZYFLIE = {"mass_kg": 0.027, "thrust_to_weight": 2.25, "tilt_limit_deg": 20.0, "xy_speed_limit": 1.0}
MAX_STEPS = 10_000
N_X, N_U = 10, 4
PX, PY, PZ, VX, VY, VZ, ROLL, PITCH, YAW, THRUST = range(10)


def _max_abs_cos_sin(a, d):
    """``(max |cos t|, max |sin t|)`` over ``t ∈ [a − d, a + d]`` (numpy arrays or numba scalars): ``|cos|``
    falls off with the distance ``ρ ∈ [0, π/2]`` of ``t`` to the nearest multiple of π; ``|sin|`` with the
    distance ``π/2 − ρ`` to the nearest ``π/2 + kπ``. ``ρ = atan2(|sin a|, |cos a|)``, not ``|a − π rint(a/π)|``:
    ``sin``/``cos`` reduce their argument exactly, a float multiple of π does not (at ``|a| = 1e10`` that is off
    by 3e-7, beyond 1e16 by more than π/2, and the maxima would fall below the true values)."""
    rho = np.arctan2(np.abs(np.sin(a)), np.abs(np.cos(a)))
    # + 4e-16 (two ulps at 1) rounds outward: sin, cos and atan2 are each off by up to an ulp
    return (
        np.minimum(np.cos(np.maximum(rho - d, 0.0)) + 4e-16, 1.0),
        np.minimum(np.cos(np.maximum(np.pi / 2 - rho - d, 0.0)) + 4e-16, 1.0),
    )


def _accel_remainder(phi, th, psi, T, dphi, dth, dpsi, dT):
    """Sound bound on ``|a_i(y + δ) − a_i(y) − ∇a_i δ|`` (``i = x, y, z``) over ``|δ| <= (dφ, dθ, dψ, dT)``.

    ``a = T r(φ, θ, ψ)`` with ``r`` a sum of five products of one ``cos``/``sin`` per angle. For a product term
    ``t`` the Lagrange remainder ``½ δᵀ H(ξ) δ`` is bounded entrywise: ``|∂²(T t)/∂α²| <= T̄ Π m``,
    ``|∂²(T t)/∂α∂β| <= T̄ f_α f_β m_γ``, ``|∂²(T t)/∂T∂α| <= f_α Π_{β≠α} m_β`` and ``∂²/∂T² = 0``, where ``m`` is
    the interval maximum of the factor's absolute value, ``f`` that of its derivative (``cos ↔ sin``; 0 for an
    angle the term does not contain) and ``T̄ = |T| + dT``. Works elementwise on arrays and on numba scalars.
    """
    Cf, Sf = _max_abs_cos_sin(phi, dphi)
    Ct, St = _max_abs_cos_sin(th, dth)
    Cp, Sp = _max_abs_cos_sin(psi, dpsi)
    Tb = np.abs(T) + dT

    # Each term: (m_φ, f_φ, m_θ, f_θ, m_ψ, f_ψ); an absent angle has m = 1, f = 0 and no second derivative.
    def term(mf, ff, sf, mt, ft, st, mp, fp, sp):
        # s_α: bound of the second derivative's factor in α alone (= m_α, or 0 if the angle is absent)
        q = (
            sf * mt * mp * dphi * dphi
            + st * mf * mp * dth * dth
            + sp * mf * mt * dpsi * dpsi
            + 2.0 * (ff * ft * mp * dphi * dth + ff * fp * mt * dphi * dpsi + ft * fp * mf * dth * dpsi)
        )
        lin = (ff * mt * mp * dphi + ft * mf * mp * dth + fp * mf * mt * dpsi) * dT
        return 0.5 * Tb * q + lin

    # r_x = cψ sθ cφ + sψ sφ
    rx = term(Cf, Sf, Cf, St, Ct, St, Cp, Sp, Cp) + term(Sf, Cf, Sf, 1.0, 0.0, 0.0, Sp, Cp, Sp)
    # r_y = sψ sθ cφ − cψ sφ
    ry = term(Cf, Sf, Cf, St, Ct, St, Sp, Cp, Sp) + term(Sf, Cf, Sf, 1.0, 0.0, 0.0, Cp, Sp, Cp)
    # r_z = cθ cφ
    rz = term(Cf, Sf, Cf, Ct, St, Ct, 1.0, 0.0, 0.0)
    return rx, ry, rz


@functools.lru_cache(maxsize=1)
def _compiled_remainder():
    """:meth:`Quadrotor.remainder_bound` compiled for reach's loop (``params = [dt]``): the same formulas."""
    from numba import njit
    from numba.extending import register_jitable
    from safeguard_core.analysis.kernels import REMAINDER_SIGNATURE

    # the very functions remainder_bound calls on arrays, made callable from compiled code as well
    register_jitable(_max_abs_cos_sin)
    core = register_jitable(_accel_remainder)

    @njit(REMAINDER_SIGNATURE, cache=True)
    def quadrotor_remainder(x, u, dx, du, params, out):  # noqa: ARG001 (a(x) does not depend on u)
        dt = params[0]
        hv, hp = dt, 0.5 * dt * dt
        for i in range(x.shape[0]):
            for r in range(2):
                rx, ry, rz = core(
                    x[i, 6],
                    x[i, 7],
                    x[i, 8],
                    x[i, 9],
                    abs(dx[i, r, 6]),
                    abs(dx[i, r, 7]),
                    abs(dx[i, r, 8]),
                    abs(dx[i, r, 9]),
                )
                out[i, r, 0] = hp * rx
                out[i, r, 1] = hp * ry
                out[i, r, 2] = hp * rz
                out[i, r, 3] = hv * rx
                out[i, r, 4] = hv * ry
                out[i, r, 5] = hv * rz
                for j in range(6, 10):
                    out[i, r, j] = 0.0

    return quadrotor_remainder


def _int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= MAX_STEPS:
        raise InputError(f"{name}: expected an integer in [{low}, {MAX_STEPS}], got {value!r}")
    return int(value)


def _hermite_weights(K: int) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Acceleration profile basis on ``k = 0..K``: ``h₀₀(s) = (1−s)²(1+2s)`` (1 → 0, flat at both ends) and
    the bell ``s(1−s)`` (0 at both ends); and their sums over ``k < K`` (what the velocity change integrates)."""
    s = np.arange(K + 1) / K
    h = (1.0 - s) ** 2 * (1.0 + 2.0 * s)
    bell = s * (1.0 - s)
    return h, bell, float(h[:-1].sum()), float(bell[:-1].sum())


#: The longest step the model is used with: the tracking loop runs once per step, and far beyond the lags' time
#: constants the linearized closed loop is ill-conditioned (measured on the scenario: 2 s works, 5 s diverges).
MAX_DT = 1.0


class Quadrotor(Dynamics):
    """A Crazyflie-class quadrotor with a first-order attitude and thrust loop; segments track a desired 3-D
    velocity, the fail-safe brakes to hover."""

    n_x = N_X
    n_u = N_U
    n_params = 3
    position_dims = (0, 1, 2)
    angle_dims = (ROLL, PITCH, YAW)
    param_names = ("vx", "vy", "vz")
    state_names = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "thrust")
    input_names = ("thrust_cmd", "roll_cmd", "pitch_cmd", "yaw_cmd")
    remainder_dims = (ROLL, PITCH, YAW, THRUST)  # a(x) reads only the attitude and thrust intervals ...
    remainder_uses_du = False  # ... and f is affine in u
    #: What the uncertainty sweep scales (``Scenario.scaled_uncertainty``): the motion-noise covariance.
    uncertainty = {"motion_noise": "Q"}

    def __init__(
        self,
        dt: float = 0.1,
        segment_steps: int = 15,
        fail_safe_steps: int = 20,
        speed_limits: Any = (1.0, 1.0, 0.5),
        tilt_limit_deg: float = CRAZYFLIE["tilt_limit_deg"],
        thrust_to_weight: float = CRAZYFLIE["thrust_to_weight"],
        vertical_accel_limit: float = 3.0,
        tau_attitude: float = 0.15,
        tau_yaw: float = 0.3,
        tau_thrust: float = 0.08,
        Q: Any = (1e-6, 1e-6, 1e-6, 5e-5, 5e-5, 5e-5, 2e-6, 2e-6, 2e-6, 2e-4),
    ) -> None:
        self.dt = as_positive_scalar("dt", dt)
        if not self.dt <= MAX_DT:
            raise InputError(
                f"dt: expected a step of at most {MAX_DT:g} s (one step holds the command while the attitude and "
                f"thrust lags, tau {tau_attitude:g}/{tau_yaw:g}/{tau_thrust:g} s, settle; at 5 s the linearized loop's "
                f"sets diverge, at 30 s the tracking LQR has no solution), got {dt!r}"
            )
        # the profile needs K >= 2 steps: for K = 1 the bell s(1 - s) vanishes on every step it acts on (0/0)
        self.segment_steps = _int("segment_steps", segment_steps, 2)
        self.fail_safe_steps = _int("fail_safe_steps", fail_safe_steps, 4)  # K + the two-step exact stop
        lim = as_array("speed_limits", speed_limits)
        if lim.shape != (3,) or not np.all(np.isfinite(lim)) or np.any(lim <= 0):
            raise InputError(
                f"speed_limits: expected 3 positive numbers (|vx|, |vy|, |vz| limits in m/s), got "
                f"{lim.tolist() if lim.size < 10 else lim.shape}"
            )
        self.param_low, self.param_high = -lim, lim.copy()
        tilt = as_positive_scalar("tilt_limit_deg", tilt_limit_deg)
        if not tilt < 60.0:
            raise InputError(f"tilt_limit_deg: expected a tilt limit in (0, 60) degrees, got {tilt_limit_deg!r}")
        self.tilt_limit = math.radians(tilt)
        self.thrust_to_weight = as_positive_scalar("thrust_to_weight", thrust_to_weight)
        if not self.thrust_to_weight > 1.0:
            raise InputError(
                f"thrust_to_weight: expected more than 1 (it must be able to hover), got {thrust_to_weight!r}"
            )
        self.thrust_limit = self.thrust_to_weight * GRAVITY
        az = as_positive_scalar("vertical_accel_limit", vertical_accel_limit)
        # the thrust vector of the steepest, strongest commanded acceleration must stay within the thrust limit
        if not (GRAVITY + az) / math.cos(self.tilt_limit) <= self.thrust_limit or not az < GRAVITY:
            raise InputError(
                f"vertical_accel_limit: expected at most {self.thrust_limit * math.cos(self.tilt_limit) - GRAVITY:.3g} "
                f"m/s^2 (thrust limit {self.thrust_to_weight:g} g at {tilt:g} deg tilt) and below g, "
                f"got {vertical_accel_limit!r}"
            )
        self.vertical_accel_limit = az
        needed = self.braking_steps()
        if self.fail_safe_steps < needed:
            raise InputError(
                f"fail_safe_steps: expected at least {needed} to brake from the speed limits "
                f"{self.param_high.tolist()} m/s within the {tilt:g} deg tilt and {az:g} m/s^2 vertical limits "
                f"(dt = {self.dt:g}), got {self.fail_safe_steps}"
            )
        self.tau_attitude = as_positive_scalar("tau_attitude", tau_attitude)
        self.tau_yaw = as_positive_scalar("tau_yaw", tau_yaw)
        self.tau_thrust = as_positive_scalar("tau_thrust", tau_thrust)
        self.Q = as_covariance("Q", Q, N_X)
        dt = self.dt
        self._alpha = np.array(
            [
                math.exp(-dt / self.tau_thrust),
                math.exp(-dt / self.tau_attitude),
                math.exp(-dt / self.tau_attitude),
                math.exp(-dt / self.tau_yaw),
            ]
        )
        # lag state order [T, φ, θ, ψ] <- input order [T_cmd, φ_cmd, θ_cmd, ψ_cmd]
        self._lag_idx = [THRUST, ROLL, PITCH, YAW]
        self._profiles = {}

    def braking_steps(self) -> int:
        """Fewest fail-safe steps whose braking profile stops the fastest commanded velocity (a segment ends at it
        with zero acceleration) without clipping: the bell's peak ``c/4`` per axis, horizontally within the tilt
        cone left by the vertical braking, vertically within ``vertical_accel_limit``. Shorter tails would be
        clipped and end with a large exact-stop jump that breaks the tilt and thrust limits."""
        vh, vz = float(np.hypot(self.param_high[0], self.param_high[1])), float(self.param_high[2])
        for F in range(4, MAX_STEPS + 1):
            _, bell, _, bsum = _hermite_weights(F - 2)
            peak = float(bell.max()) / (bsum * self.dt)  # peak acceleration per m/s of velocity change
            az = vz * peak
            if az <= self.vertical_accel_limit and vh * peak <= (GRAVITY - az) * math.tan(self.tilt_limit):
                return F
        return MAX_STEPS + 1

    def __repr__(self) -> str:
        return (
            f"Quadrotor(dt={self.dt}, segment_steps={self.segment_steps}, fail_safe_steps={self.fail_safe_steps}, "
            f"speed_limits={self.param_high.tolist()}, tilt_limit_deg={math.degrees(self.tilt_limit):g})"
        )

    @property
    def remainder_kernel(self):
        """``(compiled remainder bound, [dt])`` for reach's compiled loop (see ``Dynamics.remainder_kernel``)."""
        return _compiled_remainder(), np.array([self.dt])

    def hover(self, position: Any, yaw: float = 0.0) -> np.ndarray:
        """The state at rest (hovering) at ``position (..., 3)`` with heading ``yaw``."""
        p = np.asarray(position, dtype=float)
        x = np.zeros(p.shape[:-1] + (N_X,))
        x[..., :3] = p
        x[..., YAW] = yaw
        x[..., THRUST] = GRAVITY
        return x

    # -- model ------------------------------------------------------------------------------------
    @staticmethod
    def acceleration(x: np.ndarray) -> np.ndarray:
        """``a(x) = T R(φ, θ, ψ) e₃ − g e₃``: ``(..., n_x) -> (..., 3)``."""
        x = np.asarray(x, dtype=float)
        cf, sf = np.cos(x[..., ROLL]), np.sin(x[..., ROLL])
        ct, st = np.cos(x[..., PITCH]), np.sin(x[..., PITCH])
        cp, sp = np.cos(x[..., YAW]), np.sin(x[..., YAW])
        T = x[..., THRUST]
        return np.stack([T * (cp * st * cf + sp * sf), T * (sp * st * cf - cp * sf), T * (ct * cf) - GRAVITY], axis=-1)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x, u)``, batched over leading dimensions."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        dt = self.dt
        a = self.acceleration(x)
        out = np.empty(batch + (N_X,))
        out[..., 0:3] = x[..., 0:3] + dt * x[..., 3:6] + (0.5 * dt * dt) * a
        out[..., 3:6] = x[..., 3:6] + dt * a
        al = self._alpha
        out[..., self._lag_idx] = al * x[..., self._lag_idx] + (1.0 - al) * u
        return out

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Analytic ``A = ∂f/∂x`` and ``B = ∂f/∂u`` at ``(x, u)``."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        x = np.broadcast_to(x, batch + (N_X,))
        cf, sf = np.cos(x[..., ROLL]), np.sin(x[..., ROLL])
        ct, st = np.cos(x[..., PITCH]), np.sin(x[..., PITCH])
        cp, sp = np.cos(x[..., YAW]), np.sin(x[..., YAW])
        T = x[..., THRUST]
        # ∂a/∂(φ, θ, ψ, T): (..., 3, 4)
        J = np.empty(batch + (3, 4))
        J[..., 0, 0] = T * (-cp * st * sf + sp * cf)
        J[..., 1, 0] = T * (-sp * st * sf - cp * cf)
        J[..., 2, 0] = T * (-ct * sf)
        J[..., 0, 1] = T * (cp * ct * cf)
        J[..., 1, 1] = T * (sp * ct * cf)
        J[..., 2, 1] = T * (-st * cf)
        J[..., 0, 2] = T * (-sp * st * cf + cp * sf)
        J[..., 1, 2] = T * (cp * st * cf + sp * sf)
        J[..., 2, 2] = 0.0
        J[..., 0, 3] = cp * st * cf + sp * sf
        J[..., 1, 3] = sp * st * cf - cp * sf
        J[..., 2, 3] = ct * cf
        dt = self.dt
        A = np.zeros(batch + (N_X, N_X))
        idx = np.arange(N_X)
        A[..., idx, idx] = 1.0
        for i in range(3):
            A[..., i, 3 + i] = dt
        A[..., 0:3, 6:10] = (0.5 * dt * dt) * J
        A[..., 3:6, 6:10] = dt * J
        B = np.zeros(batch + (N_X, N_U))
        for j, (row, al) in enumerate(zip(self._lag_idx, self._alpha)):
            A[..., row, row] = al
            B[..., row, j] = 1.0 - al
        return A, B

    # -- intra-step motion ------------------------------------------------------------------------
    #: :meth:`chord_deviation` reads the roll, pitch and thrust intervals (``|a|`` does not depend on the yaw).
    chord_deviation_dims = (ROLL, PITCH, THRUST)

    def intra_step(self, x: np.ndarray, u: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Positions ``(..., S, 3)`` at fractions ``s`` of the step: the step holds ``a(x)``, so
        ``p(s) = p + s·dt·v + ½ (s·dt)² a(x)`` (the parabola whose end is ``step``'s position)."""
        x = np.asarray(x, dtype=float)
        s = np.asarray(s, dtype=float)[:, None]
        a = self.acceleration(x)[..., None, :]
        t = s * self.dt
        out = x[..., None, 0:3] + t * x[..., None, 3:6] + (0.5 * t * t) * a
        return np.broadcast_to(out, np.broadcast_shapes(x.shape[:-1], np.shape(u)[:-1]) + out.shape[-2:])

    def chord_deviation(self, x: np.ndarray, u: np.ndarray, dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        """``dt²/8 · max |a|`` over the box: ``p(s) − chord(s) = −½ dt² s(1 − s) a``, largest at ``s = ½``. With
        ``r = R e₃`` a unit vector and ``r_z = cos φ cos θ``, ``|a|² = T² − 2 g T cos φ cos θ + g²`` is convex in
        ``T`` and linear in ``c = cos φ cos θ``: its maximum over the box is at a corner of ``[T] × [c]``, with
        ``[c]`` the product of the two cosines' interval ranges (rounded outward)."""
        x = np.asarray(x, dtype=float)
        dx = np.abs(np.asarray(dx, dtype=float))
        ranges = []
        for i in (ROLL, PITCH):
            a, d = x[..., i], dx[..., i]
            rho = np.abs(np.arctan2(np.sin(a), np.cos(a)))  # distance to the nearest multiple of 2π
            hi = np.cos(np.maximum(rho - d, 0.0)) + 4e-16
            lo = np.where(rho + d >= np.pi, -1.0, np.cos(np.minimum(rho + d, np.pi))) - 4e-16
            ranges.append((lo, hi))
        (l1, h1), (l2, h2) = ranges
        prods = np.stack([l1 * l2, l1 * h2, h1 * l2, h1 * h2])
        c_lo, c_hi = prods.min(axis=0), prods.max(axis=0)
        T, dT = x[..., THRUST], dx[..., THRUST]
        g = GRAVITY
        worst = np.zeros(np.broadcast_shapes(T.shape, dT.shape, c_lo.shape))
        for t in (T - dT, T + dT):
            for c in (c_lo, c_hi):
                np.maximum(worst, t * t + g * g - 2.0 * g * t * c, out=worst)
        bound = (self.dt * self.dt / 8.0) * np.sqrt(worst) * (1.0 + 1e-12)
        return np.broadcast_to(bound, np.broadcast_shapes(bound.shape, np.shape(u)[:-1]))

    def remainder_bound(self, x: np.ndarray, u: np.ndarray, dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        """Sound bound on ``|f(x+δx, u+δu) − f(x,u) − A δx − B δu|`` over ``|δx| <= dx``: ``½ dt²`` (position
        rows) and ``dt`` (velocity rows) times the remainder of ``a(x)`` (``_accel_remainder``); 0 elsewhere."""
        x = np.asarray(x, dtype=float)
        dx = np.abs(np.asarray(dx, dtype=float))
        batch = np.broadcast_shapes(x.shape[:-1], dx.shape[:-1], np.shape(u)[:-1], np.shape(du)[:-1])
        rx, ry, rz = _accel_remainder(
            x[..., ROLL],
            x[..., PITCH],
            x[..., YAW],
            x[..., THRUST],
            dx[..., ROLL],
            dx[..., PITCH],
            dx[..., YAW],
            dx[..., THRUST],
        )
        dt = self.dt
        out = np.zeros(batch + (N_X,))
        r = np.stack(np.broadcast_arrays(rx, ry, rz), axis=-1)
        out[..., 0:3] = (0.5 * dt * dt) * r
        out[..., 3:6] = dt * r
        return out

    # -- references ---------------------------------------------------------------------------------
    def _limit(self, a: np.ndarray) -> np.ndarray:
        """Clip accelerations ``(..., 3)`` to the vertical limit and the tilt cone of the thrust vector."""
        a = a.copy()
        a[..., 2] = np.clip(a[..., 2], -self.vertical_accel_limit, self.vertical_accel_limit)
        h = np.hypot(a[..., 0], a[..., 1])
        hmax = (GRAVITY + a[..., 2]) * math.tan(self.tilt_limit)
        scale = np.where(h > hmax, hmax / np.maximum(h, 1e-300), 1.0)
        a[..., :2] *= scale[..., None]
        return a

    def _command(self, x: np.ndarray, x_next_v: np.ndarray, a_next: np.ndarray, yaw_cmd: np.ndarray) -> np.ndarray:
        """The input at ``x`` whose next state has acceleration ``a_next`` (attitude from the thrust vector, lags
        inverted), holding the yaw command."""
        al = self._alpha
        psi_next = al[3] * x[..., YAW] + (1.0 - al[3]) * yaw_cmd
        t = a_next + np.array([0.0, 0.0, GRAVITY])
        T = np.sqrt(np.sum(t * t, axis=-1))
        c, s = np.cos(psi_next), np.sin(psi_next)
        tx = c * t[..., 0] + s * t[..., 1]  # R_z(−ψ) t
        ty = -s * t[..., 0] + c * t[..., 1]
        phi = np.arcsin(np.clip(-ty / T, -1.0, 1.0))
        theta = np.arctan2(tx, t[..., 2])
        u = np.empty(x.shape[:-1] + (N_U,))
        u[..., 0] = (T - al[0] * x[..., THRUST]) / (1.0 - al[0])
        u[..., 1] = (phi - al[1] * x[..., ROLL]) / (1.0 - al[1])
        u[..., 2] = (theta - al[2] * x[..., PITCH]) / (1.0 - al[2])
        u[..., 3] = yaw_cmd
        return u

    def _track(self, x0: np.ndarray, v_target: np.ndarray, steps: int, stop: bool) -> tuple[np.ndarray, np.ndarray]:
        """Roll the model along the acceleration profile toward ``v_target``; ``stop``: the last two steps are the
        exact stop (velocity to 0, then hover)."""
        K = steps - 2 if stop else steps
        if K not in self._profiles:
            self._profiles[K] = _hermite_weights(max(K, 1))
        h, bell, hsum, bsum = self._profiles[K]
        dt = self.dt
        a0 = self.acceleration(x0)
        c = ((v_target - x0[..., 3:6]) / dt - a0 * hsum) / bsum  # (..., 3): reaches v_target at k = K
        yaw_cmd = x0[..., YAW].copy()
        xs = np.empty(x0.shape[:-1] + (steps + 1, N_X))
        us = np.empty(x0.shape[:-1] + (steps, N_U))
        xs[..., 0, :] = x0
        x = x0
        for k in range(steps):
            v_next = x[..., 3:6] + dt * self.acceleration(x)
            if k < K:
                a_next = self._limit(a0 * h[k + 1] + c * bell[k + 1])
            elif k == K:
                a_next = -v_next / dt  # exact: the velocity after the next step is 0
            else:
                a_next = np.zeros_like(v_next)  # hover
            u = self._command(x, v_next, a_next, yaw_cmd)
            x = self.step(x, u)
            us[..., k, :] = u
            xs[..., k + 1, :] = x
        return xs, us

    def segment(self, x0: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference toward the desired velocity ``params (..., 3)`` for ``segment_steps`` steps."""
        x0 = np.asarray(x0, dtype=float)
        params = np.asarray(params, dtype=float)
        batch = np.broadcast_shapes(x0.shape[:-1], params.shape[:-1])
        x0 = np.broadcast_to(x0, batch + (N_X,))
        v = np.broadcast_to(np.clip(params, self.param_low, self.param_high), batch + (3,))
        return self._track(x0, v, self.segment_steps, stop=False)

    def fail_safe(self, x_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Brake to hover in ``fail_safe_steps`` steps (profile to rest, then the exact two-step stop)."""
        x_end = np.asarray(x_end, dtype=float)
        return self._track(x_end, np.zeros(x_end.shape[:-1] + (3,)), self.fail_safe_steps, stop=True)


@hookimpl
def safeguard_register_dynamics(register) -> None:
    """Register the quadrotor model."""
    register("quadrotor", Quadrotor)


@hookimpl
def safeguard_register_scenarios(register) -> None:
    """Register the ``quadrotor`` scenario (``scenarios/quadrotor.toml`` in this package)."""
    from importlib import resources

    register(
        "quadrotor",
        resources.files("safeguard_quadrotor").joinpath("scenarios", "quadrotor.toml"),
        "Quadrotor in a 3-D forest (safeguard-quadrotor)",
    )
    register(
        "quadrotor-crossing",
        resources.files("safeguard_quadrotor").joinpath("scenarios", "quadrotor-crossing.toml"),
        "Quadrotor in the 3-D forest with a second drone crossing its path (safeguard-quadrotor)",
    )
