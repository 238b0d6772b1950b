"""Algorithm 1 with time-indexed (``Moving``) obstacles: every segment is checked at its *global* time.

Segment ``n`` of a plan starts at global step ``15 n``; ``Safeguard.plan_segment`` passes that offset to
``is_reach_safe``, which evaluates ``obstacle.at(k)`` at ``k = offset … offset + 25``. Both tests build a
moving obstacle whose verdict for segment 2 depends on the offset, in opposite directions, and run the whole
of ``Safeguard.plan``: checking segment 2 at local time (offset 0) fails one of them either way. Single-core
about 1 s each (a few reach calls; the kernels are compiled and cached on disk).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.reach import reach
from safeguard_core.analysis.safety import is_reach_safe
from safeguard_core.contract.references import make_references
from safeguard_core.contract.world import Box, Moving
from safeguard_core.planning.safeguard import Safeguard, SafeguardConfig
from safeguard_core.scenarios.scenario import Stack
from tests.test_safeguard import ScriptedPlanner, StateTask  # per segment a mode and its samples; the last repeats

START = np.array([-6.0, 0.0, 0.0, 0.0])
STRAIGHT, STOP = (0.0, 0.5), (0.0, 0.0)
SEGMENT = 15  # steps per segment (DESIGN §6); segment 2 starts at global step 15
AWAY = Box([0.0, 100.0], [0.1, 0.1])  # where the moving obstacle is when it is "absent"


@pytest.fixture(scope="module")
def base():
    return load_scenario().build(Session())


def _stack(base, planner, obstacles):
    world = replace(base.scenario.world, start=START, obstacles=tuple(obstacles))
    sc = replace(base.scenario, world=world, max_segments=2)
    return Stack(sc, dict(base.parts, planner=planner, task=StateTask()))


def _segment2_safe(stack, offset):
    """Independent Eqn (14) for segment 2's straight mode from segment 1's end set, at a given time offset."""
    s, sc = stack, stack.scenario
    first = make_references(s.dynamics, START, np.array(STRAIGHT))
    second = make_references(s.dynamics, first.x[first.segment_end], np.array(STRAIGHT))
    parts = (s.dynamics, s.sensor, s.estimator, s.controller, s.set_type)
    r1 = reach(first, *parts, sc.m, P0=s.estimator.P0, linearization=sc.linearization)
    r2 = reach(second, *parts, sc.m, start=r1.end, linearization=sc.linearization)
    return bool(is_reach_safe(r2, s.collision_checker, sc.world.obstacles, sc.m, time_offset=offset))


def _plan_reverifies(stack, plan):
    """The whole executed reference, analysed from P0 at global time 0, misses the moving obstacle."""
    s, sc = stack, stack.scenario
    res = reach(
        plan.reference,
        s.dynamics,
        s.sensor,
        s.estimator,
        s.controller,
        s.set_type,
        sc.m,
        P0=s.estimator.P0,
        linearization=sc.linearization,
    )
    return bool(is_reach_safe(res, s.collision_checker, sc.world.obstacles, sc.m, time_offset=0))


def test_obstacle_that_arrives_at_segment_2s_global_time_is_avoided(base):
    """A wall ahead (x ∈ [−3.9, −2.1]) appears at global step 26 and stays, after segment 1's braking tail has
    ended (that tail stays behind x = −4.05). Segment 2's straight mode (global steps 15–40, its sets reach
    x = −4.4 by step 26) runs into it; at local time (0–25) its sets would miss the wall (the offset decides the
    sets' check; its rest state at x = −3 lies where the wall will be, which the rest-state check sees at either
    offset). Algorithm 1 must reject the mode and take the safe sample (stop: kv = 0)."""
    wall = Box([-3.0, 0.0], [0.9, 1.0])
    mv = Moving(lambda k: wall if k >= 26 else AWAY, forever=lambda k: [wall])  # it stays once there
    planner = ScriptedPlanner([(STRAIGHT, []), (STRAIGHT, [STRAIGHT, STOP])])
    stack = _stack(base, planner, [mv])
    sets_only = _stack(base, planner, [Moving(mv.obstacle_at)])  # no declared future: the steps' sets alone
    assert not _segment2_safe(sets_only, SEGMENT) and _segment2_safe(sets_only, 0)  # the offset decides
    assert not _segment2_safe(stack, 0)  # ... and the rest state lies in the wall's future
    plan = Safeguard(stack, SafeguardConfig(max_candidates=2, batch_size=2)).plan(np.random.default_rng(0))
    assert [s.choice for s in plan.segments] == ["mode", "sample"], plan.segments
    np.testing.assert_allclose(plan.segments[1].params, STOP)
    assert plan.segments[1].candidates_checked == 3
    assert _plan_reverifies(stack, plan)


def test_obstacle_gone_by_segment_2s_global_time_does_not_block_it(base):
    """A wall (x ∈ [−4.6, −3.0]) stands there during global steps 0–12 only; segment 1 stays behind x = −5.1
    until then. Segment 2 (global steps 15–40) never meets it, but its local steps 5–12 would: checked at local
    time, Algorithm 1 would refuse the mode and, with no samples, fall back to segment 1's fail-safe."""
    wall = Box([-3.8, 0.0], [0.8, 1.0])
    mv = Moving(lambda k: wall if k <= 12 else AWAY, forever=lambda k: [wall] if k <= 12 else [])  # gone for good
    planner = ScriptedPlanner([(STRAIGHT, []), (STRAIGHT, [])])
    stack = _stack(base, planner, [mv])
    assert _segment2_safe(stack, SEGMENT) and not _segment2_safe(stack, 0)  # the offset decides
    plan = Safeguard(stack, SafeguardConfig(max_candidates=0)).plan(np.random.default_rng(0))
    assert [s.choice for s in plan.segments] == ["mode", "mode"], plan.segments
    assert plan.outcome == "max-segments" and plan.reference.x.shape[0] == 2 * SEGMENT + 10 + 1
    assert _plan_reverifies(stack, plan)
