"""Matplotlib drawing helpers shared by the commands (Agg backend, no screen needed)."""
from __future__ import annotations

from typing import Any

import numpy as np

from .interfaces import ProbabilisticSet


def new_figure(n_panels: int = 1, size: tuple[float, float] = (8.0, 5.5)) -> tuple[Any, list[Any]]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0] * n_panels, size[1]), dpi=110)
    FigureCanvasAgg(fig)
    return fig, [fig.add_subplot(1, n_panels, i + 1) for i in range(n_panels)]


def draw_obstacle(ax: Any, obs: Any, k: int = 0, **style: Any) -> None:
    from matplotlib.patches import Circle, Rectangle
    from matplotlib.patches import Polygon as PolygonPatch

    from .obstacles import Box, Disk, Polygon

    obs = obs.at(k)
    if isinstance(obs, Box):
        lo = obs.center - obs.half_sizes
        ax.add_patch(Rectangle((lo[0], lo[1]), 2 * obs.half_sizes[0], 2 * obs.half_sizes[1], **style))
    elif isinstance(obs, Polygon):
        ax.add_patch(PolygonPatch(obs.vertices[:, :2], closed=True, **style))
    elif isinstance(obs, Disk):
        ax.add_patch(Circle(tuple(obs.center[:2]), obs.radius, **style))


def draw_world(ax: Any, world: Any) -> None:
    """Bounds, obstacles (grey) and goal (green)."""
    for obs in world.obstacles:
        draw_obstacle(ax, obs, facecolor="0.35", edgecolor="k", alpha=0.8)
    draw_obstacle(ax, world.goal, facecolor="tab:green", edgecolor="darkgreen", alpha=0.3)
    b = world.bounds
    ax.set_xlim(b[0, 0], b[0, 1])
    ax.set_ylim(b[1, 0], b[1, 1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def boundary_points(sets: ProbabilisticSet, m: float, n_dirs: int = 96) -> np.ndarray:
    """Boundary points ``(..., n_dirs, 2)`` of 2-D level-m sets ``c + Gβ + E u``: the support point in each
    direction (exact, so the drawn polygon is inscribed in the true set and converges to it). Sets with
    non-finite data (or too large for float64 arithmetic, ~1e150) give non-finite points, without warnings."""
    with np.errstate(over="ignore", invalid="ignore"):
        c, G, E = sets.confidence_parts(m)
        ang = np.linspace(0.0, 2 * np.pi, n_dirs, endpoint=False)
        d = np.stack([np.cos(ang), np.sin(ang)], axis=-1)  # (D, 2)
        gd = np.einsum("...ig,Di->...Dg", G, d)
        zpart = np.einsum("...ig,...Dg->...Di", G, np.sign(gd))
        Ed = np.einsum("...ij,Di->...Dj", E, d)  # Eᵀd
        norm = np.linalg.norm(Ed, axis=-1, keepdims=True)
        epart = np.einsum("...ij,...Dj->...Di", E, np.divide(Ed, norm, out=np.zeros_like(Ed), where=norm > 0))
        return c[..., None, :] + zpart + epart


def draw_sets(ax: Any, sets: ProbabilisticSet, m: float, **style: Any) -> None:
    """Outline every step's level-m position set (time is the last batch axis). Sets with non-finite data
    (reach sets that diverged and overflowed: unbounded, never safe) have no outline and are left out."""
    from matplotlib.collections import PolyCollection

    pts = boundary_points(sets, m).reshape(-1, 96, 2)
    pts = pts[np.isfinite(pts).all(axis=(-2, -1))]
    ax.add_collection(PolyCollection(list(pts), **{"facecolor": "tab:orange", "edgecolor": "tab:orange",
                                                   "alpha": 0.25, "lw": 0.5, **style}))


def draw_rollouts(ax: Any, rollouts: Any, dims: tuple[int, int] = (0, 1), max_lines: int = 200) -> None:
    """Rollouts in blue, collided ones in red."""
    x = rollouts.x
    i, j = dims
    for r in range(min(max_lines, x.shape[0])):
        color = "tab:red" if rollouts.collided[r] else "tab:blue"
        ax.plot(x[r, :, i], x[r, :, j], color=color, lw=0.5, alpha=0.35)


def draw_reference(ax: Any, reference: Any, dims: tuple[int, int] = (0, 1), label: str = "reference") -> None:
    i, j = dims
    ax.plot(reference.x[:, i], reference.x[:, j], "k-", lw=1.4, label=label)
    ax.plot(reference.x[reference.segment_end, i], reference.x[reference.segment_end, j], "ko", ms=4)
