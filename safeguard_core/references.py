"""Building references: a planned segment followed by its fail-safe tail, batched over parameters."""

from __future__ import annotations

from typing import Any

import numpy as np

from .checks import check_last_dim
from .errors import InputError, PluginError
from .interfaces import Dynamics, Reference

__all__ = [
    "CONSISTENCY_TOL",
    "check_at_rest",
    "check_candidate",
    "check_consistent",
    "expected_params",
    "make_references",
    "param_names",
    "position_names",
    "state_names",
]

#: Dynamic consistency (``check_consistent``): ``|f(x̃_k, ũ_k) ⊖ x̃_{k+1}| <= CONSISTENCY_TOL · max(1, |x̃_{k+1}|)`` per
#: component. Rounding of one step of a well-behaved model is about 1e-16 relative; 1e-9 leaves room for models that
#: build their references with another, mathematically equal, formula than ``step``.
CONSISTENCY_TOL = 1e-9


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


def consistency_gap(dynamics: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``|f(x̃_k, ũ_k) ⊖ x̃_{k+1}|`` scaled by ``max(1, |x̃_{k+1}|)``, the largest component per step ``(..., N)``: how far
    a reference is from satisfying the dynamics' own ``step`` (the model the analysis linearizes)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if u.shape[-2] == 0:
        return np.zeros(u.shape[:-1])
    xs, us = np.array(x[..., :-1, :]), np.array(u)  # copies: the plugin cannot reach the caller's arrays
    xs.setflags(write=False)
    us.setflags(write=False)
    fx = np.asarray(dynamics.step(xs, us), dtype=float)
    if fx.shape != xs.shape:
        raise PluginError(f"{type(dynamics).__name__}.step: expected states of shape {xs.shape}, got {fx.shape}")
    gap = np.abs(dynamics.difference(fx, x[..., 1:, :])) / np.maximum(1.0, np.abs(x[..., 1:, :]))
    return np.where(np.isfinite(gap), gap, np.inf).max(axis=-1)


def check_consistent(dynamics: Any, reference: Reference, who: str) -> None:
    """The reference must satisfy ``x̃_{k+1} = f(x̃_k, ũ_k)`` (the dynamics' own ``step``) to ``CONSISTENCY_TOL`` at
    every step: the analysis linearizes ``step`` about it, so a reference that ``segment`` or ``fail_safe`` built
    with another motion than ``step`` would be tracked by a controller that the sets do not describe. Raises
    :class:`~safeguard_core.errors.PluginError` naming the first step off."""
    gap = consistency_gap(dynamics, reference.x, reference.u)
    bad = np.flatnonzero(~(gap <= CONSISTENCY_TOL))
    if bad.size:
        k = int(bad[0])
        raise PluginError(
            f"{who}: expected a reference that satisfies the dynamics' own step, x[k+1] = f(x[k], u[k]) (to "
            f"{CONSISTENCY_TOL:g} relative), got a gap of {float(gap[k]):.3g} at step {k} ({bad.size} steps off)"
        )


# -- trajectory parameters and coordinate names (commands, JSON and plots) -------------------------------------------
def _names(dyn: Any, attr: str, n: int, prefix: str) -> list[str]:
    names = getattr(dyn, attr, None)
    if names is None:
        return [f"{prefix}{i}" for i in range(n)]
    names = list(names)
    if len(names) != n or not all(isinstance(s, str) and s for s in names):
        raise InputError(f"dynamics {type(dyn).__name__}.{attr}: expected {n} names, got {names!r}")
    return names


def param_names(dyn: Any) -> list[str]:
    """Names of the trajectory parameters: the dynamics' ``param_names``, default ``p0, p1, ...``."""
    return _names(dyn, "param_names", int(dyn.n_params), "p")


def state_names(dyn: Any) -> list[str]:
    """Names of the state coordinates: the dynamics' ``state_names``, default ``x0, x1, ...``."""
    return _names(dyn, "state_names", int(dyn.n_x), "x")


def position_names(dyn: Any) -> list[str]:
    """Names of the position coordinates (``state_names`` at ``position_dims``)."""
    names = state_names(dyn)
    return [names[i] for i in dyn.position_dims]


def expected_params(dyn: Any) -> str:
    """What a candidate's trajectory parameters must be, for messages: their count, names and limits."""
    lo, hi = np.asarray(dyn.param_low, dtype=float), np.asarray(dyn.param_high, dtype=float)
    n = int(dyn.n_params)
    parts = ", ".join(f"{name} in [{a:g}, {b:g}]" for name, a, b in zip(param_names(dyn), lo, hi))
    return f"{n} number{'s' if n != 1 else ''} ({parts})"


def check_candidate(stack: Any, params: Any, name: str) -> np.ndarray:
    """Trajectory parameters of one candidate: finite, ``(n_params,)``, within the dynamics' limits."""
    dyn = stack.dynamics
    p = np.asarray(params, dtype=float)
    lo, hi = np.asarray(dyn.param_low, dtype=float), np.asarray(dyn.param_high, dtype=float)
    if p.shape != (int(dyn.n_params),) or not np.all(np.isfinite(p)) or np.any(p < lo) or np.any(p > hi):
        raise InputError(f"{name}: expected {expected_params(dyn)}, got {p.tolist()}")
    return p
