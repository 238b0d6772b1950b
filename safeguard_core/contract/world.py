"""The world every task and plan speaks of: bounds, start, goal box, obstacles and footprint (``World``), and the
unsafe regions themselves — plain data with a batched point test; checkers read the fields.

Static obstacles return themselves from ``at(k)``; ``Moving`` wraps a function ``k -> Obstacle``. A scenario's
``[world]`` table (and a plan file's ``world``) becomes a ``World`` through :func:`world_from_table`.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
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
    """A time-indexed obstacle: ``obstacle_at(k)`` is the (static) obstacle at time index ``k``."""

    obstacle_at: Callable[[int], Obstacle]
    dim: int = 2

    def at(self, k: int) -> Obstacle:
        return self.obstacle_at(int(k))

    def contains(self, points: np.ndarray, footprint: float = 0.0, k: int = 0) -> np.ndarray:
        return self.at(k).contains(points, footprint)


def obstacle_from_dict(spec: Mapping[str, Any], where: str = "obstacle") -> Obstacle:
    """Parse one TOML obstacle table (``type = "box" | "polygon" | "disk"``)."""
    spec = dict(spec)
    kind = spec.pop("type", None)
    shapes = {"box": ("center", "half_sizes"), "polygon": ("vertices",), "disk": ("center", "radius")}
    if kind not in shapes:
        raise InputError(f"{where}: expected type one of {', '.join(shapes)}, got {kind!r}")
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
            obs = obstacle_from_dict(spec, f"[world] obstacles[{i}]")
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
        if bool(np.all(obs.at(0).contains(corners, footprint))):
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
