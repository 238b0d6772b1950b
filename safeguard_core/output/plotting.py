"""Matplotlib drawing helpers shared by the commands (Agg backend, no screen needed).

Robots with two position coordinates get one top view per picture; robots with three get a 3-D view plus the
top (first–second coordinate) and side (first–third) projections (:func:`position_views`). ``dims`` of the
world, obstacle and set helpers index the *position* coordinates (obstacles and sets live in position space);
``dims`` of the rollout and reference helpers index the *state*.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..contract.kinds import M_MAX, ProbabilisticSet, every_ellipsoid

N_DIRS = 96
#: Colour map and range of sets coloured by their certified level m* (red: near an obstacle; green: clear).
LEVEL_CMAP = "RdYlGn"
LEVEL_MAX = M_MAX


def _figure(figsize: tuple[float, float], fig: Any = None) -> Any:
    """A figure of ``figsize`` inches: a new Agg-backed one that pyplot does not manage (the commands run
    without a screen and in threads), or ``fig`` (one of pyplot's, say) resized and cleared."""
    if fig is not None:
        fig.clf()
        fig.set_size_inches(*figsize)
        return fig
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=110)
    FigureCanvasAgg(fig)
    return fig


def new_figure(n_panels: int = 1, size: tuple[float, float] = (8.0, 5.5), fig: Any = None) -> tuple[Any, list[Any]]:
    """A figure of ``n_panels`` panels side by side, each ``size`` inches; drawn into ``fig`` if given."""
    fig = _figure((size[0] * n_panels, size[1]), fig)
    return fig, [fig.add_subplot(1, n_panels, i + 1) for i in range(n_panels)]


def position_views(n_pos: int) -> list[tuple[int, ...]]:
    """The views of a position space: ``[(0, 1)]`` in 2-D; ``[(0, 1, 2), (0, 1), (0, 2)]`` (3-D view, top,
    side) in 3-D; the first two coordinates otherwise."""
    if n_pos == 3:
        return [(0, 1, 2), (0, 1), (0, 2)]
    if n_pos < 2:
        raise ValueError(f"cannot draw a position space of dimension {n_pos} (expected 2 or 3)")
    return [(0, 1)]


def new_grid(
    rows: int, views: Sequence[tuple[int, ...]], size: tuple[float, float] = (6.0, 5.0), fig: Any = None
) -> tuple[Any, list[list[Any]]]:
    """A figure of ``rows`` rows, one column per view (3-D axes for 3-coordinate views); drawn into ``fig`` if
    given."""
    cols = len(views)
    fig = _figure((size[0] * cols, size[1] * rows), fig)
    axes = [
        [
            fig.add_subplot(rows, cols, r * cols + c + 1, **({"projection": "3d"} if len(v) == 3 else {}))
            for c, v in enumerate(views)
        ]
        for r in range(rows)
    ]
    if any(len(v) == 3 for v in views):
        fig.subplots_adjust(wspace=0.4)  # room for the 3-D axes' z label beside the next view
    return fig, axes


def _cuboid_edges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The 12 edges ``(12, 2, 3)`` of the axis-aligned box ``[lo, hi]``."""
    corners = np.array([[hi[i] if (v >> i) & 1 else lo[i] for i in range(3)] for v in range(8)])
    edges = [(a, a | (1 << i)) for a in range(8) for i in range(3) if not (a >> i) & 1]
    return np.array([[corners[a], corners[b]] for a, b in edges])


def draw_obstacle(ax: Any, obs: Any, k: int = 0, dims: tuple[int, ...] = (0, 1), **style: Any) -> None:
    """One obstacle at time ``k``: its projection onto position coordinates ``dims`` (a 2-D view), or, for three
    ``dims``, a wireframe cuboid (boxes; other shapes have no 3-D drawing)."""
    from matplotlib.patches import Circle, Rectangle
    from matplotlib.patches import Polygon as PolygonPatch

    from ..contract.world import Box, Disk, Polygon

    obs = obs.at(k)
    if len(dims) == 3:
        if isinstance(obs, Box) and obs.dim == 3:
            from mpl_toolkits.mplot3d.art3d import Line3DCollection

            color = style.get("edgecolor", "k")
            ax.add_collection3d(
                Line3DCollection(
                    list(_cuboid_edges(obs.center - obs.half_sizes, obs.center + obs.half_sizes)),
                    colors=color,
                    linewidths=0.8,
                )
            )
        return
    i, j = dims
    if isinstance(obs, Box):
        lo = obs.center - obs.half_sizes
        ax.add_patch(Rectangle((lo[i], lo[j]), 2 * obs.half_sizes[i], 2 * obs.half_sizes[j], **style))
    elif isinstance(obs, Polygon):
        if tuple(dims) == (0, 1):  # a polygon is a region of the first two coordinates
            ax.add_patch(PolygonPatch(obs.vertices[:, :2], closed=True, **style))
    elif isinstance(obs, Disk):
        if max(i, j) < obs.center.shape[0]:
            ax.add_patch(Circle((obs.center[i], obs.center[j]), obs.radius, **style))


def outside_bounds(obs: Any, bounds: np.ndarray) -> bool:
    """Whether the obstacle (at time 0) lies entirely outside ``bounds (d, 2)`` in some coordinate — a guard
    such as a floor or ceiling slab that keeps the sets inside the world, not something in it."""
    from ..contract.world import Box, Disk, Polygon

    obs = obs.at(0)
    b = np.asarray(bounds, dtype=float)
    if isinstance(obs, Box):
        lo, hi = obs.center - obs.half_sizes, obs.center + obs.half_sizes
    elif isinstance(obs, Disk):
        lo, hi = obs.center - obs.radius, obs.center + obs.radius
    elif isinstance(obs, Polygon):
        lo, hi = obs.vertices.min(axis=0), obs.vertices.max(axis=0)
    else:
        return False
    d = min(len(lo), b.shape[0])
    return bool(np.any((hi[:d] <= b[:d, 0]) | (lo[:d] >= b[:d, 1])))


#: Snapshots drawn of a moving obstacle's occupancy (time colour: viridis, early dark to late yellow).
MOVING_SNAPSHOTS = 7


def draw_moving(ax: Any, obs: Any, bounds: np.ndarray, dims: tuple[int, ...] = (0, 1)) -> None:
    """A moving obstacle over time: its occupancy (path grown by the prediction error) at ``MOVING_SNAPSHOTS`` times
    from the start to the end of its motion in the world, coloured by time and labelled at both ends, and its path."""
    import matplotlib

    t_end = obs._end_time(0.0)
    if t_end <= 0.0:
        t_end = float(obs.times[-1]) or 1.0
    times = np.linspace(0.0, t_end, MOVING_SNAPSHOTS)
    cmap = matplotlib.colormaps["viridis"]
    for n, t in enumerate(times):
        colour = cmap(n / max(1, len(times) - 1))
        draw_obstacle(ax, obs.at_time(float(t)), dims=dims, facecolor=colour, edgecolor=colour, alpha=0.35)
        if len(dims) == 2 and n in (0, len(times) - 1):
            c = obs.center_at(float(t))
            ax.annotate(f"t = {t:.1f} s", (c[dims[0]], c[dims[1]]), fontsize=7, ha="center", va="bottom")
    path = np.stack([obs.center_at(float(t)) for t in np.linspace(0.0, t_end, 50)])
    if len(dims) == 2:
        ax.plot(path[:, dims[0]], path[:, dims[1]], ls="--", lw=0.8, color="0.3")
    else:
        ax.plot(path[:, dims[0]], path[:, dims[1]], path[:, dims[2]], ls="--", lw=0.8, color="0.3")


def draw_world(ax: Any, world: Any, dims: tuple[int, ...] = (0, 1), names: Sequence[str] = ("x", "y", "z")) -> None:
    """Bounds, obstacles (grey) and goal (green), in the view of position coordinates ``dims`` (``names``:
    the position coordinates' names, for the axis labels). Obstacles entirely outside the bounds (guards such
    as floor and ceiling slabs) are left out: in a top view they would cover everything."""
    from ..contract.world import MovingObstacle

    for obs in world.obstacles:
        if isinstance(obs, MovingObstacle):
            draw_moving(ax, obs, world.bounds, dims)
            continue
        if outside_bounds(obs, world.bounds):
            continue
        draw_obstacle(ax, obs, dims=dims, facecolor="0.35", edgecolor="k", alpha=0.8)
    draw_obstacle(ax, world.goal, dims=dims, facecolor="tab:green", edgecolor="darkgreen", alpha=0.3)
    b = world.bounds
    if len(dims) == 3:
        ax.set_xlim(b[dims[0], 0], b[dims[0], 1])
        ax.set_ylim(b[dims[1], 0], b[dims[1], 1])
        ax.set_zlim(b[dims[2], 0], b[dims[2], 1])
        ax.set_box_aspect(tuple(float(b[d, 1] - b[d, 0]) for d in dims))
        ax.set_xlabel(f"{names[dims[0]]} [m]")
        ax.set_ylabel(f"{names[dims[1]]} [m]")
        ax.set_zlabel(f"{names[dims[2]]} [m]")
        return
    i, j = dims
    ax.set_xlim(b[i, 0], b[i, 1])
    ax.set_ylim(b[j, 0], b[j, 1])
    ax.set_aspect("equal")
    ax.set_xlabel(f"{names[i]} [m]")
    ax.set_ylabel(f"{names[j]} [m]")


def support_points(sets: ProbabilisticSet, m: float, directions: np.ndarray) -> np.ndarray:
    """Support points ``(..., D, d)`` of the level-m sets ``c + Gβ + Σ_j F_j u_j + E u`` (``confidence_shapes``:
    the zonotope, every bounded ellipsoid and the Gaussian one) in ``directions (D, d)``: points of the sets (on
    their boundary) maximising ``dᵀx``, the sum of each part's support point (``G sign(Gᵀd)``; ``F Fᵀd / |Fᵀd|``,
    0 where ``Fᵀd = 0``). Sets with non-finite data (or too large for float64 arithmetic, ~1e150) give non-finite
    points, without warnings."""
    with np.errstate(over="ignore", invalid="ignore"):
        c, G, F, E = (np.asarray(a, dtype=float) for a in sets.confidence_shapes(m))
        d = np.asarray(directions, dtype=float)
        gd = np.einsum("...ig,Di->...Dg", G, d)
        zpart = np.einsum("...ig,...Dg->...Di", G, np.sign(gd))
        # the ellipsoids: the bounded ones and the Gaussian one last, (..., k+1, d, d)
        every = every_ellipsoid(F, E)
        Fd = np.einsum("...kij,Di->...kDj", every, d)  # Fᵀd
        norm = np.linalg.norm(Fd, axis=-1, keepdims=True)
        unit = np.divide(Fd, norm, out=np.zeros_like(Fd), where=norm > 0)
        epart = np.einsum("...kij,...kDj->...Di", every, unit)
        return np.asarray(c[..., None, :] + zpart + epart, dtype=float)


def _circle(n_dirs: int) -> np.ndarray:
    ang = np.linspace(0.0, 2 * np.pi, n_dirs, endpoint=False)
    return np.stack([np.cos(ang), np.sin(ang)], axis=-1)  # (D, 2)


def boundary_points(sets: ProbabilisticSet, m: float, n_dirs: int = N_DIRS) -> np.ndarray:
    """Boundary points ``(..., n_dirs, 2)`` of 2-D level-m sets ``c + Gβ + E u``: the support point in each
    direction (exact, so the drawn polygon is inscribed in the true set and converges to it). Sets with
    non-finite data (or too large for float64 arithmetic, ~1e150) give non-finite points, without warnings."""
    return support_points(sets, m, _circle(n_dirs))


def outline_points(sets: ProbabilisticSet, m: float, dims: Sequence[int] = (0, 1), n_dirs: int = N_DIRS) -> np.ndarray:
    """Outline ``(..., n_dirs, 2)`` of the level-m sets seen along the other coordinates (their shadow on the
    coordinates ``dims``): the sets' support points in the directions of that plane, projected onto it. Every
    point is a point of the set (its shadow is exactly the image of the level-m set the checkers test, which is
    larger than the level-m set of ``sets.project(dims)``: the confidence radius grows with the dimension), so
    the polygon is inscribed in the shadow and converges to it. 2-D sets and ``dims = (0, 1)``: exactly
    :func:`boundary_points`."""
    ds = tuple(int(i) for i in dims)
    if sets.dim == 2 and ds == (0, 1):
        return boundary_points(sets, m, n_dirs)
    d = np.zeros((n_dirs, sets.dim))
    d[:, list(ds)] = _circle(n_dirs)
    return support_points(sets, m, d)[..., list(ds)]


def wireframe_points(sets: ProbabilisticSet, m: float, n_dirs: int = 48) -> np.ndarray:
    """Three closed curves ``(..., 3, n_dirs, 3)`` on the boundary of 3-D level-m sets: the support points in
    the directions of the three coordinate planes (each curve is the set's rim seen along one axis)."""
    circle = _circle(n_dirs)
    d = np.zeros((3, n_dirs, 3))
    for r, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
        d[r][:, [i, j]] = circle
    pts = support_points(sets, m, d.reshape(-1, 3))
    return pts.reshape(pts.shape[:-2] + (3, n_dirs, 3))


def draw_sets(
    ax: Any,
    sets: ProbabilisticSet,
    m: float,
    dims: tuple[int, ...] = (0, 1),
    levels: np.ndarray | None = None,
    select: np.ndarray | None = None,
    **style: Any,
) -> Any:
    """Outline every step's level-m position set (time is the last batch axis): its shadow on position
    coordinates ``dims`` (two of them), or, for three ``dims`` of a 3-D set, a wireframe of three rims. Sets with
    non-finite data (reach sets that diverged and overflowed: unbounded, never safe) have no outline and are
    left out (:func:`diverged_steps` finds them, to mark them as a fault). ``select`` (flat indices into the batch)
    draws only those sets (a verified candidate's executed steps). ``levels`` (one per drawn set, e.g. the
    certified levels of a plan certificate) colour the sets on ``LEVEL_CMAP`` over ``[0, LEVEL_MAX]`` instead of
    orange; the collection is returned (for a colour bar)."""
    n_sets = int(np.prod(np.shape(sets.center)[:-1], dtype=np.int64))
    pick = np.arange(n_sets) if select is None else np.asarray(select, dtype=np.intp).reshape(-1)
    if levels is not None:
        from matplotlib import colormaps

        lv = np.broadcast_to(np.asarray(levels, dtype=float).reshape(-1), pick.shape)
        colours = colormaps[LEVEL_CMAP](np.clip(lv, 0.0, LEVEL_MAX) / LEVEL_MAX)
    if len(dims) == 3:
        from mpl_toolkits.mplot3d.art3d import Line3DCollection

        pts = wireframe_points(sets, m)
        pts = pts.reshape((n_sets, 3) + pts.shape[-2:])[pick].reshape(-1, pts.shape[-2], 3)
        keep = np.isfinite(pts).all(axis=(-2, -1))
        loops = [np.concatenate([p, p[:1]]) for p in pts[keep]]
        colour: Any = "tab:orange" if levels is None else np.repeat(colours, 3, axis=0)[keep]
        coll = Line3DCollection(loops, **{"colors": colour, "alpha": 0.35, "linewidths": 0.5, **style})
        ax.add_collection3d(coll)
        return coll
    from matplotlib.collections import PolyCollection

    pts = outline_points(sets, m, tuple(dims)).reshape(-1, N_DIRS, 2)[pick]
    keep = np.isfinite(pts).all(axis=(-2, -1))
    colour = "tab:orange" if levels is None else colours[keep]
    coll = PolyCollection(
        list(pts[keep]), **{"facecolor": colour, "edgecolor": colour, "alpha": 0.25, "lw": 0.5, **style}
    )
    ax.add_collection(coll)
    return coll


def diverged_steps(sets: ProbabilisticSet, m: float, extent: float) -> np.ndarray:
    """Flat indices of the sets whose level-``m`` set is not finite or reaches farther than ``extent`` from its
    centre along a coordinate (an analysis that diverged: drawn as a marked fault, never as a filled region)."""
    lo, hi = sets.box(m)
    c = np.asarray(sets.center)
    with np.errstate(invalid="ignore", over="ignore"):
        reach_ = np.maximum(np.abs(np.asarray(hi) - c), np.abs(c - np.asarray(lo))).reshape(-1, c.shape[-1])
    return np.flatnonzero(~np.all(reach_ <= extent, axis=-1))


def level_colorbar(fig: Any, ax: Any, label: str = "certified level m* of the step's set") -> None:
    """A colour bar for sets drawn with ``levels`` (``LEVEL_CMAP`` over ``[0, LEVEL_MAX]``)."""
    from matplotlib import cm, colors

    mappable = cm.ScalarMappable(norm=colors.Normalize(0.0, LEVEL_MAX), cmap=LEVEL_CMAP)
    fig.colorbar(mappable, ax=ax, label=label, shrink=0.8)


def draw_rollouts(ax: Any, rollouts: Any, dims: tuple[int, ...] = (0, 1), max_lines: int = 200) -> None:
    """Rollouts in blue, collided ones in red (state coordinates ``dims``: two, or three on 3-D axes)."""
    x = rollouts.x
    for r in range(min(max_lines, x.shape[0])):
        color = "tab:red" if rollouts.collided[r] else "tab:blue"
        ax.plot(*(x[r, :, i] for i in dims), color=color, lw=0.5, alpha=0.35)


def draw_reference(ax: Any, reference: Any, dims: tuple[int, ...] = (0, 1), label: str = "reference") -> None:
    """The reference (black) and the start of its fail-safe tail (dot), state coordinates ``dims``."""
    x, e = reference.x, reference.segment_end
    ax.plot(*(x[:, i] for i in dims), "k-", lw=1.4, label=label)
    ax.plot(*(x[e, i] for i in dims), "ko", ms=4)
