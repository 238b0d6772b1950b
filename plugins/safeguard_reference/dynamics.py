"""The ``dubins`` rover: state ``[x, y, θ, v]``, input ``[ω, a]``, Euler step ``dt`` (paper Sec. VI).

``f(x, u) = [x + dt·v·cosθ, y + dt·v·sinθ, θ + dt·ω, v + dt·a]``. Only ``v·cosθ`` and ``v·sinθ`` are
nonlinear; ``remainder_bound`` bounds their second-order Lagrange remainder over a box (see docs/rover.md).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from safeguard_core.contract.checks import as_array, as_covariance, as_positive_scalar, check_last_dim
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import Dynamics

__all__ = ["Dubins"]

_EYE4 = np.eye(4).reshape(16)
#: Most steps a segment or the fail-safe tail may have (every reference and rollout is allocated at this length).
MAX_STEPS = 10_000


def _max_abs_cos_sin(th: np.ndarray, dth: np.ndarray) -> np.ndarray:
    """``[max |cos t|, max |sin t|]`` over ``t ∈ [θ − δ, θ + δ]`` (elementwise, stacked on a new last axis).

    ``|cos|`` falls off with the distance ``ρ ∈ [0, π/2]`` of ``t`` to the nearest multiple of π, so its maximum
    over the interval is ``cos(max(0, ρ(θ) − δ))``; for ``|sin|`` the distance to the nearest ``π/2 + kπ`` is
    ``π/2 − ρ(θ)``. One ``cos`` call for both."""
    rho = np.abs(th - np.pi * np.rint(th / np.pi))
    dist = np.stack([rho, np.pi / 2 - rho], axis=-1) - dth[..., None]
    np.maximum(dist, 0.0, out=dist)
    return np.cos(dist, out=dist)


@functools.lru_cache(maxsize=1)
def _compiled_remainder():
    """The compiled form of :meth:`Dubins.remainder_bound` for reach's loop kernel (compiled on first use, cached on
    disk): same formulas and operation order, a block of candidates' two boxes per call; ``params = [dt]``."""
    from numba import njit

    from safeguard_core.analysis.kernels import REMAINDER_SIGNATURE

    @njit(REMAINDER_SIGNATURE, cache=True)
    def dubins_remainder(x, u, dx, du, params, out):  # noqa: ARG001 (u, du: θ and v are affine in the input)
        dt = params[0]
        half = 0.5 * dt
        for i in range(x.shape[0]):
            th, v = x[i, 2], x[i, 3]
            rho = abs(th - np.pi * np.rint(th / np.pi))
            for r in range(2):
                dth, dv = abs(dx[i, r, 2]), abs(dx[i, r, 3])
                cmax = math.cos(max(rho - dth, 0.0))
                smax = math.cos(max(np.pi / 2 - rho - dth, 0.0))
                vbar = abs(v) + dv
                a = (half * vbar) * (dth * dth)
                b = (dt * dth) * dv
                out[i, r, 0] = a * cmax + b * smax
                out[i, r, 1] = a * smax + b * cmax
                out[i, r, 2] = 0.0
                out[i, r, 3] = 0.0

    return dubins_remainder


def _broadcast_shape(*shapes: tuple[int, ...]) -> tuple[int, ...]:
    """``np.broadcast_shapes`` with a fast path when every shape broadcasts into the longest one."""
    big = max(shapes, key=len)
    for s in shapes:
        if s != big and not all(o == 1 or o == b for o, b in zip(s[::-1], big[::-1])):
            return np.broadcast_shapes(*shapes)
    return big


def _rows(a: np.ndarray, shape: tuple[int, ...]) -> list[list[float]]:
    """Rows of ``a (..., k)`` broadcast to ``shape + (k,)``, flattened, as Python lists."""
    if a.shape[:-1] == shape:
        return a.reshape(-1, a.shape[-1]).tolist()
    if a.size == a.shape[-1]:
        return [a.reshape(-1).tolist()] * (math.prod(shape) if shape else 1)
    return np.broadcast_to(a, shape + a.shape[-1:]).reshape(-1, a.shape[-1]).tolist()


def _param_limits(value: Any) -> tuple[np.ndarray, np.ndarray]:
    """``param_limits``: ``[lim_ω, lim_v]`` (symmetric ``±lim``) or ``[[low, high], [low, high]]``."""
    arr = as_array("param_limits", value)
    if arr.shape == (2,):
        if np.any(arr <= 0):
            raise InputError(f"param_limits: expected positive limits |k| <= lim, got {arr.tolist()}")
        return -arr, arr.copy()
    if arr.shape == (2, 2):
        if np.any(arr[:, 0] >= arr[:, 1]):
            raise InputError(f"param_limits: expected [low, high] rows with low < high, got {arr.tolist()}")
        return arr[:, 0].copy(), arr[:, 1].copy()
    raise InputError(f"param_limits: expected shape (2,) or (2, 2), got shape {arr.shape}")


class Dubins(Dynamics):
    """Dubins rover with acceleration input; segments ``(kω, kv)`` and a braking fail-safe tail."""

    n_x = 4
    n_u = 2
    n_params = 2
    position_dims = (0, 1)
    angle_dims = (2,)
    param_names = ("k_omega", "k_v")
    state_names = ("x", "y", "theta", "v")
    remainder_dims = (2, 3)  # the bound uses only the heading and speed intervals ...
    remainder_uses_du = False  # ... and no input interval (θ and v are affine in the input)
    #: The built-in scenario's component sections (DESIGN §6) are this robot's: a scenario may leave them out.
    rover_defaults = True
    #: What the uncertainty sweep scales (``Scenario.scaled_uncertainty``): the motion-noise covariance.
    uncertainty = {"motion_noise": "Q"}

    @property
    def remainder_kernel(self):
        """``(compiled remainder bound, [dt])`` for reach's compiled loop (see ``Dynamics.remainder_kernel``)."""
        return _compiled_remainder(), np.array([self.dt])

    def __init__(
        self,
        dt: float = 0.2,
        accel_limit: float = 0.25,
        segment_steps: int = 15,
        param_limits: Any = (0.5, 0.5),
        Q: Any = (1e-4, 1e-4, 5e-4, 1e-4),
        fail_safe_steps: int | str = "auto",
    ) -> None:
        self.dt = as_positive_scalar("dt", dt)
        self.accel_limit = as_positive_scalar("accel_limit", accel_limit)
        if (
            isinstance(segment_steps, bool)
            or not isinstance(segment_steps, (int, np.integer))
            or not 1 <= segment_steps <= MAX_STEPS
        ):
            raise InputError(f"segment_steps: expected an integer in [1, {MAX_STEPS}], got {segment_steps!r}")
        self.segment_steps = int(segment_steps)
        self.param_low, self.param_high = _param_limits(param_limits)
        self.Q = as_covariance("Q", Q, 4)
        vmax = float(max(abs(self.param_low[1]), abs(self.param_high[1])))
        # Steps to brake from the fastest commanded speed; the tiny slack absorbs 0.5/0.05 = 10.000000000000002.
        needed = max(1, math.ceil(vmax / (self.accel_limit * self.dt) - 1e-9))
        if needed > MAX_STEPS:
            raise InputError(
                f"{'dt' if self.dt < 1e-3 else 'accel_limit'}: braking from |kv| = {vmax:g} at "
                f"{self.accel_limit:g} m/s^2 takes {needed if needed < 1e15 else format(needed, '.3g')} steps of "
                f"dt = {self.dt:g}; expected at most {MAX_STEPS} (a larger dt or accel_limit)"
            )
        # "auto": enough steps to brake from the fastest speed
        if isinstance(fail_safe_steps, str) and fail_safe_steps == "auto":
            fail_safe_steps = needed
        if (
            isinstance(fail_safe_steps, bool)
            or not isinstance(fail_safe_steps, (int, np.integer))
            or not needed <= fail_safe_steps <= MAX_STEPS
        ):
            raise InputError(
                f'fail_safe_steps: expected "auto" or an integer in [{needed}, {MAX_STEPS}] (steps to brake from '
                f"|kv| = {vmax:g}), got {fail_safe_steps!r}"
            )
        self.fail_safe_steps = int(fail_safe_steps)

    def __repr__(self) -> str:
        return (
            f"Dubins(dt={self.dt}, accel_limit={self.accel_limit}, segment_steps={self.segment_steps}, "
            f"fail_safe_steps={self.fail_safe_steps})"
        )

    # -- model ------------------------------------------------------------------------------------
    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x, u)`` (Euler step), batched."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        th, v = x[..., 2], x[..., 3]
        dt = self.dt
        batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        # Component-major memory (a (..., 4) view of a (4, ...) array): the batched hot loops then work on
        # contiguous rows; the shape and values are the ordinary (..., 4).
        out = np.empty((4,) + batch)
        dv = dt * v
        out[0] = x[..., 0] + dv * np.cos(th)
        out[1] = x[..., 1] + dv * np.sin(th)
        out[2] = th + dt * u[..., 0]
        out[3] = v + dt * u[..., 1]
        return np.moveaxis(out, 0, -1)

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Analytic ``A = ∂f/∂x`` and ``B = ∂f/∂u`` at ``(x, u)``."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        th, v = x[..., 2], x[..., 3]
        c, s = np.cos(th), np.sin(th)
        dt = self.dt
        # constant parts by one broadcast copy each, then the four varying entries (strided writes are the cost)
        A = np.empty(batch + (16,))
        A[...] = _EYE4
        np.multiply(-dt * v, s, out=A[..., 2])
        np.multiply(dt, c, out=A[..., 3])
        np.multiply(dt * v, c, out=A[..., 6])
        np.multiply(dt, s, out=A[..., 7])
        B = np.zeros(batch + (8,))
        B[..., 4] = dt
        B[..., 7] = dt
        return A.reshape(batch + (4, 4)), B.reshape(batch + (4, 2))

    # -- intra-step motion ------------------------------------------------------------------------
    #: The chord-deviation bound reads no state interval: the Euler step's position moves on the chord.
    chord_deviation_dims: tuple[int, ...] = ()

    def intra_step(self, x: np.ndarray, u: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Positions ``(..., S, 2)`` at fractions ``s`` of the step: ``p + s·dt·v·(cosθ, sinθ)``. The Euler step moves
        at the step's initial velocity, so the motion it stands for is the straight line to the next position
        (a robot turning within the step bulges off it by at most ``|v|·|ω|·dt²/8``, 1.25 mm at the built-in
        limits: model error of Euler's own order, docs/rover.md)."""
        x = np.asarray(x, dtype=float)
        s = np.asarray(s, dtype=float)
        dv = self.dt * x[..., 3]
        vel = np.stack([dv * np.cos(x[..., 2]), dv * np.sin(x[..., 2])], axis=-1)
        batch = np.broadcast_shapes(x.shape[:-1], np.shape(u)[:-1])
        out = x[..., None, 0:2] + s[:, None] * vel[..., None, :]
        return np.broadcast_to(out, batch + out.shape[-2:])

    def chord_deviation(self, x: np.ndarray, u: np.ndarray, dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        """0: every intra-step position lies on the chord (see :meth:`intra_step`)."""
        return np.zeros(np.broadcast_shapes(np.shape(x)[:-1], np.shape(u)[:-1], np.shape(dx)[:-1], np.shape(du)[:-1]))

    def remainder_bound(self, x: np.ndarray, u: np.ndarray, dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        """Sound bound on the linearization error over ``|δx| <= dx, |δu| <= du``.

        For ``g = v·cosθ``: ``g_θθ = −v cosθ``, ``g_θv = −sinθ``, ``g_vv = 0``, so the Lagrange remainder is
        ``½ dt |g_θθ(ζ) δθ² + 2 g_θv(ζ) δθ δv| <= ½ dt (v̄·c̄·dθ² + 2·s̄·dθ·dv)`` with ``v̄ = |v|+dv`` and
        ``c̄, s̄`` the maxima of ``|cos|, |sin|`` over the θ-interval (swapped for ``v·sinθ``). θ and v
        are affine in the input, so ``du`` contributes nothing.
        """
        x = np.asarray(x, dtype=float)
        dx = np.asarray(dx, dtype=float)
        if dx.size <= 8 and x.size <= 8:
            u, du = np.asarray(u), np.asarray(du)
            if u.size <= 4 and du.size <= 4:
                return self._remainder_small(x, u, dx, du)
        dx = np.abs(dx)
        th, v = x[..., 2], x[..., 3]
        dth, dv = dx[..., 2], dx[..., 3]
        cs = _max_abs_cos_sin(th, dth)  # (..., 2): max |cos|, max |sin| over the heading interval
        vbar = np.abs(v) + dv
        half = 0.5 * self.dt
        a = (half * vbar) * (dth * dth)  # ½dt v̄ dθ²
        b = (self.dt * dth) * dv  # ½dt · 2 dθ dv
        o0 = a * cs[..., 0] + b * cs[..., 1]
        o1 = a * cs[..., 1] + b * cs[..., 0]
        bshape = o0.shape
        for other in (x.shape[:-1], dx.shape[:-1], np.shape(u)[:-1], np.shape(du)[:-1]):
            if other != bshape and not (
                len(other) <= len(bshape) and all(o == 1 or o == b for o, b in zip(other[::-1], bshape[::-1]))
            ):
                bshape = np.broadcast_shapes(bshape, other)
        out = np.zeros(bshape + (4,))
        out[..., 0] = o0
        out[..., 1] = o1
        return out

    def _remainder_small(self, x: np.ndarray, u: np.ndarray, dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        """:meth:`remainder_bound` for at most two boxes (one candidate's ``l^f`` and ``l^f̄`` in reach) on Python
        floats, the same formulas and operation order: numpy's per-call overhead dominates at this size."""
        xs, ds = x.shape[:-1], dx.shape[:-1]
        if (
            x.size == 4
            and len(xs) <= len(ds)
            and u.size <= 2
            and du.size <= 2
            and u.ndim <= len(ds) + 1
            and du.ndim <= len(ds) + 1
        ):
            shape = ds  # the common case (reach: one state against its two boxes)
            db = dx.reshape(-1, 4).tolist()
            xb = [x.reshape(4).tolist()] * len(db)
        else:
            shape = _broadcast_shape(xs, ds, np.shape(u)[:-1], np.shape(du)[:-1])
            xb = _rows(x, shape)
            db = _rows(dx, shape)
        half, dt = 0.5 * self.dt, self.dt
        cos, pi = math.cos, math.pi
        out = []
        for (_, _, th, v), (_, _, dth, dv) in zip(xb, db):
            dth, dv = abs(dth), abs(dv)
            rho = abs(th - pi * round(th / pi))
            cmax = cos(max(rho - dth, 0.0))
            smax = cos(max(pi / 2 - rho - dth, 0.0))
            vbar = abs(v) + dv
            a = (half * vbar) * (dth * dth)
            b = (dt * dth) * dv
            out.append((a * cmax + b * smax, a * smax + b * cmax, 0.0, 0.0))
        return np.array(out).reshape(shape + (4,))

    # -- manoeuvres -------------------------------------------------------------------------------
    def _accel(self, target_v: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.clip((target_v - v) / self.dt, -self.accel_limit, self.accel_limit)

    def segment(self, x0: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(kω, kv)`` -> ``segment_steps`` steps with ``ω = kω``, ``a = clip((kv − v)/dt, ±accel_limit)``."""
        x0 = check_last_dim("x0", x0, 4)
        params = check_last_dim("params", params, 2)
        batch = np.broadcast_shapes(x0.shape[:-1], params.shape[:-1])
        n = self.segment_steps
        xs = np.empty(batch + (n + 1, 4))
        us = np.empty(batch + (n, 2))
        x = np.broadcast_to(x0, batch + (4,))
        kw = np.broadcast_to(params[..., 0], batch)
        kv = np.broadcast_to(params[..., 1], batch)
        xs[..., 0, :] = x
        for k in range(n):
            us[..., k, 0] = kw
            us[..., k, 1] = self._accel(kv, x[..., 3])
            x = self.step(x, us[..., k, :])
            xs[..., k + 1, :] = x
        return xs, us

    def fail_safe(self, x_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Braking: ``ω = 0``, ``a = clip(−v/dt, ±accel_limit)`` for ``fail_safe_steps`` steps."""
        x_end = check_last_dim("x_end", x_end, 4)
        batch = x_end.shape[:-1]
        n = self.fail_safe_steps
        xs = np.empty(batch + (n + 1, 4))
        us = np.zeros(batch + (n, 2))
        x = x_end
        xs[..., 0, :] = x
        for k in range(n):
            us[..., k, 1] = self._accel(0.0, x[..., 3])
            x = self.step(x, us[..., k, :])
            xs[..., k + 1, :] = x
        return xs, us


@hookimpl
def safeguard_register_dynamics(register) -> None:
    """Register the reference rover model."""
    register("dubins", Dubins)


@hookimpl
def safeguard_register_scenarios(register) -> None:
    """Register the reference rover scenario as ``rover`` (the default of every command).

    The file stays packaged with the framework (``safeguard_core/scenarios/rover.toml``), which also
    fills in the sections another scenario file leaves out; this registers that one file by name."""
    from importlib import resources

    register("rover", resources.files("safeguard_core").joinpath("scenarios", "rover.toml"))
    register(
        "rover-thin-wall",
        resources.files("safeguard_reference").joinpath("scenarios", "rover-thin-wall.toml"),
        "Dubins rover, a 4 cm wall with a gap, near-zero noise: a between-step collision point checks let through",
    )
    register(
        "rover-crossing",
        resources.files("safeguard_reference").joinpath("scenarios", "rover-crossing.toml"),
        "Dubins rover, a pedestrian-sized disk crossing the corridor that the planner does not see",
    )
