"""Samplers (Algorithm 1's candidate draws): a sampler decides what is tried, never what is accepted.

Garbage from a sampler is a fault ending in the verified fail-safe; a hostile but well-formed sampler cannot get an
unsafe segment executed (checked against the kit's brute-force oracle, independent of the exact checker); the
``cem`` sampler does what it is for (finds safe candidates closer to the mode than ``random`` in the same budget).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from safeguard_core import Session, load_scenario
from safeguard_core.contract.kinds import CandidateStream, Sampler
from safeguard_core.planning.safeguard import Safeguard, SafeguardConfig
from safeguard_core.scenarios.files import resolve_scenario
from safeguard_core.scenarios.scenario import Stack
from safeguard_core.testing import brute_force_2d, chained_reach, plan_references


@pytest.fixture(scope="module")
def base():
    return load_scenario().build(Session())


def with_sampler(base, sampler, **world):
    sc = base.scenario
    if world:
        sc = replace(sc, world=replace(sc.world, **world))
    return Stack(sc, dict(base.parts, sampler=sampler))


class Garbage(Sampler):
    """Proposes ``kind`` of garbage; records every stream it began."""

    def __init__(self, kind: str) -> None:
        self.kind, self.streams = kind, []

    def begin(self, distribution, mode, rng):
        outer = self

        class Stream(CandidateStream):
            def propose(self, n):
                if outer.kind == "raise":
                    raise RuntimeError("no candidates today")
                good = distribution.sample(rng, n)
                return {
                    "nan": np.full_like(good, np.nan),
                    "outside": good * 10.0,
                    "shape": good[:-1] if n > 1 else good[:0],
                    "strings": [["a", "b"]] * n,
                }[outer.kind]

        stream = Stream()
        self.streams.append(stream)
        return stream


@pytest.mark.parametrize("kind", ["nan", "outside", "shape", "strings", "raise"])
def test_a_sampler_that_returns_garbage_ends_in_the_verified_fail_safe(base, kind):
    stack = with_sampler(base, Garbage(kind))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=50)).plan(np.random.default_rng(0))
    assert stack.sampler.streams, "the scenario must need samples for this test to mean anything"
    assert plan.outcome == "fail-safe"
    last = plan.segments[-1]
    assert last.choice == "fail-safe" and last.fault and ("sampler" in last.fault or "no candidates" in last.fault)
    assert all(s.choice == "mode" for s in plan.segments[:-1])  # only verified modes were executed before
    ref = plan.reference
    assert abs(ref.x[-1, 3]) < 1e-12  # it ends at rest


class Hostile(Sampler):
    """Well-formed candidates that drive at full speed into the nearest obstacle whenever it can: whatever the
    planner wanted, it proposes the corner of the parameter box that turns toward the first box."""

    def begin(self, distribution, mode, rng):
        class Stream(CandidateStream):
            def __init__(self):
                self.seen = []

            def propose(self, n):
                corner = np.array([0.5, 0.5]) if rng.random() < 0.5 else np.array([-0.5, 0.5])
                jitter = rng.uniform(-0.02, 0.02, size=(n, 2))
                return np.clip(corner + jitter, -0.5, 0.5)

            def update(self, params, safe, distance):
                assert not params.flags.writeable and not safe.flags.writeable and not distance.flags.writeable
                assert safe.dtype == bool and np.all(np.isinf(distance[~safe]))
                self.seen.append(int(safe.sum()))

        return Stream()


def test_a_hostile_sampler_cannot_get_an_unsafe_segment_executed(base):
    """Oracle: the executed plan re-analysed segment by segment (as Algorithm 1 chains them) and every step's set
    tested against the obstacles by the kit's brute-force point oracle (explicit boundary points, no checker
    code): no step may be surely hitting an obstacle."""
    stack = with_sampler(base, Hostile())
    plan = Safeguard(stack, SafeguardConfig(max_candidates=100)).plan(np.random.default_rng(3))
    executed = [s for s in plan.segments if s.params is not None]
    assert any(s.choice == "sample" for s in executed) or plan.outcome == "fail-safe"
    sc, dyn = stack.scenario, stack.dynamics
    segs, _ = plan_references(dyn, np.asarray(sc.world.start, float), np.array([s.params for s in executed]))
    results = chained_reach(
        segs, dyn, stack.sensor, stack.estimator, stack.controller, stack.set_type, sc.m, np.asarray(stack.estimator.P0)
    )
    for i, (seg, res) in enumerate(zip(segs, results)):
        hit, _ = brute_force_2d(res.position, sc.world.obstacles, sc.m, sc.world.footprint)
        assert not hit.any(), f"segment {i}: step {int(np.argmax(hit))} of an executed set hits an obstacle"


def test_each_segment_gets_a_fresh_stream_and_the_default_is_random(base):
    class Counting(Sampler):
        def __init__(self):
            self.begun = 0

        def begin(self, distribution, mode, rng):
            self.begun += 1
            assert not mode.flags.writeable

            class Stream(CandidateStream):
                def propose(self, n):
                    return distribution.sample(rng, n)

            return Stream()

    counting = Counting()
    plan = Safeguard(with_sampler(base, counting)).plan(np.random.default_rng(0))
    sampled = sum(s.choice in ("sample", "fail-safe") and s.candidates_checked > 1 for s in plan.segments)
    assert counting.begun == sampled >= 1
    # the same draws as the default sampler (random: the planner's distribution), so the same plan
    default = Safeguard(base).plan(np.random.default_rng(0))
    np.testing.assert_array_equal(plan.reference.x, default.reference.x)
    assert [s.choice for s in plan.segments] == [s.choice for s in default.segments]


def test_the_scenario_chooses_the_sampler_and_its_budget():
    session = Session()
    sc = resolve_scenario(
        None,
        [
            "safeguard.sampler=cem",
            "safeguard.max_candidates=40",
            "safeguard.batch_size=20",
            "safeguard.sampler_options.elite_fraction=0.5",
        ],
        session=session,
    )
    stack = sc.build(session)
    assert type(stack.sampler).__name__ == "CEMSampler" and stack.sampler.elite_fraction == 0.5
    cfg = SafeguardConfig.from_scenario(sc)
    assert (cfg.max_candidates, cfg.batch_size, cfg.max_seconds, cfg.distance) == (40, 20, None, "parameter")
    assert SafeguardConfig.from_scenario(sc, max_candidates=7).max_candidates == 7
    shown = sc.resolve(session)["safeguard"]
    assert shown["sampler"] == "cem" and shown["sampler_options"]["smoothing"] == 0.7  # defaults filled in


# -- cem does what it is for ---------------------------------------------------------------------------
class Uniform:
    """A planner distribution: uniform over the box (no information about where safety is)."""

    def __init__(self, low, high):
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)

    def mode(self):
        return np.zeros(2)

    def sample(self, rng, n):
        return rng.uniform(self.low, self.high, size=(n, 2))


def _search(sampler, seed, budget=200, batch=20):
    """Algorithm 1's loop on a synthetic problem: safe iff ``p0 >= 0.3 + 0.2 p1²`` (a curved boundary), mode at 0;
    returns the distance of the best safe candidate found."""
    rng = np.random.default_rng(seed)
    stream = sampler.begin(Uniform([-1, -1], [1, 1]), np.zeros(2), rng)
    best = np.inf
    for _ in range(budget // batch):
        p = stream.propose(batch)
        assert p.shape == (batch, 2) and np.all(np.abs(p) <= 1)
        safe = p[:, 0] >= 0.3 + 0.2 * p[:, 1] ** 2
        d = np.where(safe, np.linalg.norm(p, axis=1), np.inf)
        best = min(best, d.min())
        stream.update(p, safe, d)
    return best


def test_cem_finds_safe_candidates_closer_to_the_mode_than_random_in_the_same_budget():
    """The closest safe point is at distance 0.3. Over 40 seeds, CEM's best candidate after 200 draws is closer to
    it than random's in most seeds and on average (measured: mean excess 0.0034 against random's 0.070, closer in
    39 of 40 seeds; with its mean never refit, CEM's excess is 0.041 and it is closer in 25 of 40: this fails)."""
    from safeguard_reference.samplers import CEMSampler

    from safeguard_core.planning.sampling import RandomSampler

    class Box:
        param_low, param_high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])

    cem, rnd = CEMSampler(dynamics=Box()), RandomSampler()
    c = np.array([_search(cem, s) for s in range(40)])
    r = np.array([_search(rnd, s) for s in range(40)])
    assert np.all(c >= 0.3 - 1e-12) and np.all(r >= 0.3 - 1e-12)  # nothing unsafe counted
    assert (c - 0.3).mean() < 0.5 * (r - 0.3).mean(), ((c - 0.3).mean(), (r - 0.3).mean())
    assert np.mean(c < r) > 0.7


class _Unprintable(Exception):
    def __str__(self):
        raise RuntimeError("the message itself fails")


class _NotAString(Exception):
    def __str__(self):
        return 5  # noqa: PLE0307 - str() raises TypeError (the point)


class Raising(Sampler):
    def __init__(self, exc):
        self.exc = exc

    def begin(self, distribution, mode, rng):
        exc = self.exc

        class Stream(CandidateStream):
            def propose(self, n):
                raise exc

        return Stream()


@pytest.mark.parametrize("max_seconds", [None, 30.0])
@pytest.mark.parametrize("exc", [_Unprintable(), _NotAString()], ids=["str-raises", "str-not-a-string"])
def test_a_sampler_exception_whose_message_fails_still_ends_in_the_fail_safe(base, exc, max_seconds):
    """Reporting the fault must not be a second way out of the fault handler: ``plan`` never raises for a plugin."""
    stack = with_sampler(base, Raising(exc))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=20, max_seconds=max_seconds)).plan(np.random.default_rng(0))
    assert plan.outcome == "fail-safe"
    assert plan.segments[-1].fault.startswith(type(exc).__name__)
    assert abs(plan.reference.x[-1, 3]) < 1e-12


def test_the_choice_is_a_safe_candidate_even_when_every_distance_is_infinite(base, monkeypatch):
    """The selection rule's distance can overflow to inf for a safe candidate (a dynamics with huge positions, the
    trajectory distance): the chosen candidate must still be one the check found safe, never index 0 of the
    batch by default."""
    from safeguard_core.analysis.reach import initial_start
    from safeguard_core.planning import safeguard as sg_module

    g = Safeguard(base)
    dyn = base.dynamics
    x0 = np.array([-3.6, 0.4, 0.0, 0.0])  # before the first box: some candidates reach it
    start = initial_start(base.set_type, g.P0, base.scenario.m, dyn.n_x)
    pool = np.random.default_rng(0).uniform(dyn.param_low, dyn.param_high, size=(200, dyn.n_params))
    _, ok = g._candidates(x0, pool, start, 0)
    unsafe, safe = pool[~ok][:2], pool[ok][:1]
    assert len(unsafe) == 2 and len(safe) == 1

    class Dist:
        def mode(self):
            return unsafe[0]

    class Planner:
        def propose(self, observation):
            return Dist()

    class Fixed(Sampler):
        def begin(self, distribution, mode, rng):
            class Stream(CandidateStream):
                def propose(self, n):
                    return np.concatenate([unsafe[1:], safe])  # the unsafe one first

            return Stream()

    stack = Stack(base.scenario, dict(base.parts, planner=Planner(), sampler=Fixed()))
    monkeypatch.setattr(sg_module, "_distance", lambda *a, **k: np.full(2, np.inf))
    _, params, choice, _ = Safeguard(stack, SafeguardConfig(max_candidates=2, batch_size=2)).plan_segment(
        x0, start, 0, np.random.default_rng(0)
    )
    assert choice == "sample"
    np.testing.assert_array_equal(params, safe[0])


def test_a_keyboard_interrupt_raised_in_the_segment_worker_is_a_plugin_fault(base):
    """With ``max_seconds`` the segment runs in a worker thread; Python delivers Ctrl-C to the main thread only, so a
    KeyboardInterrupt in the worker was raised by a plugin: a fault ending in the fail-safe, not an abort of plan."""

    class MyInterrupt(KeyboardInterrupt):
        pass

    for exc in (KeyboardInterrupt("from a plugin"), MyInterrupt()):
        stack = with_sampler(base, Raising(exc))
        plan = Safeguard(stack, SafeguardConfig(max_candidates=20, max_seconds=30.0)).plan(np.random.default_rng(0))
        assert plan.outcome == "fail-safe"
        assert type(exc).__name__ in plan.segments[-1].fault


def test_an_abandoned_segment_worker_never_draws_from_the_callers_generator(base):
    """``max_seconds`` abandons a late segment's worker, which runs on: it must not keep drawing from the plan's
    generator, which the caller goes on using (``run_episode`` simulates the rollouts with it), or the rollouts
    depend on thread timing. Without a timeout the draws are the same as without ``max_seconds``."""
    import time

    class Slow(Sampler):
        def begin(self, distribution, mode, rng):
            class Stream(CandidateStream):
                def propose(self, n):
                    time.sleep(0.4)
                    return distribution.sample(rng, n)

            return Stream()

    rng = np.random.default_rng(0)
    plan = Safeguard(with_sampler(base, Slow()), SafeguardConfig(max_candidates=20, max_seconds=0.15)).plan(rng)
    assert plan.outcome == "fail-safe" and "budget overrun" in plan.segments[-1].fault
    after = rng.bit_generator.state
    time.sleep(0.8)  # the worker wakes up and draws its batch
    assert rng.bit_generator.state == after, "the abandoned worker drew from the caller's generator"
    # the budget alone (nothing late) changes no draw
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    p1 = Safeguard(base, SafeguardConfig(max_candidates=40)).plan(r1)
    p2 = Safeguard(base, SafeguardConfig(max_candidates=40, max_seconds=600.0)).plan(r2)
    np.testing.assert_array_equal(p1.reference.x, p2.reference.x)
    assert r1.bit_generator.state == r2.bit_generator.state


def test_scenarios_built_without_a_safeguard_section_share_no_sampler_options():
    """``Scenario.safeguard``'s default must be a fresh dict per scenario, its ``sampler_options`` included."""
    from safeguard_core.scenarios.scenario import SAFEGUARD_DEFAULTS, Scenario

    sc = load_scenario()
    fields = {
        k: getattr(sc, k)
        for k in (
            "name",
            "description",
            "m",
            "seed",
            "max_segments",
            "linearization",
            "world",
            "simulation",
            "components",
        )
    }
    a, b = Scenario(**fields), Scenario(**fields)
    a.safeguard["sampler_options"]["elite_fraction"] = 0.5
    assert b.safeguard["sampler_options"] == {} and SAFEGUARD_DEFAULTS["sampler_options"] == {}


def test_the_default_sampler_needs_no_entry_point(capsys, monkeypatch):
    """``random`` is the core's own draw (``safeguard_core.planning.sampling.RandomSampler``, what a stack without a
    sampler
    uses): a session whose entry points are restricted to the eight component kinds (a setup that worked before
    samplers existed) still builds and shows the default scenario. Another sampler still needs its plugin."""
    from safeguard_core.cli import run
    from safeguard_core.contract.errors import PluginError

    eight = "dubins,pose,ekf,lqr,sets,checkers,rover-boxes,ppo"
    session = Session(allow=eight.split(","))
    sc = load_scenario()
    stack = sc.build(session)
    assert type(Safeguard(stack).sampler).__name__ == "RandomSampler"
    assert sc.resolve(session)["safeguard"]["sampler"] == "random"
    monkeypatch.setenv("SAFEGUARD_PLUGINS", eight)
    assert run(["scenario", "show"]) == 0, capsys.readouterr().err
    with pytest.raises(PluginError, match="unknown sampler 'cem'"):
        resolve_scenario(None, ["safeguard.sampler=cem"], session=session).build(session)
