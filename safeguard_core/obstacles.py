"""Unsafe regions in position space. Plain data with a batched point test; checkers read the fields.

Static obstacles return themselves from ``at(k)``; ``Moving`` wraps a function ``k -> Obstacle``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .checks import as_array, as_nonnegative, as_vector, readonly_copy
from .errors import InputError
from .interfaces import Obstacle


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
