"""The ``quadrotor-forest`` task: world sampling (determinism, geometry, clearance from start and goal,
solvability), the observation (layout by hand, bounds, batching), segment outcomes and rewards on constructed
trajectories (expected values by hand), and the framework's environment around it with the real dynamics.

Expected values are computed from the numbers in each test, not with the task's own helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from safeguard_core.contract.errors import InputError, ScenarioError
from safeguard_core.contract.kinds import COLLISION, GOAL, OUT_OF_WORLD, RUNNING
from safeguard_core.contract.world import Box, Disk, World
from safeguard_core.experiments.env import TaskBatch, sample_worlds

import safeguard_quadrotor.task as qt
from safeguard_quadrotor.dynamics import Quadrotor
from safeguard_quadrotor.task import DEFAULT_WORLD, QuadrotorForestTask

G = 9.81
BOUNDS = np.array([[-6.0, 6.0], [-3.0, 3.0], [0.0, 3.0]])
FLOOR = Box([0.0, 0.0, -0.25], [6.5, 3.5, 0.25])  # what the task adds below z = 0 ...
CEILING = Box([0.0, 0.0, 3.25], [6.5, 3.5, 0.25])  # ... and above z = 3 (slabs 0.5 m thick)


@pytest.fixture(scope="module")
def dyn():
    return Quadrotor()


@pytest.fixture(scope="module")
def task(dyn):
    return QuadrotorForestTask(dynamics=dyn)


def hover(p, yaw=0.0):
    return np.array([*p, 0.0, 0.0, 0.0, 0.0, 0.0, yaw, G])


def line(a, b, steps):
    """Hover-like states along the straight line a -> b (steps + 1 states)."""
    t = np.linspace(0.0, 1.0, steps + 1)[:, None]
    xs = np.tile(hover(a), (steps + 1, 1))
    xs[:, :3] = np.asarray(a, float) + t * (np.asarray(b, float) - np.asarray(a, float))
    return xs


def world(obstacles=(), slabs=True, footprint=0.1, goal=((5.0, 0.0, 1.5), (0.75, 1.5, 0.75))):
    obs = tuple(Box(np.array(c, float), np.array(h, float)) for c, h in obstacles)
    return World(
        BOUNDS.copy(),
        hover((-5.0, 0.0, 1.5)),
        Box(np.array(goal[0]), np.array(goal[1])),
        obs + ((FLOOR, CEILING) if slabs else ()),
        footprint,
    )


def goal_distance(p, c=(5.0, 0.0, 1.5), h=(0.75, 1.5, 0.75)):
    gap = np.maximum(np.abs(np.asarray(p, float) - c) - h, 0.0)
    return float(np.sqrt(np.sum(gap**2)))


def gap(c1, h1, c2, h2):
    """Distance between boxes from their faces: per axis the larger of 0, lo2 − hi1, lo1 − hi2."""
    lo1, hi1 = np.asarray(c1) - h1, np.asarray(c1) + h1
    lo2, hi2 = np.asarray(c2) - h2, np.asarray(c2) + h2
    d = np.maximum(0.0, np.maximum(lo2 - hi1, lo1 - hi2))
    return float(np.sqrt(d @ d))


# -- documented numbers ------------------------------------------------------------------------------------------------
def test_reward_constants_are_the_documented_ones(task):
    assert (
        qt.PROGRESS_WEIGHT,
        qt.GOAL_BONUS,
        qt.COLLISION_PENALTY,
        qt.OUT_OF_WORLD_PENALTY,
        qt.TIME_PENALTY,
        qt.CLEARANCE_WEIGHT,
        qt.CLEARANCE_MARGIN,
        qt.SUBSTEPS,
    ) == (1.0, 10.0, 10.0, 10.0, 0.05, 0.5, 0.3, 4)
    assert task.observation_dim == 12 + 10 * 4 == 52
    assert QuadrotorForestTask(nearest=2).observation_dim == 32


# -- sampling ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 5, 2024])
def test_same_seed_same_worlds_other_seed_other_worlds(task, seed):
    a = task.sample(np.random.default_rng(seed), 40)
    b = task.sample(np.random.default_rng(seed), 40)
    c = task.sample(np.random.default_rng(seed + 1), 40)
    for wa, wb in zip(a, b):
        np.testing.assert_array_equal(wa.start, wb.start)
        assert len(wa.obstacles) == len(wb.obstacles)
        for oa, ob in zip(wa.obstacles, wb.obstacles):
            np.testing.assert_array_equal(oa.center, ob.center)
            np.testing.assert_array_equal(oa.half_sizes, ob.half_sizes)
    assert not np.array_equal(np.stack([w.start for w in a]), np.stack([w.start for w in c]))
    assert not np.array_equal(a[0].obstacles[0].center, c[0].obstacles[0].center)
    assert task.sample(np.random.default_rng(seed), 0) == []


@pytest.mark.parametrize(
    "rng, n",
    [(0, 3), (np.random.default_rng(0), -1), (np.random.default_rng(0), 2.5), (np.random.default_rng(0), True)],
)
def test_sample_rejects_bad_arguments(task, rng, n):
    with pytest.raises(InputError, match=r"^sample: expected (a numpy.random.Generator|an integer n >= 0), got"):
        task.sample(rng, n)


def test_sampled_worlds_pass_the_frameworks_checks_with_the_real_dynamics(task, dyn):
    """``sample_worlds`` checks each world: the start is the dynamics' state, at rest (its fail-safe holds it),
    inside the bounds and clear of every obstacle."""
    worlds = sample_worlds(task, dyn, np.random.default_rng(3), 60)
    assert len(worlds) == 60


@pytest.mark.parametrize("seed", [1, 17])
def test_forest_geometry_clearances_and_starts(seed):
    t = QuadrotorForestTask(start_yaw=(-0.2, 0.3), min_gap=0.9)
    worlds = t.sample(np.random.default_rng(seed), 150)
    start_c, start_h = np.array([-5.0, 0.0, 1.5]), np.array([0.5, 1.5, 0.5])  # [-5.5, -4.5] x [-1.5, 1.5] x [1, 2]
    goal_c, goal_h = np.array([5.0, 0.0, 1.5]), np.array([0.75, 1.5, 0.75])
    for w in worlds:
        assert len(w.obstacles) == 6 + 2 + 2
        forest, slabs = w.obstacles[:8], w.obstacles[8:]
        for got, want in zip(slabs, (FLOOR, CEILING)):
            np.testing.assert_allclose(got.center, want.center)
            np.testing.assert_allclose(got.half_sizes, want.half_sizes)
        for i, o in enumerate(forest):
            c, h = o.center, o.half_sizes
            assert -3.0 <= c[0] <= 3.0 and -3.0 <= c[1] <= 3.0
            if i < 6:  # columns: square, 0.2-0.35 half width, floor to ceiling
                assert h[0] == h[1] and 0.2 <= h[0] <= 0.35
                assert c[2] - h[2] == pytest.approx(0.0) and c[2] + h[2] == pytest.approx(3.0)
            else:  # floating boxes
                assert np.all((h >= 0.2) & (h <= 0.45)) and 0.8 <= c[2] <= 2.2
            assert gap(c, h, start_c, start_h) >= 0.9 - 1e-12
            assert gap(c, h, goal_c, goal_h) >= 0.9 - 1e-12
            for o2 in forest[:i]:
                assert gap(c, h, o2.center, o2.half_sizes) >= 0.9 - 1e-12
        s = w.start
        assert -5.5 <= s[0] <= -4.5 and -1.5 <= s[1] <= 1.5 and 1.0 <= s[2] <= 2.0 and -0.2 <= s[8] <= 0.3
        np.testing.assert_array_equal(s[[3, 4, 5, 6, 7, 9]], [0, 0, 0, 0, 0, G])
        np.testing.assert_array_equal(w.bounds, BOUNDS)
        assert w.footprint == 0.1
    starts = np.stack([w.start for w in worlds])
    assert np.ptp(starts[:, 1]) > 2.0 and np.ptp(starts[:, 8]) > 0.3  # the ranges are really drawn from


def test_no_floor_and_ceiling_means_only_the_forest():
    w = QuadrotorForestTask(floor_and_ceiling=False, columns=3, boxes=1).sample(np.random.default_rng(0), 1)[0]
    assert len(w.obstacles) == 4


def _free_voxels(w, h=0.1):
    """Voxels whose centre is farther than footprint + half a voxel diagonal from every obstacle and inside the
    bounds less that margin: a subset of the robot's free space, so connected voxels mean a real path."""
    margin = w.footprint + h * math.sqrt(3) / 2
    axes = [np.arange(lo + h / 2, hi, h) for lo, hi in w.bounds]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    P = np.stack([X, Y, Z], -1)
    free = np.ones(X.shape, bool)
    for i, (lo, hi) in enumerate(w.bounds):
        free &= (P[..., i] > lo + margin) & (P[..., i] < hi - margin)
    for o in w.obstacles:
        d = np.maximum(np.abs(P - o.center) - o.half_sizes, 0.0)
        free &= np.sqrt(np.sum(d * d, -1)) > margin
    return free, axes


def _connected(w, a, b):
    from scipy import ndimage

    free, axes = _free_voxels(w)
    labels, _ = ndimage.label(free)  # 6-connectivity
    idx = [tuple(int(np.argmin(np.abs(ax - p[i]))) for i, ax in enumerate(axes)) for p in (a, b)]
    la, lb = labels[idx[0]], labels[idx[1]]
    return la != 0 and la == lb


def test_sampled_forests_leave_a_path_from_start_to_goal():
    t = QuadrotorForestTask(columns=8, boxes=3, min_gap=0.8)  # denser than the defaults
    for w in t.sample(np.random.default_rng(9), 12):
        assert _connected(w, w.start[:3], w.goal.center)


def test_the_path_check_sees_a_blocked_forest():
    """The negative control of the test above: a wall of trunks closer than the robot's diameter blocks it."""
    wall = [((0.0, y, 1.5), (0.3, 0.3, 1.5)) for y in np.arange(-2.75, 3.0, 0.65)]  # 0.05 m gaps
    assert not _connected(world(wall), (-5.0, 0.0, 1.5), (5.0, 0.0, 1.5))
    assert _connected(world(wall[1:]), (-5.0, 0.0, 1.5), (5.0, 0.0, 1.5))  # one trunk less: a way round


def test_too_dense_a_forest_is_one_line():
    t = QuadrotorForestTask(columns=60, min_gap=1.0)
    with pytest.raises(
        InputError,
        match=r"^\[task\] quadrotor-forest: could not place 60 columns and 2 boxes at "
        r"least min_gap = 1 m apart .*wider band$",
    ) as info:
        t.sample(np.random.default_rng(0), 2)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (
            {"start_x": (-6.5, -4.5)},
            r"^\[task\] start_x/start_y/start_z: expected a start region inside the \[world\] bounds",
        ),
        ({"start_z": (0.05, 1.0)}, r"^\[task\] start_x/start_y/start_z: expected a start region inside"),
        (
            {"start_x": (4.5, 5.0)},
            r"^\[task\] start_x/start_y/start_z: expected a start region apart from the \[world\] goal",
        ),
        ({"band_x": (3.0, -3.0)}, r"^\[task\] band_x: expected \[low, high\] with low <= high, got \[3.0, -3.0\]$"),
        ({"column_half_width": (-0.1, 0.2)}, r"^\[task\] column_half_width: expected values >= 0, got \[-0.1, 0.2\]$"),
        ({"box_z": (1.0,)}, r"^\[task\] box_z: expected shape \(2,\), got shape \(1,\)$"),
        ({"min_gap": 0.1}, r"^\[task\] min_gap: expected at least twice the \[world\] footprint \(0.2"),
        ({"min_gap": "1"}, r"^\[task\] min_gap: expected a non-negative number, got '1'$"),
        ({"columns": 2.5}, r"^\[task\] columns: expected an integer, got 2.5$"),
        ({"boxes": -1}, r"^\[task\] boxes: expected an integer in \[0, 100\], got -1$"),
        ({"nearest": 0}, r"^\[task\] nearest: expected an integer in \[1, 64\], got 0$"),
        ({"floor_and_ceiling": "yes"}, r"^\[task\] floor_and_ceiling: expected true or false, got 'yes'$"),
    ],
)
def test_bad_parameters_are_one_line_naming_the_key(kwargs, pattern):
    with pytest.raises(InputError, match=pattern) as info:
        QuadrotorForestTask(**kwargs)
    assert "\n" not in str(info.value)


def test_a_rover_world_or_dynamics_is_refused():
    from safeguard_core.scenarios.files import load_scenario

    rover = load_scenario()
    with pytest.raises(
        ScenarioError, match=r"expected a 3-D \[world\] \(bounds \(3, 2\)\), got bounds of shape \(2, 2\)"
    ):
        QuadrotorForestTask(world=rover.world)

    class Dubins:
        n_x, position_dims, angle_dims = 4, (0, 1), (2,)

    with pytest.raises(
        ScenarioError, match=r"expected dynamics with the state .* got n_x = 4, position_dims = \[0, 1\]"
    ):
        QuadrotorForestTask(dynamics=Dubins())


# -- observation -------------------------------------------------------------------------------------------------------
def test_observation_layout_by_hand():
    t = QuadrotorForestTask(nearest=4)
    w = world(
        [
            ((1.0, 0.0, 1.5), (0.3, 0.3, 1.5)),  # column: gaps (0.7, 0, 0) -> 0.7
            ((-2.0, 2.0, 1.0), (0.2, 0.3, 0.4)),  # box: gaps (1.8, 1.7, 0.6) -> 2.55
            ((0.0, -1.0, 1.5), (0.25, 0.25, 1.5)),
        ]
    )  # column: gaps (0, 0.75, 0) -> 0.75
    x = np.array([0.0, 0.0, 2.0, 0.5, -0.2, 0.1, 2 * math.pi + 0.1, -0.05, 1.0, 10.31])
    obs = t.observe(w, x)
    expect = [
        0.0,
        0.0,
        2.0,
        0.5,
        -0.2,
        0.1,
        0.1,
        -0.05,
        0.5,
        5.0,
        0.0,
        -0.5,
        1.0,
        0.0,
        -0.5,
        0.3,
        0.3,
        1.5,
        0.7,
        0.0,
        0.0,
        1.0,  # nearest: the column at x = 1 (0.7)
        0.0,
        -1.0,
        -0.5,
        0.25,
        0.25,
        1.5,
        0.0,
        -0.75,
        0.0,
        1.0,  # then the column at y = -1 (0.75)
        -2.0,
        2.0,
        -1.0,
        0.2,
        0.3,
        0.4,
        -1.8,
        1.7,
        -0.6,
        1.0,  # then the box (2.55); no floor, ceiling
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    ]  # a fourth obstacle does not exist
    np.testing.assert_allclose(obs, expect, atol=1e-12)
    assert obs.shape == (52,) and obs.dtype == np.float64


def test_balls_are_observed_and_checked_as_their_bounding_box():
    w = World(
        BOUNDS.copy(),
        hover((-5, 0, 1.5)),
        Box(np.array([5.0, 0, 1.5]), np.array([0.75, 1.5, 0.75])),
        (Disk(np.array([0.0, 1.0, 1.0]), 0.4),),
        0.0,
    )
    t = QuadrotorForestTask(world=w)
    obs = t.observe(w, hover((0.0, 0.0, 1.0)))
    np.testing.assert_allclose(obs[12:22], [0.0, 1.0, 0.0, 0.4, 0.4, 0.4, 0.0, 0.6, 0.0, 1.0])
    # the box corner (0.38, 0.62, 1.0) is outside the ball but inside its bounding box: a collision (conservative)
    xs = np.stack([hover((0.38, 0.62, 1.0))] * 2)
    assert t.evaluate_segment([w], xs[:1], xs[None])[1][0] == COLLISION


def test_observe_batch_equals_observe_for_worlds_of_different_sizes(task):
    rng = np.random.default_rng(2)
    worlds = task.sample(rng, 5) + [world([((0.0, 0.0, 1.5), (0.3, 0.3, 1.5))]), world([])]
    x = np.stack([hover(rng.uniform([-5, -2, 0.5], [5, 2, 2.5]), rng.uniform(-3, 3)) for _ in worlds])
    x[:, 3:6] = rng.uniform(-1, 1, (len(worlds), 3))
    batch = task.observe_batch(worlds, x)
    single = np.stack([task.observe(w, xi) for w, xi in zip(worlds, x)])
    np.testing.assert_allclose(batch, single, atol=1e-12)
    rev = task.observe_batch(worlds[::-1], x[::-1])  # a new batch (the cache must notice)
    np.testing.assert_allclose(rev, batch[::-1], atol=1e-12)
    np.testing.assert_array_equal(batch[-1, 12:], 0.0)  # a world without obstacles
    np.testing.assert_array_equal(batch[-2, 12 + 10 :], 0.0)  # one obstacle, three empty rows
    assert task.observe_batch([], np.zeros((0, 10))).shape == (0, 52)


@pytest.mark.parametrize(
    "bad, pattern",
    [
        (
            np.zeros(9),
            r"^quadrotor-forest observe: expected a finite reference state of shape \(10,\), got shape \(9,\)$",
        ),
        (
            np.full(10, np.nan),
            r"^quadrotor-forest observe: expected a finite reference state of shape \(10,\), got NaN",
        ),
    ],
)
def test_bad_reference_states_are_one_line(task, bad, pattern):
    with pytest.raises(InputError, match=pattern):
        task.observe(world(), bad)
    with pytest.raises(
        InputError, match=r"observe_batch: expected x_refs of shape \(2, 10\) for 2 worlds, got shape \(3, 10\)"
    ):
        task.observe_batch([world(), world()], np.zeros((3, 10)))


def test_observations_stay_inside_the_declared_bounds(task, dyn):
    lo, hi = task.observation_bounds()
    assert lo.shape == hi.shape == (52,) and np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)
    rng = np.random.default_rng(4)
    worlds = task.sample(rng, 200)
    x = np.stack([w.start for w in worlds])
    obs = [task.observe_batch(worlds, x)]
    for _ in range(3):  # states the dynamics really reaches: segments with random parameters
        xs, _ = dyn.segment(x, rng.uniform(dyn.param_low, dyn.param_high, (200, 3)))
        inside = np.all((xs[..., :3] >= BOUNDS[:, 0]) & (xs[..., :3] <= BOUNDS[:, 1]), axis=(1, 2))
        x = np.where(inside[:, None], xs[:, -1], x)
        obs.append(task.observe_batch(worlds, x))
    obs = np.concatenate(obs)
    assert np.all(obs >= lo) and np.all(obs <= hi)


# -- segment outcome and reward ----------------------------------------------------------------------------------------
COLUMN = ((0.0, 0.0, 1.5), (0.3, 0.3, 1.5))
FLOATER = ((2.0, 2.0, 1.5), (0.3, 0.3, 0.3))


def evaluate(t, w, xs):
    r, o = t.evaluate_segment([w], xs[:1], xs[None])
    return float(r[0]), int(o[0])


def test_running_far_from_everything():
    t, w = QuadrotorForestTask(), world([COLUMN, FLOATER])
    xs = line((-4.0, -2.0, 1.5), (-2.0, -2.0, 1.5), 20)
    r, o = evaluate(t, w, xs)
    d0, d1 = math.sqrt(8.25**2 + 0.5**2), math.sqrt(6.25**2 + 0.5**2)  # to the goal box's face
    assert o == RUNNING and r == pytest.approx(d0 - d1 - 0.05, abs=1e-12)


def test_collision_with_a_trunk_counts_from_the_footprint():
    """From x = −1.01 in steps of 0.1 (samples 0.025 apart) the robot's ball (0.1) first touches the trunk
    (|x| <= 0.3) at the sample x = −0.385: the reward uses the distance to the goal there."""
    t, w = QuadrotorForestTask(), world([COLUMN, FLOATER])
    xs = line((-1.01, 0.0, 1.5), (0.99, 0.0, 1.5), 20)
    r, o = evaluate(t, w, xs)
    assert o == COLLISION
    d0, d_hit = 4.25 + 1.01, 4.25 + 0.385
    assert r == pytest.approx(d0 - d_hit - 0.05 - 0.5 - 10.0, abs=1e-9)
    r_point, o_point = evaluate(t, world([COLUMN, FLOATER], footprint=0.0), xs)  # a point robot: at x = −0.285
    assert o_point == COLLISION and r_point == pytest.approx(d0 - (4.25 + 0.285) - 0.05 - 0.5 - 10.0, abs=1e-9)


def test_floor_is_a_collision_with_the_slabs_and_out_of_world_without():
    xs = line((-4.0, 0.0, 0.51), (-4.0, 0.0, -0.49), 10)  # down 1 m: samples every 0.025 m from z = 0.51
    t = QuadrotorForestTask()
    r, o = evaluate(t, world([COLUMN]), xs)
    d0 = math.sqrt(8.25**2 + 0.24**2)  # below the goal box (z >= 0.75)
    d_floor = math.sqrt(8.25**2 + (0.75 - 0.085) ** 2)  # the ball touches the floor slab at z = 0.085 (<= 0.1)
    assert o == COLLISION and r == pytest.approx(d0 - d_floor - 0.05 - 0.5 - 10.0, abs=1e-9)
    t_open = QuadrotorForestTask(floor_and_ceiling=False)
    r, o = evaluate(t_open, world([COLUMN], slabs=False), xs)
    d_out = math.sqrt(8.25**2 + (0.75 + 0.015) ** 2)  # first sample below z = 0: z = −0.015
    assert o == OUT_OF_WORLD and r == pytest.approx(d0 - d_out - 0.05 - 10.0, abs=1e-9)


def test_leaving_sideways_is_out_of_world():
    t, w = QuadrotorForestTask(), world([COLUMN])
    xs = line((-4.0, 2.51, 1.5), (-4.0, 3.51, 1.5), 10)  # first sample beyond y = 3: y = 3.01
    r, o = evaluate(t, w, xs)
    d0, d_out = math.sqrt(8.25**2 + 1.01**2), math.sqrt(8.25**2 + 1.51**2)
    assert o == OUT_OF_WORLD and r == pytest.approx(d0 - d_out - 0.05 - 10.0, abs=1e-9)


def test_reaching_the_goal():
    t, w = QuadrotorForestTask(), world([COLUMN, FLOATER])
    xs = line((3.51, 0.0, 1.5), (4.51, 0.0, 1.5), 10)  # enters the goal box (x >= 4.25) at x = 4.26
    r, o = evaluate(t, w, xs)
    assert o == GOAL and r == pytest.approx(0.74 - 0.0 - 0.05 + 10.0, abs=1e-9)


def test_grazing_a_trunk_costs_the_clearance_penalty():
    """Passing 0.15 m from the trunk (footprint included) costs 0.5·(0.3 − 0.15)/0.3 = 0.25."""
    t, w = QuadrotorForestTask(), world([COLUMN])
    xs = line((-1.0, 0.55, 1.5), (1.0, 0.55, 1.5), 20)
    r, o = evaluate(t, w, xs)
    assert o == RUNNING and r == pytest.approx(2.0 - 0.05 - 0.25, abs=1e-9)
    r_far, _ = evaluate(t, w, line((-1.0, 0.75, 1.5), (1.0, 0.75, 1.5), 20))  # 0.35 m: no penalty
    assert r_far == pytest.approx(2.0 - 0.05, abs=1e-9)


def test_a_collision_beats_the_goal_at_the_same_sample():
    t = QuadrotorForestTask()
    w = world([((4.6, 0.0, 1.5), (0.2, 0.2, 0.2))])  # a box inside the goal box
    xs = line((3.51, 0.0, 1.5), (4.51, 0.0, 1.5), 10)  # goal from x = 4.26, the box's ball from x >= 4.3
    assert evaluate(t, w, xs)[1] == GOAL
    xs = line((4.31, 0.0, 1.5), (4.51, 0.0, 1.5), 2)  # starts in the goal and touching the box
    assert evaluate(t, w, xs)[1] == COLLISION


def test_batched_evaluation_equals_one_world_at_a_time(task, dyn):
    rng = np.random.default_rng(6)
    worlds = task.sample(rng, 6) + [world([COLUMN]), world([], slabs=False)]
    x0 = np.stack([w.start for w in worlds])
    x0[6, :3], x0[7, :3] = (-0.8, 0.0, 1.5), (4.0, 0.0, 1.5)
    xs, _ = dyn.segment(x0, rng.uniform(dyn.param_low, dyn.param_high, (len(worlds), 3)))
    xs[6] = line((-0.8, 0.0, 1.5), (0.7, 0.0, 1.5), 15)
    r, o = task.evaluate_segment(worlds, x0, xs)
    assert r.shape == o.shape == (8,) and r.dtype == np.float64 and np.issubdtype(o.dtype, np.integer)
    for i, w in enumerate(worlds):
        ri, oi = task.evaluate_segment([w], x0[i : i + 1], xs[i : i + 1])
        assert oi[0] == o[i] and ri[0] == pytest.approx(r[i], abs=1e-12)
    assert o[6] == COLLISION
    with pytest.raises(InputError, match=r"expected x_start \(8, 10\) and xs \(8, T\+1, 10\) for 8 worlds"):
        task.evaluate_segment(worlds, x0, xs[:, :, :3])


def test_compiled_samples_match_a_numpy_reference():
    rng = np.random.default_rng(8)
    B, T, m = 5, 7, 4
    xs = rng.uniform(-2, 2, (B, T + 1, 10))
    c, h = rng.uniform(-2, 2, (B, m, 3)), rng.uniform(0.1, 0.8, (B, m, 3))
    gc, gh = rng.uniform(-1, 1, (B, 3)), rng.uniform(0.2, 1.0, (B, 3))
    bounds = np.broadcast_to(np.array([[-1.5, 1.5]] * 3), (B, 3, 2))
    p, dist, out, at_goal = qt.segment_samples(xs, c, h, gc, gh, bounds, substeps=4)
    assert p.shape == (B, 4 * T + 1, 3)
    s = np.arange(4 * T + 1) / 4
    k = np.minimum(np.floor(s).astype(int), T - 1)
    ref = xs[:, k, :3] + (s - k)[None, :, None] * (xs[:, k + 1, :3] - xs[:, k, :3])
    np.testing.assert_allclose(p, ref, atol=1e-12)
    d = np.full((B, 4 * T + 1), np.inf)
    for j in range(m):
        g = np.maximum(np.abs(ref - c[:, None, j]) - h[:, None, j], 0)
        d = np.minimum(d, np.linalg.norm(g, axis=-1))
    np.testing.assert_allclose(dist, d, atol=1e-12)
    np.testing.assert_array_equal(out, np.any(np.abs(ref) > 1.5, -1))
    np.testing.assert_array_equal(at_goal, np.all(np.abs(ref - gc[:, None]) <= gh[:, None], -1))
    assert (dist == 0).any() and out.any() and at_goal.any()  # the draw exercises every case


# -- the framework's environment, with the real dynamics ---------------------------------------------------------------
def test_task_batch_steps_and_resets(task, dyn):
    batch = TaskBatch(8, task=task, dynamics=dyn, max_segments=3)
    rng = np.random.default_rng(0)
    obs = batch.reset(rng)
    assert obs.shape == (8, 52)
    outcomes = []
    for _ in range(3):
        action = np.clip(obs[:, 9:12], dyn.param_low, dyn.param_high)  # straight at the goal
        start = batch.state.copy()
        obs, reward, term, trunc, outcome = batch.step(action)
        np.testing.assert_allclose(obs[:, 9:12], np.stack([w.goal.center for w in batch.worlds]) - batch.state[:, :3])
        assert np.all(batch.state[:, 0] > start[:, 0])  # moving toward the goal
        outcomes += list(outcome)
    assert set(outcomes) <= {RUNNING, COLLISION, GOAL, OUT_OF_WORLD, 4}
    assert np.all(trunc | term)  # after max_segments every episode has ended


def test_gymnasium_env_checker_passes(task, dyn):
    pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env
    from safeguard_core.experiments.env import TaskEnv
    from safeguard_core.scenarios.files import load_scenario

    env = TaskEnv(task=task, dynamics=dyn, scenario=load_scenario())
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (52,) and env.action_space.shape == (3,)


def test_default_world_is_the_quadrotor_scenarios_world():
    from importlib import resources

    from safeguard_core.scenarios.files import load_scenario

    sc = load_scenario(resources.files("safeguard_quadrotor").joinpath("scenarios", "quadrotor.toml"))
    np.testing.assert_array_equal(DEFAULT_WORLD.bounds, sc.world.bounds)
    np.testing.assert_array_equal(DEFAULT_WORLD.start, sc.world.start)
    np.testing.assert_array_equal(DEFAULT_WORLD.goal.center, sc.world.goal.center)
    np.testing.assert_array_equal(DEFAULT_WORLD.goal.half_sizes, sc.world.goal.half_sizes)
    assert DEFAULT_WORLD.footprint == sc.world.footprint
