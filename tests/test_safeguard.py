"""Algorithm 1: each branch (mode safe; a safe sample closest to the mode; none safe -> previous
fail-safe), every injected fault ending in the verified fail-safe, and the executed plan re-verified."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.reach import reach
from safeguard_core.analysis.safety import is_reach_safe
from safeguard_core.contract.kinds import Planner, Task, TrajectoryDistribution
from safeguard_core.contract.references import make_references
from safeguard_core.contract.world import Box
from safeguard_core.planning.safeguard import Safeguard, SafeguardConfig
from safeguard_core.scenarios.scenario import Stack

START = np.array([-6.0, 0.0, 0.0, 0.0])
LOW, HIGH = np.array([-0.5, -0.5]), np.array([0.5, 0.5])


@dataclass
class ListDistribution(TrajectoryDistribution):
    """Mode and samples given explicitly (samples are handed out in order)."""

    the_mode: np.ndarray = None  # type: ignore[assignment]
    samples: np.ndarray = None  # type: ignore[assignment]

    def mode(self):
        return self.the_mode

    def sample(self, rng, n):
        out, self.samples = self.samples[:n], self.samples[n:]
        return out


class StateTask(Task):
    """A task whose observation is the reference state, in any world (the scripted planners ignore it)."""

    observation_dim = 4

    def sample(self, rng, n):
        raise NotImplementedError("StateTask has no random worlds")

    def observe(self, world, x_ref):
        return np.array(x_ref, float)

    def evaluate_segment(self, worlds, x_start, xs):
        raise NotImplementedError("StateTask has no training reward")


class ScriptedPlanner(Planner):
    """Per segment: a mode and a list of samples; ``fail`` injects a fault at a segment."""

    def __init__(self, script, fail=None):
        self.script, self.fail, self.calls = script, fail or {}, 0

    def propose(self, observation):
        i = min(self.calls, len(self.script) - 1)
        self.calls += 1
        kind = self.fail.get(i)
        if kind == "raise":
            raise RuntimeError("planner exploded")
        mode, samples = self.script[i]
        mode = np.array([np.nan, 0.5]) if kind == "nan" else np.asarray(mode, float)
        return ListDistribution(LOW, HIGH, mode, np.asarray(samples, float).reshape(-1, 2))


@pytest.fixture(scope="module")
def base():
    return load_scenario().build(Session())


def stack_with(base, planner, obstacles, checker=None, max_segments=20):
    sc = base.scenario
    world = replace(sc.world, start=START, obstacles=tuple(obstacles))
    sc = replace(sc, world=world, max_segments=max_segments)
    parts = dict(base.parts, planner=planner, task=StateTask())
    if checker is not None:
        parts["collision_checker"] = checker
    return Stack(sc, parts)


def safe_single(stack, params, start=None, x0=START):
    """Independent check of one candidate from the start: Eqn (14) via reach + checker."""
    s, sc = stack, stack.scenario
    ref = make_references(s.dynamics, x0, np.asarray(params, float))
    res = reach(
        ref,
        s.dynamics,
        s.sensor,
        s.estimator,
        s.controller,
        s.set_type,
        sc.m,
        P0=s.estimator.P0,
        linearization=sc.linearization,
    )
    return bool(is_reach_safe(res, s.collision_checker, sc.world.obstacles, sc.m))


def verify_plan(stack, plan):
    """The executed reference (all segments + final tail) is safe by the same analysis from the start."""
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
    return bool(is_reach_safe(res, s.collision_checker, sc.world.obstacles, sc.m))


AHEAD = Box([-4.3, 0.0], [0.3, 0.3])  # right in front of the start: straight ahead is unsafe


def test_mode_safe_is_taken(base):
    planner = ScriptedPlanner([((0.0, 0.5), [])])
    stack = stack_with(base, planner, [Box([0.0, 4.0], [0.5, 0.5])], max_segments=2)
    plan = Safeguard(stack, SafeguardConfig(max_candidates=50)).plan(np.random.default_rng(0))
    assert [s.choice for s in plan.segments] == ["mode", "mode"]
    assert all(s.candidates_checked == 1 for s in plan.segments)
    assert plan.outcome == "max-segments"
    assert verify_plan(stack, plan)


def test_unsafe_mode_takes_the_safe_sample_closest_to_the_mode(base):
    samples = np.array([[0.0, 0.45], [0.5, 0.5], [-0.45, 0.5], [0.3, 0.5], [0.05, 0.5], [-0.3, 0.4], [0.1, 0.3]])
    planner = ScriptedPlanner([((0.0, 0.5), samples)])
    stack = stack_with(base, planner, [AHEAD], max_segments=1)
    assert not safe_single(stack, (0.0, 0.5))
    safe = [safe_single(stack, p) for p in samples]
    assert any(safe) and not all(safe), safe
    dist = np.where(safe, np.linalg.norm(samples - [0.0, 0.5], axis=1), np.inf)
    expected = samples[int(np.argmin(dist))]
    plan = Safeguard(stack, SafeguardConfig(max_candidates=len(samples), batch_size=3)).plan(np.random.default_rng(0))
    seg = plan.segments[0]
    assert seg.choice == "sample"
    np.testing.assert_allclose(seg.params, expected)
    assert seg.candidates_checked == 1 + len(samples)
    assert verify_plan(stack, plan)


def test_trajectory_distance_can_choose_differently(base):
    samples = np.array([[0.5, 0.5], [-0.45, 0.5], [0.3, 0.5], [-0.3, 0.4]])
    planner = ScriptedPlanner([((0.0, 0.5), samples)])
    stack = stack_with(base, planner, [AHEAD], max_segments=1)
    plan = Safeguard(stack, SafeguardConfig(max_candidates=4, distance="trajectory")).plan(np.random.default_rng(0))
    safe = np.array([safe_single(stack, p) for p in samples])
    mode_ref = make_references(stack.dynamics, START, np.array([0.0, 0.5]))
    refs = make_references(stack.dynamics, np.broadcast_to(START, (4, 4)), samples)
    d = np.mean(np.linalg.norm(refs.x[:, :16, :2] - mode_ref.x[:16, :2], axis=-1), axis=-1)
    expected = samples[int(np.argmin(np.where(safe, d, np.inf)))]
    np.testing.assert_allclose(plan.segments[0].params, expected)


def test_none_safe_executes_the_previous_fail_safe(base):
    # segment 1: straight (safe); segment 2: everything drives into a wall -> keep segment 1's braking tail
    wall = Box([-2.9, 0.0], [0.25, 3.0])
    unsafe = np.array([[0.0, 0.5], [0.1, 0.5], [-0.1, 0.5]])
    planner = ScriptedPlanner([((0.0, 0.5), []), ((0.0, 0.5), unsafe)])
    stack = stack_with(base, planner, [wall], max_segments=5)
    plan = Safeguard(stack, SafeguardConfig(max_candidates=3)).plan(np.random.default_rng(0))
    assert [s.choice for s in plan.segments] == ["mode", "fail-safe"]
    assert plan.outcome == "fail-safe" and plan.failsafe_used
    first = make_references(stack.dynamics, START, np.array([0.0, 0.5]))
    np.testing.assert_allclose(plan.reference.x, first.x)  # segment 1 + its own verified braking tail
    assert abs(plan.reference.x[-1, 3]) < 1e-12  # stopped
    assert verify_plan(stack, plan)


def test_nothing_safe_on_the_first_segment_stays_at_rest(base):
    planner = ScriptedPlanner([((0.0, 0.5), [[0.0, 0.4]])])
    stack = stack_with(base, planner, [Box([-5.4, 0.0], [0.3, 3.0])])
    plan = Safeguard(stack, SafeguardConfig(max_candidates=1)).plan(np.random.default_rng(0))
    assert plan.outcome == "fail-safe"
    assert plan.reference.x.shape[0] == 1 and plan.reference.u.shape[0] == 0
    np.testing.assert_allclose(plan.reference.x[0], START)


class BrokenChecker:
    def __init__(self, inner, fail_on_call):
        self.inner, self.fail_on_call, self.calls = inner, fail_on_call, 0

    def disjoint(self, *a, **kw):
        self.calls += 1
        if self.calls == self.fail_on_call:
            raise RuntimeError("checker crashed")
        return self.inner.disjoint(*a, **kw)


@pytest.mark.parametrize("fault", ["raise", "nan", "checker", "overrun", "bad-samples"])
def test_every_fault_ends_in_the_verified_fail_safe(base, fault):
    script = [((0.0, 0.5), []), ((0.0, 0.5), [[0.2, 0.5]] * 4)]
    planner = ScriptedPlanner(script, fail={1: fault} if fault in ("raise", "nan") else None)
    # checker calls: segment 1's mode check, its re-check on the private copy (verify_chosen), then segment 2's mode
    checker = BrokenChecker(base.collision_checker, fail_on_call=3) if fault == "checker" else None
    obstacles = [Box([0.0, 4.0], [0.5, 0.5])]
    if fault == "bad-samples":  # mode unsafe at segment 2 and samples outside the limits
        planner = ScriptedPlanner([((0.0, 0.5), []), ((0.0, 0.5), [[0.9, 0.5]] * 4)])
        obstacles = [Box([-3.5, 0.0], [0.3, 3.0])]
    stack = stack_with(base, planner, obstacles, checker=checker, max_segments=4)
    config = SafeguardConfig(max_candidates=4)
    if fault == "overrun":
        ticks = iter(np.arange(0.0, 1e6, 1.0))
        config = SafeguardConfig(max_candidates=4, max_seconds=1e9)
        sg = Safeguard(stack, config, clock=lambda: next(ticks))
        sg.plan_segment_orig = sg.plan_segment
        calls = {"n": 0}

        def slow(*a, **kw):  # the second segment's mode check takes "forever"
            calls["n"] += 1
            if calls["n"] == 2:
                sg.config = replace(config, max_seconds=0.5)
            return sg.plan_segment_orig(*a, **kw)

        sg.plan_segment = slow
    else:
        sg = Safeguard(stack, config)
    plan = sg.plan(np.random.default_rng(0))
    assert plan.outcome == "fail-safe", plan.segments
    assert plan.segments[0].choice == "mode" and plan.segments[1].choice == "fail-safe"
    assert plan.segments[1].fault, "the fault must be reported"
    first = make_references(stack.dynamics, START, np.array([0.0, 0.5]))
    np.testing.assert_allclose(plan.reference.x, first.x)
    assert verify_plan(stack, plan)


def test_reaching_the_goal_stops_and_brakes(base):
    sc = base.scenario
    world = replace(sc.world, start=np.array([3.5, 0.0, 0.0, 0.0]), obstacles=())
    stack = Stack(
        replace(sc, world=world), dict(base.parts, planner=ScriptedPlanner([((0.0, 0.5), [])]), task=StateTask())
    )
    plan = Safeguard(stack).plan(np.random.default_rng(0))
    assert plan.outcome == "goal" and len(plan.segments) == 1
    assert abs(plan.reference.x[-1, 3]) < 1e-12


def test_budget_and_distance_are_validated():
    from safeguard_core import InputError

    with pytest.raises(InputError, match="distance"):
        SafeguardConfig(distance="euclid")
    with pytest.raises(InputError, match="max_seconds"):
        SafeguardConfig(max_seconds=0)


def test_real_planner_run_is_verified_end_to_end(base):
    plan = Safeguard(base, SafeguardConfig(max_candidates=100)).plan(np.random.default_rng(0))
    assert plan.outcome in ("goal", "fail-safe", "max-segments")
    assert verify_plan(base, plan)


def test_plan_warms_the_checker_up_before_the_first_timed_segment(base):
    """The compiled 2-D checker compiles on first use (about 12 s on a fresh install): ``Safeguard.warm_up`` calls the
    checker's optional ``warm_up(dim)`` before any segment is timed, once per plan, with the position dimension; a
    checker whose warm-up raises still plans (its fault, if any, shows in the first segment)."""
    calls = []
    real = base.collision_checker

    class Spy(type(real)):
        def warm_up(self, dim):
            calls.append((dim, len(segments_timed)))
            if dim == 2 and len(calls) > 1:
                raise RuntimeError("warm-up trouble")
            super().warm_up(dim)

    segments_timed: list[float] = []

    def clock():
        segments_timed.append(0.0)
        return float(len(segments_timed))

    stack = Stack(base.scenario, dict(base.parts, collision_checker=Spy()))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20), clock=clock).plan(np.random.default_rng(0))
    assert calls == [(2, 0)], "warm_up must run once, with the position dimension, before the first segment's clock"
    again = Safeguard(stack, SafeguardConfig(max_candidates=20)).plan(np.random.default_rng(0))
    assert len(calls) == 2 and again.outcome == plan.outcome and again.reference.x.shape == plan.reference.x.shape
