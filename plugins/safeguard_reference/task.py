"""The ``rover-boxes`` task: the reference scenario's planning problem (DESIGN §6) for the Dubins rover.

* Worlds (``sample``): start ``x, y, θ`` uniform in their ranges with ``v = 0``; two box obstacles with
  independent uniform half sizes, centre ``x`` uniform in ``obstacle_x`` (pairs closer than ``min_x_gap``
  horizontally are redrawn), centre ``y`` of the first in ``upper_obstacle_y`` and of the second in
  ``lower_obstacle_y``; goal box, bounds and footprint are the scenario's ``[world]`` ones.
* Observation (12 floats, ``make_observation``): the reference state ``(x, y, θ, v)`` with θ wrapped to
  ``[−π, π)``, then both obstacles as ``(cx, cy, half_x, half_y)``, ordered by their centre ``x``.
* Reward per segment (``evaluate_segment``, documented in ``docs/planner.md``): positions are checked densely
  (``SUBSTEPS`` samples per dynamics step) for goal / collision / leaving the world.

* Crossing pedestrians (``crossing``, optional): each world also gets a disk of radius ``radius`` that waits at
  one edge of the world (bottom or top, drawn with equal odds) until ``start_time``, then crosses the corridor at
  ``x`` (uniform in its range) at ``speed`` (uniform) and walks on out of the world (``after = "leave"``), with the
  prediction error ``prediction_error`` growing by ``error_rate`` per second — a
  :class:`~safeguard_core.contract.world.MovingObstacle`. The planner does not see it (it observes the static
  obstacles only; it was trained without pedestrians): the safeguard has to.

Scenario section ``[task]``: ``plugin = "rover-boxes"`` and the ranges above (defaults: the paper's).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from safeguard_core import hookimpl
from safeguard_core.contract.checks import as_array, is_number
from safeguard_core.contract.errors import InputError, ScenarioError
from safeguard_core.contract.kinds import COLLISION, GOAL, OUT_OF_WORLD, Task, earliest_outcome, wrap_angle
from safeguard_core.contract.world import Box, Disk, Moving, MovingObstacle, World

OBS_DIM = 12
N_OBSTACLES = 2
SUBSTEPS = 4  # collision samples per dynamics step (linear interpolation between states)

# Reward (see docs/planner.md).
PROGRESS_WEIGHT = 1.0
GOAL_BONUS = 10.0
COLLISION_PENALTY = 10.0
OUT_OF_WORLD_PENALTY = 10.0
TIME_PENALTY = 0.05

RANGE_KEYS = (
    "start_x",
    "start_y",
    "start_theta",
    "obstacle_half_size",
    "obstacle_x",
    "upper_obstacle_y",
    "lower_obstacle_y",
)


# -- observations -----------------------------------------------------------------------------------------
#: ``[task] crossing`` keys and defaults (a pedestrian: radius 0.3 m, 0.4–0.8 m/s).
CROSSING_DEFAULTS: dict[str, Any] = {
    "radius": 0.3,
    "x": (-4.5, 2.5),
    "speed": (0.4, 0.8),
    "start_time": (0.0, 8.0),
    "prediction_error": 0.05,
    "error_rate": 0.02,
}


def _crossing(table: Any) -> dict[str, Any]:
    """``[task] crossing``, validated (one ``ScenarioError`` line naming the key)."""
    if not isinstance(table, dict):
        raise ScenarioError(f"[task] crossing: expected a table of {', '.join(CROSSING_DEFAULTS)}, got {table!r}")
    unknown = sorted(set(table) - set(CROSSING_DEFAULTS))
    if unknown:
        raise ScenarioError(
            f"[task] crossing: unknown key(s) {', '.join(map(repr, unknown))}; accepted: {', '.join(CROSSING_DEFAULTS)}"
        )
    out = {**CROSSING_DEFAULTS, **table}
    for key in ("x", "speed", "start_time"):
        out[key] = _range(f"crossing {key}", out[key])
    if not out["speed"][0] > 0:
        raise ScenarioError(f"[task] crossing speed: expected speeds > 0, got {list(out['speed'])}")
    for key in ("radius", "prediction_error", "error_rate"):
        v = out[key]
        if not is_number(v) or not float(v) >= 0 or (key == "radius" and not float(v) > 0):
            what = "positive" if key == "radius" else "non-negative"
            raise ScenarioError(f"[task] crossing {key}: expected a {what} number, got {v!r}")
        out[key] = float(v)
    return out


def static_obstacles(obstacles: Sequence[Any]) -> list[Any]:
    """The obstacles the planner sees: the static ones (it was trained on static boxes; a moving obstacle is the
    safeguard's to handle, as a pedestrian the planner's perception does not report)."""
    return [o for o in obstacles if not isinstance(o, Moving)]


def obstacle_rows(obstacles: Sequence[Any]) -> np.ndarray:
    """Obstacle objects -> ``(2, 4)`` rows ``(cx, cy, half_x, half_y)``. Boxes are taken as they are; other
    convex obstacles by their axis-aligned bounding box (conservative). Exactly two are expected."""
    if len(obstacles) != N_OBSTACLES:
        raise InputError(
            f"planner observation: expected {N_OBSTACLES} obstacles (the planner's training setup), "
            f"got {len(obstacles)}"
        )
    rows = []
    for i, ob in enumerate(obstacles):
        ob = ob.at(0) if hasattr(ob, "at") else ob
        if isinstance(ob, Box):
            c, h = ob.center, ob.half_sizes
        elif hasattr(ob, "vertices") and np.ndim(ob.vertices) == 2:
            v = np.asarray(ob.vertices, float)
            c, h = (v.max(0) + v.min(0)) / 2, (v.max(0) - v.min(0)) / 2
        elif hasattr(ob, "radius"):
            c, h = np.asarray(ob.center, float), np.full(len(ob.center), float(ob.radius))
        else:
            raise InputError(
                f"planner observation: obstacle {i}: expected a Box, Polygon or Disk, got {type(ob).__name__}"
            )
        if len(c) != 2:
            raise InputError(f"planner observation: obstacle {i}: expected a 2-D obstacle, got {len(c)}-D")
        rows.append(np.concatenate([c, h]))
    return np.array(rows, dtype=float)


def make_observation(x_ref: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """``x_ref (..., 4)`` and obstacle rows ``(..., 2, 4)`` -> observation ``(..., 12)`` (float64).

    θ is wrapped to ``[−π, π)``; obstacles are sorted by centre ``x`` so the order callers pass them in
    does not matter.
    """
    x = np.asarray(x_ref, float)
    ob = np.asarray(obstacles, float)
    if x.shape[-1:] != (4,) or ob.shape[-2:] != (N_OBSTACLES, 4):
        raise InputError(
            f"planner observation: expected x_ref (..., 4) and obstacles (..., 2, 4), got {x.shape} and {ob.shape}"
        )
    x = x.copy()
    x[..., 2] = wrap_angle(x[..., 2])
    order = np.argsort(ob[..., 0], axis=-1, kind="stable")
    ob = np.take_along_axis(ob, order[..., None], axis=-2)
    shape = np.broadcast_shapes(x.shape[:-1], ob.shape[:-2])
    x = np.broadcast_to(x, shape + (4,))
    ob = np.broadcast_to(ob, shape + (N_OBSTACLES, 4))
    return np.concatenate([x, ob.reshape(shape + (8,))], axis=-1)


# -- segment outcome ----------------------------------------------------------------------------------------
def dense_positions(xs: np.ndarray, substeps: int = SUBSTEPS) -> np.ndarray:
    """States ``(B, T+1, n_x)`` -> positions ``(B, T*substeps+1, 2)`` linearly interpolated between steps."""
    p = xs[..., :2]
    t = np.arange(substeps) / substeps
    seg = p[..., :-1, None, :] + t[:, None] * (p[..., 1:, None, :] - p[..., :-1, None, :])
    seg = seg.reshape(p.shape[:-2] + (-1, 2))
    return np.concatenate([seg, p[..., -1:, :]], axis=-2)


def _inside(p: np.ndarray, box: np.ndarray) -> np.ndarray:
    """``p (B, T, 2)`` in boxes ``box (B, 4)`` (or ``(4,)``) -> ``bool (B, T)``."""
    box = np.asarray(box)
    c, h = box[..., None, :2], box[..., None, 2:]
    return np.all(np.abs(p - c) <= h, axis=-1)


def first_event(
    p: np.ndarray, obstacles: np.ndarray, goal: np.ndarray, bounds: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Earliest event along dense positions ``p (B, T, 2)`` with obstacle rows ``(B, k, 4)``, goal boxes
    ``(B, 4)`` (or ``(4,)``) and bounds ``(B, 2, 2)`` (or ``(2, 2)``): returns ``(outcome (B,), index (B,))``.

    A collision (point inside an obstacle, boundary included) or leaving the world wins over reaching the
    goal at the same sample; ``RUNNING`` with index ``T−1`` when nothing happens.
    """
    B, T = p.shape[:2]
    hit = np.zeros((B, T), bool)
    for j in range(obstacles.shape[1]):
        hit |= _inside(p, obstacles[:, j])
    bounds = np.asarray(bounds)
    lo, hi = bounds[..., None, :, 0], bounds[..., None, :, 1]
    out = np.any((p < lo) | (p > hi), axis=-1)
    return earliest_outcome(hit, out, _inside(p, goal))


def goal_distance(p: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Euclidean distance from positions ``(..., 2)`` to goal boxes ``(..., 4)`` (0 inside)."""
    goal = np.asarray(goal)
    gap = np.clip(np.abs(p - goal[..., :2]) - goal[..., 2:], 0.0, None)
    return np.sqrt(np.sum(gap * gap, axis=-1))


def _box_row(box: Any) -> np.ndarray:
    return np.concatenate([np.asarray(box.center, float), np.asarray(box.half_sizes, float)])


# -- the task -------------------------------------------------------------------------------------------------
def _range(key: str, value: Any) -> tuple[float, float]:
    arr = as_array(f"[task] {key}", value, (2,))
    if arr[0] > arr[1]:
        raise ScenarioError(f"[task] {key}: expected [low, high] with low <= high, got {arr.tolist()}")
    return float(arr[0]), float(arr[1])


class RoverBoxesTask(Task):
    """Random worlds with two box obstacles between the rover's start region and the goal (DESIGN §6)."""

    observation_dim = OBS_DIM

    def __init__(
        self,
        start_x: Any = (-7.0, -5.0),
        start_y: Any = (-1.0, 1.0),
        start_theta: Any = (-math.pi / 10, math.pi / 10),
        obstacle_half_size: Any = (0.75, 0.85),
        obstacle_x: Any = (-3.5, 3.5),
        upper_obstacle_y: Any = (-0.25, 3.0),
        lower_obstacle_y: Any = (-3.0, 0.25),
        min_x_gap: float = 2.0,
        crossing: Any = None,
        *,
        world: Any = None,
        dynamics: Any = None,
    ) -> None:
        given = dict(
            start_x=start_x,
            start_y=start_y,
            start_theta=start_theta,
            obstacle_half_size=obstacle_half_size,
            obstacle_x=obstacle_x,
            upper_obstacle_y=upper_obstacle_y,
            lower_obstacle_y=lower_obstacle_y,
        )
        self.ranges = {k: _range(k, given[k]) for k in RANGE_KEYS}
        if not is_number(min_x_gap):
            raise ScenarioError(f"[task] min_x_gap: expected a non-negative number, got {min_x_gap!r}")
        gap = as_array("[task] min_x_gap", [min_x_gap], (1,))[0]
        if gap < 0:
            raise ScenarioError(f"[task] min_x_gap: expected a non-negative number, got {min_x_gap!r}")
        self.min_x_gap = float(gap)
        if self.ranges["obstacle_half_size"][0] < 0:
            raise ScenarioError(
                f"[task] obstacle_half_size: expected non-negative half sizes, got "
                f"{list(self.ranges['obstacle_half_size'])}"
            )
        lo, hi = self.ranges["obstacle_x"]
        if self.min_x_gap > hi - lo:
            raise ScenarioError(
                f"[task] min_x_gap: expected at most the obstacle_x width {hi - lo}, got {self.min_x_gap}"
            )
        if dynamics is not None and (int(dynamics.n_x) != 4 or tuple(dynamics.position_dims) != (0, 1)):
            raise ScenarioError(
                f"[task] rover-boxes: expected dynamics with the state (x, y, θ, v), got n_x = "
                f"{int(dynamics.n_x)}, position_dims = {list(dynamics.position_dims)}"
            )
        if world is None:
            from safeguard_core.scenarios.files import load_scenario

            world = load_scenario().world
        if np.asarray(world.bounds).shape != (2, 2):
            raise ScenarioError(
                f"[task] rover-boxes: expected a 2-D [world] (bounds (2, 2)), got bounds of shape "
                f"{np.asarray(world.bounds).shape}"
            )
        self.world = world
        self.crossing = None if crossing is None else _crossing(crossing)
        if self.crossing is not None:
            b = np.asarray(world.bounds, float)
            if not 2 * self.crossing["radius"] < b[1, 1] - b[1, 0]:
                raise ScenarioError(
                    f"[task] crossing radius: expected less than half the world's height {b[1, 1] - b[1, 0]:g}, got "
                    f"{self.crossing['radius']:g}"
                )

    def __repr__(self) -> str:
        return f"RoverBoxesTask({self.ranges}, min_x_gap={self.min_x_gap})"

    # -- worlds ---------------------------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, n: int) -> list[World]:
        """``n`` random worlds (see the module doc); only ``rng`` is drawn from, in a fixed order."""
        if not isinstance(rng, np.random.Generator):
            raise InputError(f"sample: expected a numpy.random.Generator, got {type(rng).__name__}")
        if isinstance(n, bool) or int(n) != n or int(n) < 0:
            raise InputError(f"sample: expected an integer n >= 0, got {n!r}")
        n = int(n)
        r = self.ranges

        def uni(key: str, size: Any) -> np.ndarray:
            lo, hi = r[key]
            return rng.uniform(lo, hi, size)

        start = np.zeros((n, 4))
        start[:, 0] = uni("start_x", n)
        start[:, 1] = uni("start_y", n)
        start[:, 2] = uni("start_theta", n)
        xs = uni("obstacle_x", (n, 2))
        gap = self.min_x_gap
        bad = np.abs(xs[:, 0] - xs[:, 1]) < gap
        while np.any(bad):  # rejection sampling, vectorised; acceptance ≈ ((w − gap)/w)² per draw
            xs[bad] = uni("obstacle_x", (int(bad.sum()), 2))
            bad = np.abs(xs[:, 0] - xs[:, 1]) < gap
        obstacles = np.empty((n, 2, 4))
        obstacles[:, :, 0] = xs
        obstacles[:, 0, 1] = uni("upper_obstacle_y", n)
        obstacles[:, 1, 1] = uni("lower_obstacle_y", n)
        obstacles[:, :, 2:] = uni("obstacle_half_size", (n, 2, 2))
        w = self.world
        self._check_worlds(start, obstacles)
        bounds = np.asarray(w.bounds, float)
        goal = Box(np.asarray(w.goal.center, float), np.asarray(w.goal.half_sizes, float))
        moving: list[tuple[Any, ...]] = [()] * n
        if self.crossing is not None:  # drawn after everything else: worlds without crossings are unchanged
            cr = self.crossing
            x = rng.uniform(*cr["x"], n)
            speed = rng.uniform(*cr["speed"], n)
            t0 = rng.uniform(*cr["start_time"], n)
            up = rng.random(n) < 0.5
            lo, hi = bounds[1, 0] + cr["radius"], bounds[1, 1] - cr["radius"]
            moving = []
            for i in range(n):
                y0, y1 = (lo, hi) if up[i] else (hi, lo)
                t1 = t0[i] + (hi - lo) / speed[i]
                moving.append(
                    (
                        MovingObstacle(
                            shape=Disk(np.zeros(2), cr["radius"]),
                            times=np.array([t0[i], t1]),
                            centers=np.array([[x[i], y0], [x[i], y1]]),
                            error=cr["prediction_error"],
                            error_rate=cr["error_rate"],
                            after="leave",
                            bounds=bounds,
                        ),
                    )
                )
        return [
            World(
                bounds,
                start[i],
                goal,
                tuple(Box(o[:2], o[2:]) for o in obstacles[i]) + moving[i],
                float(w.footprint),
            )
            for i in range(n)
        ]

    def _check_worlds(self, start: np.ndarray, obstacles: np.ndarray) -> None:
        """Ranges that draw a start outside the bounds or inside an obstacle make no valid world (every
        rollout would "collide" from its first state): one line naming the first such world."""
        b = np.asarray(self.world.bounds, float)
        p = start[:, :2]
        outside = np.any((p < b[:2, 0]) | (p > b[:2, 1]), axis=-1)
        gap = np.clip(np.abs(p[:, None, :] - obstacles[:, :, :2]) - obstacles[:, :, 2:], 0.0, None)
        inside = np.any(np.sum(gap * gap, axis=-1) <= float(self.world.footprint) ** 2, axis=-1)
        for bad, what in ((outside, f"outside [world] bounds {b.tolist()}"), (inside, "inside one of its obstacles")):
            if np.any(bad):
                i = int(np.argmax(bad))
                raise InputError(
                    f"[task]: environment {i} starts at {np.round(p[i], 3).tolist()}, {what}; "
                    "make the start and obstacle ranges exclusive"
                )

    # -- observation ----------------------------------------------------------------------------------------
    def observe(self, world: Any, x_ref: np.ndarray) -> np.ndarray:
        """Reference state ``(4,)`` in ``world`` (its two obstacles) -> observation ``(12,)``."""
        x = np.asarray(x_ref, dtype=float)
        if x.shape != (4,) or not np.all(np.isfinite(x)):
            raise InputError(
                f"rover-boxes task: expected a finite reference state (x, y, θ, v) of shape (4,), got {x.shape}"
            )
        return make_observation(x, obstacle_rows(static_obstacles(world.obstacles)))

    def observe_batch(self, worlds: Sequence[Any], x_refs: np.ndarray) -> np.ndarray:
        rows = [obstacle_rows(static_obstacles(w.obstacles)) for w in worlds]
        return make_observation(np.asarray(x_refs, float), np.stack(rows) if rows else np.zeros((0, N_OBSTACLES, 4)))

    @staticmethod
    def _rows(worlds: Sequence[Any]) -> np.ndarray:
        """The static obstacles' rows (training and its reward know no pedestrians)."""
        rows = [obstacle_rows(static_obstacles(w.obstacles)) for w in worlds]
        return np.stack(rows) if rows else np.zeros((0, N_OBSTACLES, 4))

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Loose bounds: the world box (+2), θ ∈ [−π, π], ``|v| <= 1``, obstacle centres in the world, half sizes."""
        b = np.asarray(self.world.bounds, float)
        span = float(np.max(b[:, 1] - b[:, 0]))
        lo = np.array([b[0, 0] - 2, b[1, 0] - 2, -np.pi, -1.0] + [b[0, 0], b[1, 0], 0.0, 0.0] * 2)
        hi = np.array([b[0, 1] + 2, b[1, 1] + 2, np.pi, 1.0] + [b[0, 1], b[1, 1], span, span] * 2)
        return lo, hi

    # -- training -----------------------------------------------------------------------------------------------
    def evaluate_segment(
        self, worlds: Sequence[Any], x_start: np.ndarray, xs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reward per segment: ``PROGRESS_WEIGHT·(d_before − d_after) − TIME_PENALTY`` with ``d`` the distance
        to the goal box, plus ``GOAL_BONUS`` on reaching it, minus ``COLLISION_PENALTY`` /
        ``OUT_OF_WORLD_PENALTY``. On an event the position used for ``d_after`` is the one where it happened."""
        n = len(worlds)
        goal = np.stack([_box_row(w.goal) for w in worlds])
        bounds = np.stack([np.asarray(w.bounds, float) for w in worlds])
        p = dense_positions(xs)
        outcome, index = first_event(p, self._rows(worlds), goal, bounds)
        d0 = goal_distance(np.asarray(x_start)[:, :2], goal)
        p_end = p[np.arange(n), index]
        d1 = goal_distance(p_end, goal)
        reward = PROGRESS_WEIGHT * (d0 - d1) - TIME_PENALTY
        reward = reward + GOAL_BONUS * (outcome == GOAL)
        reward = reward - COLLISION_PENALTY * (outcome == COLLISION) - OUT_OF_WORLD_PENALTY * (outcome == OUT_OF_WORLD)
        return reward, outcome


@hookimpl
def safeguard_register_tasks(register):
    register("rover-boxes", RoverBoxesTask)
