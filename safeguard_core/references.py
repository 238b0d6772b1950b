"""Building references: a planned segment followed by its fail-safe tail, batched over parameters."""

from __future__ import annotations

from typing import Any

import numpy as np

from .checks import check_last_dim
from .errors import PluginError
from .interfaces import Dynamics, Reference

__all__ = ["check_at_rest", "make_references"]


def make_references(dynamics: Dynamics, x0: np.ndarray, params: np.ndarray) -> Reference:
    """Segment from ``x0 (..., n_x)`` with ``params (..., n_params)`` plus the fail-safe tail from its end.

    The result has ``segment_steps + fail_safe_steps`` steps, ``segment_end = segment_steps`` and batch shape
    ``broadcast(x0.shape[:-1], params.shape[:-1])``. Its arrays are read-only (new arrays, not the plugin's):
    every plugin that later receives the reference (estimator, controller, checker) sees the states that are
    checked, and a plugin that writes into them gets an error instead of changing what is executed.
    """
    x0 = check_last_dim("x0", x0, dynamics.n_x)
    params = check_last_dim("params", params, dynamics.n_params)
    xs, us = dynamics.segment(x0, params)
    n = dynamics.segment_steps
    if xs.shape[-2] != n + 1 or us.shape[-2] != n:
        raise PluginError(
            f"{type(dynamics).__name__}.segment: expected {n + 1} states and {n} inputs, got {xs.shape} and {us.shape}"
        )
    fx, fu = dynamics.fail_safe(xs[..., -1, :])
    x = np.concatenate([xs, fx[..., 1:, :]], axis=-2)
    u = np.concatenate([us, fu], axis=-2)
    x.setflags(write=False)
    u.setflags(write=False)
    return Reference(x, u, float(dynamics.dt), n)


def check_at_rest(dynamics: Any, x: np.ndarray, who: str) -> None:
    """``x`` must be a state at rest: the dynamics' own fail-safe from ``x`` holds it still (its contract: "once
    stopped it holds still"). Every executed plan ends in such a state; raises
    :class:`~safeguard_core.errors.PluginError`."""
    fx, _ = dynamics.fail_safe(np.asarray(x, dtype=float))
    fx = np.asarray(fx, dtype=float)
    gap = float(np.max(np.abs(dynamics.difference(fx, x)))) if fx.size else 0.0
    if not gap <= 1e-9 * max(1.0, float(np.max(np.abs(x)))):
        raise PluginError(
            f"{who}: expected a state at rest (the fail-safe from it holds still), got "
            f"{np.round(x, 6).tolist()}, which the fail-safe moves by {gap:.3g}"
        )
