"""Building references (a planned segment followed by its fail-safe tail, batched over parameters) and checking
what plugins hand back about them: dynamic consistency, states at rest, a world the dynamics can start in."""

from __future__ import annotations

from typing import Any

import numpy as np

from .checks import check_last_dim
from .errors import InputError, PluginError, SafeguardError
from .kinds import Dynamics, Reference, wrap_angle
from .world import World, bound_obstacles

__all__ = [
    "CONSISTENCY_TOL",
    "check_at_rest",
    "check_candidate",
    "check_consistent",
    "check_world",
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
    :class:`~safeguard_core.contract.errors.PluginError`."""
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
    :class:`~safeguard_core.contract.errors.PluginError` naming the first step off."""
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


def check_world(
    w: "World",
    dyn: Any,
    where: str = "world",
    whose: str = "the dynamics",
    error: type[SafeguardError] = InputError,
) -> None:
    """A world the dynamics can start in: a start state of the dynamics' shape, finite, at rest (until a segment
    is verified the fail-safe is to stay there), inside the bounds (one row per position dimension) and clear
    of every obstacle. For the scenario's ``[world]`` and for every world a task samples; one ``error`` line."""
    n_x, pos = int(dyn.n_x), list(dyn.position_dims)
    start = np.asarray(w.start, dtype=float)
    if start.shape != (n_x,) or not np.all(np.isfinite(start)):
        raise error(
            f"{where} start: expected {n_x} finite numbers (the state of {whose}), got "
            f"{start.tolist() if start.size <= 12 else 'shape ' + str(start.shape)}"
        )
    ang = [int(i) for i in getattr(dyn, "angle_dims", ())]
    if ang and np.any(np.abs(start[ang]) > np.pi):
        # an angle far from [−π, π] breaks the linearization in floating point (at 1e16 a perturbation rounds away)
        bad = [i for i in ang if abs(start[i]) > np.pi]

        def shown(a: float) -> str:
            w = float(wrap_angle(np.asarray(a, dtype=np.float64)))
            if abs(a) < 4.0:  # just beyond ±π (one ulp, say): %g would print ±3.14159, which looks inside
                return f"{float(a)!r} ({abs(float(a)) - np.pi:.3g} beyond π; wrapped: {w:.6g})"
            return f"{a:g}" + (f" (wrapped: {w:.6g})" if abs(w) <= np.pi else "")  # beyond ~1e15 nothing is exact

        raise error(
            f"{where} start: expected angles (state dims {ang}) within [−π, π], got "
            + ", ".join(f"{shown(start[i])} at dim {i}" for i in bad)
        )
    b = np.asarray(w.bounds, dtype=float)
    if b.shape != (len(pos), 2):
        raise error(
            f"{where} bounds: expected {len(pos)} rows (the position dimensions of {whose}), got shape {b.shape}"
        )
    p = start[pos]
    if np.any(p < b[:, 0]) or np.any(p > b[:, 1]):
        raise error(f"{where} start: expected a position inside {where} bounds {b.tolist()}, got {p.tolist()}")
    try:
        check_at_rest(dyn, start, f"{where} start")
    except PluginError as exc:
        raise error(str(exc)) from None
    for i, obs in enumerate(bound_obstacles(w.obstacles, float(dyn.dt))):
        if bool(obs.at(0).contains(p, w.footprint)):
            raise error(
                f"{where} start: the start position {p.tolist()} is inside {where} obstacles[{i}] (the "
                "robot would start in collision)"
                if bool(obs.at(0).contains(p, 0.0))
                else f"{where} start: the robot's footprint (radius {w.footprint:g}) at the start position "
                f"{p.tolist()} overlaps {where} obstacles[{i}] (the robot would start in collision)"
            )
