"""The ``beacons`` sensor: range and relative bearing to fixed beacons, ``z = h(x) + b + ε``, ``ε ~ N(0, R)``.

For a state whose first three entries are ``(x, y, θ)`` (the Dubins rover ``(x, y, θ, v)``) and beacons ``p_j``:
``r_j = ‖p_j − (x, y)‖`` and ``φ_j = atan2(p_j,y − y, p_j,x − x) − θ`` wrapped to ``[−π, π)``, ordered
``[r_1, φ_1, r_2, φ_2, ...]`` (``n_z = 2·n_beacons``). Noise and bias bound are one ``[range, bearing]`` pair for
every beacon or one pair per beacon; ``R`` is diagonal. ``difference`` wraps the bearing components.

Linearization error (``remainder_bound``), per beacon, ``ρ`` the distance to it, ``D = ‖(dx, dy)‖`` the largest
position step of the box and ``ρ_min`` the distance from the beacon to the position box. θ enters ``φ`` linearly
and ``r`` not at all, so only the position Hessians count: ``∇²r = (I − uuᵀ)/ρ`` (eigenvalues 0 and ``1/ρ``) and
``∇²φ = [[2ab, b²−a²], [b²−a², −2ab]]/ρ⁴`` (``(a, b) = p_j − (x, y)``; trace 0, determinant ``−1/ρ⁴``: eigenvalues
``±1/ρ²``). On a box that does not contain the beacon, Lagrange's form along the segment gives ``½D²/ρ_min`` for the
range and ``½D²/ρ_min²`` for the (continuous) bearing; the latter is the wrapped error too when
``s_φ + ½D²/ρ_min² < π`` (``s_φ = Σ_i |C_i| dx_i``: no wrap-around inside the box). Otherwise the fallbacks hold
everywhere: the range is 1-Lipschitz (``D + s_r``), a wrapped difference is at most π (``π + s_φ``). Every bound is
the minimum of the valid ones, grown by a relative ``1e-12`` for rounding. Details: docs/rover.md.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from safeguard_core.contract.checks import as_array, shape_of
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import Dynamics, Sensor, wrap_angle

__all__ = ["BeaconSensor", "DEFAULT_BEACONS", "MAX_BEACONS"]

#: Default beacons: those of the ``rover-beacons`` scenario (around the reference rover world).
DEFAULT_BEACONS = ((-4.0, 3.5), (0.0, -3.5), (4.0, 3.5))
#: Most beacons one sensor may have (``R`` is ``2n x 2n``).
MAX_BEACONS = 1000
#: Relative growth of every remainder bound: covers the rounding of the few operations that compute it.
SAFETY = 1.0 + 1e-12
#: A reference closer than this to a beacon gets a note (``reference_notes``): there the bearing's linearization error
#: bound grows as (position error / distance)² and the filter loses the bearing (a planned rover failed safe at 0.76 m).
NEAR = 1.0


def _pairs(name: str, value: Any, n: int, what: str) -> np.ndarray:
    """``(n, 2)`` non-negative ``[range, bearing]`` pairs from one pair for all beacons or one per beacon."""
    shape = shape_of(name, value)
    if shape not in ((2,), (n, 2)):
        raise InputError(
            f"{name}: expected one [range, bearing] pair for every beacon, shape (2,), or one per "
            f"beacon, shape ({n}, 2), got shape {shape}"
        )
    arr = np.array(np.broadcast_to(as_array(name, value, shape), (n, 2)))
    bad = np.flatnonzero(np.any(arr < 0, axis=1))
    if bad.size:
        j = int(bad[0])
        raise InputError(f"{name}: expected non-negative {what}, got {arr[j].tolist()} for beacon {j}")
    return arr


def _positions(value: Any) -> np.ndarray:
    shape = shape_of("beacons", value)
    if shape == (0,):
        raise InputError("beacons: expected at least one beacon position [x, y], got none")
    if len(shape) != 2 or shape[1] != 2:
        raise InputError(f"beacons: expected a list of [x, y] positions, shape (n, 2), got shape {shape}")
    if shape[0] > MAX_BEACONS:
        raise InputError(f"beacons: expected at most {MAX_BEACONS} beacons, got {shape[0]}")
    return as_array("beacons", value, (None, 2))


class BeaconSensor(Sensor):
    """Range and bearing ``[r_1, φ_1, ...]`` to ``beacons`` from a state ``(x, y, θ, ...)`` (see the module docs)."""

    #: What the uncertainty sweep scales (``Scenario.scaled_uncertainty``): noise covariance and bias bound.
    uncertainty = {"sensor_noise": "R", "bias_bound": "bias_bound"}

    def __init__(
        self,
        beacons: Any = DEFAULT_BEACONS,
        R: Any = (0.01, 0.0004),
        bias_bound: Any = (0.1, 0.03),
        *,
        dynamics: Dynamics | None = None,
    ) -> None:
        self.beacons = _positions(beacons)
        n = self.beacons.shape[0]
        self.n_beacons, self.n_z = n, 2 * n
        self.angle_dims = tuple(range(1, 2 * n, 2))
        var = _pairs("R", R, n, "variances")
        self.R = np.diag(var.reshape(-1))
        self._sd = np.sqrt(var.reshape(-1))
        self._bias = _pairs("bias_bound", bias_bound, n, "bounds").reshape(-1)
        self._bias.setflags(write=False)
        for a in (self.beacons, self.R, self._sd):
            a.setflags(write=False)
        if dynamics is not None:
            pos, ang = tuple(dynamics.position_dims), tuple(getattr(dynamics, "angle_dims", ()))
            if int(dynamics.n_x) < 3 or pos != (0, 1) or 2 not in ang:
                raise InputError(
                    f"expected dynamics whose state starts (x, y, θ) (position_dims (0, 1), "
                    f"2 in angle_dims), got n_x = {int(dynamics.n_x)}, position_dims = {pos}, "
                    f"angle_dims = {ang}"
                )

    def __repr__(self) -> str:
        return (
            f"BeaconSensor(beacons={self.beacons.tolist()}, R={np.diag(self.R).tolist()}, "
            f"bias_bound={self._bias.tolist()})"
        )

    def _offsets(self, x: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(a, b, θ)``: beacon minus position ``(..., n_beacons)`` each, and the heading ``(..., 1)``."""
        x = np.asarray(x, dtype=float)
        if x.ndim < 1 or x.shape[-1] < 3:
            raise InputError(f"beacons: expected states (..., n_x) with n_x >= 3 (x, y, θ first), got shape {x.shape}")
        return self.beacons[:, 0] - x[..., 0:1], self.beacons[:, 1] - x[..., 1:2], x[..., 2:3]

    def h(self, x: np.ndarray) -> np.ndarray:
        """``[r_1, φ_1, r_2, φ_2, ...]`` of each state, bearings wrapped to ``[−π, π)``."""
        a, b, th = self._offsets(x)
        out = np.empty(a.shape + (2,))
        out[..., 0] = np.hypot(a, b)
        out[..., 1] = wrap_angle(np.arctan2(b, a) - th)
        return out.reshape(a.shape[:-1] + (self.n_z,))

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """``C (..., n_z, n_x)``: ``∂r/∂p = −(a, b)/ρ``, ``∂φ/∂p = (b, −a)/ρ²``, ``∂φ/∂θ = −1``; position columns 0
        at a beacon (``ρ = 0``: a subgradient of the range; the bound then falls back to its global forms)."""
        n_x = np.shape(x)[-1] if np.ndim(x) else 0
        a, b, _ = self._offsets(x)
        rho = np.hypot(a, b)
        inv = np.divide(1.0, rho, out=np.zeros_like(rho), where=rho > 0)
        ua, ub = a * inv, b * inv  # unit vector to the beacon (0 at it)
        C = np.zeros(a.shape + (2, n_x))
        C[..., 0, 0], C[..., 0, 1] = -ua, -ub
        C[..., 1, 0], C[..., 1, 1], C[..., 1, 2] = ub * inv, -ua * inv, -1.0
        return C.reshape(a.shape[:-1] + (self.n_z, n_x))

    def bias_bound(self, x: np.ndarray) -> np.ndarray:
        """``b̄``: the same ``(n_z,)`` bound at every state (a read-only broadcast view)."""
        return np.broadcast_to(self._bias, np.shape(x)[:-1] + (self.n_z,))

    def reference_notes(self, x: np.ndarray) -> list[str]:
        """Beacons the reference passes within ``NEAR`` of: so close, the bearing's linearization error grows as
        (position error / distance)² (at the beacon the bearing is undefined), so the estimate and the sets grow."""
        pos = np.asarray(x, dtype=float)[..., :2].reshape(-1, 2)
        notes = []
        for i, beacon in enumerate(self.beacons):
            d = np.hypot(*(pos - beacon).T)
            k = int(np.argmin(d))
            if d[k] < NEAR:
                notes.append(
                    f"beacons: the reference passes {d[k]:.2g} m from beacon {i} at {np.round(beacon, 3).tolist()} "
                    f"(step {k}): so close, its bearing's linearization error grows as (position error / distance)^2 "
                    f"and the estimate and the sets grow with it (keep beacons at least {NEAR:g} m off the path)"
                )
        return notes

    def remainder_bound(self, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """Sound bound ``(..., n_z)`` on ``|h(x+δ) ⊖ h(x) − C δ|`` over ``|δ| <= dx`` (``⊖`` wraps the bearings)."""
        a, b, _ = self._offsets(x)
        dx = np.abs(np.asarray(dx, dtype=float))
        if dx.ndim < 1 or dx.shape[-1] < 3:
            raise InputError(f"beacons: expected boxes dx (..., n_x) with n_x >= 3, got shape {dx.shape}")
        ax, ay, ath = dx[..., 0:1], dx[..., 1:2], dx[..., 2:3]
        abs_a, abs_b = np.abs(a), np.abs(b)
        rho = np.hypot(a, b)
        inv = np.divide(1.0, rho, out=np.zeros_like(rho), where=rho > 0)
        s_r = (abs_a * ax + abs_b * ay) * inv  # max |∇r · δ| over the box
        s_phi = (abs_b * ax + abs_a * ay) * inv * inv + ath  # max |∇φ · δ|
        rho_min = np.hypot(np.maximum(abs_a - ax, 0.0), np.maximum(abs_b - ay, 0.0))
        D = np.hypot(ax, ay)
        q = np.divide(D, rho_min, out=np.full(np.broadcast_shapes(D.shape, rho_min.shape), np.inf), where=rho_min > 0)
        with np.errstate(over="ignore", invalid="ignore"):
            lag_r = 0.5 * D * q  # ½ D² / ρ_min  (inf at ρ_min = 0)
            lag_phi = 0.5 * q * q  # ½ D² / ρ_min²
            out = np.empty(np.broadcast_shapes(s_r.shape, lag_r.shape) + (2,))
            np.minimum(np.nan_to_num(lag_r, nan=np.inf), D + s_r, out=out[..., 0])
            out[..., 1] = np.where(s_phi + lag_phi < math.pi, lag_phi, math.pi + s_phi)
        out *= SAFETY
        return out.reshape(out.shape[:-2] + (self.n_z,))


@hookimpl
def safeguard_register_sensors(register) -> None:
    """Register the reference range-bearing sensor."""
    register("beacons", BeaconSensor)


@hookimpl
def safeguard_register_scenarios(register) -> None:
    """Register the rover with beacons as ``rover-beacons`` (``scenarios/rover-beacons.toml`` in this package)."""
    from importlib import resources

    register(
        "rover-beacons",
        resources.files("safeguard_reference").joinpath("scenarios", "rover-beacons.toml"),
        "Dubins rover with range-bearing beacons (nonlinear sensor), EKF, LQR, probabilistic zonotopes",
    )
