"""The ``gnss-imu`` sensor: GNSS position and AHRS attitude, ``z = h(x) + b + ε`` with ``ε ~ N(0, R)``, ``|b| <= b̄(x)``.

``z (6,) = [px, py, pz, φ, θ, ψ]``: the position from a GNSS receiver and roll, pitch, yaw from an attitude and
heading reference system (AHRS: the IMU's own attitude filter, gyro + accelerometer + magnetometer). ``h`` is a
selection of state coordinates — by default the quadrotor layout ``x = [p (3), v (3), φ, θ, ψ, T]``, i.e.
indices ``(0, 1, 2, 6, 7, 8)``; with the ``dynamics`` dependency injected, its ``position_dims`` and
``angle_dims`` — so ``C`` is constant and the linearization error is 0 (``Sensor.remainder_bound``).

Bias model. GNSS errors are dominated by slowly varying, correlated terms (atmosphere, orbit/clock, and near
structures *multipath*); the paper models them as a bounded bias ``|b| <= b̄``. Under the canopy of the forest
(trunks and branches reflect and block the signals) multipath grows: ``bias_regions`` are 3-D boxes with their
own 6-vector bound. Outside every region ``b̄ = bias_bound``; inside one the region's bound *replaces* it
(as for the reference ``pose`` sensor, so a region may also be quieter); where regions overlap, their
elementwise maximum. AHRS attitude biases (mounting misalignment, magnetometer disturbance of the yaw) are
small.

Default numbers (chosen for a room-sized demo, not taken from a datasheet of one receiver):

* position noise sd 0.05 m horizontally, 0.075 m vertically (``R = diag(0.0025, 0.0025, 0.005625, …)``).
  Stand-alone (non-RTK) GNSS is metres; scaled to a 12 m x 6 m x 3 m forest we keep the usual shape — the
  vertical error about 1.5x the horizontal one (VDOP/HDOP) — and a size that the filtered estimate of a
  Crazyflie-class drone can fly with between trunks 0.8 m apart.
* attitude noise sd 0.01 rad (0.57°) roll/pitch, 0.02 rad (1.1°) yaw: the order of consumer MEMS AHRS
  specifications (≈0.5° static roll/pitch, 1–2° magnetic heading).
* bias bound 0.05 m in each position coordinate (same size as the noise, like the paper's rover: 0.1 m bias
  with 0.1 m noise), 0.005 rad roll/pitch, 0.01 rad yaw. No default region (the sensor does not know the
  map); a scenario puts one over the forest band of its task, e.g. for the ``quadrotor-forest`` defaults
  (band ``x, y ∈ [−3, 3]``, trunks up to 0.35 m wide) three times the position bound under the canopy::

      [sensor]
      plugin = "gnss-imu"
      bias_regions = [{ center = [0.0, 0.0, 1.5], half_sizes = [3.5, 3.5, 1.5],
                        bias_bound = [0.15, 0.15, 0.15, 0.005, 0.005, 0.01] }]

  The ``quadrotor`` scenario itself uses an RTK-class receiver instead (sd 1.5 cm, bias 1.5 cm, doubled under
  the canopy; AHRS sd 0.005 rad). Measured on 8 forests of the task (``default_rng(7)``): with twice that (3 cm
  noise and bias, 6 cm under the canopy, AHRS 0.01 rad) the m = 3 position sets reach about ±0.23 m at the end
  of a braking tail and the safeguarded planner reached the goal in 1 of 8 (stuck among trunks 1 m apart, or
  in the fail-safe); with the scenario's numbers in 8 of 8.

The innovation ``difference`` wraps the three angle components to ``[−π, π)``.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import numpy as np
from safeguard_core.contract.checks import as_covariance, as_nonnegative, as_tables, as_vector
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import Sensor

__all__ = ["GnssImuSensor", "BiasRegion3D", "DEFAULT_R", "DEFAULT_BIAS_BOUND", "MEASURED_DIMS"]

N_Z = 6
#: Default measured state coordinates (the quadrotor layout: position 0-2, roll/pitch/yaw 6-8).
MEASURED_DIMS = (0, 1, 2, 6, 7, 8)
DEFAULT_R = (0.05**2, 0.05**2, 0.075**2, 0.01**2, 0.01**2, 0.02**2)
DEFAULT_BIAS_BOUND = (0.05, 0.05, 0.05, 0.005, 0.005, 0.01)
ANGLE_COMPONENTS = (3, 4, 5)  # roll, pitch, yaw in z


class BiasRegion3D:
    """A box ``|p − center| <= half_sizes`` in 3-D position space with its own bias bound ``(6,)``."""

    def __init__(self, center: Any, half_sizes: Any, bias_bound: Any, where: str = "bias_regions") -> None:
        self.center = as_vector(f"{where} center", center, 3)
        self.half_sizes = as_nonnegative(f"{where} half_sizes", half_sizes, 3)
        self.bias_bound = as_nonnegative(f"{where} bias_bound", bias_bound, N_Z)

    def describe(self) -> dict[str, list[float]]:
        return {
            "center": self.center.tolist(),
            "half_sizes": self.half_sizes.tolist(),
            "bias_bound": self.bias_bound.tolist(),
        }


def _regions(value: Any) -> tuple[BiasRegion3D, ...]:
    return as_tables(
        "bias_regions",
        value,
        ("center", "half_sizes", "bias_bound"),
        lambda spec, where: BiasRegion3D(spec["center"], spec["half_sizes"], spec["bias_bound"], where),
        BiasRegion3D,
    )


@functools.lru_cache(maxsize=8)
def _selection(n: int, dims: tuple[int, ...]) -> np.ndarray:
    C = np.zeros((N_Z, n))
    C[np.arange(N_Z), list(dims)] = 1.0
    C.setflags(write=False)
    return C


class GnssImuSensor(Sensor):
    """GNSS position + AHRS attitude of a quadrotor; see the module doc for the model and its default numbers."""

    n_z = N_Z
    angle_dims = ANGLE_COMPONENTS
    #: What the uncertainty sweep scales (``Scenario.scaled_uncertainty``): noise covariance and bias bounds.
    uncertainty = {"sensor_noise": "R", "bias_bound": ["bias_bound", "bias_regions[].bias_bound"]}

    def __init__(
        self,
        R: Any = DEFAULT_R,
        bias_bound: Any = DEFAULT_BIAS_BOUND,
        bias_regions: Sequence[Any] = (),
        *,
        dynamics: Any = None,
    ) -> None:
        self.R = as_covariance("R", R, N_Z, positive_definite=True)
        self.bias_bound_default = as_nonnegative("bias_bound", bias_bound, N_Z)
        self.bias_regions = _regions(bias_regions)
        self._sd = np.sqrt(np.diag(self.R))
        self.dims = MEASURED_DIMS
        if dynamics is not None:
            pos, ang = tuple(int(i) for i in dynamics.position_dims), tuple(int(i) for i in dynamics.angle_dims)
            if len(pos) != 3 or len(ang) != 3:
                raise InputError(
                    f"gnss-imu: expected dynamics with 3 position and 3 angle (roll, pitch, yaw) "
                    f"dimensions, got position_dims {list(pos)} and angle_dims {list(ang)}"
                )
            self.dims = pos + ang
        self._n_min = max(self.dims) + 1
        self._pos = list(self.dims[:3])
        if self.bias_regions:
            self._rc = np.stack([r.center for r in self.bias_regions])  # (n_regions, 3)
            self._rh = np.stack([r.half_sizes for r in self.bias_regions])  # (n_regions, 3)
            self._rb = np.stack([r.bias_bound for r in self.bias_regions])  # (n_regions, 6)

    def __repr__(self) -> str:
        return (
            f"GnssImuSensor(R={np.diag(self.R).tolist()}, bias_bound={self.bias_bound_default.tolist()}, "
            f"regions={len(self.bias_regions)})"
        )

    def _states(self, x: Any, what: str) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim < 1 or x.shape[-1] < self._n_min:
            raise InputError(
                f"gnss-imu {what}: expected states of shape (..., n_x) with n_x >= {self._n_min} "
                f"(measured coordinates {list(self.dims)}), got shape {x.shape}"
            )
        return x

    def h(self, x: np.ndarray) -> np.ndarray:
        """``[p, φ, θ, ψ]`` of each state: ``(..., n_x) -> (..., 6)``."""
        x = self._states(x, "h")
        xt = np.moveaxis(x, -1, 0)
        comp = np.empty((N_Z,) + x.shape[:-1])  # component-major, like the pose sensor (the simulator's layout)
        for i, d in enumerate(self.dims):
            comp[i] = xt[d]
        return np.moveaxis(comp, 0, -1)

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """The selection matrix ``C (6, n_x)`` broadcast to the batch (a read-only view of one matrix: reach
        sees that it is constant)."""
        x = self._states(x, "jacobian")
        return np.broadcast_to(_selection(x.shape[-1], self.dims), x.shape[:-1] + (N_Z, x.shape[-1]))

    def bias_bound(self, x: np.ndarray) -> np.ndarray:
        """``b̄(x) (..., 6)``: the default bound, replaced inside bias regions (elementwise max where they overlap)."""
        x = self._states(x, "bias_bound")
        batch = x.shape[:-1]
        if not self.bias_regions:
            return np.broadcast_to(self.bias_bound_default, batch + (N_Z,)).copy()
        p = x[..., self._pos]
        inside = np.all(np.abs(p[..., None, :] - self._rc) <= self._rh, axis=-1)  # (..., n_regions)
        region = np.where(inside[..., None], self._rb, -np.inf).max(axis=-2)  # (..., 6)
        return np.where(inside.any(axis=-1)[..., None], region, self.bias_bound_default)

    def overbounded_R(self, x: np.ndarray, m: float) -> np.ndarray:
        """``R̂``: diagonal ``((b̄_i + m√R_ii)/m)²`` at ``x``, ``(..., 6, 6)`` (the base-class formula, written
        without the broadcast identity product)."""
        sd = (self.bias_bound(x) + m * self._sd) / m
        out = np.zeros(sd.shape + (N_Z,))
        idx = np.arange(N_Z)
        out[..., idx, idx] = sd * sd
        return out


@hookimpl
def safeguard_register_sensors(register) -> None:
    """Register the GNSS + AHRS sensor."""
    register("gnss-imu", GnssImuSensor)
