"""Building references: a planned segment followed by its fail-safe tail, batched over parameters."""
from __future__ import annotations

import numpy as np

from .checks import check_last_dim
from .interfaces import Dynamics, Reference

__all__ = ["make_references"]


def make_references(dynamics: Dynamics, x0: np.ndarray, params: np.ndarray) -> Reference:
    """Segment from ``x0 (..., n_x)`` with ``params (..., n_params)`` plus the fail-safe tail from its end.

    The result has ``segment_steps + fail_safe_steps`` steps, ``segment_end = segment_steps`` and batch shape
    ``broadcast(x0.shape[:-1], params.shape[:-1])``.
    """
    x0 = check_last_dim("x0", x0, dynamics.n_x)
    params = check_last_dim("params", params, dynamics.n_params)
    xs, us = dynamics.segment(x0, params)
    n = dynamics.segment_steps
    if xs.shape[-2] != n + 1 or us.shape[-2] != n:
        from .errors import PluginError

        raise PluginError(
            f"{type(dynamics).__name__}.segment: expected {n + 1} states and {n} inputs, got {xs.shape} and {us.shape}"
        )
    fx, fu = dynamics.fail_safe(xs[..., -1, :])
    x = np.concatenate([xs, fx[..., 1:, :]], axis=-2)
    u = np.concatenate([us, fu], axis=-2)
    return Reference(x, u, float(dynamics.dt), n)
