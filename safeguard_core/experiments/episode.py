"""One environment of the paper's experiment: plan with the planner alone and safeguarded, then simulate
Monte Carlo rollouts tracking each planned reference to its end (goal + braking, or the fail-safe).

A rollout is *safe* when its true position never enters an obstacle (point robot unless the world has a
footprint); it *reaches the goal* when it is safe and its true position enters the goal box. Rollouts run the plan's
own gain schedule (``Plan.gains``: what was verified), never the controller's gains for the whole plan. The
safeguarded plan's ``risk_bound`` and ``min_level`` are its certificate's (the levels Algorithm 1 certified, with the
claim they rest on); the planner alone was never verified, so its bound comes from an analysis of its plan with its
own gain schedule (:func:`safeguard_core.analysis.risk.plan_risk`), for comparison only.

Random streams: the safeguarded planning (the sampler's draws) uses the episode's generator itself; each planner's
rollouts use a child stream of their own (``rng.spawn``, which draws nothing from the parent), so the planner
alone's rollouts do not move when the sampler or its budget changes: two samplers compared on the same seeds
share the baseline exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..analysis.risk import PlanRisk, plan_risk
from ..contract.kinds import Reference
from ..contract.world import World
from ..planning.safeguard import Plan, Safeguard, SafeguardConfig, plan_direct
from ..simulation.simulate import simulate

PLANNERS = ("direct", "safeguarded")


@dataclass
class EpisodeResult:
    """Plans, rollouts and metrics of both planners in one world."""

    world: World
    plans: dict[str, Plan]
    rollouts: dict[str, Any]
    metrics: dict[str, dict[str, Any]]
    risks: dict[str, PlanRisk]


def path_length(reference: Reference, position_dims: list[int]) -> float:
    p = reference.x[:, position_dims]
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=-1)))


def rollout_metrics(rollouts: Any, world: World, position_dims: list[int]) -> dict[str, float]:
    """Safe and goal fractions of a batch of rollouts."""
    pos = rollouts.x[..., position_dims]  # (n, T+1, d)
    in_goal = world.goal.contains(pos)
    safe = ~rollouts.collided
    return {"safe_fraction": float(np.mean(safe)), "goal_fraction": float(np.mean(safe & np.any(in_goal, axis=-1)))}


def run_episode(
    stack: Any,
    world: World,
    rng: np.random.Generator,
    n_rollouts: int,
    *,
    bias_model: str | None = None,
    config: SafeguardConfig | None = None,
) -> EpisodeResult:
    """Plan both ways in ``world`` and simulate ``n_rollouts`` rollouts of each plan (fixed-seed ``rng`` for the
    planning; a child stream of it per planner's rollouts)."""
    sc, dyn = stack.scenario, stack.dynamics
    pos_dims = list(dyn.position_dims)
    bias = bias_model or sc.simulation["bias_model"]
    sim_rngs = rng.spawn(len(PLANNERS))  # before planning: the children do not depend on how much it draws
    plans = {"direct": plan_direct(stack, world)}
    # the planner's own time per segment (its records; the controller's gains for the schedule are not planning)
    t_direct = sum(s.planning_time_s for s in plans["direct"].segments)
    guard = Safeguard(stack, config, world=world)
    plans["safeguarded"] = guard.plan(rng)
    rollouts, metrics, risks = {}, {}, {}
    for (name, plan), sim_rng in zip(plans.items(), sim_rngs):
        cert = plan.certificate
        P0 = np.asarray(stack.estimator.P0 if cert is None else cert.P0, dtype=float)
        sim = simulate(
            plan.reference,
            dyn,
            stack.sensor,
            stack.estimator,
            None,
            P0,
            sim_rng,
            n_rollouts,
            bias,
            world.obstacles,
            world.footprint,
            gains=plan.gains,
            substeps=int(sc.simulation["substeps"]),
        )
        if cert is not None:
            risk = PlanRisk(cert.levels, cert.risk_bound, claim=cert.claim, note=cert.claim_reason)
        else:
            risk = plan_risk(
                stack,
                plan.reference,
                world,
                linearization=guard.linearization,
                gains=plan.gains,
                continuous=guard.continuous,
            )
        risks[name] = risk
        rollouts[name] = sim
        summ = plan.summary()
        n_seg = max(1, len(plan.segments))
        m: dict[str, Any] = rollout_metrics(sim, world, pos_dims)
        m.update(
            {
                "outcome": plan.outcome,
                "failsafe": plan.failsafe_used,
                "segments": summ["segments"],
                "path_length": path_length(plan.reference, pos_dims),
                "planning_time_per_segment_s": (
                    summ["planning_time_per_segment_s"] if name == "safeguarded" else t_direct / n_seg
                ),
                "candidates_per_segment": summ["candidates_checked"] / n_seg,
                "faults": summ["faults"],
                "notes": summ["notes"],
                **risk.summary(),
            }
        )
        if cert is not None:
            m["fingerprint"] = cert.fingerprint
        metrics[name] = m
    return EpisodeResult(world, plans, rollouts, metrics, risks)
