"""``[safeguard] max_risk`` counts step 0: the plan bound ``Σ_k erfc(m*_k/√2)`` runs over every executed step, the
start set's included. The first segment's terms bring step 0 (later segments zero theirs: it is the previous segment's
end, counted there), so ``RiskState.spent`` after a segment is the sum of the certified terms of global steps
``0 … end``. A budget that forgot step 0 would accept plans whose certified bound exceeds ``max_risk`` by exactly
that term; the test below builds a world where the term is large enough for that to change the plan. Point checks
(``continuous=False``): the world is built so that the riskier mode passes the step sets; with time-interval sets it
does not, and their budget (each boundary step counted again) is tested in tests/test_intervals.py.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.special import erfc

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.risk import plan_risk
from safeguard_core.contract.world import Box
from safeguard_core.planning.safeguard import Safeguard, SafeguardConfig
from safeguard_core.scenarios.scenario import Stack
from tests.test_safeguard import ScriptedPlanner, StateTask

KINDS = ("dynamics", "sensor", "estimator", "controller", "set_type", "collision_checker")
#: The estimator's start covariance x25 (position standard deviation 0.05 m instead of 0.01 m): the start set is then
#: wide enough that an obstacle 0.2 m from the start gives step 0 a term of about 3e-4 (m* ≈ 3.6); at the default
#: P0 the same obstacle would give m* = 8 (the cap, a term of 1e-15) and step 0 could not matter.
P0 = [2.5e-3, 2.5e-3, 1e-5, 0.0]
#: Left of the start [-6, 0] facing +x: its lower edge y = 0.2 is 0.2 m from the start position.
BESIDE = Box([-6.0, 0.5], [0.3, 0.3])
STRAIGHT = [0.0, 0.5]  # drives along the obstacle: the riskier first segment (the mode)
AWAY = [-0.5, 0.5]  # turns right, away from it: the safer sample
LATER = [([0.3, 0.5], []), ([0.0, 0.5], [])]  # segments 2 and 3, far from the obstacle


@pytest.fixture(scope="module")
def base():
    return load_scenario().with_params("estimator", P0=P0).build(Session(), KINDS)


def scripted(base, first):
    """Three segments: ``first`` = (mode, samples) of segment 1, then ``LATER``; the one obstacle ``BESIDE``."""
    sc = base.scenario
    sc = replace(sc, world=replace(sc.world, obstacles=(BESIDE,)), max_segments=3)
    return Stack(sc, dict(base.parts, planner=ScriptedPlanner([first] + LATER), task=StateTask()))


def unbudgeted_bound(base, first_params):
    """The certified bound of the plan that takes ``first_params`` and then ``LATER`` (no budget), and its step-0
    term."""
    plan = Safeguard(scripted(base, (first_params, [])), SafeguardConfig(max_candidates=0, continuous=False)).plan(
        np.random.default_rng(0)
    )
    assert [s.choice for s in plan.segments] == ["mode"] * 3
    return plan.certificate.risk_bound, float(erfc(plan.certificate.levels[0] / np.sqrt(2.0)))


def test_the_risk_budget_counts_the_start_sets_term(base, monkeypatch):
    """With ``max_risk`` between the straight plan's bound without and with step 0's term, the safeguard must refuse
    the straight mode (its certified bound is over budget only because of step 0) and take the safer sample; the
    executed plan's certified bound, the same bound summed here from the certificate's levels over all steps
    (step 0 included), and an independent risk analysis of the executed reference (``plan_risk``: one reach from
    ``P0``) all stay within ``max_risk``. Each segment's ``RiskState.spent`` must be the certified terms of steps
    ``0 … its end``.

    The budget is ``B_straight − T0/2`` (``T0 ≈ 3.4e-4`` the step-0 term, ``B_straight ≈ 1.35e-2``): a budget that
    forgot step 0 sees the straight plan at ``B_straight − T0 <= max_risk`` and executes it, certified at
    ``B_straight`` > ``max_risk`` (measured with step 0 zeroed for the first segment as well: certified bound
    0.013526 for max_risk 0.013357; with it zeroed only in ``verify_chosen``, the plan is unchanged but ``spent``
    after segment 1 is 0.002177 instead of 0.002515, short by T0). Deterministic (scripted planner, no draws)."""
    straight, t0 = unbudgeted_bound(base, STRAIGHT)
    away, t0_away = unbudgeted_bound(base, AWAY)
    assert t0 == t0_away > 1e-4, "step 0's term must not be negligible"
    budget = straight - 0.5 * t0
    assert straight - t0 <= budget < straight and away < budget  # only step 0 tells the two budgets apart

    spent = []
    original = Safeguard.verify_chosen

    def spy(self, ref, start, time_offset, risk):
        out = original(self, ref, start, time_offset, risk)
        spent.append((time_offset + ref.segment_end, out[4].spent))  # (end, K, sets, levels, risk, chord)
        return out

    monkeypatch.setattr(Safeguard, "verify_chosen", spy)
    stack = scripted(base, (STRAIGHT, [AWAY]))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=1, max_risk=budget, continuous=False)).plan(
        np.random.default_rng(0)
    )
    cert = plan.certificate

    assert cert.risk_bound <= budget, (
        f"certified bound {cert.risk_bound:.6g} exceeds max_risk {budget:.6g} "
        f"(by {cert.risk_bound - budget:.3g}; step 0's term is {t0:.3g})"
    )
    levels = np.asarray(cert.levels)
    assert levels.shape == (plan.reference.n_steps + 1,)
    terms = erfc(levels / np.sqrt(2.0))  # every executed step, step 0 included
    assert terms[0] == pytest.approx(t0, rel=1e-12)
    assert float(np.sum(terms)) <= budget * (1 + 1e-9)
    again = plan_risk(stack, plan.reference, stack.scenario.world, gains=plan.gains).levels
    assert float(np.sum(erfc(np.maximum(again, stack.scenario.m) / np.sqrt(2.0)))) <= budget * (1 + 1e-9)

    assert [s.choice for s in plan.segments] == ["sample", "mode", "mode"]
    np.testing.assert_allclose(plan.segments[0].params, AWAY)
    assert [end for end, _ in spent] == [15, 30, 45] == [15 * (i + 1) for i in range(len(plan.segments))]
    for end, got in spent:
        assert got == pytest.approx(float(np.sum(terms[: end + 1])), rel=1e-12), end
