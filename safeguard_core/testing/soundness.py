"""Monte Carlo soundness checks for reachability, reusable by plugin authors.

``check_reach_soundness`` runs the recursive analysis along a reference, simulates the true closed loop
(nonlinear dynamics, noise, the runtime estimator, the controller, a bias model) and tests per-step
coverage of the m-level state and position sets against ``p = erf(m/√2)`` (one-sided binomial,
Bonferroni over steps: false-alarm rate at most ``alpha`` per call). Swap in your own estimator, set
type or dynamics and call it from your test suite.
"""
from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

from ..interfaces import Controller, Dynamics, Estimator, Reference, Sensor, SetType
from ..reach import reach
from ..simulate import simulate
from ..validate import CoverageReport, coverage

BIAS_MODELS = ("constant", "corners", "white", "walk")


def reach_coverage(
    reference: Reference, dynamics: Dynamics, sensor: Sensor, estimator: Estimator, controller: Controller,
    set_type: SetType, m: float, P0: np.ndarray, *, bias_model: str, n_rollouts: int, seed: int,
    alpha: float = 1e-3, linearization: str = "gaussian",
) -> CoverageReport:
    """Coverage report of one (reference, bias model) pair."""
    res = reach(reference, dynamics, sensor, estimator, controller, set_type, m, P0=P0,
                linearization=linearization, keep=("state",))
    sim = simulate(reference, dynamics, sensor, estimator, controller, P0, np.random.default_rng(seed),
                   n_rollouts, bias_model)
    return coverage(sim.x, res.state, res.position, list(dynamics.position_dims), m, alpha,
                    angle_dims=tuple(getattr(dynamics, "angle_dims", ())))


def check_reach_soundness(
    reference: Reference, dynamics: Dynamics, sensor: Sensor, estimator: Estimator, controller: Controller,
    set_type: SetType, m: float, P0: np.ndarray, *, bias_models: Iterable[str] = BIAS_MODELS,
    n_rollouts: int = 2000, seed: int = 0, alpha: float = 1e-3, linearization: str = "gaussian",
) -> list[CoverageReport]:
    """Assert that the reach sets contain the rollouts at ``>= p`` for every bias model.

    Raises ``AssertionError`` naming the bias model, the worst step and its coverage when a test rejects.
    False-alarm rate: at most ``alpha`` per bias model (so ``len(bias_models)·alpha`` per call).
    """
    reports = []
    for i, model in enumerate(bias_models):
        rep = reach_coverage(reference, dynamics, sensor, estimator, controller, set_type, m, P0,
                             bias_model=model, n_rollouts=n_rollouts, seed=seed + i, alpha=alpha,
                             linearization=linearization)
        if not rep.passed:
            raise AssertionError(
                f"reach sets not sound under bias model {model!r}: {rep.worst} set at step {rep.worst_step} "
                f"covers {rep.min_coverage:.4f} < nominal {rep.nominal:.4f} (p-value {rep.min_p_value:.2e}, "
                f"alpha {alpha})"
            )
        reports.append(rep)
    return reports


def linear_stack(params: dict[str, Any], *, segment_steps: int = 10, fail_safe_steps: int = 5, m: float = 3.0,
                 set_type: str = "probzonotope") -> dict[str, Any]:
    """Build a linear (or mildly nonlinear) closed loop from ``random_closed_loop`` parameters, with the
    reference EKF and set type found through a ``Session`` (so installed plugins are what is tested)."""
    from ..registry import Session
    from .systems import TestSystemsPlugin

    session = Session(plugins=[TestSystemsPlugin()])
    dyn = session.build("dynamics", "linear", {
        "A": params["A"], "B": params["B"], "Q": params["Q"], "nonlinearity": params.get("nonlinearity", 0.0),
        "position_dims": (0, 1), "segment_steps": segment_steps, "fail_safe_steps": fail_safe_steps,
        "compiled_remainder": bool(params.get("compiled_remainder", False))})
    sen = session.build("sensor", "linear", {"C": params["C"], "R": params["R"], "bias_bound": params["bias_bound"]})
    est = session.build("estimator", "ekf", {"P0": params["P0"]}, dynamics=dyn, sensor=sen, m=m)
    ctl = session.build("controller", "constant-gain", {"K": params["K"]})
    sets = session.build("set_type", set_type, {})
    return {"dynamics": dyn, "sensor": sen, "estimator": est, "controller": ctl, "set_type": sets}


def stacks_parts(stack: dict[str, Any]) -> Sequence[Any]:
    return (stack["dynamics"], stack["sensor"], stack["estimator"], stack["controller"], stack["set_type"])
