"""Time-interval sets (safeguard_core.analysis.intervals) and what rests on them: the enclosure against an
independent oracle (the set type's own ``contains`` and support functions of sampled hull points), the covering
covariance, the compiled kernels against numpy, the intra-step kit check on shipped and broken dynamics, interval
soundness on random systems through the kit, and the two reproductions of issue #27's first hole (a reference
that crosses a thin wall between two steps: point checks pass it, interval checks do not; sub-stepped rollouts see
the collision the per-step ones miss)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeguard_core import Session
from safeguard_core.analysis.intervals import covering_covariance, interval_parts, interval_sets, step_levels
from safeguard_core.analysis.reach import reach, reach_with_stack
from safeguard_core.analysis.safety import is_reach_safe
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.references import make_references
from safeguard_core.planning.safeguard import Safeguard, SafeguardConfig
from safeguard_core.scenarios.files import resolve_scenario
from safeguard_core.simulation.simulate import simulate
from safeguard_core.testing import check_intra_step
from safeguard_core.testing.soundness import check_interval_soundness, linear_stack, stacks_parts
from safeguard_core.testing.systems import LinearDynamics, LinearSensor, random_closed_loop
from safeguard_reference.dynamics import Dubins
from safeguard_reference.sets import ProbZonotopeType
from safeguard_quadrotor.dynamics import Quadrotor

M = 3.0


def _psd(rng, d, scale, rank=None):
    A = rng.normal(size=(d, rank or d)) * scale
    return A @ A.T


def _steps(rng, d, g, T, drift, related):
    """Position sets of ``T`` steps: generators carried on (rotated a little, as reach's are) or unrelated."""
    c = np.cumsum(rng.normal(size=(T, d)) * drift, axis=0)
    G = np.empty((T, d, g))
    G[0] = rng.normal(size=(d, g)) * 0.1
    for k in range(1, T):
        if related:
            th = rng.normal() * 0.2
            R = np.eye(d)
            R[:2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
            G[k] = R @ G[k - 1] + rng.normal(size=(d, g)) * 0.01
        else:
            G[k] = rng.normal(size=(d, g)) * 0.1
    rank = None if rng.random() < 0.8 else 1  # singular covariances too
    S = np.stack([_psd(rng, d, 10.0 ** rng.uniform(-2, -0.5), rank) for _ in range(T)])
    return c, G, S


def _hull_points(rng, sets, delta, k, n):
    """Points of ``conv(X_k ∪ X_{k+1}) ⊕ δ_k B``: level-M points of both sets (box corners and random β, the
    ellipsoid's boundary), random convex combinations, a random offset of length <= δ."""
    d = sets.dim
    pts = []
    for j in (k, k + 1):
        c, G, S = (np.asarray(a)[j] for a in sets.parts())
        beta = np.where(
            rng.random((n, G.shape[-1])) < 0.5,
            rng.choice([-1.0, 1.0], (n, G.shape[-1])),
            rng.uniform(-1, 1, (n, G.shape[-1])),
        )
        u = rng.normal(size=(n, d))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        w, V = np.linalg.eigh(S)
        E = V * np.sqrt(np.clip(w, 0, None))
        pts.append(c + beta @ G.T + sets.radius(M) * u @ E.T)
    s = rng.uniform(0, 1, (n, 1))
    s[: n // 4] = 0.0  # the step sets themselves, too
    s[n // 4 : n // 2] = 1.0
    e = rng.normal(size=(n, d))
    e *= (delta[k] * rng.uniform(0, 1, (n, 1)) ** (1 / d)) / np.linalg.norm(e, axis=1, keepdims=True)
    return (1 - s) * pts[0] + s * pts[1] + e


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    d=st.sampled_from([2, 3]),
    g=st.integers(0, 8),
    related=st.booleans(),
    compiled=st.booleans(),
)
def test_enclosure_holds_every_hull_point(seed, d, g, related, compiled):
    """Every point of the hull of two level-M step sets, grown by δ, is in the interval set: by the set type's own
    ``contains`` (exact for a probabilistic zonotope) and by the support function in 64 random directions."""
    rng = np.random.default_rng(seed)
    T = 4
    c, G, S = _steps(rng, d, g, T, drift=rng.choice([0.01, 0.3]), related=related)
    delta = rng.choice([0.0, 0.05], T - 1) * rng.random(T - 1)
    sets = ProbZonotopeType().wrap(c, G, S, m=M)
    ci, Gi, Si = interval_parts(c, G, S, delta, compiled=compiled)
    inter = sets.like(ci, Gi, Si)
    for k in range(T - 1):
        q = _hull_points(rng, sets, delta, k, 400)
        inside = inter.contains(q[:, None, :], M)[:, k]  # the point against interval k
        assert inside.all(), f"{np.count_nonzero(~inside)} hull points of interval {k} outside its set"
        L = rng.normal(size=(64, d))
        L /= np.linalg.norm(L, axis=1, keepdims=True)
        h = L @ ci[k] + np.abs(L @ Gi[k]).sum(1) + sets.radius(M) * np.sqrt(np.einsum("ld,de,le->l", L, Si[k], L))
        assert np.all(q @ L.T <= h + 1e-9), "a hull point beyond the interval set's support"


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), d=st.sampled_from([2, 3]), cond=st.floats(0, 12))
def test_covering_covariance_dominates_both(seed, d, cond):
    """``Σ ⪰ Σ₁`` and ``Σ ⪰ Σ₂`` (smallest eigenvalue of the differences >= 0 up to rounding), for well- and
    ill-conditioned and singular covariances, numpy and compiled; and no larger than ``Σ₁ + Σ₂`` in trace."""
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(d, d)))
    S1 = (Q * 10.0 ** -rng.uniform(0, cond, d)) @ Q.T
    S2 = S1 * rng.uniform(0.5, 2.0) + _psd(rng, d, rng.uniform(0, 0.3), rank=int(rng.integers(1, d + 1)))
    S = np.stack([S1, S2])[None]
    zeros = np.zeros((1, 2, d, 0))
    for cov in (covering_covariance(S1, S2), interval_parts(np.zeros((1, 2, d)), zeros, S, np.zeros((1, 1)))[2][0, 0]):
        scale = max(np.abs(S1).max(), np.abs(S2).max())
        for A in (S1, S2):
            assert np.linalg.eigvalsh(cov - A).min() >= -1e-12 * scale
        assert np.trace(cov) <= np.trace(S1 + S2) * (1 + 1e-12)


def test_compiled_kernels_equal_numpy():
    """2-D: the same numbers; 3-D: the same generators, a covariance the numpy one's (exact scale) is below."""
    rng = np.random.default_rng(3)
    for d in (2, 3):
        c, G, S = _steps(rng, d, 6, 8, 0.1, True)
        delta = rng.uniform(0, 0.01, 7)
        a = interval_parts(c[None], G[None], S[None], delta[None], compiled=True)
        b = interval_parts(c[None], G[None], S[None], delta[None], compiled=False)
        np.testing.assert_allclose(a[0], b[0], atol=1e-15)
        np.testing.assert_allclose(a[1], b[1], atol=1e-15)
        if d == 2:
            np.testing.assert_allclose(a[2], b[2], rtol=1e-12, atol=1e-18)
        else:
            for k in range(7):
                assert np.linalg.eigvalsh(a[2][0, k] - b[2][0, k]).min() >= -1e-14


def test_step_levels_take_the_smaller_interval():
    assert np.array_equal(step_levels(np.array([5.0, 3.0, 4.0])), [5.0, 3.0, 3.0, 4.0])
    assert np.array_equal(step_levels(np.array([[2.0], [7.0]])), [[2.0, 2.0], [7.0, 7.0]])
    with pytest.raises(InputError):
        step_levels(np.zeros(0))


def test_interval_sets_refuses_bad_chords_and_set_types():
    sets = ProbZonotopeType().wrap(np.zeros((3, 2)), np.zeros((3, 2, 1)), np.tile(np.eye(2), (3, 1, 1)), m=M)
    for bad in (np.array([0.1, -0.1]), np.array([np.nan, 0.0]), np.zeros(3)):
        with pytest.raises(InputError, match="chord deviations"):
            interval_sets(sets, bad)

    class NoParts:
        pass

    with pytest.raises(InputError, match="continuous = false"):
        interval_sets(NoParts(), None)  # type: ignore[arg-type]


# -- the intra-step declaration and its kit check ---------------------------------------------------------------


def test_kit_passes_the_shipped_dynamics():
    check_intra_step(Dubins())
    check_intra_step(Quadrotor())
    check_intra_step(LinearDynamics(np.eye(3), np.eye(3)[:, :2], np.eye(3) * 1e-4, bulge=0.05))


class _HalfChord(Quadrotor):
    def chord_deviation(self, x, u, dx, du):
        return 0.99 * super().chord_deviation(x, u, dx, du)


class _Arc(Dubins):
    """Turns within the step (an arc) but declares the chord's 0."""

    def intra_step(self, x, u, s):
        out = super().intra_step(x, u, s).copy()
        s = np.asarray(s)[:, None]
        out += 0.01 * (s * (1 - s))[..., :] * np.array([0.0, 1.0])
        return out


class _WrongEnd(Dubins):
    def intra_step(self, x, u, s):
        return super().intra_step(x, u, s) * 1.001


class _TooFast(Dubins):
    """Declares only a speed limit, below the speeds its segments reach (the generic chord model)."""

    max_speed = 0.1
    intra_step = Dubins.__bases__[0].intra_step  # the generic chord
    chord_deviation = Dubins.__bases__[0].chord_deviation


class _YawBound(Quadrotor):
    """Claims its bound ignores the thrust interval, which it reads."""

    chord_deviation_dims = (6, 7)


@pytest.mark.parametrize(
    "dyn, match",
    [
        (_HalfChord(), "chord_deviation is not sound"),
        (_Arc(), "chord_deviation is not sound"),
        (_WrongEnd(), "at s = 0|at s = 1"),
        (_TooFast(), "max_speed"),
        (_YawBound(), "chord_deviation_dims"),
    ],
)
def test_kit_catches_a_wrong_declaration(dyn, match):
    with pytest.raises(AssertionError, match=match):
        check_intra_step(dyn)


# -- interval soundness on random systems (the kit) ---------------------------------------------------------------


def _random_system(seed, bulge, declared=None):
    sysd = random_closed_loop(np.random.default_rng(seed), n=3, n_u=2)
    parts = linear_stack({**sysd, "bulge": bulge})
    dyn = parts["dynamics"]
    if declared is not None:  # the motion bulges by `bulge`, the declaration says `declared`
        dyn.bulge = declared
        moving = LinearDynamics(sysd["A"], sysd["B"], sysd["Q"], bulge=bulge, segment_steps=10, fail_safe_steps=5)
        dyn.intra_step = moving.intra_step  # type: ignore[method-assign]
    ref = make_references(dyn, np.zeros(3), np.array([0.5, -0.3]))
    return (ref, *stacks_parts(parts), M, sysd["P0"])


@pytest.mark.parametrize("seed", [0, 1])
def test_interval_sets_sound_on_random_systems(seed):
    """Sub-stepped rollouts of random closed loops whose motion bulges off the chord by 0.05 (declared): no
    implication violation, coverage >= 1 − 2(1 − p) per (interval, fraction) at alpha = 1e-3 (power against a 1-point
    shortfall reported per model; >= 0.5 at 2000 rollouts and ~45 tests)."""
    reps = check_interval_soundness(*_random_system(seed, 0.05), bias_models=("constant", "corners"), n_rollouts=2000)
    assert all(r.violations == 0 for r in reps)
    assert all(r.power > 0.5 for r in reps)


def test_interval_soundness_catches_an_undeclared_bulge():
    """A system whose motion bulges by 0.5 declaring half of it: caught by the implication test (the hull of the
    step sets, a few tenths wide, holds a smaller bulge; see the kit check for exact declarations)."""
    with pytest.raises(AssertionError, match="outside their interval set"):
        check_interval_soundness(*_random_system(0, 0.5, declared=0.25), bias_models=("constant",), n_rollouts=500)


# -- issue #27's first hole: a thin wall crossed between two steps --------------------------------------------------


@pytest.fixture(scope="module")
def thin_wall():
    session = Session()
    return resolve_scenario("rover-thin-wall", session=session).build(session)


def _crossings(stack):
    """References that drive straight at the wall (y = 0, at x = 0) from starts just before it."""
    dyn = stack.dynamics
    x0 = np.zeros((41, 4))
    x0[:, 0] = np.linspace(-0.9, -0.5, 41)
    x0[:, 3] = 0.5
    return make_references(dyn, x0, np.broadcast_to([0.0, 0.5], (41, 2)))


def test_point_checks_miss_the_crossing_interval_checks_do_not(thin_wall):
    stack = thin_wall
    refs = _crossings(stack)
    assert np.all(np.diff(np.sign(refs.x[..., 0]), axis=-1).any(axis=-1)), "every reference crosses x = 0"
    start_args = dict(P0=stack.estimator.P0)
    point = reach_with_stack(stack, refs, **start_args)
    cont = reach_with_stack(stack, refs, chord=True, **start_args)
    obs, m, f = stack.scenario.world.obstacles, stack.scenario.m, stack.scenario.world.footprint
    point_safe = is_reach_safe(point, stack.collision_checker, obs, m, f)
    assert point_safe.any(), "some crossing has every step set clear of the 4 cm wall (the hole)"
    assert not is_reach_safe(cont, stack.collision_checker, obs, m, f).any(), "interval checks see every crossing"
    # the rollouts of a crossing that point checks pass: collide only when sub-stepped
    i = int(np.flatnonzero(point_safe)[0])
    args = (refs[i], stack.dynamics, stack.sensor, stack.estimator, stack.controller, stack.estimator.P0)
    per_step = simulate(*args, np.random.default_rng(0), 50, "none", obs, f)
    sub = simulate(*args, np.random.default_rng(0), 50, "none", obs, f, substeps=5)
    assert not per_step.collided.any() and sub.collided.all()
    k = int(np.argmax(np.diff(np.sign(refs.x[i, :, 0])) != 0))
    assert np.all(sub.first_collision == k), "a collision between steps k and k+1 counts at k"


def test_thin_wall_scenario_point_vs_interval(thin_wall):
    """The acceptance runs: point checks let a plan through whose sub-stepped rollouts hit the wall; the default
    interval checks keep every rollout clear."""
    from safeguard_core.experiments.episode import run_episode

    stack = thin_wall
    out = {}
    for flag in (False, True):
        cfg = SafeguardConfig.from_scenario(stack.scenario, continuous=flag)
        ep = run_episode(stack, stack.scenario.world, np.random.default_rng(0), 40, config=cfg)
        out[flag] = ep.metrics["safeguarded"]["safe_fraction"]
    assert out[False] < 1.0 and out[True] == 1.0


def test_continuous_needs_a_declaration(thin_wall):
    class Silent(LinearDynamics):
        intra_step = LinearDynamics.__bases__[0].intra_step
        chord_deviation = LinearDynamics.__bases__[0].chord_deviation

    sysd = random_closed_loop(np.random.default_rng(0), n=4, n_u=2)
    dyn = Silent(sysd["A"], sysd["B"], sysd["Q"])
    ref = make_references(dyn, np.zeros(4), np.zeros(2))
    with pytest.raises(InputError, match="declares no intra-step motion"):
        reach(ref, dyn, None, None, None, ProbZonotopeType(), M, P0=np.eye(4), chord=True)  # type: ignore[arg-type]
    with pytest.raises(InputError, match=r"substeps = 1"):
        simulate(
            ref,
            dyn,
            LinearSensor(np.eye(4), np.eye(4), np.zeros(4)),
            None,
            None,
            np.eye(4),  # type: ignore[arg-type]
            np.random.default_rng(0),
            2,
            substeps=3,
            gains=np.zeros((ref.n_steps, 2, 4)),
        )
    stack = replace(thin_wall, parts=dict(thin_wall.parts, dynamics=dyn))
    with pytest.raises(InputError, match="continuous = false"):
        Safeguard(stack)


# -- the certificate, verify, the risk budget and validate in continuous mode --------------------------------------


def test_plan_json_carries_the_interval_sets_it_checked(tmp_path):
    """plan.json (format 3) says the plan was checked between the steps and carries, per executed interval, the
    chord deviation and the interval set — those the certificate rebuilds from its own step sets."""
    import json

    from safeguard_core.cli import run

    assert run(["run", "--out", str(tmp_path), "--rollouts", "2", "--set", "scenario.max_segments=3"]) == 0
    cert = json.loads((tmp_path / "plan.json").read_text())["plans"]["safeguarded"]["certificate"]
    T = len(cert["levels"]) - 1
    assert cert["format"] == 3 and cert["continuous"] is True
    iv = cert["intervals"]
    assert len(iv["chord_deviation"]) == len(iv["center"]) == T and np.all(np.array(iv["chord_deviation"]) >= 0)
    c = np.array(iv["center"])
    steps = np.array(cert["position_sets"]["center"])
    np.testing.assert_allclose(c, 0.5 * (steps[1:] + steps[:-1]), atol=1e-12)


def test_max_risk_holds_with_interval_sets():
    """Under max_risk the running sum counts a segment boundary twice; the certificate's bound (each step once, at
    the smaller level of its two executed intervals) stays within the budget."""
    session = Session()
    stack = resolve_scenario("rover", session=session).build(session)
    stack = replace(stack, scenario=replace(stack.scenario, max_segments=4))
    for budget in (0.05, 0.2):
        cfg = SafeguardConfig.from_scenario(stack.scenario, max_risk=budget, continuous=True)
        plan = Safeguard(stack, cfg).plan(np.random.default_rng(0))
        cert = plan.certificate
        assert cert.continuous and cert.risk_bound <= budget
        ivs = cert.interval_sets()
        assert ivs is not None and ivs.center.shape[0] == plan.reference.n_steps


def test_validate_continuous_tests_every_substep():
    from safeguard_core.simulation.validate import validate_scenario

    session = Session()
    stack = resolve_scenario("rover", session=session).build(session)
    rep = validate_scenario(stack, 1000, "corners", 0, 1e-3, "gaussian", continuous=True)
    iv = rep["intervals"]
    assert rep["passed"] and iv["passed"] and iv["violations"] == 0
    assert np.shape(iv["coverage"]) == (stack.dynamics.segment_steps + stack.dynamics.fail_safe_steps, 4)
    assert iv["nominal"] < iv["step_nominal"] <= iv["min_coverage"] + 0.01


def test_covering_nearly_proportional_covariances():
    """Consecutive steps' covariances are nearly proportional: the scale λ_max(Σ₁⁻¹Σ₂) = 1 + ε must not lose ε to
    cancellation (the trace/determinant form loses √eps ≈ 1.5e-8 there, more than its slack): Σ ⪰ Σ₂ to 1e-15
    relative, both paths, 2-D and 3-D."""
    rng = np.random.default_rng(11)
    for d in (2, 3):
        for _ in range(300):
            Q, _ = np.linalg.qr(rng.normal(size=(d, d)))
            S1 = (Q * 10.0 ** -rng.uniform(0, 3, d)) @ Q.T
            eps = 10.0 ** -rng.uniform(6, 10)
            L = np.linalg.cholesky(S1)
            R, _ = np.linalg.qr(rng.normal(size=(d, d)))
            S2 = L @ R @ np.diag([1.0 + eps, 1.0 - eps] + [1.0] * (d - 2)) @ R.T @ L.T  # Σ₁⁻¹Σ₂ has 1 ± ε
            S2 = 0.5 * (S2 + S2.T)
            S = np.stack([S1, S2])[None]
            zeros = np.zeros((1, 2, d, 0))
            for cov in (
                covering_covariance(S1, S2),
                interval_parts(np.zeros((1, 2, d)), zeros, S, np.zeros((1, 1)))[2][0, 0],
            ):
                for A in (S1, S2):
                    assert np.linalg.eigvalsh(cov - A).min() >= -1e-15 * np.abs(A).max()
