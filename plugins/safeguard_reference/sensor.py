"""The ``pose`` sensor: ``z = (x, y, θ) + b + ε`` with ``ε ~ N(0, R)`` and ``|b| <= b̄(x)``.

``b̄`` is ``bias_bound`` everywhere except inside the optional ``bias_regions`` (axis-aligned boxes in the
position plane), where the region's own bound applies; where regions overlap, the elementwise maximum.
The innovation ``difference`` wraps the heading component to ``[−π, π)``.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import numpy as np

from safeguard_core.contract.checks import as_covariance, as_nonnegative, as_tables, as_vector
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import Sensor
from safeguard_core.contract.world import Box

__all__ = ["PoseSensor", "BiasRegion"]


class BiasRegion:
    """A box ``|p − center| <= half_sizes`` in the position plane with its own bias bound ``(3,)``."""

    def __init__(self, center: Any, half_sizes: Any, bias_bound: Any, where: str = "bias_regions") -> None:
        try:
            self.box = Box(
                as_vector(f"{where} center", center, 2), as_nonnegative(f"{where} half_sizes", half_sizes, 2)
            )
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        self.bias_bound = as_nonnegative(f"{where} bias_bound", bias_bound, 3)

    def describe(self) -> dict[str, list[float]]:
        return {
            "center": self.box.center.tolist(),
            "half_sizes": self.box.half_sizes.tolist(),
            "bias_bound": self.bias_bound.tolist(),
        }


def _regions(value: Sequence[Any]) -> tuple[BiasRegion, ...]:
    return as_tables(
        "bias_regions",
        value,
        ("center", "half_sizes", "bias_bound"),
        lambda spec, where: BiasRegion(spec["center"], spec["half_sizes"], spec["bias_bound"], where),
        BiasRegion,
    )


@functools.lru_cache(maxsize=4)
def _pose_jacobian(n: int) -> np.ndarray:
    C = np.zeros((3, n))
    C[0, 0] = C[1, 1] = C[2, 2] = 1.0
    C.setflags(write=False)
    return C


class PoseSensor(Sensor):
    """Direct pose measurement ``h(x) = x[..., :3]`` of a state whose first three entries are ``(x, y, θ)``."""

    n_z = 3
    angle_dims = (2,)
    #: What the uncertainty sweep scales (``Scenario.scaled_uncertainty``): noise covariance and bias bound.
    uncertainty = {"sensor_noise": "R", "bias_bound": ["bias_bound", "bias_regions[].bias_bound"]}

    def __init__(
        self, R: Any = (0.01, 0.01, 0.001), bias_bound: Any = (0.1, 0.1, 0.0), bias_regions: Sequence[Any] = ()
    ) -> None:
        self.R = as_covariance("R", R, 3)
        self.bias_bound_default = as_nonnegative("bias_bound", bias_bound, 3)
        self.bias_regions = _regions(bias_regions)
        self._sd = np.sqrt(np.diag(self.R))

    def __repr__(self) -> str:
        return (
            f"PoseSensor(R={np.diag(self.R).tolist()}, bias_bound={self.bias_bound_default.tolist()}, "
            f"regions={len(self.bias_regions)})"
        )

    def h(self, x: np.ndarray) -> np.ndarray:
        """``(x, y, θ)`` of each state."""
        x = np.asarray(x, dtype=float)
        return x[..., :3].copy(order="K")

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """``C = [I₃ 0]`` broadcast to the batch (a read-only view of one matrix: reach sees that it is constant)."""
        x = np.asarray(x, dtype=float)
        return np.broadcast_to(_pose_jacobian(x.shape[-1]), x.shape[:-1] + (3, x.shape[-1]))

    def bias_bound(self, x: np.ndarray) -> np.ndarray:
        """``b̄(x)``: the default bound, replaced inside bias regions (elementwise max where they overlap)."""
        x = np.asarray(x, dtype=float)
        batch = x.shape[:-1]
        comp = np.empty((3,) + batch)  # component-major, like Dubins.step (contiguous rows for the simulator)
        comp[...] = self.bias_bound_default.reshape((3,) + (1,) * len(batch))
        out = np.moveaxis(comp, 0, -1)
        if not self.bias_regions:
            return out
        pos = x[..., :2]
        region_max = np.full(batch + (3,), -np.inf)
        for region in self.bias_regions:
            inside = region.box.contains(pos)
            region_max = np.where(inside[..., None], np.maximum(region_max, region.bias_bound), region_max)
        return np.where(np.isfinite(region_max), region_max, out)

    def overbounded_R(self, x: np.ndarray, m: float) -> np.ndarray:
        """``R̂``: diagonal ``((b̄_i + m√R_ii)/m)²`` at ``x``."""
        sd = (self.bias_bound(x) + m * self._sd) / m
        out = np.zeros(sd.shape + (3,))
        out[..., 0, 0], out[..., 1, 1], out[..., 2, 2] = sd[..., 0] ** 2, sd[..., 1] ** 2, sd[..., 2] ** 2
        return out


@hookimpl
def safeguard_register_sensors(register) -> None:
    """Register the reference pose sensor."""
    register("pose", PoseSensor)
