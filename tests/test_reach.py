"""Recursive reachability (Eqn 13): agreement with the non-recursive baseline, segment chaining, bounded
generators, and Monte Carlo soundness on random linear / mildly nonlinear systems and on the rover.

Statistical tests: each coverage validation rejects with probability at most alpha = 1e-3 when the sets
are sound (one-sided binomial, Bonferroni over steps). All draws use fixed seeds (hypothesis profile "ci"
is derandomized), so the suite is deterministic; a failure means the property failed on that drawn case.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeguard_core import InputError, Session, load_scenario
from safeguard_core.analysis import stats
from safeguard_core.analysis.baseline import reach_nonrecursive
from safeguard_core.analysis.coverage import nominal_probability
from safeguard_core.analysis.reach import initial_start, reach
from safeguard_core.scenarios.scenario import ANALYSIS_KINDS
from safeguard_core.simulation.validate import validate_scenario
from safeguard_core.contract.kinds import Reference
from safeguard_core.contract.references import make_references
from safeguard_core.testing.soundness import (
    BIAS_MODELS,
    check_reach_soundness,
    linear_stack,
    sized_rollouts,
    stacks_parts,
)
from safeguard_core.testing.systems import random_closed_loop

M = 3.0


@pytest.fixture(scope="module")
def rover():
    return load_scenario().build(Session(), ANALYSIS_KINDS)


def rover_parts(stack):
    return (stack.dynamics, stack.sensor, stack.estimator, stack.controller, stack.set_type)


def linear_reference(stack, seed: int = 0) -> Reference:
    dyn = stack["dynamics"]
    rng = np.random.default_rng(seed)
    return make_references(dyn, rng.normal(size=dyn.n_x), rng.uniform(-0.5, 0.5, size=dyn.n_u))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recursive_equals_nonrecursive_on_linear_system(seed):
    stack = linear_stack(random_closed_loop(np.random.default_rng(seed)))
    ref = linear_reference(stack, seed)
    P0 = stack["estimator"].P0
    a = reach(ref, *stacks_parts(stack), M, P0=P0, keep=("state", "joint"), order=1e9, linearization="off")
    b = reach_nonrecursive(ref, *stacks_parts(stack), M, P0=P0, linearization="off")
    np.testing.assert_allclose(a.joint.covariance, b.joint.covariance, atol=1e-12)
    dirs = np.random.default_rng(seed).normal(size=(20, 2 * stack["dynamics"].n_x))
    for d in dirs:
        np.testing.assert_allclose(a.joint.support(d, M), b.joint.support(d, M), atol=1e-10, rtol=1e-10)
        np.testing.assert_allclose(a.position.support(d[:2], M), b.position.support(d[:2], M), atol=1e-10)


def test_recursive_equals_nonrecursive_on_rover_with_linearization(rover):
    ref = make_references(rover.dynamics, np.array([-5.0, 0, 0, 0]), np.array([0.2, 0.5]))
    for lin in ("gaussian", "zonotope"):
        a = reach(ref, *rover_parts(rover), M, P0=rover.estimator.P0, keep=("joint",), order=1e9, linearization=lin)
        b = reach_nonrecursive(ref, *rover_parts(rover), M, P0=rover.estimator.P0, linearization=lin)
        for d in np.random.default_rng(1).normal(size=(10, 8)):
            np.testing.assert_allclose(a.joint.support(d, M), b.joint.support(d, M), atol=1e-10)


def test_chained_segments_equal_one_run(rover):
    """A segment starts from the stored set at the previous segment's end (not its tail's end)."""
    dyn = rover.dynamics
    first = make_references(dyn, np.array([-6.0, 0.0, 0.0, 0.0]), np.array([0.3, 0.4]))
    second = make_references(dyn, first.x[first.segment_end], np.array([-0.2, 0.5]))
    seg = first.segment_end
    run = Reference(np.concatenate([first.x[:seg], second.x]), np.concatenate([first.u[:seg], second.u]), first.dt, seg)
    parts, P0 = rover_parts(rover), rover.estimator.P0
    r1 = reach(first, *parts, M, P0=P0)
    np.testing.assert_allclose(r1.end.P, r1.P[seg])
    r2 = reach(second, *parts, M, start=r1.end)
    whole = reach(run, *parts, M, P0=P0)
    np.testing.assert_allclose(r2.P, whole.P[seg:], atol=1e-14)
    for d in np.random.default_rng(0).normal(size=(8, 2)):
        np.testing.assert_allclose(r2.position.support(d, M), whole.position.support(d, M)[seg:], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(
            r1.position.support(d, M)[: seg + 1], whole.position.support(d, M)[: seg + 1], rtol=1e-9
        )


def test_twenty_segments_stay_bounded_and_close_to_unreduced(rover):
    """Regression for the wrapping effect: reduced sets enclose the unreduced ones and stay within 1.6x."""
    dyn, parts, P0 = rover.dynamics, rover_parts(rover), rover.estimator.P0
    rng = np.random.default_rng(0)
    start = initial_start(rover.set_type, P0, M, dyn.n_x)
    exact = initial_start(rover.set_type, P0, M, dyn.n_x)
    order = rover.set_type.order
    x = np.array([-6.0, 0.0, 0.0, 0.0])
    for s in range(20):
        ref = make_references(dyn, x, np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.2, 0.5)]))
        r = reach(ref, *parts, M, start=start)
        e = reach(ref, *parts, M, start=exact, order=1e9)
        start, exact, x = r.end, e.end, ref.x[ref.segment_end]
        assert start.joint.n_generators <= order * 2 * dyn.n_x
    for d in np.random.default_rng(1).normal(size=(16, 8)):
        hi, lo = start.joint.support(d, M), exact.joint.support(d, M)
        assert hi >= lo - 1e-12
        assert hi <= 1.6 * lo


def test_reach_rejects_bad_input(rover):
    ref = make_references(rover.dynamics, np.array([-5.0, 0, 0, 0]), np.array([0.2, 0.5]))
    bad = Reference(ref.x.copy(), ref.u.copy(), ref.dt, ref.segment_end)
    bad.x[3, 0] = np.nan
    with pytest.raises(InputError, match="finite"):
        reach(bad, *rover_parts(rover), M, P0=rover.estimator.P0)
    with pytest.raises(InputError, match="linearization"):
        reach(ref, *rover_parts(rover), M, P0=rover.estimator.P0, linearization="taylor")
    with pytest.raises(InputError, match="start set or an initial covariance"):
        reach(ref, *rover_parts(rover), M)


@pytest.mark.parametrize("segment_end", [-1, "past"])
@pytest.mark.parametrize("keep", [("position",), ("position", "state")])  # the compiled loop and the generic one
def test_reach_rejects_a_segment_end_outside_the_reference(rover, segment_end, keep):
    # Found by mypy: with segment_end outside 0..N the end set was never recorded (a ReachStart holding None, or
    # an IndexError on the covariances) instead of a one-line InputError.
    ref = make_references(rover.dynamics, np.array([-5.0, 0, 0, 0]), np.array([0.2, 0.5]))
    seg = ref.n_steps + 1 if segment_end == "past" else segment_end
    bad = Reference(ref.x, ref.u, ref.dt, seg)
    with pytest.raises(InputError, match=rf"segment_end: expected an index in 0\.\.{ref.n_steps}, got {seg}"):
        reach(bad, *rover_parts(rover), M, P0=rover.estimator.P0, keep=keep)


def test_batched_equals_one_by_one(rover):
    dyn = rover.dynamics
    params = np.random.default_rng(3).uniform(-0.5, 0.5, size=(6, 2))
    refs = make_references(dyn, np.broadcast_to(np.array([-6.0, 0.5, 0.1, 0.0]), (6, 4)), params)
    batch = reach(refs, *rover_parts(rover), M, P0=rover.estimator.P0)
    d = np.array([0.6, -0.8])
    for i in range(6):
        one = reach(refs[i], *rover_parts(rover), M, P0=rover.estimator.P0)
        np.testing.assert_allclose(batch.position.support(d, M)[i], one.position.support(d, M), rtol=1e-10)


@settings(max_examples=6)
@given(seed=st.integers(0, 2**31 - 1), nonlinear=st.booleans())
def test_reach_sound_on_random_systems(seed, nonlinear):
    """Random (mildly nonlinear) closed loops, random gains, noise and bias bounds, every bias model:
    per-step coverage >= p. False-alarm rate <= 4e-3 per example (alpha 1e-3 per bias model, Bonferroni over
    the steps). Rollouts sized by ``check_reach_soundness`` to power 0.9 per bias model against one step
    covering only p − 0.01 (asserted below for the 16-step references used here)."""
    rng = np.random.default_rng(seed)
    params = random_closed_loop(rng, nonlinearity=0.05 if nonlinear else 0.0, bias_scale=0.1)
    stack = linear_stack(params)
    ref = linear_reference(stack, seed)
    n = sized_rollouts(M, 1e-3, 2 * (ref.n_steps + 1))
    assert stats.power(n, nominal_probability(M), 1e-3, 0.01, 2 * (ref.n_steps + 1)) >= 0.9
    check_reach_soundness(
        ref,
        *stacks_parts(stack),
        M,
        stack["estimator"].P0,
        n_rollouts=n,
        seed=seed,
        linearization="gaussian" if nonlinear else "off",
    )


FACTORS = [(q, r, b) for q in (1, 2, 3) for r in (1, 2, 3) for b in (1, 2, 3)]


@pytest.mark.parametrize("q,r,b", FACTORS)
def test_rover_sound_in_all_27_scenarios(q, r, b):
    """The rover in every (Q, R, b̄) factor scenario of the paper, every bias model. False-alarm rate <= 4e-3
    per scenario (alpha 1e-3 per bias model, Bonferroni over 26 steps x 2 sets). 1,765 rollouts per bias model:
    power 0.90 to detect one step whose true coverage is p − 0.01 (1,000 rollouts, the earlier size, had 0.50:
    removing the sensor bias entirely passed 8 of the 9 b x 1 scenarios)."""
    stack = load_scenario().scaled_uncertainty(q, r, b).build(Session(), ANALYSIS_KINDS)
    n = sized_rollouts(M, 1e-3, 52)
    assert n == 1765 and stats.power(n, nominal_probability(M), 1e-3, 0.01, 52) >= 0.9
    for i, model in enumerate(BIAS_MODELS):
        res = validate_scenario(
            stack, n, model, seed=100 * q + 10 * r + b + i, alpha=1e-3, linearization=stack.scenario.linearization
        )
        assert res["passed"], (model, res["min_coverage"], res["worst"])


def test_gaussian_set_type_is_caught_under_worst_case_bias():
    """The `gaussian` type turns the bias into a Gaussian of equal variance: unsound against a constant
    worst-case bias. Validation must reject it (it does by a wide margin: coverage ~0.8 at b x 3)."""
    base = load_scenario().scaled_uncertainty(1, 1, 3)
    stack = base.with_component("set_type", "gaussian").build(Session(), ANALYSIS_KINDS)
    res = validate_scenario(stack, 2000, "corners", seed=0, alpha=1e-3, linearization="gaussian")
    assert not res["passed"]
    assert res["min_coverage"] < 0.95
    # the same scenario with the sound probabilistic zonotope passes
    sound = base.build(Session(), ANALYSIS_KINDS)
    assert validate_scenario(sound, 2000, "corners", seed=0, alpha=1e-3, linearization="gaussian")["passed"]


def test_coverage_test_can_fail():
    """The binomial test rejects a coverage clearly below p (and accepts p itself)."""
    from safeguard_core.analysis.coverage import coverage_test

    p = 0.9973
    assert not coverage_test(np.array([990, 1000]), 1000, p, 1e-3)[3]
    assert coverage_test(np.array([997, 998]), 1000, p, 1e-3)[3]


def test_cli_bench_reach_json(capsys):
    """The benchmark's JSON: every documented field, Table I at the five segments, ratios from its own rows."""
    import json

    from safeguard_core.cli import run

    assert run(["bench", "reach", "--json", "--repeats", "1", "--batch", "20"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["batch"] == 20 and data["steps_per_candidate"] == 25 and data["repeats"] == 1
    assert isinstance(data["threads"], int) and data["threads"] >= 1
    for key in ("single_ms", "batched_us_per_candidate", "batched_gains_ms"):
        assert data[key] > 0, key
    rows = data["table1"]
    assert [r["segment"] for r in rows] == [1, 5, 10, 15, 20]
    assert data["recursive_ratio_last_first"] == rows[-1]["recursive_ms"] / rows[0]["recursive_ms"]
    assert data["nonrecursive_ratio_last_first"] == rows[-1]["nonrecursive_ms"] / rows[0]["nonrecursive_ms"]


@pytest.mark.parametrize("set_name", sorted(Session().components["set_type"]))
@pytest.mark.parametrize("linearization", ["gaussian", "zonotope"])
@pytest.mark.parametrize("order", [4, 1e9])
def test_recorded_sets_are_the_loop_sets_for_every_set_type(set_name, linearization, order):
    """Reach records the per-step sets in buffers sized from the generators entering per step; a set type that
    adds more on entry (the bounded ``zonotope`` encloses every entering covariance by generators) grows them.
    The recorded position and state sets equal the projections of the loop's own (joint) sets, step by step,
    over a reference long enough for several reductions (order 4) or without any (order 1e9: the count grows
    past the buffers' first estimate)."""
    stack = load_scenario().with_component("set_type", set_name).build(Session(), ANALYSIS_KINDS)
    dyn = stack.dynamics
    first = make_references(dyn, np.array([-6.0, 0.0, 0.0, 0.0]), np.array([0.3, 0.4]))
    second = make_references(dyn, first.x[first.segment_end], np.array([-0.2, 0.5]))
    seg = first.segment_end
    run = Reference(np.concatenate([first.x[:seg], second.x]), np.concatenate([first.u[:seg], second.u]), first.dt, seg)
    res = reach(
        run,
        *rover_parts(stack),
        M,
        P0=stack.estimator.P0,
        keep=("state", "joint"),
        order=order,
        linearization=linearization,
    )
    assert res.position.center.shape == (run.n_steps + 1, 2)
    e = res.joint.project(list(range(dyn.n_x)))  # ξ = [e; ê]: the true-state deviation
    rng = np.random.default_rng(0)
    with np.errstate(invalid="ignore", over="ignore"):  # the zonotope's sets diverge on this run (finite ones compared)
        for d in rng.normal(size=(6, dyn.n_x)):
            want = e.support(d, M) + run.x @ d
            got = res.state.support(d, M)
            ok = np.isfinite(want)
            assert ok[:10].all()
            np.testing.assert_allclose(got[ok], want[ok], rtol=1e-9)
        for d in rng.normal(size=(6, 2)):
            want = e.project([0, 1]).support(d, M) + run.x[:, :2] @ d
            got = res.position.support(d, M)
            ok = np.isfinite(want)
            np.testing.assert_allclose(got[ok], want[ok], rtol=1e-9)


@pytest.mark.parametrize("set_name", ["probzonotope", "zonotope", "gaussian"])
def test_a_reference_without_steps_is_its_start_set(set_name):
    """A plan that failed safe at once is one state: its reach result is the start set at step 0 (for the
    re-verification of such plans), equal to step 0 of any longer reference from the same state."""
    stack = load_scenario().with_component("set_type", set_name).build(Session(), ANALYSIS_KINDS)
    x0 = np.array([-6.0, 0.0, 0.0, 0.0])
    one = Reference(x0[None], np.zeros((0, 2)), 0.2, 0)
    longer = make_references(stack.dynamics, x0, np.array([0.2, 0.5]))
    parts = (stack.dynamics, stack.sensor, stack.estimator, stack.controller, stack.set_type)
    for keep in (("position",), ("position", "state", "joint")):
        a = reach(one, *parts, M, P0=stack.estimator.P0, keep=keep)
        b = reach(longer, *parts, M, P0=stack.estimator.P0, keep=keep)
        assert a.position.center.shape == (1, 2) and a.P.shape == (1, 4, 4)
        for d in (np.array([1.0, 0.0]), np.array([0.6, -0.8])):
            np.testing.assert_allclose(a.position.support(d, M), b.position.support(d, M)[..., :1], rtol=1e-12)
        np.testing.assert_allclose(a.P[0], stack.estimator.P0)
