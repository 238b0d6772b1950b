"""Monte Carlo soundness checks for reachability, reusable by plugin authors.

``check_reach_soundness`` runs the recursive analysis along a reference, simulates the true closed loop
(nonlinear dynamics, noise, the runtime estimator, the controller, a bias model) and tests per-step
coverage of the m-level state and position sets against ``p = erf(m/√2)`` (one-sided binomial,
Bonferroni over steps: false-alarm rate at most ``alpha`` per call). ``check_plan_soundness`` does the same
for a plan of several segments analysed exactly as Algorithm 1 does (each segment's reach from the previous
segment's end set, position sets only — for a ``separable`` set type with a linear sensor that is reach's
compiled path — with the set type's reductions), on the executed reference. Swap in your own estimator, set
type or dynamics and call them from your test suite.

Size and power (``safeguard_core.analysis.stats``): with ``n`` rollouts and ``tests`` per-step checks the false-alarm
rate is at most ``alpha``, and the probability of rejecting when one step's true coverage is ``p − 0.01`` is
``stats.power(n, p, alpha, 0.01, tests)``. Left at ``None``, ``n_rollouts`` is sized to power 0.9 for that
1-point shortfall (``stats.rollouts_for_power``); the reports carry both numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from ..analysis import stats
from ..analysis.coverage import (
    CoverageReport,
    IntervalCoverageReport,
    coverage,
    coverage_test,
    interval_coverage,
    nominal_probability,
)
from ..analysis.reach import ReachResult, initial_start, reach
from ..contract.kinds import Controller, Dynamics, Estimator, Reference, Sensor, SetType
from ..contract.references import make_references
from ..simulation.simulate import simulate

SHORTFALL = 0.01  # the coverage shortfall (1 percentage point) the sized tests detect with power >= POWER
POWER = 0.9


def sized_rollouts(m: float, alpha: float, tests: int, shortfall: float = SHORTFALL, target: float = POWER) -> int:
    """Rollouts for power ``target`` against a one-step shortfall ``shortfall`` (Bonferroni over ``tests``)."""
    return stats.rollouts_for_power(nominal_probability(m), alpha, shortfall, tests, target)


BIAS_MODELS = ("constant", "corners", "white", "walk")


def reach_coverage(
    reference: Reference,
    dynamics: Dynamics,
    sensor: Sensor,
    estimator: Estimator,
    controller: Controller,
    set_type: SetType,
    m: float,
    P0: np.ndarray,
    *,
    bias_model: str,
    n_rollouts: int,
    seed: int,
    alpha: float = 1e-3,
    linearization: str = "gaussian",
) -> CoverageReport:
    """Coverage report of one (reference, bias model) pair."""
    res = reach(
        reference,
        dynamics,
        sensor,
        estimator,
        controller,
        set_type,
        m,
        P0=P0,
        linearization=linearization,
        keep=("state",),
    )
    assert res.state is not None  # kept: keep=("state",)
    sim = simulate(
        reference, dynamics, sensor, estimator, controller, P0, np.random.default_rng(seed), n_rollouts, bias_model
    )
    return coverage(
        sim.x,
        res.state,
        res.position,
        list(dynamics.position_dims),
        m,
        alpha,
        angle_dims=tuple(getattr(dynamics, "angle_dims", ())),
    )


def check_reach_soundness(
    reference: Reference,
    dynamics: Dynamics,
    sensor: Sensor,
    estimator: Estimator,
    controller: Controller,
    set_type: SetType,
    m: float,
    P0: np.ndarray,
    *,
    bias_models: Iterable[str] = BIAS_MODELS,
    n_rollouts: int | None = None,
    seed: int = 0,
    alpha: float = 1e-3,
    linearization: str = "gaussian",
) -> list[CoverageReport]:
    """Assert that the reach sets contain the rollouts at ``>= p`` for every bias model.

    Raises ``AssertionError`` naming the bias model, the worst step and its coverage when a test rejects.
    False-alarm rate: at most ``alpha`` per bias model (so ``len(bias_models)·alpha`` per call). Power per bias
    model against a one-step coverage of ``p − 0.01``: ``stats.power(n_rollouts, p, alpha, 0.01, 2·(N+1))``
    (state and position sets at ``N+1`` steps); ``n_rollouts=None`` sizes it to 0.9 (1,765 rollouts for the
    rover's 26 steps, 52 tests, at alpha = 1e-3; the earlier default 2,000 had 0.949, 1,000 rollouts 0.504).
    """
    if n_rollouts is None:
        n_rollouts = sized_rollouts(m, alpha, 2 * (reference.n_steps + 1))
    reports = []
    for i, model in enumerate(bias_models):
        rep = reach_coverage(
            reference,
            dynamics,
            sensor,
            estimator,
            controller,
            set_type,
            m,
            P0,
            bias_model=model,
            n_rollouts=n_rollouts,
            seed=seed + i,
            alpha=alpha,
            linearization=linearization,
        )
        if not rep.passed:
            raise AssertionError(
                f"reach sets not sound under bias model {model!r}: {rep.worst} set at step {rep.worst_step} "
                f"covers {rep.min_coverage:.4f} < nominal {rep.nominal:.4f} (p-value {rep.min_p_value:.2e}, "
                f"alpha {alpha})"
            )
        reports.append(rep)
    return reports


def check_interval_soundness(
    reference: Reference,
    dynamics: Dynamics,
    sensor: Sensor,
    estimator: Estimator,
    controller: Controller,
    set_type: SetType,
    m: float,
    P0: np.ndarray,
    *,
    bias_models: Iterable[str] = BIAS_MODELS,
    n_rollouts: int = 2000,
    substeps: int = 4,
    seed: int = 0,
    alpha: float = 1e-3,
    linearization: str = "gaussian",
) -> list[IntervalCoverageReport]:
    """Assert that the time-interval sets hold the rollouts between the steps, for every bias model: sub-stepped
    rollouts (``substeps``, along the dynamics' ``intra_step``) against the enclosures of reach's step sets grown by
    its chord deviations (:func:`safeguard_core.analysis.coverage.interval_coverage`: no point outside its interval
    set whose two end positions are inside their step sets, and per (interval, fraction) coverage at least
    ``1 − 2(1 − p)``). False-alarm rate of the coverage test: at most ``alpha`` per bias model; the implication has
    none (one violation is a bug). Each report carries its power against a 1-point shortfall."""
    from ..analysis.intervals import interval_sets

    parts = (dynamics, sensor, estimator, controller)
    res = reach(reference, *parts, set_type, m, P0=P0, linearization=linearization, chord=True)
    assert res.chord is not None  # asked for
    intervals = interval_sets(res.position, res.chord)  # the analysis is the same for every bias model
    reports = []
    for i, model in enumerate(bias_models):
        rng = np.random.default_rng(seed + i)
        sim = simulate(reference, *parts, P0, rng, n_rollouts, model, substeps=substeps, keep_substeps=True)
        assert sim.sub_positions is not None  # kept
        pos = list(dynamics.position_dims)
        rep = interval_coverage(sim.sub_positions, sim.x[..., pos], intervals, res.position, m, alpha)
        if not rep.passed:
            raise AssertionError(
                f"time-interval sets not sound under bias model {model!r}: {rep.violations} sub-step point(s) outside "
                f"their interval set with both ends inside their step sets; worst coverage {rep.min_coverage:.4f} "
                f"(nominal {rep.nominal:.4f}, p-value {rep.min_p_value:.2e}) at interval {rep.worst_interval}, "
                f"fraction {rep.worst_fraction:.3g}"
            )
        reports.append(rep)
    return reports


def linear_stack(
    params: dict[str, Any],
    *,
    segment_steps: int = 10,
    fail_safe_steps: int = 5,
    m: float = 3.0,
    set_type: str = "probzonotope",
) -> dict[str, Any]:
    """Build a linear (or mildly nonlinear) closed loop from ``random_closed_loop`` parameters, with the
    reference EKF and set type found through a ``Session`` (so installed plugins are what is tested)."""
    from ..contract.registry import Session
    from .systems import TestSystemsPlugin

    session = Session(plugins=[TestSystemsPlugin()])
    dyn = session.build(
        "dynamics",
        "linear",
        {
            "A": params["A"],
            "B": params["B"],
            "Q": params["Q"],
            "nonlinearity": params.get("nonlinearity", 0.0),
            "position_dims": (0, 1),
            "segment_steps": segment_steps,
            "fail_safe_steps": fail_safe_steps,
            "compiled_remainder": bool(params.get("compiled_remainder", False)),
            "bulge": float(params.get("bulge", 0.0)),
        },
    )
    sen = session.build("sensor", "linear", {"C": params["C"], "R": params["R"], "bias_bound": params["bias_bound"]})
    est = session.build("estimator", "ekf", {"P0": params["P0"]}, dynamics=dyn, sensor=sen, m=m)
    ctl = session.build("controller", "constant-gain", {"K": params["K"]})
    sets = session.build("set_type", set_type, {})
    return {"dynamics": dyn, "sensor": sen, "estimator": est, "controller": ctl, "set_type": sets}


def stacks_parts(stack: dict[str, Any]) -> Sequence[Any]:
    return (stack["dynamics"], stack["sensor"], stack["estimator"], stack["controller"], stack["set_type"])


# ---------------------------------------------------------------------------------------------------
# plans: several segments chained as Algorithm 1 chains them
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlanCoverage:
    """Per-step position coverage of a chained analysis by Monte Carlo rollouts of the executed reference."""

    coverage: np.ndarray  # (T,) over the executed reference's steps
    rollouts: int
    nominal: float
    alpha: float
    tests: int
    min_coverage: float
    worst_step: int
    min_p_value: float
    lower_bound: float
    passed: bool
    end_generators: tuple[int, ...]  # generators of each segment's end set: a drop is a reduction
    false_alarm_rate: float  # stats.false_alarm_rate(rollouts, nominal, alpha, tests)
    power: float  # stats.power(rollouts, nominal, alpha, SHORTFALL, tests)


def contains_many(sets: Any, points: np.ndarray, m: float) -> np.ndarray:
    """``sets.contains(points, m)`` for many rollouts ``points (n, T, d)`` against sets of batch ``(T,)``, with
    the sure part decided first: a point ``c + E u`` with ``|u| <= 1 − 1e-9`` (every other part at 0) lies in the
    level-``m`` set ``c ⊕ Z(0, G) ⊕ Σ_j Ell(F_j) ⊕ Ell(E)`` by definition (``E`` the Gaussian part of the set's own
    ``confidence_shapes``; not ``confidence_parts``, whose ``E`` may be an outer ellipsoid of bounded parts too).
    Only the other points (a small fraction for Monte Carlo rollouts) go to ``contains``, packed per step (padded
    with the centre)."""
    pts = np.asarray(points, dtype=float)
    c, _, _, E = (np.asarray(a, float) for a in sets.confidence_shapes(m))
    y = pts - c  # (n, T, d)
    w, V = np.linalg.eigh(E @ np.swapaxes(E, -1, -2))  # E Eᵀ = V diag(w) Vᵀ: inside iff yᵀ(EEᵀ)⁻¹y <= 1
    ok = w.min(axis=-1) > 1e-12 * np.maximum(w.max(axis=-1), 1e-300)  # (T,): a well-conditioned ellipse
    z = np.einsum("tde,nte->ntd", np.swapaxes(V, -1, -2), y)
    q = np.sum(z * z / np.where(ok[:, None], w, 1.0)[None], axis=-1)
    sure = (q <= 1 - 1e-9) & ok[None, :]
    rest = ~sure
    per_step = rest.sum(axis=0)
    out = sure.copy()
    R = int(per_step.max(initial=0))
    if R:
        packed = np.broadcast_to(c, (R,) + c.shape).copy()
        rank = np.cumsum(rest, axis=0) - 1  # position of each remaining point within its step
        ni, ti = np.nonzero(rest)
        packed[rank[ni, ti], ti] = pts[ni, ti]
        res = np.asarray(sets.contains(packed, m))
        out[ni, ti] = res[rank[ni, ti], ti]
    return out


def plan_references(dynamics: Dynamics, x0: np.ndarray, params: np.ndarray) -> tuple[list[Reference], Reference]:
    """Segments for ``params (S, n_params)``, each from the previous segment's end state (as Algorithm 1 plans
    them), and the executed reference: every segment's planned part, then the last segment's fail-safe tail."""
    params = np.atleast_2d(np.asarray(params, dtype=float))
    x = np.asarray(x0, dtype=float)
    segments = []
    for prm in params:
        ref = make_references(dynamics, x, prm)
        segments.append(ref)
        x = ref.x[ref.segment_end]
    last = segments[-1]
    xs = [segments[0].x[:1]] + [r.x[1 : r.segment_end + 1] for r in segments] + [last.x[last.segment_end + 1 :]]
    us = [r.u[: r.segment_end] for r in segments] + [segments[-1].u[segments[-1].segment_end :]]
    steps = sum(r.segment_end for r in segments)
    return segments, Reference(np.concatenate(xs), np.concatenate(us), segments[0].dt, steps)


def chained_reach(
    segments: Sequence[Reference],
    dynamics: Dynamics,
    sensor: Sensor,
    estimator: Estimator,
    controller: Controller,
    set_type: SetType,
    m: float,
    P0: np.ndarray,
    linearization: str = "gaussian",
) -> list[ReachResult]:
    """Algorithm 1's analysis: segment ``i`` from ``ξ_0`` (``i = 0``) or from segment ``i−1``'s end set and EKF
    covariance; position sets only (``reach``'s default, its compiled path for a separable set type)."""
    start = initial_start(set_type, P0, m, dynamics.n_x)
    out = []
    for ref in segments:
        res = reach(ref, dynamics, sensor, estimator, controller, set_type, m, start=start, linearization=linearization)
        out.append(res)
        start = res.end
    return out


def plan_coverage(
    dynamics: Dynamics,
    sensor: Sensor,
    estimator: Estimator,
    controller: Controller,
    set_type: SetType,
    m: float,
    P0: np.ndarray,
    x0: np.ndarray,
    params: np.ndarray,
    *,
    bias_model: str = "corners",
    n_rollouts: int | None = None,
    seed: int = 0,
    alpha: float = 1e-3,
    linearization: str = "gaussian",
) -> PlanCoverage:
    """Coverage of the executed reference of a plan (segments ``params``) by its chained position sets: step
    ``k`` of segment ``i`` is global step ``i·segment_end + k``; each segment's sets are used up to its end,
    the last segment's to the end of its tail. ``n_rollouts=None``: sized for power 0.9 (``T`` tests)."""
    segments, executed = plan_references(dynamics, x0, params)
    results = chained_reach(segments, dynamics, sensor, estimator, controller, set_type, m, P0, linearization)
    T = executed.x.shape[0]
    n = sized_rollouts(m, alpha, T) if n_rollouts is None else int(n_rollouts)
    sim = simulate(executed, dynamics, sensor, estimator, controller, P0, np.random.default_rng(seed), n, bias_model)
    pos = list(dynamics.position_dims)
    counts = np.empty(T, dtype=np.int64)
    g0 = 0
    for i, (ref, res) in enumerate(zip(segments, results)):
        last = i == len(segments) - 1
        k = ref.x.shape[-2] if last else ref.segment_end
        # the executed reference continues past a segment's end: its states there belong to the next segment,
        # so the tail's sets get their own centres (trivially inside, decided before any contains call)
        pts = sim.x[:, g0 : g0 + ref.x.shape[-2]][..., pos]
        pts[:, k:] = np.asarray(res.position.center)[k:]
        inside = contains_many(res.position, pts, m)[:, :k]
        counts[g0 : g0 + k] = inside.sum(axis=0)
        g0 += k
    assert g0 == T
    p = nominal_probability(m)
    min_p, lower, worst, passed = coverage_test(counts, n, p, alpha)
    return PlanCoverage(
        coverage=counts / n,
        rollouts=n,
        nominal=p,
        alpha=alpha,
        tests=T,
        min_coverage=float(counts.min() / n),
        worst_step=worst,
        min_p_value=min_p,
        lower_bound=lower,
        passed=passed,
        end_generators=tuple(int(r.end.joint.n_generators) for r in results),
        false_alarm_rate=stats.false_alarm_rate(n, p, alpha, T),
        power=stats.power(n, p, alpha, SHORTFALL, T),
    )


def check_plan_soundness(*args: Any, **kwargs: Any) -> PlanCoverage:
    """:func:`plan_coverage`, raising ``AssertionError`` (worst step, coverage, p-value) when the test rejects.
    False-alarm rate at most ``alpha``; power ``report.power`` against a one-step 1-point shortfall."""
    rep = plan_coverage(*args, **kwargs)
    if not rep.passed:
        raise AssertionError(
            f"chained position sets not sound: step {rep.worst_step} covers {rep.min_coverage:.4f} < nominal "
            f"{rep.nominal:.4f} (p-value {rep.min_p_value:.2e}, alpha {rep.alpha}, {rep.rollouts} rollouts)"
        )
    return rep
