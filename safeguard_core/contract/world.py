"""The world every task and plan speaks of: bounds, start, goal box, obstacles and footprint (``World``), and the
unsafe regions themselves — plain data with a batched point test; checkers read the fields.

Static obstacles return themselves from ``at(k)``; ``Moving`` wraps a function ``k -> Obstacle``. A scenario's
``[world]`` table (and a plan file's ``world``) becomes a ``World`` through :func:`world_from_table`.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .checks import as_array, as_nonnegative, as_vector, is_number, readonly_copy
from .errors import InputError, ScenarioError


class Obstacle(abc.ABC):
    """A convex unsafe region in position space; ``at(k)`` gives it at time index ``k`` (static: itself)."""

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """The dimension ``d`` of its position space (a subclass may make it a plain attribute)."""

    def at(self, k: int) -> "Obstacle":
        return self

    @abc.abstractmethod
    def contains(self, points: np.ndarray, footprint: float = 0.0) -> np.ndarray:
        """Whether a disk (ball) of radius ``footprint`` around ``points (..., d)`` touches it: ``-> bool (...)``."""


@dataclass(frozen=True)
class Box(Obstacle):
    """Axis-aligned box ``|p − center| <= half_sizes`` (2-D rectangle or 3-D cuboid). Obstacles are values:
    their arrays are read-only copies (a planner turning the world into robot coordinates in place gets an
    error instead of moving what the safeguard checks)."""

    center: np.ndarray
    half_sizes: np.ndarray

    def __post_init__(self) -> None:
        c = as_vector("box center", self.center)
        h = as_nonnegative("box half_sizes", self.half_sizes, c.shape[0])
        object.__setattr__(self, "center", readonly_copy(c))
        object.__setattr__(self, "half_sizes", readonly_copy(h))

    @property
    def dim(self) -> int:
        return self.center.shape[0]

    @property
    def vertices(self) -> np.ndarray:
        """Corner points ``(2**d, d)``."""
        signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * self.dim, indexing="ij")).reshape(self.dim, -1).T
        return self.center + signs * self.half_sizes

    def halfspaces(self) -> tuple[np.ndarray, np.ndarray]:
        """``(N (f, d), b (f,))`` with the box ``= {p : N p <= b}``, rows unit length."""
        eye = np.eye(self.dim)
        N = np.concatenate([eye, -eye])
        b = np.concatenate([self.center + self.half_sizes, -(self.center - self.half_sizes)])
        return N, b

    def contains(self, points: np.ndarray, footprint: float = 0.0) -> np.ndarray:
        """Whether a disk of radius ``footprint`` around ``points (..., d)`` touches the box."""
        gap = np.clip(np.abs(points - self.center) - self.half_sizes, 0.0, None)
        return np.sum(gap * gap, axis=-1) <= footprint * footprint


@dataclass(frozen=True)
class Polygon(Obstacle):
    """Convex polygon in 2-D given by its vertices (any order; the convex hull is used)."""

    vertices: np.ndarray

    def __post_init__(self) -> None:
        from scipy.spatial import ConvexHull, QhullError

        v = as_array("polygon vertices", self.vertices, (None, 2))
        if v.shape[0] < 3:
            raise InputError(f"polygon vertices: expected at least 3 points, got {v.shape[0]}")
        try:
            hull = ConvexHull(v)
        except QhullError:
            raise InputError("polygon vertices: expected a polygon with non-zero area, got collinear points") from None
        object.__setattr__(self, "vertices", readonly_copy(v[hull.vertices]))

    dim = 2

    def halfspaces(self) -> tuple[np.ndarray, np.ndarray]:
        v = self.vertices  # counter-clockwise from ConvexHull in 2-D
        edges = np.roll(v, -1, axis=0) - v
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return normals, np.einsum("fd,fd->f", normals, v)

    def contains(self, points: np.ndarray, footprint: float = 0.0) -> np.ndarray:
        N, b = self.halfspaces()
        if footprint == 0.0:
            return np.all(points @ N.T <= b, axis=-1)
        # distance from point to convex polygon <= footprint
        inside = np.all(points @ N.T <= b, axis=-1)
        v = self.vertices
        a, e = v, np.roll(v, -1, axis=0) - v
        rel = points[..., None, :] - a
        t = np.clip(np.einsum("...fd,fd->...f", rel, e) / np.einsum("fd,fd->f", e, e), 0.0, 1.0)
        closest = a + t[..., None] * e
        dist = np.min(np.linalg.norm(points[..., None, :] - closest, axis=-1), axis=-1)
        return inside | (dist <= footprint)


@dataclass(frozen=True)
class Disk(Obstacle):
    """Disk (2-D) or ball (3-D) ``|p − center| <= radius``."""

    center: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", readonly_copy(as_vector("disk center", self.center)))
        object.__setattr__(self, "radius", float(as_nonnegative("disk radius", [self.radius], 1)[0]))

    @property
    def dim(self) -> int:
        return self.center.shape[0]

    def contains(self, points: np.ndarray, footprint: float = 0.0) -> np.ndarray:
        return np.linalg.norm(points - self.center, axis=-1) <= self.radius + footprint


@dataclass(frozen=True)
class Moving(Obstacle):
    """A time-indexed obstacle: ``obstacle_at(k)`` is the (static) obstacle at time index ``k``. ``forever(k)``, when
    given, declares how its motion continues: static obstacles holding every place it may occupy at any index
    ``>= k`` (what a fail-safe's rest state must stay clear of; Algorithm 1 refuses a ``Moving`` without it)."""

    obstacle_at: Callable[[int], Obstacle]
    dim: int = 2
    forever: Callable[[int], Sequence[Obstacle]] | None = None

    def at(self, k: int) -> Obstacle:
        return self.obstacle_at(int(k))

    def contains(self, points: np.ndarray, footprint: float = 0.0, k: int = 0) -> np.ndarray:
        return self.at(k).contains(points, footprint)


#: How a :class:`MovingObstacle`'s motion continues after its last waypoint.
MOTION_ENDS = ("stop", "leave")
#: Most pieces :meth:`MovingObstacle.forever_from_time` cuts a path into (longer paths get longer pieces).
MAX_PIECES = 400


@dataclass(frozen=True, eq=False)
class MovingObstacle(Moving):
    """A box or disk that moves along a piecewise-linear path in continuous time, with a prediction error that grows
    with time (an occupancy set, as CommonRoad's set-based prediction for traffic participants).

    ``shape`` is the obstacle at the origin of its path (its centre is replaced by the path's); ``times (W,)`` in
    seconds (increasing) and ``centers (W, d)`` are the waypoints (one waypoint: it stands still). Before the first
    time it waits at the first waypoint; after the last it stops there (``after = "stop"``) or leaves at its last
    velocity (``"leave"``) until it is beyond ``bounds`` (the world's), and may then be anywhere beyond them. The
    occupancy at time ``t`` is the shape at ``c(t)`` grown by ``error + error_rate · t`` (a box by that much per side,
    a disk in radius), the error frozen at the last waypoint (after it the motion is declared). ``dt`` binds the time
    index ``k`` to ``t = k·dt`` (``bound(dt)``; :meth:`~safeguard_core.scenarios.scenario.Scenario.build` binds the
    scenario's world to the dynamics' time step); ``at(k)`` is the occupancy at ``k``, :meth:`during` the occupancy
    over ``[k, k+1]`` (time-interval checks), :meth:`forever_from` every place at any time ``>= k``."""

    obstacle_at: Any = None
    dim: int = 2
    forever: Any = None
    shape: Any = None
    times: Any = None
    centers: Any = None
    error: float = 0.0
    error_rate: float = 0.0
    after: str = "stop"
    bounds: Any = None
    dt: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.shape, (Box, Disk)):
            raise InputError(f"moving obstacle: expected a box or disk shape, got {type(self.shape).__name__}")
        d = self.shape.dim
        t = as_vector("moving obstacle times", self.times)
        c = as_array("moving obstacle waypoints", self.centers, (t.shape[0], d))
        if t.shape[0] < 1 or np.any(np.diff(t) <= 0):
            raise InputError(f"moving obstacle waypoints: expected increasing times, got {t.tolist()}")
        if self.after not in MOTION_ENDS:
            raise InputError(f"moving obstacle after: expected one of {', '.join(MOTION_ENDS)}, got {self.after!r}")
        for name in ("error", "error_rate"):
            object.__setattr__(
                self, name, float(as_nonnegative(f"moving obstacle {name}", [getattr(self, name)], 1)[0])
            )
        if self.after == "leave" and self.bounds is None:
            raise InputError('moving obstacle: after = "leave" needs the world bounds it leaves')
        if self.bounds is not None:
            object.__setattr__(self, "bounds", readonly_copy(as_array("moving obstacle bounds", self.bounds, (d, 2))))
        if self.dt is not None and not (is_number(self.dt) and float(self.dt) > 0):
            raise InputError(f"moving obstacle dt: expected a positive time step, got {self.dt!r}")
        object.__setattr__(self, "times", readonly_copy(t))
        object.__setattr__(self, "centers", readonly_copy(c))
        object.__setattr__(self, "dim", d)
        object.__setattr__(self, "obstacle_at", self._at_index)
        object.__setattr__(self, "forever", self.forever_from)

    # -- the path ---------------------------------------------------------------------------------------------
    @property
    def end_velocity(self) -> np.ndarray:
        """The velocity on the last path piece (0 with one waypoint)."""
        t, c = self.times, self.centers
        return np.zeros(self.dim) if t.shape[0] < 2 else (c[-1] - c[-2]) / (t[-1] - t[-2])

    def center_at(self, t: float) -> np.ndarray:
        """The path's centre at time ``t`` (seconds)."""
        tt, c = self.times, self.centers
        if t <= tt[0]:
            return np.array(c[0])
        if t >= tt[-1]:
            return c[-1] + (self.end_velocity * (t - tt[-1]) if self.after == "leave" else 0.0)
        return np.array([np.interp(t, tt, c[:, i]) for i in range(self.dim)])

    def error_at(self, t: float) -> float:
        """The prediction error at time ``t``: ``error + error_rate · t``, growing from ``t = 0`` while the declared
        path lasts and frozen at its last waypoint (after it the motion is declared: it stops there or goes on at
        its last velocity)."""
        t = min(max(0.0, float(t)), max(0.0, float(self.times[-1])))
        return self.error + self.error_rate * t

    def occupancy(self, lo: np.ndarray, hi: np.ndarray, r: float) -> Obstacle:
        """The shape swept over centres in the box ``[lo, hi]``, grown by ``r``: a box (for a box) or a disk."""
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        if isinstance(self.shape, Box):
            return Box(mid, self.shape.half_sizes + half + r)
        return Disk(mid, self.shape.radius + r + float(np.linalg.norm(half)))

    def at_time(self, t: float) -> Obstacle:
        """The occupancy at time ``t`` (seconds)."""
        c = self.center_at(t)
        return self.occupancy(c, c, self.error_at(t))

    def _step(self) -> float:
        if self.dt is None:
            raise InputError(
                "moving obstacle: its time step is not bound (MovingObstacle.bound(dt); a scenario's "
                "world is bound to its dynamics' dt when it is built)"
            )
        return float(self.dt)

    def _at_index(self, k: int) -> Obstacle:
        return self.at_time(k * self._step())

    def during_time(self, t0: float, t1: float) -> Obstacle:
        """The occupancy over ``[t0, t1]``: the shape swept over the box of the path's centres in it (the ends and the
        waypoints between), grown by the larger error (at ``t1``)."""
        pts = [self.center_at(t0), self.center_at(t1)]
        pts += [c for t, c in zip(self.times, self.centers) if t0 < t < t1]
        P = np.stack(pts)
        return self.occupancy(P.min(axis=0), P.max(axis=0), self.error_at(t1))

    def during(self, k: int) -> Obstacle:
        """The occupancy over the step interval ``[k, k+1]``."""
        dt = self._step()
        return self.during_time(k * dt, (k + 1) * dt)

    def _end_time(self, t0: float) -> float:
        """When its motion ends: the last waypoint (stop), or when its shape is beyond the bounds (leave)."""
        t_end = float(self.times[-1])
        if self.after == "stop":
            return max(t_end, t0)
        v = self.end_velocity
        assert self.bounds is not None  # checked in __post_init__
        extent = float(np.max(self.shape.half_sizes)) if isinstance(self.shape, Box) else float(self.shape.radius)
        extent += self.error_at(t_end)
        if not np.any(v):  # "leaves" at zero velocity: it stays where it is, forever
            return max(t_end, t0)
        out = np.inf
        for i in range(self.dim):  # beyond the bounds in one coordinate is outside the world: the first such time
            if v[i] > 0:
                out = min(out, t_end + max(0.0, (self.bounds[i, 1] + extent - self.centers[-1, i]) / v[i]))
            elif v[i] < 0:
                out = min(out, t_end + max(0.0, (self.bounds[i, 0] - extent - self.centers[-1, i]) / v[i]))
        return max(float(out), t0)

    def beyond_bounds(self) -> list[Obstacle]:
        """The world beyond its bounds, as slabs along every face reaching a thousand world sizes out: where a leaving
        obstacle may be once it has left (a rest state out there is not clear of it)."""
        assert self.bounds is not None  # a leaving obstacle has them (__post_init__)
        b = self.bounds
        span = float(np.max(b[:, 1] - b[:, 0]))
        far = 1e3 * max(span, 1.0)
        out: list[Obstacle] = []
        for i in range(self.dim):
            for side, edge in ((-1.0, b[i, 0]), (1.0, b[i, 1])):
                center = 0.5 * (b[:, 0] + b[:, 1])
                half = 0.5 * (b[:, 1] - b[:, 0]) + far
                center[i] = edge + side * 0.5 * far
                half[i] = 0.5 * far
                out.append(Box(center, half))
        return out

    def forever_from_time(self, t0: float, chunk: float | None = None) -> list[Obstacle]:
        """Static obstacles holding every place it may occupy at any time ``>= t0``: the path from ``t0`` to the end
        of its motion in chunks no longer than ``chunk`` (default: the shape's size, at least 0.1), each swept: the last
        ends where it stops (and stays, its error frozen) or beyond the bounds (it left the world)."""
        size = float(np.min(self.shape.half_sizes)) if isinstance(self.shape, Box) else float(self.shape.radius)
        chunk = max(size, 0.1) if chunk is None else float(chunk)
        t_end = self._end_time(t0)
        cuts = [t0] + [float(t) for t in self.times if t0 < t < t_end] + [t_end]
        lengths = [
            float(np.linalg.norm(self.center_at(tb) - self.center_at(ta))) for ta, tb in zip(cuts[:-1], cuts[1:])
        ]
        total = sum(lengths)
        if total / chunk > MAX_PIECES:  # a very long path: coarser pieces (each still swept: as sound, looser)
            chunk = total / MAX_PIECES
        out: list[Obstacle] = []
        for (ta, tb), length in zip(zip(cuts[:-1], cuts[1:]), lengths):
            n = max(1, int(np.ceil(length / chunk)))
            edges = np.linspace(ta, tb, n + 1)
            out += [self.during_time(float(a), float(b)) for a, b in zip(edges[:-1], edges[1:])]
        if self.after == "leave" and np.any(self.end_velocity):
            out += self.beyond_bounds()  # it left the world: it may be anywhere out there
        return out  # the last piece ends where it stops (its error frozen there), or beyond the bounds

    def forever_from(self, k: int) -> list[Obstacle]:
        """:meth:`forever_from_time` at the time of index ``k``."""
        return self.forever_from_time(k * self._step())

    def bound(self, dt: float) -> "MovingObstacle":
        """The same obstacle with its time index bound to ``t = k·dt``."""
        return replace(self, dt=float(dt))

    def to_dict(self) -> dict[str, Any]:
        """The scenario table it was read from (plan.json's world)."""
        base = (
            {"type": "box", "half_sizes": self.shape.half_sizes.tolist()}
            if isinstance(self.shape, Box)
            else {"type": "disk", "radius": float(self.shape.radius)}
        )
        wp = np.concatenate([self.times[:, None], self.centers], axis=1).tolist()
        out: dict[str, Any] = {**base, "waypoints": wp, "after": self.after}
        if self.error or self.error_rate:
            out.update({"prediction_error": self.error, "error_rate": self.error_rate})
        return out


def bound_obstacles(obstacles: Sequence[Obstacle], dt: float) -> tuple[Obstacle, ...]:
    """``obstacles`` with every :class:`MovingObstacle` bound to the time step ``dt`` (the others as they are)."""
    return tuple(o.bound(dt) if isinstance(o, MovingObstacle) else o for o in obstacles)


#: The keys that make a box or disk move (:class:`MovingObstacle`).
MOTION_KEYS = ("velocity", "until", "waypoints", "prediction_error", "error_rate", "after")


def obstacle_from_dict(spec: Mapping[str, Any], where: str = "obstacle", bounds: Any = None) -> Obstacle:
    """Parse one TOML obstacle table (``type = "box" | "polygon" | "disk"``). A box or disk moves with
    ``velocity`` (from ``center``, until ``until`` seconds, then ``after``: default ``"leave"`` without ``until``,
    ``"stop"`` with it) or ``waypoints = [[t, x, y], ...]`` (instead of ``center``; default ``after = "stop"``),
    optionally with ``prediction_error`` (m) growing by ``error_rate`` (m/s): a :class:`MovingObstacle`."""
    spec = dict(spec)
    kind = spec.pop("type", None)
    shapes = {"box": ("center", "half_sizes"), "polygon": ("vertices",), "disk": ("center", "radius")}
    if kind not in shapes:
        raise InputError(f"{where}: expected type one of {', '.join(shapes)}, got {kind!r}")
    motion = {k: spec.pop(k) for k in MOTION_KEYS if k in spec}
    if motion:
        if kind == "polygon":
            raise InputError(f"{where}: a polygon cannot move ({', '.join(motion)}); make it a box or a disk")
        try:
            return _moving_from_dict(kind, spec, motion, bounds, where)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
    unknown = sorted(set(spec) - set(shapes[kind]))
    missing = sorted(set(shapes[kind]) - set(spec))
    if unknown:
        raise InputError(
            f"{where}: unknown key(s) {', '.join(map(repr, unknown))} for a {kind}; accepted: {', '.join(shapes[kind])}"
        )
    if missing:
        raise InputError(f"{where}: missing key(s) {', '.join(missing)} for a {kind}")
    try:
        if kind == "box":
            return Box(spec["center"], spec["half_sizes"])
        if kind == "polygon":
            return Polygon(spec["vertices"])
        return Disk(spec["center"], spec["radius"])
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None


def _moving_from_dict(kind: str, spec: dict[str, Any], motion: dict[str, Any], bounds: Any, where: str) -> Obstacle:
    """The :class:`MovingObstacle` of an obstacle table with motion keys (see :func:`obstacle_from_dict`)."""
    size_key = "half_sizes" if kind == "box" else "radius"
    allowed = {size_key, "center"}
    unknown = sorted(set(spec) - allowed)
    if unknown:
        raise InputError(
            f"unknown key(s) {', '.join(map(repr, unknown))} for a moving {kind}; accepted: center, {size_key}, "
            + ", ".join(MOTION_KEYS)
        )
    if size_key not in spec:
        raise InputError(f"missing key {size_key} for a {kind}")
    if "after" in motion and motion["after"] not in MOTION_ENDS:
        raise InputError(f"after: expected one of {', '.join(MOTION_ENDS)}, got {motion['after']!r}")
    has_wp, has_v = "waypoints" in motion, "velocity" in motion
    if has_wp == has_v:
        raise InputError(
            f"expected velocity (with center) or waypoints (instead of center), got {'both' if has_wp else 'neither'}"
        )
    if has_wp:
        if "center" in spec or "until" in motion:
            raise InputError("waypoints give the path: leave out center and until")
        wp = as_array("waypoints", motion["waypoints"], (None, None))
        if wp.shape[0] < 1 or wp.shape[1] < 3:
            raise InputError(f"waypoints: expected rows [t, x, y(, z)], got shape {wp.shape}")
        times, centers = wp[:, 0], wp[:, 1:]
        after = motion.get("after", "stop")
    else:
        if "center" not in spec:
            raise InputError("velocity needs center (where it is at t = 0)")
        c = as_vector("center", spec["center"])
        v = as_vector("velocity", motion["velocity"], c.shape[0])
        if "until" in motion:
            until = motion["until"]
            if not is_number(until) or not float(until) > 0:
                raise InputError(f"until: expected a time in seconds > 0, got {until!r}")
            times, centers = np.array([0.0, float(until)]), np.stack([c, c + float(until) * v])
            after = motion.get("after", "stop")
        else:
            times, centers = np.array([0.0, 1.0]), np.stack([c, c + v])
            after = motion.get("after", "leave")
            if after != "leave":
                raise InputError(f"after = {after!r} needs until (when the constant-velocity motion ends)")
    d = centers.shape[1]
    if bounds is not None and np.shape(bounds)[0] != d:
        what = "waypoints" if has_wp else "center and velocity"
        raise InputError(
            f"{what}: expected {np.shape(bounds)[0]}-D positions (the world is {np.shape(bounds)[0]}-D), got {d}-D"
        )
    zero = np.zeros(d)
    shape = Box(zero, spec["half_sizes"]) if kind == "box" else Disk(zero, spec["radius"])
    return MovingObstacle(
        shape=shape,
        times=times,
        centers=centers,
        error=motion.get("prediction_error", 0.0),
        error_rate=motion.get("error_rate", 0.0),
        after=after,
        bounds=bounds,
    )


def any_contains(obstacles: Sequence[Obstacle], points: np.ndarray, footprint: float = 0.0, k: int = 0) -> np.ndarray:
    """Whether ``points (..., d)`` hit any obstacle (at time index ``k``)."""
    hit = np.zeros(points.shape[:-1], dtype=bool)
    for obs in obstacles:
        hit |= obs.at(k).contains(points, footprint)
    return hit


@dataclass(frozen=True)
class World:
    """The static map: bounds ``(d, 2)``, start state, goal box, obstacles, robot footprint radius."""

    bounds: np.ndarray
    start: np.ndarray
    goal: Box
    obstacles: tuple[Obstacle, ...]
    footprint: float = 0.0


#: The keys of a ``[world]`` table.
WORLD_KEYS = ("bounds", "start", "goal", "footprint", "obstacles")


def check_keys(section: str, table: Mapping[str, Any], allowed: tuple[str, ...] | set[str]) -> None:
    """A scenario table holds only the ``allowed`` keys (one ``ScenarioError`` line listing the unknown ones)."""
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ScenarioError(
            f"[{section}]: unknown key(s) {', '.join(map(repr, unknown))}; accepted: {', '.join(allowed)}"
        )


def world_from_table(table: Mapping[str, Any]) -> World:
    """A scenario's ``[world]`` table as a validated ``World`` (one ``ScenarioError`` line naming the key)."""
    check_keys("world", table, WORLD_KEYS)
    missing = [k for k in ("bounds", "start", "goal") if k not in table]
    if missing:
        raise ScenarioError(f"[world]: missing key(s) {', '.join(missing)}")
    try:
        bounds = as_array("[world] bounds", table["bounds"], (None, 2))
        if np.any(bounds[:, 0] >= bounds[:, 1]):
            raise ScenarioError(f"[world] bounds: expected [low, high] rows with low < high, got {bounds.tolist()}")
        d = bounds.shape[0]
        start = as_vector("[world] start", table["start"])
        goal_spec = table["goal"]
        if not isinstance(goal_spec, Mapping):
            raise ScenarioError(f"[world] goal: expected a table {{center, half_sizes}}, got {goal_spec!r}")
        check_keys("world.goal", goal_spec, ("center", "half_sizes"))
        missing = [k for k in ("center", "half_sizes") if k not in goal_spec]
        if missing:
            raise ScenarioError(f"[world] goal: missing key(s) {', '.join(missing)}")
        goal = Box(
            as_vector("[world] goal center", goal_spec["center"], d),
            as_nonnegative("[world] goal half_sizes", goal_spec["half_sizes"], d),
        )
        obs_specs = table.get("obstacles", [])
        if not isinstance(obs_specs, list):
            raise ScenarioError(f"[world] obstacles: expected a list of tables, got {type(obs_specs).__name__}")
        obstacles = []
        for i, spec in enumerate(obs_specs):
            if not isinstance(spec, Mapping):
                raise ScenarioError(f"[world] obstacles[{i}]: expected a table, got {spec!r}")
            obs = obstacle_from_dict(spec, f"[world] obstacles[{i}]", bounds)
            if obs.dim != d:
                raise ScenarioError(
                    f"[world] obstacles[{i}]: expected a {d}-D obstacle (bounds are {d}-D), got {obs.dim}-D"
                )
            obstacles.append(obs)
        footprint = nonnegative_number("[world] footprint", table.get("footprint", 0.0))
    except ScenarioError:
        raise
    except InputError as exc:
        raise ScenarioError(str(exc)) from None
    corners = goal.vertices
    if np.any(goal.center - goal.half_sizes > bounds[:, 1]) or np.any(goal.center + goal.half_sizes < bounds[:, 0]):
        raise ScenarioError(
            f"[world] goal: expected a box that meets [world] bounds {bounds.tolist()}, got center "
            f"{goal.center.tolist()}, half_sizes {goal.half_sizes.tolist()}"
        )
    for i, obs in enumerate(obstacles):
        # obstacles (inflated by the footprint) are convex: the goal box is inside iff its corners are
        now = obs.at_time(0.0) if isinstance(obs, MovingObstacle) else obs.at(0)
        if bool(np.all(now.contains(corners, footprint))):
            raise ScenarioError(
                f"[world] goal: the goal box (center {goal.center.tolist()}, half_sizes "
                f"{goal.half_sizes.tolist()}) lies entirely inside [world] obstacles[{i}]; "
                "no plan can reach it"
            )
    return World(bounds, start, goal, tuple(obstacles), footprint)


def nonnegative_number(name: str, value: Any) -> float:
    """A finite number >= 0 from scenario data (one ``ScenarioError`` line otherwise)."""
    if not is_number(value):
        raise ScenarioError(f"{name}: expected a non-negative number, got {value!r}")
    return float(as_nonnegative(name, [value], 1)[0])
