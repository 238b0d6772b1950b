"""Validation of one scenario: its reference's reach sets against closed-loop Monte Carlo rollouts (the
statistics, coverage and tightness, are :mod:`safeguard_core.analysis.coverage`'s)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..analysis.coverage import coverage, interval_coverage, tightness
from ..contract.errors import InputError


def check_finite_result(what: str, *arrays: np.ndarray) -> None:
    """The analysis must not hand NaN or infinity to the user as if it were a set (exit 2: the scenario's
    uncertainty is too large for the analysis, e.g. a heading variance whose linearization error diverges)."""
    for a in arrays:
        if not np.all(np.isfinite(np.asarray(a, dtype=float))):
            raise InputError(
                f"{what}: the reach sets diverged to NaN or infinity (the uncertainty in Q, R, P0 or "
                "bias_bound is too large for the analysis to bound)"
            )


def validate_scenario(
    stack: Any,
    rollouts: int,
    bias_model: str,
    seed: int,
    alpha: float,
    linearization: str,
    params: np.ndarray | None = None,
    continuous: bool = False,
) -> dict[str, Any]:
    """Coverage of one scenario's reference (``[simulation] reference_params`` by default) by its reach sets, and
    their tightness (``"tightness"``: per family the smallest scale about each step's centre that still holds the
    nominal fraction of the same rollouts; :func:`safeguard_core.analysis.coverage.tightness`). ``continuous``: the
    rollouts are sub-stepped (``[simulation] substeps``, at least 2) and the time-interval sets tested at every
    sub-step too (``"intervals"``, :func:`safeguard_core.analysis.coverage.interval_coverage`); ``passed`` needs
    both."""
    from ..analysis.reach import reach_with_stack
    from ..contract.references import check_candidate, make_references
    from .simulate import simulate

    sc = stack.scenario
    p = check_candidate(
        stack,
        sc.simulation["reference_params"] if params is None else params,
        "[simulation] reference_params" if params is None else "params",
    )
    ref = make_references(stack.dynamics, sc.world.start, p)
    substeps = int(sc.simulation.get("substeps", 1))
    if continuous and substeps < 2:
        raise InputError(f"--continuous: expected [simulation] substeps >= 2 to test between the steps, got {substeps}")
    res = reach_with_stack(stack, ref, linearization=linearization, keep=("state",), chord=continuous)
    assert res.state is not None  # kept: keep=("state",)
    c, G, E = res.position.confidence_parts(sc.m)
    check_finite_result("validate", res.state.center, c, G, E)
    sim = simulate(
        ref,
        stack.dynamics,
        stack.sensor,
        stack.estimator,
        stack.controller,
        stack.estimator.P0,
        np.random.default_rng(seed),
        rollouts,
        bias_model,
        substeps=substeps if continuous else 1,
        keep_substeps=continuous,
    )
    rep = coverage(
        sim.x,
        res.state,
        res.position,
        list(stack.dynamics.position_dims),
        sc.m,
        alpha,
        angle_dims=tuple(stack.dynamics.angle_dims),
    )
    tight = tightness(
        sim.x, res.state, res.position, list(stack.dynamics.position_dims), sc.m, tuple(stack.dynamics.angle_dims)
    )
    out = rep.as_dict()
    out.update({"bias_model": bias_model, "seed": seed, "scenario": sc.name, "tightness": tight.as_dict()})
    if continuous:
        from ..analysis.intervals import interval_sets

        assert res.chord is not None and sim.sub_positions is not None  # asked for
        pos = list(stack.dynamics.position_dims)
        irep = interval_coverage(
            sim.sub_positions, sim.x[..., pos], interval_sets(res.position, res.chord), res.position, sc.m, alpha
        )
        out["intervals"] = {**irep.as_dict(), "substeps": substeps, "max_chord_deviation": float(np.max(res.chord))}
        out["passed"] = bool(out["passed"] and irep.passed)
    return out
