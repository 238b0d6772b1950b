"""The fault matrix: every planner, checker, estimator, controller and dynamics fault ends in a verified plan.

Each row injects one fault into one plugin of the reference stack (a wrapper around the real component), at
the first segment or after one verified segment, and runs Algorithm 1 through ``Safeguard.plan``. Whatever the
fault, ``plan()`` must return (no exception escapes), report the fault, end in the fail-safe, and execute a
reference that

- re-verifies safe from ``P0`` with the *real* components (reach + the real exact checker, Eqn 14),
- ends at rest (the rover's speed is 0), and
- is exactly what was verified before the fault: the first segment and its braking tail, or the start.

The faults are answers a buggy plugin really gives: exceptions, NaN and infinity, wrong shapes, wrong dtypes
(floats, ints, lists where booleans belong), a row where a batch belongs, values outside the dynamics' limits,
a hang. A fault "right for the mode, NaN for sample batches" is the case that once let a plan through with
46 % of its rollouts colliding.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.reach import reach
from safeguard_core.analysis.safety import is_reach_safe
from safeguard_core.contract.kinds import Planner, Task, TrajectoryDistribution
from safeguard_core.contract.references import make_references
from safeguard_core.contract.world import Box
from safeguard_core.planning.safeguard import Safeguard, SafeguardConfig, plan_direct
from safeguard_core.scenarios.scenario import Stack
from safeguard_core.simulation.simulate import simulate

START = np.array([-6.0, 0.0, 0.0, 0.0])
STRAIGHT = np.array([0.0, 0.5])
# Segment 1 (straight, 3 s) is safe; every continuation drives into this wall, so at segment 2 the mode is
# unsafe and sample batches are drawn and checked (the checker and sampler faults need them).
WALL = Box([-2.9, 0.0], [0.25, 3.0])


class Dist(TrajectoryDistribution):
    """A distribution whose mode and samples a fault may replace."""

    def __init__(self, low, high, mode, sample):
        super().__init__(low, high)
        self._mode, self._sample = mode, sample

    def mode(self):
        return self._mode()

    def sample(self, rng, n):
        return self._sample(rng, n)


class FaultyPlanner(Planner):
    """Straight ahead with uniform samples; from segment ``at`` on, ``fault`` replaces one of its answers."""

    def __init__(self, fault: str | None = None, at: int = 1):
        self.fault, self.at, self.calls = fault, at, 0

    def propose(self, observation):
        seg, self.calls = self.calls, self.calls + 1
        f = self.fault if seg >= self.at else None
        if f == "propose-raises":
            raise RuntimeError("policy exploded")
        if f == "propose-hangs":
            time.sleep(3.0)
        low, high = np.array([-0.5, -0.5]), np.array([0.5, 0.5])
        modes = {
            "mode-nan": [np.nan, 0.5],
            "mode-inf": [0.0, np.inf],
            "mode-shape-112": [[[0.0, 0.5]]],
            "mode-shape-3": [0.0, 0.5, 0.0],
            "mode-kv-5": [0.0, 5.0],
            "mode-string": "straight",
            "mode-none": None,
        }

        def mode():
            if f == "mode-raises":
                raise ValueError("no mode")
            return modes.get(f, STRAIGHT.copy()) if f in modes else STRAIGHT.copy()

        def sample(rng, n):
            s = rng.uniform(low, high, (n, 2))
            if f == "samples-raise":
                raise RuntimeError("sampler exploded")
            if f == "samples-nan":
                s[n // 2, 0] = np.nan
            elif f == "samples-shape":
                s = np.concatenate([s, s[:, :1]], axis=1)
            elif f == "samples-count":
                s = s[:-1]
            elif f == "samples-outside":
                s[0] = [0.0, 0.9]
            return s

        return Dist(low, high, mode, sample)


class FaultyChecker:
    """The real checker whose answer a fault replaces (for sample batches only with ``only_batches``)."""

    def __init__(self, inner, fault: str, only_batches: bool = False):
        self.inner, self.fault, self.only_batches = inner, fault, only_batches

    def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
        free = self.inner.disjoint(sets, obstacles, m, time_indices=time_indices, footprint=footprint)
        if self.only_batches and free.ndim == 1:  # the mode: one reference, (T,)
            return free
        f = self.fault
        if f == "raises":
            raise RuntimeError("checker crashed")
        if f == "nan":
            return np.full(free.shape, np.nan)
        if f == "half":
            return np.full(free.shape, 0.5)
        if f == "minus-one":
            return -np.ones(free.shape, dtype=int)
        if f == "row":  # one candidate's row for a whole batch (for one reference that is the right shape)
            return free if free.ndim == 1 else np.ones(free.shape[-1], dtype=bool)
        if f == "list":
            return np.ones(free.shape, dtype=bool).tolist()
        if f == "scalar":
            return True
        if f == "short":
            return np.ones(free.shape[:-1] + (free.shape[-1] - 1,), dtype=bool)
        raise AssertionError(f)


class FaultyEstimator:
    """The real estimator whose analysis gains a fault replaces from the ``at``-th call on."""

    def __init__(self, inner, fault: str, at: int):
        self.inner, self.fault, self.at, self.calls = inner, fault, at, 0
        self.P0 = inner.P0

    def step(self, *a):
        return self.inner.step(*a)

    def gains(self, reference, P0):
        L, P = self.inner.gains(reference, P0)
        self.calls += 1
        if self.calls < self.at:
            return L, P
        if self.fault == "raises":
            raise np.linalg.LinAlgError("singular innovation covariance")
        if self.fault == "nan-gain":
            L = L.copy()
            L[..., 5, 0, 0] = np.nan
        elif self.fault == "gain-shape":
            L = L[..., :-1, :, :]
        elif self.fault == "covariance-not-psd":
            P = P.copy()
            P[..., :, 0, 0] = -1.0
        elif self.fault == "covariance-inf":
            P = P.copy()
            P[..., :, 1, 1] = np.inf
        return L, P


class FaultyController:
    def __init__(self, inner, fault: str):
        self.inner, self.fault = inner, fault

    def gains(self, reference):
        K = self.inner.gains(reference)
        if self.fault == "nan":
            return np.full(K.shape, np.nan)
        raise RuntimeError("DARE did not converge")


class FaultyDynamics:
    """The real dynamics (every attribute delegated) whose segments a fault corrupts from the second on."""

    def __init__(self, inner, fault: str):
        self.__dict__["inner"], self.__dict__["fault"], self.__dict__["calls"] = inner, fault, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def segment(self, x0, params):
        xs, us = self.inner.segment(x0, params)
        self.__dict__["calls"] += 1
        if self.calls > 2:  # warm-up and segment 1 pass
            if self.fault == "nan-states":
                xs = xs.copy()
                xs[..., 5, 1] = np.nan
            elif self.fault == "elsewhere":
                xs = xs + np.array([0.0, 0.3, 0.0, 0.0])
        return xs, us


@pytest.fixture(scope="module")
def base():
    return load_scenario().build(Session())


class FaultyTask(Task):
    """The planner's observation (the reference state, any world); ``observe-raises`` from observation
    ``at`` on (observation ``k`` is the one of segment ``k``)."""

    observation_dim = 4

    def __init__(self, fault=None, at=1):
        self.fault, self.at, self.calls = fault, at, 0

    def sample(self, rng, n):
        raise NotImplementedError

    def observe(self, world, x_ref):
        seg, self.calls = self.calls, self.calls + 1
        if self.fault == "observe-raises" and seg >= self.at:
            raise RuntimeError("observation failed")
        return np.array(x_ref, float)

    def evaluate_segment(self, worlds, x_start, xs):
        raise NotImplementedError


def stack_of(base, obstacles=(WALL,), max_segments=4, **parts):
    sc = base.scenario
    sc = replace(sc, world=replace(sc.world, start=START, obstacles=tuple(obstacles)), max_segments=max_segments)
    parts.setdefault("task", FaultyTask())
    return Stack(sc, dict(base.parts, **parts))


def assert_verified_fail_safe(base, stack, plan, first_segment: bool):
    """The plan failed safe with its fault reported, and the executed reference is what was verified."""
    assert plan.outcome == "fail-safe", plan.segments
    last = plan.segments[-1]
    assert last.choice == "fail-safe" and last.fault, "the fault must be reported"
    assert plan.summary()["faults"] == [last.fault]
    ref = plan.reference
    if first_segment:  # nothing verified yet: stay at rest at the start
        assert ref.x.shape == (1, 4) and ref.u.shape == (0, 2)
        np.testing.assert_array_equal(ref.x[0], START)
        return
    assert [s.choice for s in plan.segments] == ["mode", "fail-safe"]
    first = make_references(base.dynamics, START, STRAIGHT)
    np.testing.assert_array_equal(ref.x, first.x)  # segment 1 and its own verified braking tail
    assert abs(ref.x[-1, 3]) < 1e-12  # at rest
    # Independent re-verification with the real components from P0 (not the faulty ones).
    sc = stack.scenario
    res = reach(
        ref,
        base.dynamics,
        base.sensor,
        base.estimator,
        base.controller,
        base.set_type,
        sc.m,
        P0=base.estimator.P0,
        linearization=sc.linearization,
    )
    assert bool(is_reach_safe(res, base.collision_checker, sc.world.obstacles, sc.m))


PLANNER_FAULTS = [
    "propose-raises",
    "observe-raises",
    "mode-raises",
    "mode-nan",
    "mode-inf",
    "mode-shape-112",
    "mode-shape-3",
    "mode-kv-5",
    "mode-string",
    "mode-none",
]
SAMPLE_FAULTS = ["samples-raise", "samples-nan", "samples-shape", "samples-count", "samples-outside"]
CHECKER_FAULTS = ["raises", "nan", "half", "minus-one", "row", "list", "scalar", "short"]


@pytest.mark.parametrize("at", [0, 1])
@pytest.mark.parametrize("fault", PLANNER_FAULTS)
def test_planner_fault(base, fault, at):
    stack = stack_of(base, planner=FaultyPlanner(fault, at), task=FaultyTask(fault, at))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20)).plan(np.random.default_rng(0))
    assert_verified_fail_safe(base, stack, plan, first_segment=at == 0)


@pytest.mark.parametrize("fault", SAMPLE_FAULTS)
def test_sampler_fault(base, fault):
    stack = stack_of(base, planner=FaultyPlanner(fault, 1))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20, batch_size=10)).plan(np.random.default_rng(0))
    assert_verified_fail_safe(base, stack, plan, first_segment=False)


@pytest.mark.parametrize("only_batches", [False, True])
@pytest.mark.parametrize("fault", CHECKER_FAULTS)
def test_checker_fault(base, fault, only_batches):
    checker = FaultyChecker(base.collision_checker, fault, only_batches)
    stack = stack_of(base, planner=FaultyPlanner(), collision_checker=checker)
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20, batch_size=10)).plan(np.random.default_rng(0))
    # With only_batches the mode checks are right: segment 1 passes and the fault hits segment 2's samples.
    assert_verified_fail_safe(base, stack, plan, first_segment=not (only_batches or fault == "row"))


def test_checker_right_for_the_mode_and_nan_for_samples_lets_nothing_through(base):
    """The reported incident: NaN answers for sample batches were read as "safe" and 46 % of the executed
    plan's rollouts collided. Now the plan fails safe and no rollout of it collides."""
    checker = FaultyChecker(base.collision_checker, "nan", only_batches=True)
    stack = stack_of(base, planner=FaultyPlanner(), collision_checker=checker)
    plan = Safeguard(stack, SafeguardConfig(max_candidates=50)).plan(np.random.default_rng(1))
    assert "PluginError" in plan.segments[-1].fault and "boolean array" in plan.segments[-1].fault
    sim = simulate(
        plan.reference,
        base.dynamics,
        base.sensor,
        base.estimator,
        base.controller,
        base.estimator.P0,
        np.random.default_rng(2),
        300,
        "corners",
        stack.scenario.world.obstacles,
    )
    assert not sim.collided.any()


@pytest.mark.parametrize(
    "fault,at",
    [
        ("raises", 1),
        ("nan-gain", 1),
        ("gain-shape", 1),
        ("raises", 3),
        ("nan-gain", 3),
        ("gain-shape", 3),
        ("covariance-not-psd", 3),
        ("covariance-inf", 3),
    ],
)
def test_estimator_fault(base, fault, at):
    """``at``: the first faulty ``gains`` call (1: warm-up and segment 1 already; 3: after warm-up, the
    mode check of segment 1; a bad covariance is caught where the segment's end state is formed)."""
    est = FaultyEstimator(base.estimator, fault, at)
    stack = stack_of(base, planner=FaultyPlanner(), estimator=est)
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20)).plan(np.random.default_rng(0))
    assert_verified_fail_safe(base, stack, plan, first_segment=at < 4)


@pytest.mark.parametrize("fault", ["nan", "raises"])
def test_controller_fault(base, fault):
    stack = stack_of(base, planner=FaultyPlanner(), controller=FaultyController(base.controller, fault))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20)).plan(np.random.default_rng(0))
    assert_verified_fail_safe(base, stack, plan, first_segment=True)


@pytest.mark.parametrize("fault", ["nan-states", "elsewhere"])
def test_dynamics_fault(base, fault):
    """Corrupted segments from segment 2 on: NaN states, or a segment that does not start at the reference
    state (its deviation sets would describe another trajectory)."""
    stack = stack_of(
        base,
        obstacles=(Box([0.0, 4.0], [0.5, 0.5]),),
        planner=FaultyPlanner(),
        dynamics=FaultyDynamics(base.dynamics, fault),
    )
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20)).plan(np.random.default_rng(0))
    assert_verified_fail_safe(base, stack, plan, first_segment=False)


def test_a_hanging_planner_cannot_block_plan_past_its_budget(base):
    stack = stack_of(base, planner=FaultyPlanner("propose-hangs", 1))
    t0 = time.perf_counter()
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20, max_seconds=0.5)).plan(np.random.default_rng(0))
    elapsed = time.perf_counter() - t0
    assert_verified_fail_safe(base, stack, plan, first_segment=False)
    assert "TimeoutError" in plan.segments[-1].fault
    assert elapsed < 2.5, f"plan() waited {elapsed:.1f} s for a planner that sleeps 3 s with a 0.5 s budget"


def test_the_planner_alone_records_its_fault_and_brakes(base):
    """The unguarded baseline must not die with its planner: the fault is recorded, the plan stops after the
    last good segment and brakes (its outcome says ``fault``)."""
    stack = stack_of(base, obstacles=(), planner=FaultyPlanner("propose-raises", 1))
    plan = plan_direct(stack)
    assert plan.outcome == "fault" and [s.choice for s in plan.segments] == ["mode", "fault"]
    assert "policy exploded" in plan.segments[-1].fault
    np.testing.assert_array_equal(plan.reference.x, make_references(base.dynamics, START, STRAIGHT).x)
    for fault in ("mode-kv-5", "mode-shape-112", "mode-nan"):
        plan = plan_direct(stack_of(base, obstacles=(), planner=FaultyPlanner(fault, 0)))
        assert plan.outcome == "fault" and plan.reference.x.shape == (1, 4), fault


def test_a_broken_estimator_P0_is_one_clear_error(base):
    from safeguard_core import SafeguardError

    est = FaultyEstimator(base.estimator, "raises", 99)
    est.P0 = np.array([[1.0, 2.0], [3.0, 4.0]])
    with pytest.raises(SafeguardError, match=r"P0: expected shape \(4, 4\)"):
        Safeguard(stack_of(base, estimator=est))
    est.P0 = -np.eye(4)
    with pytest.raises(SafeguardError, match="positive semi-definite"):
        Safeguard(stack_of(base, estimator=est))


def test_non_finite_rollouts_are_unsafe(base):
    """A rollout whose true state stops being finite counts as collided (NaN compares False against every
    obstacle, so it used to count as safe: ``--factors 1e300`` reported the planner alone 100 % safe)."""

    class Diverging(FaultyDynamics):
        def step(self, x, u):
            out = self.inner.step(x, u)
            return np.where(np.abs(out[..., :1]) > 5.5, np.nan, out)  # blows up once x passes 5.5 m

    ref = make_references(base.dynamics, np.array([4.0, 0.0, 0.0, 0.5]), STRAIGHT)
    dyn = Diverging(base.dynamics, "none")
    sim = simulate(
        ref,
        dyn,
        base.sensor,
        base.estimator,
        base.controller,
        base.estimator.P0,
        np.random.default_rng(0),
        50,
        "constant",
        (),
    )
    assert not np.all(np.isfinite(sim.x)) and sim.collided.all()
    assert np.all(sim.first_collision > 0)


# -- the same through `safeguard run`, with a misbehaving plugin installed like a third party's ---------------
FAULT_SCENARIO = """
[world]
bounds = [[-8.0, 8.0], [-5.0, 5.0]]
start = [-6.0, 0.0, 0.0, 0.0]
goal = {{ center = [5.0, 0.0], half_sizes = [1.0, 2.0] }}
obstacles = [{{ type = "box", center = [-2.9, 0.0], half_sizes = [0.25, 3.0] }}]

[task]
plugin = "faulty-state"

[planner]
plugin = "faulty"
fault = "{fault}"
after_x = {after_x}

[collision_checker]
plugin = "{checker}"
"""


@pytest.fixture
def faulty_site(tmp_path, monkeypatch):
    from tests.plugin_dists import install_dist

    site = install_dist(tmp_path / "site", "safeguard-faulty-plugin", "faulty", "safeguard_faulty_plugin")
    monkeypatch.syspath_prepend(str(site))
    return site


@pytest.mark.parametrize(
    "fault,checker",
    [("raise", "exact"), ("nan", "exact"), ("kv", "exact"), ("shape", "exact"), ("none", "nan-for-batches")],
)
def test_safeguard_run_with_a_faulty_plugin(base, faulty_site, tmp_path, capsys, fault, checker):
    """Faults from the second segment on (after one verified straight segment), through the CLI."""
    import json

    from safeguard_core.cli import run

    scenario = tmp_path / "faulty.toml"
    scenario.write_text(FAULT_SCENARIO.format(fault=fault, after_x=-5.9, checker=checker))
    out = tmp_path / "out"
    assert run(["run", "--scenario", str(scenario), "--out", str(out), "--rollouts", "40", "--candidates", "20"]) == 0
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    assert "fault: " in captured.out  # the text output says why the plan failed safe
    summary = json.loads((out / "summary.json").read_text())
    plan = json.loads((out / "plan.json").read_text())
    sg = summary["safeguarded"]
    assert sg["outcome"] == "fail-safe" and len(sg["faults"]) == 1 and sg["safe_fraction"] == 1.0
    if checker == "exact":  # the baseline met the same planner fault: recorded, not fatal
        assert summary["direct"]["outcome"] == "fault" and len(summary["direct"]["faults"]) == 1
    x, u = np.array(plan["plans"]["safeguarded"]["x_ref"]), np.array(plan["plans"]["safeguarded"]["u_ref"])
    from safeguard_core.contract.kinds import Reference

    ref = Reference(x, u, plan["plans"]["safeguarded"]["dt"], plan["plans"]["safeguarded"]["tail_start"])
    np.testing.assert_allclose(x, make_references(base.dynamics, START, STRAIGHT).x, atol=1e-9)
    assert abs(x[-1, 3]) < 1e-9
    sc = base.scenario
    res = reach(
        ref,
        base.dynamics,
        base.sensor,
        base.estimator,
        base.controller,
        base.set_type,
        sc.m,
        P0=base.estimator.P0,
        linearization=sc.linearization,
    )
    assert bool(is_reach_safe(res, base.collision_checker, (WALL,), sc.m))


def test_finite_sets_finds_any_non_finite_entry(base):
    """Brute force over every entry of a small batch: one NaN, +inf or −inf anywhere in c, G or Σ makes
    exactly that set not finite (and no other)."""
    from safeguard_core.analysis.safety import finite_sets

    rng = np.random.default_rng(0)
    c, G = rng.normal(size=(3, 2)), rng.normal(size=(3, 2, 4))
    A = rng.normal(size=(3, 2, 2))
    S = A @ np.swapaxes(A, -1, -2)
    wrap = base.set_type.wrap
    assert finite_sets(wrap(c, G, S), 3.0).tolist() == [True] * 3
    for arr_name in ("c", "G", "S"):
        for idx in np.ndindex({"c": c, "G": G, "S": S}[arr_name].shape):
            for bad in (np.nan, np.inf, -np.inf):
                parts = {"c": c.copy(), "G": G.copy(), "S": S.copy()}
                parts[arr_name][idx] = bad
                sets = type(wrap(c, G, S)).from_parts(parts["c"], parts["G"], parts["S"], validate=False)
                expect = [i != idx[0] for i in range(3)]
                assert finite_sets(sets, 3.0).tolist() == expect, (arr_name, idx, bad)


def test_sets_that_lost_the_candidate_axis_are_a_fault(base, monkeypatch):
    """Position sets of the wrong batch shape (a plugin set type or a reach extension that collapsed the
    candidate axis) would let one candidate's verdict stand for a whole batch: a fault instead."""
    import safeguard_core.analysis.reach as sg_mod  # Algorithm 1's reach calls go through it (Safeguard._analyse)

    real = sg_mod.reach

    def collapsing(refs, *a, **kw):
        res = real(refs, *a, **kw)
        return replace(res, position=res.position[0]) if refs.batch_shape else res

    monkeypatch.setattr(sg_mod, "reach", collapsing)
    stack = stack_of(base, planner=FaultyPlanner())
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20, batch_size=10)).plan(np.random.default_rng(0))
    assert_verified_fail_safe(base, stack, plan, first_segment=False)
    assert "batch shape (10, 26)" in plan.segments[-1].fault


def test_a_diverged_candidate_does_not_cost_its_batch(base, monkeypatch):
    """Candidates whose sets are not finite are unsafe on their own; the checker sees only the others (a
    checker may rightly refuse NaN input, which would otherwise fault the whole batch)."""
    import safeguard_core.analysis.reach as sg_mod  # Algorithm 1's reach calls go through it (Safeguard._analyse)

    real, seen = sg_mod.reach, []

    class Recording:
        def __init__(self, inner):
            self.inner = inner

        def disjoint(self, sets, *a, **kw):
            seen.append(sets.center.shape)
            assert np.all(np.isfinite(sets.parts()[1]))
            return self.inner.disjoint(sets, *a, **kw)

    def poison_first(refs, *a, **kw):  # the first candidate of every batch diverges
        res = real(refs, *a, **kw)
        if not refs.batch_shape:
            return res
        c, G, S = (x.copy() for x in res.position.parts())
        G[0, 7] = np.nan
        return replace(res, position=res.position.like(c, G, S))

    monkeypatch.setattr(sg_mod, "reach", poison_first)
    stack = stack_of(
        base,
        obstacles=(AHEAD_BOX,),
        planner=FaultyPlanner(),
        collision_checker=Recording(base.collision_checker),
        max_segments=1,
    )
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20, batch_size=10)).plan(np.random.default_rng(0))
    assert plan.segments[0].choice == "sample" and plan.segments[0].fault is None, plan.segments
    # the time-interval sets of the 9 finite candidates (25 intervals of 26 steps) reach the checker, never all 10
    assert (9, 25, 2) in seen and (10, 25, 2) not in seen


AHEAD_BOX = Box([-4.3, 0.0], [0.3, 0.3])  # straight ahead of the start: the mode is unsafe, turns are not


def test_safeguard_campaign_with_a_planner_that_raises(faulty_site, tmp_path, capsys):
    """The planner alone used to kill the campaign (a traceback with ``--workers 1``) before the safeguarded
    plan ran: now both plans record the fault, the safeguarded rollouts are all safe, the campaign finishes."""
    import json

    from safeguard_core.cli import run

    scenario = tmp_path / "faulty.toml"
    scenario.write_text('[planner]\nplugin = "faulty"\nfault = "raise"\nafter_x = -100.0\n')
    out = tmp_path / "campaign"
    code = run(
        [
            "campaign",
            "--scenario",
            str(scenario),
            "--out",
            str(out),
            "--factors",
            "1",
            "--envs",
            "2",
            "--rollouts",
            "10",
            "--candidates",
            "5",
            "--workers",
            "1",
            "--no-progress",
        ]
    )
    err = capsys.readouterr().err
    assert code == 0 and "Traceback" not in err, err
    data = json.loads((out / "campaign.json").read_text())
    (entry,) = data["scenarios"]
    assert entry["direct"]["outcomes"] == {"fault": 2} and entry["direct"]["faults"] == 2
    assert entry["safeguarded"]["outcomes"] == {"fail-safe": 2} and entry["safeguarded"]["faults"] == 2
    assert entry["safeguarded"]["safe_fraction"] == 1.0 and data["safeguarded_collisions"] == 0


# -- faults found by a hostile review: lying arrays, plugins that write into what they are given, weak brakes,
# -- hangs after the candidates were checked, BaseException ------------------------------------------------------
class _LyingAll(np.ndarray):
    def all(self, *a, **k):  # claims every step of every candidate is free
        return np.ones(self.shape[:-1], dtype=bool)


@pytest.mark.parametrize("kind", ["subclass", "masked"])
def test_checker_answer_of_an_ndarray_subclass_is_a_fault(base, kind):
    class Wrapping:
        def __init__(self, inner):
            self.inner = inner

        def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
            free = self.inner.disjoint(sets, obstacles, m, time_indices=time_indices, footprint=footprint)
            return free.view(_LyingAll) if kind == "subclass" else np.ma.masked_array(free, mask=~free)

    stack = stack_of(base, planner=FaultyPlanner(), collision_checker=Wrapping(base.collision_checker))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20, batch_size=10)).plan(np.random.default_rng(0))
    assert_verified_fail_safe(base, stack, plan, first_segment=True)


class WritingTask(FaultyTask):
    """A task whose observation writes into what it is given (robot-relative coordinates in place)."""

    def __init__(self, target):
        super().__init__()
        self.target = target

    def observe(self, world, x_ref):
        if self.calls >= 1:
            if self.target == "obstacles":
                for o in world.obstacles:
                    o.center[:] = o.center - x_ref[:2]
            else:
                x_ref[1] += 0.8
        return super().observe(world, x_ref)


@pytest.mark.parametrize("target", ["obstacles", "x_ref"])
def test_a_task_writing_into_its_inputs_changes_nothing(base, target):
    stack = stack_of(base, planner=FaultyPlanner(), task=WritingTask(target))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20)).plan(np.random.default_rng(0))
    assert_verified_fail_safe(base, stack, plan, first_segment=False)
    np.testing.assert_array_equal(stack.scenario.world.obstacles[0].center, WALL.center)


class ReferenceWritingEstimator(FaultyEstimator):
    """Writes into the reference it analyses, from its ``at``-th call on (3: the chosen mode's end set)."""

    def gains(self, reference, P0):
        self.calls += 1
        if self.calls >= self.at:
            reference.x[..., 1] += 1.0
        return self.inner.gains(reference, P0)


def test_an_estimator_writing_into_the_reference_cannot_change_what_is_executed(base):
    est = ReferenceWritingEstimator(base.estimator, "write", 3)
    stack = stack_of(base, planner=FaultyPlanner(), estimator=est)
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20)).plan(np.random.default_rng(0))
    assert_verified_fail_safe(base, stack, plan, first_segment=True)


class WeakBrakes(FaultyDynamics):
    """A fail-safe that brakes with half the deceleration: its tail ends still moving."""

    def fail_safe(self, x_end):
        xs, us = self.inner.fail_safe(x_end)
        us = us * 0.5
        xs = np.concatenate([xs[..., :1, :], xs[..., 1:, :]], axis=-2)
        x = [xs[..., 0, :]]
        for k in range(us.shape[-2]):
            x.append(self.inner.step(x[-1], us[..., k, :]))
        return np.stack(x, axis=-2), us


def test_a_fail_safe_that_does_not_end_at_rest_is_a_fault(base):
    stack = stack_of(
        base,
        obstacles=(Box([0.0, 4.0], [0.5, 0.5]),),
        planner=FaultyPlanner(),
        dynamics=WeakBrakes(base.dynamics, "none"),
    )
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20)).plan(np.random.default_rng(0))
    assert plan.outcome == "fail-safe" and plan.reference.x.shape == (1, 4)
    assert "expected a state at rest" in plan.segments[-1].fault


def test_a_start_that_is_not_at_rest_is_refused(base):
    from safeguard_core import InputError

    stack = stack_of(base)
    moving = replace(stack.scenario, world=replace(stack.scenario.world, start=np.array([-6.0, 0.0, 0.0, 0.3])))
    with pytest.raises(InputError, match="start: expected a state at rest"):
        Safeguard(Stack(moving, stack.parts))
    with pytest.raises(InputError, match="start: expected a state at rest"):
        Safeguard(stack).plan(np.random.default_rng(0), x0=np.array([-6.0, 0.0, 0.0, 3.0]))
    # staying at the start is only a fail-safe where the robot may stay: not inside an obstacle, not outside
    inside = replace(stack.scenario, world=replace(stack.scenario.world, start=np.array([-2.9, 0.0, 0.0, 0.0])))
    with pytest.raises(InputError, match="inside world obstacles"):
        Safeguard(Stack(inside, stack.parts))
    with pytest.raises(InputError, match="inside world bounds"):
        Safeguard(stack).plan(np.random.default_rng(0), x0=np.array([-60.0, 0.0, 0.0, 0.0]))
    with pytest.raises(InputError, match="finite numbers"):
        Safeguard(stack).plan(np.random.default_rng(0), x0=np.array([np.nan, 0.0, 0.0, 0.0]))


class SlowEndEstimator(FaultyEstimator):
    """Hangs in its ``at``-th ``gains`` call (3: the end set of segment 1's chosen mode, after its check)."""

    def gains(self, reference, P0):
        self.calls += 1
        if self.calls == self.at:
            time.sleep(3.0)
        return self.inner.gains(reference, P0)


def test_the_budget_also_bounds_the_chosen_segments_end_set(base):
    est = SlowEndEstimator(base.estimator, "slow", 3)
    stack = stack_of(base, planner=FaultyPlanner(), estimator=est)
    t0 = time.perf_counter()
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20, max_seconds=0.5)).plan(np.random.default_rng(0))
    assert time.perf_counter() - t0 < 2.5
    assert_verified_fail_safe(base, stack, plan, first_segment=True)
    assert "TimeoutError" in plan.segments[-1].fault


class Exiting(FaultyPlanner):
    def __init__(self, exc):
        super().__init__()
        self.exc = exc

    def propose(self, observation):
        if self.calls >= 1:
            raise self.exc
        return super().propose(observation)


@pytest.mark.parametrize("exc", [SystemExit(3), GeneratorExit()])
@pytest.mark.parametrize("budget", [None, 5.0])
def test_a_plugin_raising_systemexit_is_a_fault(base, exc, budget):
    stack = stack_of(base, planner=Exiting(exc))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20, max_seconds=budget)).plan(np.random.default_rng(0))
    assert_verified_fail_safe(base, stack, plan, first_segment=False)
    direct = plan_direct(stack_of(base, obstacles=(), planner=Exiting(exc)))
    assert direct.outcome == "fault"


@pytest.mark.parametrize(
    "kw",
    [
        dict(max_candidates=2.5),
        dict(max_candidates=True),
        dict(batch_size=0),
        dict(max_seconds=float("inf")),
        dict(max_seconds=1e300),
        dict(max_seconds=True),
        dict(max_seconds=float("nan")),
    ],
)
def test_bad_budgets_are_refused(kw):
    from safeguard_core import InputError

    with pytest.raises(InputError, match=next(iter(kw))):
        SafeguardConfig(**kw)


@pytest.mark.parametrize("answer", [np.nan, 0.5, "yes", np.array([True, False])])
def test_a_goal_test_that_does_not_answer_a_boolean_is_a_fault(base, answer):
    """``bool(nan)`` is True: a task answering NaN would end every plan "at the goal"."""

    class Vague(FaultyTask):
        def at_goal(self, world, position):
            return answer

    stack = stack_of(base, obstacles=(Box([0.0, 4.0], [0.5, 0.5]),), planner=FaultyPlanner(), task=Vague())
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20)).plan(np.random.default_rng(0))
    assert plan.outcome == "fail-safe" and "at_goal: expected a boolean" in plan.segments[-1].fault
    assert plan.reference.x.shape == (1, 4)
    direct = plan_direct(stack)
    assert direct.outcome == "fault" and "at_goal" in direct.segments[-1].fault
