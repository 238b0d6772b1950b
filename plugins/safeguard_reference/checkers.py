"""Collision checkers: ``exact`` (compiled kernels in 2-D and 3-D) and ``fcl`` (python-fcl, conservative, slow).

Both test the level-``m`` confidence set ``S = c + Gβ ⊕ {y : yᵀQ⁻¹y <= 1}`` (``Q = r²Σ``, see
``safeguard_reference.sets``) grown by the footprint disk ``D_f`` against every obstacle, batched over
candidates × time steps. ``exact`` in 2-D checks every obstacle in one compiled pass (the obstacles, ``Moving`` ones
at each step's time index, become a table of shapes, ``_table_2d``); otherwise the only Python loop is over the
(few) obstacles — or, for ``Moving`` obstacles, over the distinct shapes they take (steps with the same shape kind
are checked in one batched call).

``exact``, 2-D
    a compiled (numba) kernel, ``exact2d.exact2d_range``: one pass over every (set, time step) pair, split over
    threads, every obstacle per pair (two passes: the interval hulls of all pairs, then the rest for the pairs
    some hull overlaps). It runs, step for step, the batched numpy implementation kept here as the tests' oracle
    (``_exact_2d``, ``_exact_2d_core`` with ``sets.minkowski_polygon_2d``, ``sets.point_polygon_sqdist`` and
    ``sets.whitening``), except that a NaN met anywhere in it (never with the validated finite input) answers
    "not disjoint". The test:
    ``S ⊕ D_f`` meets a convex obstacle ``O`` iff ``c ∈ O ⊕ Z(0, G) ⊕ D_f ⊕ Ell(Q)`` (all summands but
    ``O`` are centrally symmetric). ``P = O ⊕ Z(0, G)`` is a convex polygon built batched by merging the
    edge directions of ``O`` and ``±2g_i`` sorted by angle. *No disk summand* (point robot and a polygon
    or box): whiten with ``W = Q_ε^{-1/2}`` (closed-form 2×2); then collision if
    ``dist(Wc, WP)² <= 1 + 1e-8``. ``Q_ε ⪰ Q`` raises Q's eigenvalues by ``1e-13 λ_max + ε₀``
    (``sets.whitening``): singular ``Q`` (pure zonotopes, flat covariances) needs it, and it only grows the
    ellipsoid (conservative by a relative <= 3e-7). A larger whitened distance is not trusted alone: its
    round-off grows with the whitened coordinates (1e7 for a covariance of condition 1e12 next to 150 long
    generators, beyond the 1e-8 slack: sets proved hit were called disjoint), so "disjoint" needs the certificate
    below, whose first direction (the whitened test's) normally gives it at once. Cheap certificates run first
    (interval hulls apart; centre inside; the support point towards the obstacle inside). *With a disk summand*
    (footprint ``f > 0`` or a disk obstacle of radius ``ρ``; ``R = f + ρ``):
    Ell ⊕ disk is no ellipse. The whitened test is run with ``R = 0`` first (a collision there is a
    collision with ``R > 0`` too). Then, for every ``R``, a search for a separating direction ``l``: disjoint iff
    ``max_{|l|=1} φ(l) > 0`` with ``φ(l) = min_{o∈O} lᵀo − (lᵀc + |Gᵀl|₁ + √(lᵀQl) + R)`` — the exact support
    functions. The search
    starts at the whitened test's separating direction, scans 64 directions and refines the best by 30
    golden-section steps. A positive value is a certificate, so this path is *sound* always and exact up to
    the search accuracy (φ is quasi-concave on the arc where it is positive, so the refinement finds the
    maximum unless the positive arc is narrower than the scan step and misses both the start and the scan).
``exact``, 3-D
    a compiled (numba) kernel, ``gjk3d.exact3d_range``: one pass over every (set, time step) pair, split over
    threads. ``S ⊕ D_f`` meets a box ``o + diag(h)β'`` (``R = f``) or a ball ``o ⊕ D_ρ`` (``h = 0``,
    ``R = f + ρ``) iff ``0 ∈ P ⊕ Ell(Q)``, ``P = (c − o) ⊕ Z(0, G) ⊕ Z(0, diag h) ⊕ D_R``. It answers
    "disjoint" *only with a certificate*, a direction ``l`` with ``lᵀ(c − o) − |Gᵀl|₁ − Σ_j h_j|l_j| − R|l|
    − √(lᵀQl + e|l|²) > 1e-10·scale·|l|`` (exact support functions, the caller's ``Q``, original coordinates;
    ``e`` bounds the round-off of ``lᵀQl``), so it is sound whatever the search does. Directions tried: the
    three axes (interval hulls apart); then ``l = W v`` for every iterate ``v`` of GJK on ``A = W P`` against the
    unit ball (``W = Q_ε^{-1/2}``, the formula of ``sets.whitening``, computed in the kernel; support mapping
    ``O(g)``; ``|v| >= dist(0, A)``, and ``l`` certifies as soon as the whitened lower bound exceeds 1). A point
    of ``A`` in the unit ball (``|v|² <= 1 + WHITENED_SLACK``) ends it "not disjoint". If whitened GJK stops
    without either (a nearly singular ``Q``: ``W`` amplifies the round-off of ``v`` in ``l``), GJK on
    ``P ⊕ Ell(Q)`` in the original coordinates tries further directions; none certifies: "not disjoint".
    Exactness: against a box without footprint ``A`` is a polytope and GJK reaches its closest point in finitely
    many steps, so the answer is exact up to ``Q_ε ⪰ Q`` (the ellipsoid grown by <= 3e-7 of its largest
    semi-axis), the slack and the tolerance; with a curved term (``R > 0``) GJK converges without terminating and
    stops after ``MAX_ITER = 128`` iterations, "not disjoint" for pairs undecided by then. Checked against two
    independent exact oracles (scipy's BVLS whitened distance in tests/test_checkers.py, the gauge bracketed by
    linear programs in ``safeguard_core.testing.check_checker_gauge_3d``): no false and no missed answer beyond
    1e-6 of touching, singular ``Σ``, 0–120 generators, footprints and balls included.
``fcl``
    the confidence set's conservative polytope enclosure (``confidence_enclosure``: the ellipsoid boxed on
    its eigen-axes; the footprint disk boxed by a square/cube; 3-D enclosures first Girard-reduced to at
    most 10 generators so their vertices can be enumerated) as an ``fcl.Convex`` against ``fcl.Box``,
    ``fcl.Cylinder``/``fcl.Sphere`` and convex polygon prisms (2-D is extruded to ``z ∈ [−0.5, 0.5]``). The
    enclosure is inflated by a relative 1e-7 so GJK round-off cannot report a touching pair disjoint.
    Never less conservative than ``exact``; slow (one fcl call per set × obstacle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Sequence

import numpy as np

from safeguard_core.contract.errors import InputError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import (
    CollisionChecker,
    ProbabilisticSet,
    every_ellipsoid,
    outer_ellipsoid,
    sqrt_psd,
)
from safeguard_core.contract.world import Box, Disk, Moving, Obstacle, Polygon

from .sets import (
    WHITENED_SLACK,
    min_eigenvalue,
    minkowski_polygon_2d,
    point_polygon_sqdist,
    whitening,
)

SCAN_DIRECTIONS = 64
GOLDEN_STEPS = 30


def _half_circle(n: int = 128) -> np.ndarray:
    """``n`` unit directions over a half turn (a sum of ellipsoids' weights depend on ``l`` up to sign)."""
    a = (np.arange(n) + 0.5) * np.pi / n
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def _hemisphere(n: int = 512) -> np.ndarray:
    """``n`` unit directions spread over a hemisphere (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = i / n
    phi = np.pi * (1.0 + math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


#: Directions whose best weights ``ExactChecker._refine_sum`` tries, per dimension.
SUM_DIRECTIONS = {2: _half_circle, 3: _hemisphere}


# ---------------------------------------------------------------------------------------------------
# input handling shared by both checkers
# ---------------------------------------------------------------------------------------------------
@dataclass
class _Parts:
    c: np.ndarray  # (B, T, d)
    G: np.ndarray  # (B, T, d, g)
    Q: np.ndarray  # (B, T, d, d): the ellipsoid, or a sound outer ellipsoid of the sum of ellipsoids below
    batch: tuple[int, ...]  # original batch shape (..., T)
    # (B, T, k+1, d, d): shape matrices of the bounded ellipsoids and the Gaussian one, whose sum Q encloses;
    # None: Q is the set's one ellipsoid
    ellipsoids: np.ndarray | None = None


@dataclass
class _Group:
    """One obstacle shape kind over a set of time positions; parameters stacked per position (or shared)."""

    kind: str  # "polygon" | "disk" | "box3" | "ball"
    steps: np.ndarray | None  # positions along T (None: all)
    verts: np.ndarray | None = None  # polygon vertices CCW (n, 2) or (S, n, 2)
    center: np.ndarray | None = None  # (d,) or (S, d)
    half: np.ndarray | None = None  # (d,) or (S, d)
    radius: np.ndarray | float = 0.0  # () or (S,)


def _finite_generators(G: np.ndarray) -> None:
    if not np.all(np.isfinite(G)):
        raise InputError("disjoint: expected finite set data, got NaN or infinity in the generators")


def _set_parts(sets: ProbabilisticSet, m: float, generators_later: bool = False) -> _Parts:
    """The sets' ``(c, G, Q)`` validated and flattened to ``(B, T, ·)``. ``generators_later``: the caller tests the
    generators for NaN and infinity itself (the compiled 2-D kernel does while it reads them) and calls
    ``_finite_generators`` before raising anything else; an error raised here then tests them first, so
    every error is the one the full check in this order would raise (centre, generators, covariance, ...)."""
    if not isinstance(sets, ProbabilisticSet):
        raise InputError(f"disjoint: expected a ProbabilisticSet, got {type(sets).__name__}")
    shapes = None
    if hasattr(sets, "confidence_shape"):
        c, G, Q = sets.confidence_shape(m)
    else:
        c, G, F, E = (np.asarray(a, dtype=float) for a in sets.confidence_shapes(m))
        if F.ndim < 3 or F.shape[-2:] != E.shape[-2:] or E.ndim < 2:
            raise InputError(
                f"disjoint: expected bounded ellipsoids of shape (..., k, d, d) beside a Gaussian part (..., d, d), "
                f"got shapes {F.shape} and {E.shape}"
            )
        if F.shape[-3] == 0:
            Q = E @ np.swapaxes(E, -1, -2)
        else:
            if not np.all(np.isfinite(F)):
                raise InputError("disjoint: expected finite set data, got NaN or infinity in the bounded ellipsoids")
            try:
                all_F = every_ellipsoid(F, E)
            except ValueError:
                raise InputError(
                    f"disjoint: set batch shapes {F.shape[:-3]} (bounded ellipsoids) and {E.shape[:-2]} (Gaussian "
                    "part) do not broadcast"
                ) from None
            shapes = all_F @ np.swapaxes(all_F, -1, -2)
            Q = outer_ellipsoid(shapes)
    if c.ndim < 2:
        raise InputError(f"disjoint: expected sets with batch shape (..., T), got a centre of shape {c.shape}")
    d = c.shape[-1]
    if G.ndim < 2 or G.shape[-2] != d:
        raise InputError(f"disjoint: expected generators of shape (..., {d}, g), got shape {G.shape}")
    if Q.shape[-2:] != (d, d):
        raise InputError(f"disjoint: expected covariance of shape (..., {d}, {d}), got shape {Q.shape}")

    def fail(message: str) -> None:
        if generators_later:
            _finite_generators(G)
        raise InputError(message)

    if not np.all(np.isfinite(c)):
        raise InputError("disjoint: expected finite set data, got NaN or infinity in the centre")
    if not generators_later:
        _finite_generators(G)
    if not np.all(np.isfinite(Q)):
        fail("disjoint: expected finite set data, got NaN or infinity in the covariance")
    try:
        batch = np.broadcast_shapes(c.shape[:-1], G.shape[:-2], Q.shape[:-2])
    except ValueError:
        fail(f"disjoint: set batch shapes {c.shape[:-1]}, {G.shape[:-2]}, {Q.shape[:-2]} do not broadcast")
    if Q.size:
        if d == 2:  # compiled, one pass (the same figures as the numpy lines below)
            from .exact2d import covariance_stats_2d

            scale, asym, low = covariance_stats_2d(np.require(Q.reshape(-1, 2, 2), float, ["C"]))
            scale = max(1.0, scale)
        else:
            scale = max(1.0, float(np.max(np.abs(Q))))
            asym = float(np.max(np.abs(Q - np.swapaxes(Q, -1, -2))))
            low = None
        if asym > 1e-9 * scale:
            fail(f"disjoint: expected a symmetric covariance, got asymmetry {asym:.3g}")
        if low is None:
            low = float(np.min(min_eigenvalue(0.5 * (Q + np.swapaxes(Q, -1, -2)))))
        if low < -1e-10 * scale:
            fail(f"disjoint: expected a positive semi-definite covariance, got eigenvalue {low:.3g}")
    T = batch[-1]
    B = int(np.prod(batch[:-1], dtype=int))
    g = G.shape[-1]
    c = np.broadcast_to(c, batch + (d,)).reshape(B, T, d)
    G = np.broadcast_to(G, batch + (d, g)).reshape(B, T, d, g)
    Q = np.broadcast_to(Q, batch + (d, d)).reshape(B, T, d, d)
    if shapes is not None:
        k = shapes.shape[-3]
        shapes = np.broadcast_to(shapes, batch + (k, d, d)).reshape(B, T, k, d, d)
    return _Parts(c, G, Q, batch, shapes)


def _check_scalars(m: Any, footprint: Any) -> tuple[float, float]:
    try:
        m = float(m)
        footprint = float(footprint)
    except (TypeError, ValueError):
        raise InputError(f"disjoint: expected numbers for m and footprint, got {m!r} and {footprint!r}") from None
    if not (math.isfinite(m) and m > 0):
        raise InputError(f"disjoint: expected a confidence level m > 0, got {m}")
    if not (math.isfinite(footprint) and footprint >= 0):
        raise InputError(f"disjoint: expected a footprint radius >= 0, got {footprint}")
    return m, footprint


def _time_indices(time_indices: Any, T: int) -> np.ndarray:
    if time_indices is None:
        return np.arange(T)
    ti = np.asarray(time_indices)
    if ti.shape != (T,) or not np.issubdtype(ti.dtype, np.integer):
        raise InputError(
            f"disjoint: expected integer time_indices of shape ({T},), got {ti.dtype} array of shape {ti.shape}"
        )
    return ti


def _ccw_box(center: np.ndarray, half: np.ndarray) -> np.ndarray:
    return center + half * np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def _describe(obs: Obstacle, d: int, where: str) -> tuple[str, tuple]:
    """(kind, parameters) of a static obstacle, validated against the set dimension ``d``."""
    if not isinstance(obs, Obstacle):
        raise InputError(f"{where}: expected an Obstacle, got {type(obs).__name__}")
    dim = getattr(obs, "dim", None)
    if dim != d:
        raise InputError(f"{where}: expected a {d}-D obstacle for {d}-D sets, got a {dim}-D {type(obs).__name__}")
    if isinstance(obs, Box):
        if d == 2:
            return "polygon", (_ccw_box(obs.center, obs.half_sizes),)
        return "box3", (obs.center, obs.half_sizes)
    if isinstance(obs, Disk):
        return ("disk" if d == 2 else "ball"), (obs.center, obs.radius)
    if isinstance(obs, Polygon):
        return "polygon", (obs.vertices,)
    raise InputError(f"{where}: unsupported obstacle type {type(obs).__name__}; expected Box, Polygon, Disk or Moving")


def _groups(obstacles: Sequence[Obstacle], d: int, ti: np.ndarray) -> list[_Group]:
    if isinstance(obstacles, Obstacle):
        obstacles = [obstacles]
    groups: list[_Group] = []
    for i, obs in enumerate(obstacles):
        where = f"obstacle {i}"
        if not isinstance(obs, Moving):
            kind, p = _describe(obs, d, where)
            groups.append(_make_group(kind, None, [p], shared=True))
            continue
        if obs.dim != d:
            raise InputError(f"{where}: expected a {d}-D obstacle for {d}-D sets, got a {obs.dim}-D Moving")
        uniq, inv = np.unique(ti, return_inverse=True)
        described = [_describe(obs.at(int(k)), d, f"{where} at time index {int(k)}") for k in uniq]
        by_kind: dict[tuple, list[int]] = {}
        for j, (kind, p) in enumerate(described):
            key = (kind, p[0].shape[0]) if kind == "polygon" else (kind,)
            by_kind.setdefault(key, []).append(j)
        for key, js in by_kind.items():
            steps = np.flatnonzero(np.isin(inv, js))
            params = [described[inv[s]][1] for s in steps]
            groups.append(_make_group(key[0], steps, params, shared=False))
    return groups


def _table_2d(obstacles: Sequence[Obstacle], ti: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The 2-D obstacles as the compiled kernel's table: ``slot (J, T)`` (obstacle ``j``'s shape at step ``t``),
    vertices ``V (S, kmax, 2)`` (CCW; a disk: its centre), vertex counts ``nv (S,)`` and disk radii ``rho (S,)``.
    Validated as ``_groups`` does (the same errors, in the same order)."""
    if isinstance(obstacles, Obstacle):
        obstacles = [obstacles]
    shapes: list[tuple[np.ndarray, float]] = []
    rows: list[np.ndarray] = []

    def shape(kind: str, p: tuple) -> tuple[np.ndarray, float]:
        if kind == "polygon":
            return np.asarray(p[0], dtype=float).reshape(-1, 2), 0.0
        return np.asarray(p[0], dtype=float).reshape(1, 2), float(p[1])

    T = ti.shape[0]
    for i, obs in enumerate(obstacles):
        where = f"obstacle {i}"
        if not isinstance(obs, Moving):
            rows.append(np.full(T, len(shapes), dtype=np.int64))
            shapes.append(shape(*_describe(obs, 2, where)))
            continue
        if obs.dim != 2:
            raise InputError(f"{where}: expected a 2-D obstacle for 2-D sets, got a {obs.dim}-D Moving")
        uniq, inv = np.unique(ti, return_inverse=True)
        described = [_describe(obs.at(int(k)), 2, f"{where} at time index {int(k)}") for k in uniq]
        rows.append(len(shapes) + inv.astype(np.int64).reshape(T))
        shapes += [shape(*p) for p in described]
    S = max(len(shapes), 1)
    kmax = max([v.shape[0] for v, _ in shapes] + [1])
    V = np.zeros((S, kmax, 2))
    nv = np.ones(S, dtype=np.int64)
    rho = np.zeros(S)
    for j, (v, r) in enumerate(shapes):
        V[j, : v.shape[0]] = v
        nv[j] = v.shape[0]
        rho[j] = r
    slot = np.stack(rows) if rows else np.zeros((0, T), dtype=np.int64)
    return slot, V, nv, rho


def _make_group(kind: str, steps: np.ndarray | None, params: list[tuple], shared: bool) -> _Group:
    pick = (lambda k: params[0][k]) if shared else (lambda k: np.stack([np.asarray(p[k], dtype=float) for p in params]))
    if kind == "polygon":
        return _Group(kind, steps, verts=pick(0))
    if kind in ("disk", "ball"):
        return _Group(kind, steps, center=pick(0), radius=pick(1))
    return _Group(kind, steps, center=pick(0), half=pick(1))


class _BaseChecker(CollisionChecker):
    exact: ClassVar[bool] = False  # claims: disjoint whenever the set truly misses the obstacles
    position_dimensions: ClassVar[tuple[int, ...]] = (2, 3)  # what disjoint accepts (checked when a stack is built)
    # True: _check_all tests the generators for NaN and infinity itself (while it reads them) instead of _set_parts
    generators_in_check: ClassVar[bool] = False

    def disjoint(
        self,
        sets: ProbabilisticSet,
        obstacles: Sequence[Obstacle],
        m: float,
        time_indices: np.ndarray | None = None,
        footprint: float = 0.0,
    ) -> np.ndarray:
        """``bool (..., T)``: True where the level-``m`` set grown by ``footprint`` misses every obstacle. Input errors
        come in one order (scalars, centre, generators, covariance, dimension, time indices, obstacles) whichever
        step tests the generators."""
        m, footprint = _check_scalars(m, footprint)
        parts = _set_parts(sets, m, generators_later=self.generators_in_check)
        d = parts.c.shape[-1]
        try:
            if d not in (2, 3):
                raise InputError(f"disjoint: expected 2-D or 3-D position sets, got dimension {d}")
            ti = _time_indices(time_indices, parts.batch[-1])
            prepared = self._prepare(obstacles, d, ti)
        except InputError:
            if self.generators_in_check:
                _finite_generators(parts.G)
            raise
        return self._check_all(parts, obstacles, d, ti, footprint, prepared).reshape(parts.batch)

    def _prepare(self, obstacles: Sequence[Obstacle], d: int, ti: np.ndarray) -> Any:
        """Obstacle data validated before any check (default: nothing; ``_check_all`` validates as it goes)."""
        return None

    def _check_all(
        self,
        parts: _Parts,
        obstacles: Sequence[Obstacle],
        d: int,
        ti: np.ndarray,
        footprint: float,
        prepared: Any = None,
    ) -> np.ndarray:
        """Disjoint ``bool (B, T)`` against every obstacle: one ``_check`` per group of shapes."""
        free = np.ones(parts.c.shape[:2], dtype=bool)
        for grp in _groups(obstacles, d, ti):
            if grp.steps is None:
                free &= self._check(parts.c, parts.G, parts.Q, grp, footprint)
            elif grp.steps.size:
                s = grp.steps
                free[:, s] &= self._check(parts.c[:, s], parts.G[:, s], parts.Q[:, s], grp, footprint)
        return free

    def _check(self, c: np.ndarray, G: np.ndarray, Q: np.ndarray, grp: _Group, footprint: float) -> np.ndarray:
        raise NotImplementedError


# ---------------------------------------------------------------------------------------------------
# exact checker
# ---------------------------------------------------------------------------------------------------
def _support_set(l: np.ndarray, c: np.ndarray, G: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Support of ``c + Gβ ⊕ Ell(Q) ⊕ D_R`` in directions ``l (..., K, d)``; ``c (..., d)`` etc."""
    h = np.einsum("...kd,...d->...k", l, c)
    if G.shape[-1]:
        h = h + np.sum(np.abs(np.einsum("...kd,...dg->...kg", l, G)), axis=-1)
    q = np.einsum("...kd,...de,...ke->...k", l, Q, l)
    nl = np.sqrt(np.sum(l * l, axis=-1))
    return h + np.sqrt(np.clip(q, 0.0, None)) + R[..., None] * nl


def _min_polygon(l: np.ndarray, V: np.ndarray) -> np.ndarray:
    """``min_j lᵀV_j``: ``l (..., K, 2)``, ``V (..., n, 2)`` -> ``(..., K)``."""
    return np.min(np.einsum("...kd,...nd->...kn", l, V), axis=-1)


def _exact_2d(c, G, Q, V, rho, footprint) -> np.ndarray:
    """Batched exact 2-D test. ``V (..., n, 2)`` CCW obstacle vertices (``n = 1``: a disk centre),
    ``rho`` disk radius (0 for polygons). Returns disjoint ``bool (...)``."""
    batch = c.shape[:-1]
    R = np.broadcast_to(np.asarray(rho, dtype=float) + footprint, batch)
    # cheap certificates first: interval hulls apart -> disjoint; centre inside the obstacle -> collision
    half = np.sum(np.abs(G), axis=-1) + np.sqrt(np.clip(np.einsum("...ii->...i", Q), 0.0, None)) + R[..., None]
    lo_o, hi_o = np.min(V, axis=-2), np.max(V, axis=-2)
    apart = np.any((c - half > hi_o) | (c + half < lo_o), axis=-1)
    if V.shape[-2] >= 3:
        e = np.roll(V, -1, axis=-2) - V
        rel = c[..., None, :] - V
        centre_in = np.all(e[..., 0] * rel[..., 1] - e[..., 1] * rel[..., 0] >= 0, axis=-1)
    else:
        centre_in = np.sum((c - V[..., 0, :]) ** 2, axis=-1) <= R * R
    free = apart.copy()
    todo = ~apart & ~centre_in
    if not np.any(todo):
        return free
    idx = np.nonzero(todo)
    Vb = np.broadcast_to(V, batch + V.shape[-2:])[idx]
    # second collision certificate: the set's support point towards the obstacle's nearest point lies in it
    cc, GG, QQ, RR = c[idx], G[idx], Q[idx], R[idx]
    if Vb.shape[-2] >= 3:
        eb = np.roll(Vb, -1, axis=-2) - Vb
        _, near = point_polygon_sqdist(cc, Vb, eb)
    else:
        near = Vb[..., 0, :]
    l = near - cc
    nl = np.linalg.norm(l, axis=-1, keepdims=True)
    l = l / np.where(nl > 0, nl, 1.0)
    Ql = np.einsum("nij,nj->ni", QQ, l)
    q = np.sqrt(np.clip(np.sum(Ql * l, axis=-1, keepdims=True), 0.0, None))
    xs = cc + np.einsum("nig,ng->ni", GG, np.sign(np.einsum("ni,nig->ng", l, GG))) + Ql / np.where(q > 0, q, 1.0)
    if Vb.shape[-2] >= 3:
        xs = xs + footprint * l
        rel = xs[:, None, :] - Vb
        sure_hit = np.all(eb[..., 0] * rel[..., 1] - eb[..., 1] * rel[..., 0] > 0, axis=-1)
    else:
        sure_hit = np.sum((xs - near) ** 2, axis=-1) < RR * RR
    rest = ~sure_hit
    if not np.any(rest):
        return free
    idx = tuple(i[rest] for i in idx)
    Vb = Vb[rest]
    free[idx] = _exact_2d_core(c[idx], G[idx], Q[idx], Vb, R[idx])
    return free


def _exact_2d_core(c, G, Q, V, R) -> np.ndarray:
    """The exact test on a flat batch ``(n,)``: ``V (n, k, 2)``, total disk radius ``R (n,)``."""
    W = whitening(Q, G, c)
    x = np.einsum("...ij,...j->...i", W, c)
    Vw = np.einsum("...ij,...nj->...ni", W, V)
    WG = W @ G
    verts, edges = minkowski_polygon_2d(Vw, WG)
    d2, closest = point_polygon_sqdist(x, verts, edges)
    hit = d2 <= 1.0 + WHITENED_SLACK
    todo = ~hit  # "disjoint" only with a certificate in the original coordinates, R = 0 too (the module docstring)
    if not np.any(todo):
        return ~hit
    free = ~hit
    idx = np.nonzero(todo)
    cc, GG, QQ, RR, VV = c[idx], G[idx], Q[idx], R[idx], V[idx]
    # separating direction of the R = 0 test, mapped back from whitened coordinates: l = W u
    u = (x - closest)[idx]
    l0 = np.einsum("nij,nj->ni", W[idx], u)
    th0 = np.arctan2(l0[:, 1], l0[:, 0])
    scale = 1.0 + np.abs(cc).sum(-1) + np.abs(GG).sum((-2, -1)) + np.sqrt(np.trace(QQ, axis1=-2, axis2=-1)) + RR
    scale = scale + np.abs(VV).max(axis=(-2, -1))
    tol = 1e-10 * scale

    def phi(theta: np.ndarray) -> np.ndarray:
        l = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
        return _min_polygon(l, VV) - _support_set(l, cc, GG, QQ, RR)

    step = 2 * np.pi / SCAN_DIRECTIONS
    grid = th0[:, None] + step * np.arange(SCAN_DIRECTIONS)
    vals = phi(grid)
    j = np.argmax(vals, axis=-1)
    best = vals[np.arange(len(j)), j]
    tb = grid[np.arange(len(j)), j]
    lo, hi = tb - step, tb + step
    gr = (math.sqrt(5) - 1) / 2
    a, b = hi - gr * (hi - lo), lo + gr * (hi - lo)
    fa, fb = phi(a[:, None])[:, 0], phi(b[:, None])[:, 0]
    for _ in range(GOLDEN_STEPS):
        best = np.maximum(best, np.maximum(fa, fb))
        left = fa > fb  # keep [lo, b]
        hi = np.where(left, b, hi)
        lo = np.where(left, lo, a)
        na = np.where(left, hi - gr * (hi - lo), b)
        nb = np.where(left, a, lo + gr * (hi - lo))
        fnew = phi(np.where(left, na, nb)[:, None])[:, 0]
        fa, fb = np.where(left, fnew, fb), np.where(left, fa, fnew)
        a, b = na, nb
    best = np.maximum(best, np.maximum(fa, fb))
    free[idx] = best > tol
    return free


def _exact_2d_compiled(c, G, Q, slot, V, nv, rho, footprint, certificates=True, with_status=False):
    """The compiled :mod:`.exact2d` kernel over flat sets ``c (B, T, 2)`` etc. against the obstacle table, one pass
    over every (set, time step) pair, split over threads: disjoint ``bool (B, T)`` (and, ``with_status``, whether
    every hull sum of the generators was finite)."""
    from safeguard_core.analysis.threads import for_each_range

    from .exact2d import exact2d_range

    B, T = c.shape[:2]
    n = B * T
    g = G.shape[-1]

    def flat(a, shape):  # C-contiguous float64 (a copy only where a view is not): the kernel's one signature
        return np.require(a.reshape((n,) + shape), float, ["C"])

    free = np.empty(n, dtype=bool)
    status = np.zeros(1, dtype=np.int64)
    if n:
        for_each_range(
            n,
            exact2d_range,
            T,
            flat(c, (2,)),
            flat(G, (2, g)),
            flat(Q, (2, 2)),
            np.require(slot, np.int64, ["C"]),
            np.require(V, float, ["C"]),
            np.require(nv, np.int64, ["C"]),
            np.require(rho, float, ["C"]),
            float(footprint),
            bool(certificates),
            free,
            status,
        )
    if with_status:
        return free.reshape(B, T), not status[0]
    return free.reshape(B, T)


def _exact_3d(c, G, Q, grp_center, half, rho, footprint) -> np.ndarray:
    """Batched exact 3-D test against a box (``half``) or a ball (``half is None``, radius ``rho``): the compiled
    whitened GJK of :mod:`.gjk3d`, one pass over every (set, time step) pair, split over threads."""
    from safeguard_core.analysis.threads import for_each_range

    from .gjk3d import exact3d_range

    batch = c.shape[:-1]
    n = int(np.prod(batch, dtype=int))
    g = G.shape[-1]

    def flat(a, shape):  # C-contiguous float64 (a copy only where a view is not): the kernel's one signature
        return np.require(np.broadcast_to(a, batch + shape).reshape((n,) + shape), float, ["C"])

    cf, Gf, Qf, o = flat(c, (3,)), flat(G, (3, g)), flat(Q, (3, 3)), flat(grp_center, (3,))
    if half is None:
        h = np.zeros((n, 3))
        R = flat(np.asarray(rho, dtype=float) + footprint, ())
    else:
        h = flat(half, (3,))
        R = np.full(n, float(footprint))
    free = np.empty(n, dtype=bool)
    if n:
        for_each_range(n, exact3d_range, cf, o, Gf, Qf, h, R, free)
    return free.reshape(batch)


class ExactChecker(_BaseChecker):
    """Exact test of (zonotope ⊕ ellipsoid ⊕ footprint disk/ball) against boxes, convex polygons and disks in 2-D
    and against boxes and balls in 3-D (compiled whitened GJK with a certified separating direction)."""

    exact: ClassVar[bool] = True  # exact in 2-D and 3-D up to the tolerances of the module docstring

    def warm_up(self, dim: int) -> None:
        """Compile (on a fresh install, about 12 s in 2-D) or load the cached kernel of ``dim``-D sets: one check of
        a small set against a box that its interval hull overlaps, so every stage of the kernel is reached."""
        if dim not in (2, 3):
            return
        from .sets import ProbZonotope

        sets = ProbZonotope.from_parts(np.zeros((1, dim)), 0.1 * np.eye(dim)[None], 0.01 * np.eye(dim)[None])
        self.disjoint(sets, (Box(np.full(dim, 0.45), np.full(dim, 0.2)),), 3.0)

    generators_in_check: ClassVar[bool] = True  # the 2-D kernel tests them while it sums their hulls

    def _prepare(self, obstacles: Sequence[Obstacle], d: int, ti: np.ndarray) -> Any:
        """In 2-D the obstacles as the compiled kernel's table (``_table_2d``); in 3-D nothing."""
        return _table_2d(obstacles, ti) if d == 2 else None

    def _check_all(
        self,
        parts: _Parts,
        obstacles: Sequence[Obstacle],
        d: int,
        ti: np.ndarray,
        footprint: float,
        prepared: Any = None,
    ) -> np.ndarray:
        """2-D: one compiled pass over every (set, step) and obstacle; 3-D: the base class's loop over shapes. Sets
        with bounded ellipsoids: that test on an outer ellipsoid of their sum, then :meth:`_refine_sum` for the
        pairs it does not clear."""
        free = self._check_one_ellipsoid(parts, obstacles, d, ti, footprint, prepared)
        if parts.ellipsoids is None or bool(np.all(free)):
            return free
        return self._refine_sum(parts, obstacles, d, ti, footprint, free)

    def _refine_sum(
        self, parts: _Parts, obstacles: Sequence[Obstacle], d: int, ti: np.ndarray, footprint: float, free: np.ndarray
    ) -> np.ndarray:
        """Exact answers for ``c ⊕ Z(0, G) ⊕ Ell(Q_1) ⊕ … ⊕ Ell(Q_J)`` where the trace-minimal outer ellipsoid
        found a hit. The sum's support is ``h(l) = h_Z(l) + Σ_j √(lᵀQ_j l) = min_w h_Z(l) + √(lᵀQ_w l)`` over the
        outer ellipsoids ``Q_w = Σ_j Q_j / w_j`` (``Σ w = 1``; equality at ``w_j ∝ √(lᵀQ_j l)``), so the sum misses a
        convex obstacle iff one ``c ⊕ Z ⊕ Ell(Q_w)`` does (a direction separating the sum separates that ``Q_w``).
        A pair whose *inner* ellipsoid ``(Σ_j Q_j^{1/2})²`` (``{Σ_j Q_j^{1/2} u}``, inside the sum) hits an obstacle
        is a hit; the rest are tested, obstacle by obstacle, with the weights of ``SUM_DIRECTIONS[d]`` directions
        until one clears it. Sound always (every ``Q_w`` holds the sum); exact up to the direction scan (the
        support's excess at a scan step ``δ`` from the best direction is of order ``δ²``)."""
        b, t = np.nonzero(~free)
        shapes = parts.ellipsoids[b, t]  # type: ignore[index]  # (n, J, d, d)
        n = b.size
        c, G, ti_sub = parts.c[b, t][None], parts.G[b, t][None], ti[t]

        def clear(Q: np.ndarray, obs: Sequence[Obstacle], sel: np.ndarray) -> np.ndarray:
            sub = _Parts(c[:, sel], G[:, sel], Q[None], (1, sel.size))
            return self._check_one_ellipsoid(sub, obs, d, ti_sub[sel], footprint, self._prepare(obs, d, ti_sub[sel]))[0]

        everything = np.arange(n)
        inner = np.sum(sqrt_psd(shapes), axis=-3)
        maybe = clear(inner @ np.swapaxes(inner, -1, -2), obstacles, everything)
        idx = np.flatnonzero(maybe)
        if not idx.size:
            return free
        dirs = SUM_DIRECTIONS[d]()
        weights = np.sqrt(np.clip(np.einsum("Di,njik,Dk->nDj", dirs, shapes[idx], dirs), 0.0, None))  # (n', D, J)
        listed = [obstacles] if isinstance(obstacles, Obstacle) else list(obstacles)
        result = np.ones(idx.size, dtype=bool)
        for obs in listed:
            ok = clear(parts.Q[b[idx], t[idx]], [obs], idx)
            # every eighth direction first, then all: one batched call per stage (not one per direction)
            for stage in (slice(None, None, 8), slice(None)):
                todo = np.flatnonzero(~ok)
                if not todo.size:
                    break
                w = weights[todo, stage]  # (n'', D', J)
                Q = outer_ellipsoid(shapes[idx[todo]][:, None], w)  # (n'', D', d, d)
                sel = np.repeat(idx[todo], w.shape[1])
                ok[todo] = clear(Q.reshape((-1, d, d)), [obs], sel).reshape(w.shape[:2]).any(axis=-1)
            result &= ok
        free[b[idx], t[idx]] = result
        return free

    def _check_one_ellipsoid(
        self,
        parts: _Parts,
        obstacles: Sequence[Obstacle],
        d: int,
        ti: np.ndarray,
        footprint: float,
        prepared: Any = None,
    ) -> np.ndarray:
        """The test of ``c ⊕ Z(0, G) ⊕ Ell(Q)`` (``parts.Q``) against every obstacle."""
        if prepared is None or not prepared[0].shape[0]:
            _finite_generators(parts.G)
            if prepared is not None:  # 2-D without obstacles
                return np.ones(parts.c.shape[:2], dtype=bool)
            return super()._check_all(parts, obstacles, d, ti, footprint)
        free, finite = _exact_2d_compiled(parts.c, parts.G, parts.Q, *prepared, footprint, with_status=True)
        if not finite:  # a hull sum that is not finite: NaN or infinity in the generators (or an overflow)
            _finite_generators(parts.G)
        return free

    def geometry_only(self, c: np.ndarray, G: np.ndarray, Q: np.ndarray, box: Any) -> np.ndarray:
        """The exact 2-D geometry alone, every cheap certificate bypassed (the worst case ``safeguard bench
        sets`` times): flat ``c (n, 2)``, ``G (n, 2, g)``, ellipsoid ``Q (n, 2, 2)`` against one box."""
        V = _ccw_box(np.asarray(box.center, dtype=float), np.asarray(box.half_sizes, dtype=float))[None]
        n = c.shape[0]
        return _exact_2d_compiled(
            c[:, None],
            G[:, None],
            Q[:, None],
            np.zeros((1, 1), dtype=np.int64),
            V,
            np.array([4]),
            np.zeros(1),
            0.0,
            certificates=False,
        ).reshape(n)

    def _check(self, c, G, Q, grp: _Group, footprint: float) -> np.ndarray:
        """3-D groups (2-D ones go to the compiled pass of ``_check_all``; ``_exact_2d`` is its numpy oracle)."""
        center = grp.center if grp.steps is None else grp.center[None]
        if grp.kind == "box3":
            half = grp.half if grp.steps is None else grp.half[None]
            return _exact_3d(c, G, Q, center, half, 0.0, footprint)
        rho = grp.radius if grp.steps is None else np.asarray(grp.radius)[None]
        return _exact_3d(c, G, Q, center, None, rho, footprint)


# ---------------------------------------------------------------------------------------------------
# fcl checker
# ---------------------------------------------------------------------------------------------------
FCL_THICKNESS = 1.0  # z-extent of 2-D prisms
FCL_MAX_GENERATORS_3D = 10


def _prism(poly: np.ndarray, h: float):
    """``fcl.Convex`` prism over a CCW polygon ``(n, 2)`` with ``z ∈ [−h/2, h/2]``."""
    import fcl

    n = poly.shape[0]
    verts = np.concatenate([np.c_[poly, np.full(n, -h / 2)], np.c_[poly, np.full(n, h / 2)]])
    faces = [n, *range(n - 1, -1, -1), n, *range(n, 2 * n)]
    for i in range(n):
        j = (i + 1) % n
        faces += [4, i, j, n + j, n + i]
    return fcl.Convex(verts, n + 2, faces)


def _zonotope_vertices_3d(c: np.ndarray, G: np.ndarray):
    """Vertices and faces (fcl format) of the convex hull of a 3-D zonotope with few generators."""
    from scipy.spatial import ConvexHull

    g = G.shape[-1]
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * g, indexing="ij")).reshape(g, -1)
    pts = c[:, None] + G @ signs
    hull = ConvexHull(pts.T)
    verts = pts.T[hull.vertices]
    remap = {v: i for i, v in enumerate(hull.vertices)}
    faces: list[int] = []
    for simplex, eq in zip(hull.simplices, hull.equations):
        a, b, cc = (pts.T[s] for s in simplex)
        tri = [remap[s] for s in simplex]
        if np.dot(np.cross(b - a, cc - a), eq[:3]) < 0:
            tri = tri[::-1]
        faces += [3, *tri]
    return verts, len(hull.simplices), faces


class FclChecker(_BaseChecker):
    """python-fcl on the confidence set's polytope enclosure (conservative; one fcl call per check)."""

    exact: ClassVar[bool] = False

    def _check(self, c, G, Q, grp: _Group, footprint: float) -> np.ndarray:
        import fcl

        from .sets import ProbZonotope

        B, T, d = c.shape
        Qs = 0.5 * (Q + np.swapaxes(Q, -1, -2))
        # enclosure generators: G, the ellipsoid's eigen-axes, the footprint square/cube
        w, V = np.linalg.eigh(Qs)
        axes = V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]
        parts = [G, axes]
        if footprint > 0:
            parts.append(np.broadcast_to(footprint * np.eye(d), (B, T, d, d)))
        enc = np.concatenate(parts, axis=-1)
        scale = 1.0 + np.abs(c).sum(-1) + np.abs(enc).sum((-2, -1))
        enc = np.concatenate([enc, (1e-7 * scale)[..., None, None] * np.eye(d)], axis=-1)
        if d == 3 and enc.shape[-1] > FCL_MAX_GENERATORS_3D:
            enc = ProbZonotope(c, enc, np.zeros(Qs.shape)).reduce(FCL_MAX_GENERATORS_3D / 3).generators
        free = np.ones((B, T), dtype=bool)
        req = fcl.CollisionRequest()
        obs_cache: dict[int, Any] = {}
        for b in range(B):
            for t in range(T):
                if d == 2:
                    verts, _ = minkowski_polygon_2d(c[b, t][None, :], enc[b, t])
                    geom = _prism(verts, FCL_THICKNESS)
                else:
                    vv, nf, faces = _zonotope_vertices_3d(c[b, t], enc[b, t])
                    geom = fcl.Convex(vv, nf, faces)
                s_obj = fcl.CollisionObject(geom, fcl.Transform())
                k = 0 if grp.steps is None else t
                o_obj = obs_cache.get(k)
                if o_obj is None:
                    o_obj = obs_cache[k] = self._obstacle(grp, k, d)
                res = fcl.CollisionResult()
                if fcl.collide(s_obj, o_obj, req, res) > 0:
                    free[b, t] = False
        return free

    @staticmethod
    def _obstacle(grp: _Group, k: int, d: int):
        import fcl

        sel = (lambda a: a) if grp.steps is None else (lambda a: np.asarray(a)[k])
        if grp.kind == "polygon":
            return fcl.CollisionObject(_prism(sel(grp.verts), FCL_THICKNESS), fcl.Transform())
        center = np.asarray(sel(grp.center), dtype=float)
        pos = np.r_[center, 0.0] if d == 2 else center
        if grp.kind == "disk":
            return fcl.CollisionObject(fcl.Cylinder(float(sel(grp.radius)), FCL_THICKNESS), fcl.Transform(pos))
        if grp.kind == "ball":
            return fcl.CollisionObject(fcl.Sphere(float(sel(grp.radius))), fcl.Transform(pos))
        hx, hy, hz = 2 * np.asarray(sel(grp.half), dtype=float)
        return fcl.CollisionObject(fcl.Box(hx, hy, hz), fcl.Transform(pos))


@hookimpl
def safeguard_register_collision_checkers(register) -> None:
    """Register ``exact`` and ``fcl``."""
    register("exact", ExactChecker)
    register("fcl", FclChecker)
