"""``[safeguard] max_risk``: Algorithm 1 accepts only candidates whose plan bound, tail included, stays at most it.

The plan bound of :mod:`safeguard_core.analysis.risk` is recomputed here from scratch on the executed reference (one
reach
along the whole plan from ``P0``, then bisection of every step's level), independently of the per-segment terms the
safeguard accumulated while choosing; the two must agree, and the recomputed bound must respect the budget.
"""

from __future__ import annotations

import numpy as np
import pytest

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.risk import M_TOL, plan_risk, risk_bound
from safeguard_core.contract.errors import InputError
from safeguard_core.planning.safeguard import RiskState, Safeguard, SafeguardConfig


@pytest.fixture(scope="module")
def stack():
    return load_scenario().build(Session())


@pytest.fixture(scope="module")
def unbudgeted(stack):
    """The demo world's safeguarded plan without a risk budget, and its bound."""
    plan = Safeguard(stack, SafeguardConfig(max_candidates=60)).plan(np.random.default_rng(0))
    return plan, plan_risk(stack, plan.reference, stack.scenario.world)


def test_every_step_of_a_safeguarded_plan_is_certified_at_least_at_m_on_its_own_sets(stack, unbudgeted):
    """Each executed step was checked at level m on the safety analysis' sets (reach at m), so bisecting those sets
    finds m* >= m - M_TOL everywhere. The plan's reported bound comes from the risk analysis (reach at RISK_LEVEL,
    wider linearization boxes); it is a probability, in (0, 1]."""
    from safeguard_core.analysis.reach import reach
    from safeguard_core.analysis.risk import certified_levels

    plan, risk = unbudgeted
    m = stack.scenario.m
    assert plan.reference.n_steps > 15, "the plan must have executed segments for this to test anything"
    pos = reach(
        plan.reference,
        stack.dynamics,
        stack.sensor,
        stack.estimator,
        stack.controller,
        stack.set_type,
        m,
        P0=stack.estimator.P0,
        linearization=stack.scenario.linearization,
    ).position
    levels = certified_levels(pos, stack.collision_checker, stack.scenario.world.obstacles)
    assert np.min(levels) >= m - M_TOL
    assert np.sum(levels < 8.0) > 10, "the plan must pass near the obstacles"
    assert risk.levels.shape == (plan.reference.n_steps + 1,)
    assert 0.0 < risk.bound <= 1.0 and risk.error is None


@pytest.mark.parametrize("fraction", [0.8, 0.4])
def test_a_risk_budget_holds_for_the_recomputed_plan_bound(stack, unbudgeted, fraction):
    """A budget below the unbudgeted plan's bound binds: the plan changes, and its bound recomputed on the whole
    executed reference stays within the budget (the per-segment terms Algorithm 1 summed agree with it)."""
    _, free = unbudgeted
    assert free.bound > 1e-3, "the demo world's plan must pass close enough to an obstacle for a budget to bind"
    budget = fraction * free.bound
    plan = Safeguard(stack, SafeguardConfig(max_candidates=60, max_risk=budget)).plan(np.random.default_rng(0))
    assert plan.reference.n_steps > 0, "a plan that never left the start tests nothing"
    assert plan.certificate.risk_bound <= budget
    got = recomputed_bound(stack, plan)
    assert got <= budget * (1 + 1e-9)
    assert got < free.bound


def recomputed_bound(stack, plan):
    """The plan's bound recomputed independently of Algorithm 1's chain: one reach along the whole executed reference
    with its gain schedule (``plan_risk``), each step's level at least ``m`` (every executed step was certified at
    ``m`` by the safety check), the union bound over the steps."""
    levels = plan_risk(stack, plan.reference, stack.scenario.world, gains=plan.gains).levels
    return float(risk_bound(np.maximum(levels, stack.scenario.m)))


def test_without_accumulating_the_executed_risk_the_budget_would_be_broken(stack, unbudgeted, monkeypatch):
    """The budget must count what earlier segments already spent: with each segment judged alone (the spent part
    dropped), the recomputed plan bound exceeds the same budget. This shows the test above can fail."""
    _, free = unbudgeted
    budget = 0.4 * free.bound
    original = Safeguard._within_risk
    monkeypatch.setattr(
        Safeguard,
        "_within_risk",
        lambda self, refs, safe, offset, risk: original(self, refs, safe, offset, RiskState(0.0, risk.start)),
    )
    plan = Safeguard(stack, SafeguardConfig(max_candidates=60, max_risk=budget)).plan(np.random.default_rng(0))
    assert recomputed_bound(stack, plan) > budget


@pytest.mark.parametrize("bad", [0, -0.1, 1.5, float("nan"), True, "0.1"])
def test_a_bad_max_risk_is_refused(bad):
    with pytest.raises(InputError, match="max_risk: expected a collision-probability bound in"):
        SafeguardConfig(max_risk=bad)


def test_one_reach_along_the_executed_plan_gives_the_chained_segments_sets(stack, unbudgeted):
    """plan_risk analyses the executed reference in one reach from P0; Algorithm 1 analysed it segment by segment,
    each from the previous end set (the kit's chained_reach). Both must give the same sets (support functions
    within 1e-9), or the bound reported and the budget enforced would be about different sets."""
    from safeguard_core.analysis.reach import reach
    from safeguard_core.testing import chained_reach, plan_references

    plan, _ = unbudgeted
    sc = stack.scenario
    params = np.array([s.params for s in plan.segments if s.params is not None])
    segments, executed = plan_references(stack.dynamics, sc.world.start, params)
    np.testing.assert_allclose(executed.x, plan.reference.x, atol=1e-12)
    chained = chained_reach(
        segments,
        stack.dynamics,
        stack.sensor,
        stack.estimator,
        stack.controller,
        stack.set_type,
        sc.m,
        stack.estimator.P0,
        sc.linearization,
    )
    full = reach(
        plan.reference,
        stack.dynamics,
        stack.sensor,
        stack.estimator,
        stack.controller,
        stack.set_type,
        sc.m,
        P0=stack.estimator.P0,
        linearization=sc.linearization,
    ).position
    pieces = [
        r.position[(slice(0 if i == 0 else 1, seg.segment_end + 1 if i < len(chained) - 1 else None),)]
        for i, (r, seg) in enumerate(zip(chained, segments))
    ]
    directions = np.random.default_rng(0).normal(size=(8, 2))
    got = np.concatenate([np.stack([p.support(l, sc.m) for l in directions], -1) for p in pieces])
    want = np.stack([full.support(l, sc.m) for l in directions], -1)
    assert got.shape == want.shape == (plan.reference.n_steps + 1, 8)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_levels_known_from_the_check_give_the_same_levels_as_bisecting_from_scratch(stack, unbudgeted):
    """Under max_risk the safeguard bisects from lower = m (every step was certified at m); plan_risk bisects from
    scratch. On the same grid both must give exactly the same m* per step (the reference checker is monotone in m),
    or a plan at its budget would report a bound above it (seen: 0.030055 for max_risk 0.03 before they shared it)."""
    from safeguard_core.analysis.reach import reach
    from safeguard_core.analysis.risk import certified_levels

    plan, _ = unbudgeted
    sc = stack.scenario
    pos = reach(
        plan.reference,
        stack.dynamics,
        stack.sensor,
        stack.estimator,
        stack.controller,
        stack.set_type,
        sc.m,
        P0=stack.estimator.P0,
        linearization=sc.linearization,
    ).position
    kw = {"footprint": 0.0}
    scratch = certified_levels(pos, stack.collision_checker, sc.world.obstacles, **kw)
    known = certified_levels(pos, stack.collision_checker, sc.world.obstacles, lower=sc.m, **kw)
    assert np.sum(scratch < 8.0) > 10, "the plan must pass near obstacles for this to test the bisection"
    np.testing.assert_array_equal(known, scratch)
