"""Moving obstacles with declared motion (``MovingObstacle``): the scenario syntax and its errors, the occupancy
geometry against a brute-force oracle (the nominal path sampled finely in time), issue #27's second hole (a disk
that moves onto the start after it was left "at rest"), the rover-crossing scenario end to end, and a campaign over
worlds whose task samples a crossing pedestrian."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeguard_core import Session
from safeguard_core.analysis.reach import reach_with_stack
from safeguard_core.analysis.safety import is_reach_safe, rest_clear
from safeguard_core.contract.errors import InputError, ScenarioError
from safeguard_core.contract.references import make_references
from safeguard_core.contract.world import Box, Disk, MovingObstacle, obstacle_from_dict, world_from_table
from safeguard_core.planning.safeguard import Safeguard, SafeguardConfig
from safeguard_core.scenarios.files import resolve_scenario

BOUNDS = np.array([[-8.0, 8.0], [-5.0, 5.0]])


# -- syntax ----------------------------------------------------------------------------------------------------------


def test_velocity_and_waypoint_forms():
    walk = obstacle_from_dict({"type": "disk", "center": [0, -4], "radius": 0.3, "velocity": [0, 0.5]}, bounds=BOUNDS)
    assert isinstance(walk, MovingObstacle) and walk.after == "leave"
    np.testing.assert_allclose(walk.center_at(4.0), [0, -2])
    np.testing.assert_allclose(walk.center_at(20.0), [0, 6])  # leaves at its velocity
    stop = obstacle_from_dict(
        {"type": "box", "center": [1, 0], "half_sizes": [0.2, 0.2], "velocity": [1, 0], "until": 2.0}, bounds=BOUNDS
    )
    assert stop.after == "stop"
    np.testing.assert_allclose(stop.center_at(10.0), [3, 0])
    wp = obstacle_from_dict(
        {
            "type": "disk",
            "radius": 0.4,
            "waypoints": [[0, 0, 0], [2, 2, 0], [3, 2, 1]],
            "prediction_error": 0.1,
            "error_rate": 0.05,
        },
        bounds=BOUNDS,
    )
    np.testing.assert_allclose(wp.center_at(2.5), [2, 0.5])
    assert wp.error_at(1.0) == pytest.approx(0.15) and wp.error_at(10.0) == pytest.approx(0.1 + 0.05 * 3)  # stops
    again = obstacle_from_dict(wp.to_dict(), bounds=BOUNDS)  # plan.json's table reads back the same obstacle
    for t in (0.0, 1.3, 2.7, 9.0):
        assert again.at_time(t).center.tolist() == wp.at_time(t).center.tolist()
        assert again.at_time(t).radius == wp.at_time(t).radius


@pytest.mark.parametrize(
    "spec, message",
    [
        ({"type": "polygon", "vertices": [[0, 0], [1, 0], [0, 1]], "velocity": [1, 0]}, "a polygon cannot move"),
        ({"type": "disk", "radius": 0.3, "center": [0, 0]} | {"velocity": [1, 0], "waypoints": [[0, 0, 0]]}, "both"),
        ({"type": "disk", "radius": 0.3, "prediction_error": 0.1}, "neither"),
        ({"type": "disk", "radius": 0.3, "waypoints": [[1, 0, 0], [0, 1, 1]]}, "increasing times"),
        ({"type": "disk", "radius": 0.3, "center": [0, 0], "velocity": [1, 0], "after": "stop"}, "needs until"),
        ({"type": "disk", "radius": 0.3, "waypoints": [[0, 0, 0]], "after": "fly"}, "expected one of stop, leave"),
        ({"type": "disk", "radius": 0.3, "waypoints": [[0, 0, 0]], "speed": 2}, "unknown key"),
        ({"type": "box", "half_sizes": [1, 1], "waypoints": [[0, 0, 0]], "error_rate": -1}, "error_rate"),
    ],
)
def test_bad_motion_is_one_line(spec, message):
    with pytest.raises(InputError, match=message) as exc:
        obstacle_from_dict(spec, "obstacles[2]", bounds=BOUNDS)
    assert "\n" not in str(exc.value) and str(exc.value).startswith("obstacles[2]")


def test_unbound_obstacle_says_so():
    mo = obstacle_from_dict({"type": "disk", "radius": 0.3, "waypoints": [[0, 0, 0]]}, bounds=BOUNDS)
    with pytest.raises(InputError, match="time step is not bound"):
        mo.at(3)
    assert mo.bound(0.2).at(3).center.tolist() == [0.0, 0.0]


# -- geometry: occupancy during an interval and for all future time, against the path sampled finely ---------------


def _shape_points(shape, n, rng):
    """Boundary points of a box (corners and edges) or a disk."""
    if isinstance(shape, Box):
        s = rng.uniform(-1, 1, (n, shape.dim))
        s[np.arange(n), rng.integers(0, shape.dim, n)] = rng.choice([-1.0, 1.0], n)
        return shape.center + s * shape.half_sizes
    a = rng.uniform(0, 2 * np.pi, n)
    return shape.center + shape.radius * np.stack([np.cos(a), np.sin(a)], axis=1)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), box=st.booleans(), after=st.sampled_from(["stop", "leave"]))
def test_occupancy_holds_the_obstacle_at_every_time(seed, box, after):
    rng = np.random.default_rng(seed)
    W = int(rng.integers(1, 5))
    times = np.cumsum(rng.uniform(0.2, 3.0, W)) - rng.choice([0.2, 5.0])  # also a path that began before t = 0
    centers = rng.uniform(-4, 4, (W, 2))
    if rng.random() < 0.2:  # a standing or a slowly drifting obstacle
        centers[:] = centers[0] + (rng.random() < 0.5) * 1e-3 * np.arange(W)[:, None]
    shape = Box([0, 0], rng.uniform(0.05, 0.6, 2)) if box else Disk([0, 0], rng.uniform(0.05, 0.6))
    mo = MovingObstacle(
        shape=shape,
        times=times,
        centers=centers,
        error=rng.uniform(0, 0.1),
        error_rate=rng.uniform(0, 0.1),
        after=after,
        bounds=BOUNDS,
        dt=float(rng.choice([0.1, 0.2, 0.5])),
    )
    dt = mo.dt
    reach = 1e3 * float(np.max(BOUNDS[:, 1] - BOUNDS[:, 0]))  # the slabs beyond the bounds reach this far out
    for k in rng.integers(0, max(0, int(times[-1] / dt)) + 20, 6):
        occ = mo.during(int(k))
        fine = np.linspace(k * dt, (k + 1) * dt, 41)
        pts = np.concatenate([_shape_points(mo.at_time(float(t)), 12, rng) for t in fine])
        assert occ.contains(pts, 1e-9).all(), "a place of the obstacle during the interval outside its occupancy"
        pieces = mo.forever_from(int(k))
        horizon = mo._end_time(k * dt) + 5.0
        later = rng.uniform(k * dt, horizon, 60)
        later = np.concatenate([later, [horizon + 100.0, 1e4]])  # long after it left (or stopped)
        for t in later:
            p = _shape_points(mo.at_time(float(t)), 8, rng)
            p = p[np.all(np.abs(p) < reach, axis=1)]  # no robot rests a thousand worlds away
            inside = np.zeros(len(p), bool)
            for piece in pieces:
                inside |= piece.contains(p, 1e-9)
            assert inside.all(), f"a place at t = {t:.3g} outside the pieces from k = {k}"


def test_the_leaving_obstacle_ends_beyond_the_bounds():
    mo = obstacle_from_dict(
        {"type": "disk", "center": [0, -4], "radius": 0.3, "velocity": [0, 1], "prediction_error": 0.1},
        bounds=BOUNDS,
    )
    t_end = mo._end_time(0.0)
    occ = mo.at_time(t_end)
    assert occ.center[1] - occ.radius >= BOUNDS[1, 1] - 1e-9


# -- issue #27's second hole: a disk that moves onto the start after blocking the way --------------------------------


@pytest.fixture(scope="module")
def rover():
    session = Session()
    return resolve_scenario("rover", session=session).build(session)


def _onto_start(stack):
    """A disk ahead of the start until t = 4 s (k = 20), then onto the start, where it stops."""
    start = np.asarray(stack.scenario.world.start)[:2]
    return MovingObstacle(
        shape=Disk([0, 0], 0.4),
        times=np.array([0.0, 4.0, 6.0]),
        centers=np.stack([start + [1.5, 0], start + [1.5, 0], start]),
        after="stop",
        bounds=stack.scenario.world.bounds,
        dt=float(stack.dynamics.dt),
    )


def test_rest_on_the_start_is_not_certified_when_the_disk_comes(rover):
    """The issue's reproduction: the plan fails safe at once (the mode drives into the disk), and staying at the
    start is *not* certified — the disk stops on it at k = 30: the bound is the vacuous 1, not 1e-15."""
    stack = rover
    disk = _onto_start(stack)
    world = replace(stack.scenario.world, obstacles=(disk,))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=0, continuous=True), world=world).plan(
        np.random.default_rng(0)
    )
    assert plan.outcome == "fail-safe" and plan.reference.n_steps == 0
    assert plan.certificate.risk_bound == 1.0
    # the same start with a disk that walks away instead: staying is certified
    away = replace(disk, centers=np.stack([disk.centers[0], disk.centers[0], disk.centers[0] + [0, 3]]))
    plan = Safeguard(stack, SafeguardConfig(max_candidates=0), world=replace(world, obstacles=(away,))).plan(
        np.random.default_rng(0)
    )
    assert plan.certificate.risk_bound < 1e-6


def test_a_candidate_whose_rest_the_disk_reaches_later_is_unsafe(rover):
    """Braking in place (kv = 0) from the start keeps every step clear while the disk is ahead, but the disk stops
    on that rest state later: rest_clear says no, so is_reach_safe does, in both modes."""
    stack = rover
    disk = _onto_start(stack)
    ref = make_references(stack.dynamics, stack.scenario.world.start, np.array([0.0, 0.0]))
    for chord in (False, True):
        res = reach_with_stack(stack, ref, chord=chord)
        assert not bool(rest_clear(res.position, stack.collision_checker, [disk], 3.0, 0.0, 0))
        assert not bool(is_reach_safe(res, stack.collision_checker, [disk], 3.0))
        gone = replace(disk, after="leave", centers=np.stack([disk.centers[0]] * 2 + [disk.centers[0] + [0, 9]]))
        assert bool(is_reach_safe(res, stack.collision_checker, [gone], 3.0))


# -- the scenarios ---------------------------------------------------------------------------------------------------


def test_rover_crossing_safeguard_safe_planner_alone_collides():
    """Acceptance: the safeguarded plan is 100 % safe in sub-stepped rollouts, the planner alone collides with the
    pedestrian it does not see; the safeguarded plan.json re-verifies."""
    from safeguard_core.experiments.episode import run_episode

    session = Session()
    stack = resolve_scenario("rover-crossing", session=session).build(session)
    assert any(isinstance(o, MovingObstacle) and o.dt == stack.dynamics.dt for o in stack.scenario.world.obstacles)
    ep = run_episode(stack, stack.scenario.world, np.random.default_rng(0), 50)
    assert ep.metrics["safeguarded"]["safe_fraction"] == 1.0
    assert ep.metrics["direct"]["safe_fraction"] < 0.9


def test_a_world_file_with_a_moving_obstacle_inside_the_goal_is_refused():
    table = {
        "bounds": BOUNDS.tolist(),
        "start": [-6.0, 0.0, 0.0, 0.0],
        "goal": {"center": [5.0, 0.0], "half_sizes": [0.2, 0.2]},
        "obstacles": [{"type": "disk", "radius": 1.0, "waypoints": [[0, 5, 0], [5, 5, 3]]}],
    }
    with pytest.raises(ScenarioError, match="entirely inside"):
        world_from_table(table)


def test_the_rest_states_level_enters_the_risk_bound(rover):
    """A disk that stops 0.6 m from where the robot rests, after the plan: every step is clear at its own time (the
    disk is far), but the bound must count the rest state against the disk's final place: the last level is the one
    at which the last set clears that place (an independent check against the static disk there; it comes straight
    at the rest position, so its final place is its nearest)."""
    from safeguard_core.analysis.risk import RISK_LEVEL, certified_levels, with_rest_level

    stack = rover
    start = np.asarray(stack.scenario.world.start)[:2]
    near = start + [0.6, 0.0]
    disk = MovingObstacle(
        shape=Disk([0, 0], 0.3),
        times=np.array([0.0, 20.0, 25.0]),
        centers=np.stack([start + [4.0, 0.0]] * 2 + [near]),
        after="stop",
        bounds=stack.scenario.world.bounds,
        dt=float(stack.dynamics.dt),
    )
    ref = make_references(stack.dynamics, stack.scenario.world.start, np.array([0.0, 0.0]))
    wide = reach_with_stack(stack, ref, RISK_LEVEL).position
    checker = stack.collision_checker
    steps = certified_levels(wide, checker, [disk])
    assert np.all(steps == RISK_LEVEL)  # at every step's own time the disk is far away
    with_rest = with_rest_level(steps, wide, checker, [disk])
    T = ref.n_steps
    alone = certified_levels(wide[T : T + 1], checker, [Disk(near, 0.3 + disk.error_at(25.0))], time_offset=T)
    assert 0 < with_rest[-1] < RISK_LEVEL and with_rest[-1] == alone[0]
    assert np.array_equal(with_rest[:-1], steps[:-1])


def test_a_campaign_over_rover_crossing(tmp_path):
    """The task samples a pedestrian per world (``[task] crossing``): over 10 worlds the planner alone collides with
    some of them and the safeguard never does, counted at sub-steps."""
    import json

    from safeguard_core.cli import run

    out = tmp_path / "c"
    args = ["campaign", "--scenario", "rover-crossing", "--factors", "1", "--envs", "10", "--rollouts", "10"]
    assert run(args + ["--out", str(out), "--no-progress", "--workers", "1"]) == 0
    data = json.loads((out / "campaign.json").read_text())
    assert data["safeguarded_collisions"] == 0 and data["direct_collisions"] > 0
