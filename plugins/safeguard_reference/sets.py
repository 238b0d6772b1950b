"""Set types: probabilistic zonotopes (reference), bounded zonotopes and Gaussians.

A set ``Z(c, G, Σ)`` describes a random vector ``x = c + G β + w`` with an unknown but bounded
``β ∈ [−1, 1]^g`` (worst case, e.g. a sensor bias) and a Gaussian ``w ~ N(0, Σ)``. Its level-``m``
confidence set (DESIGN §5) is ``c + G β ⊕ {y : yᵀ Σ⁻¹ y <= r²}`` with ``p = erf(m/√2)`` and
``r = √χ²_d⁻¹(p)`` for a ``d``-dimensional set (3.4394 for ``d = 2, m = 3``): for every admissible ``β``
it holds ``x`` with probability at least ``p``. Singular ``Σ`` is fine (the ellipsoid is flat:
``{E u : |u|₂ <= 1}`` with ``E = r Σ^{1/2}``, PSD square root).

Three registered set types share one implementation and differ only in what they keep on entry
(``from_parts`` / ``map_add`` / ``minkowski_sum`` with foreign data):

``probzonotope`` (reference, ``sound_for_bounded = True``)
    keeps ``G`` and ``Σ`` separately — the paper's representation.
``zonotope`` (``sound_for_bounded = True``, conservative)
    bounded only: a Gaussian part entering a ``d``-dimensional set is enclosed at level ``m`` by the
    ``d`` columns of ``E = r_d Σ^{1/2}`` used as generators (the ellipsoid ``{E u : |u|₂ <= 1}`` lies in
    the parallelotope ``{E β : |β|∞ <= 1}``). The radius is that of the *full* dimension ``d`` of the set the
    Gaussian enters (e.g. 8 for the joint deviation ``ξ``), not of a later projection: each entering
    Gaussian is then enclosed with probability ``p`` in its own space, which is the weakest claim that
    does not depend on later projections. Every later noise term is treated as worst case, so the
    sets grow linearly instead of with the square root of the step count: sound and much looser (sound
    at level m for sums of such terms too: ``Σ_j r_d |Σ_j^{1/2} l|₁ >= r_d √(lᵀ(Σ_j Σ_j) l)``, docs/sets.md).
``gaussian`` (``sound_for_bounded = False``, cheaper, deliberately unsound)
    covariance only: a generator ``g`` with ``β`` uniform on ``[−1, 1]`` becomes the covariance
    ``g gᵀ / 3`` (the same variance). This is exact in mean and covariance for a *random uniform* ``β``
    but not against a worst-case (constant, adversarial) bias: the level-``m`` set may miss the extreme
    points ``c ± Σ|g_i|``. Monte Carlo validation with a constant worst-case bias is expected to expose it.

Hot loop: ``map_add`` computes ``M·S ⊕ Z(0, G_new, Σ_new)`` writing ``[M G, G_new]`` with
``np.matmul(..., out=)`` into one of two preallocated buffers (ping-pong) shared along a chain of sets.
A set made by ``map_add``/``reduce`` therefore stays valid until two further ``map_add``/``reduce`` calls
on its chain; touching a stale set raises ``SafeguardError``; ``copy()`` (and ``project``, ``stack``,
``linear_map`` ...) give independent arrays.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, ClassVar, Sequence

import numpy as np
from scipy.special import chdtri, erfc

from safeguard_core.contract.checks import PSD_TOL, SYMMETRY_TOL, is_number
from safeguard_core.contract.errors import InputError, SafeguardError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import M_MAX, ProbabilisticSet, SetType

REDUCTION_METHODS = ("girard", "pca")


# ---------------------------------------------------------------------------------------------------
# small numerical helpers (also used by the collision checkers)
# ---------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=256)
def chi2_radius(m: float, d: int) -> float:
    """Radius ``r = √χ²_d⁻¹(erf(m/√2))`` of the level-``m`` ellipsoid of a ``d``-dimensional Gaussian."""
    if not (isinstance(d, (int, np.integer)) and d >= 1):
        raise InputError(f"chi2_radius: expected a dimension d >= 1, got {d!r}")
    if not (np.isfinite(m) and m > 0):
        raise InputError(f"chi2_radius: expected a confidence level m > 0, got {m!r}")
    return float(radii(np.float64(m), int(d)))


def radii(levels: np.ndarray, d: int) -> np.ndarray:
    """:func:`chi2_radius` elementwise for an array of levels ``> 0``: ``m`` itself in 1-D (exact); otherwise
    ``χ²_d⁻¹(p)`` from the upper tail ``1 − p = erfc(m/√2)``, accurate where ``p`` rounds to 1 (``chi2.ppf(erf(m/√2))``
    overstates r by 3e-4 at m = 8) and a special function, 40× cheaper than ``chi2.ppf`` for uncached levels."""
    lv = np.asarray(levels, dtype=float)
    if d == 1:
        return lv.copy()
    return np.sqrt(chdtri(int(d), erfc(lv / math.sqrt(2.0))))


def _radius(m: float, d: int) -> float:
    return chi2_radius(float(m), int(d))


def eigh_batch(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.eigh`` of a batch ``(..., d, d)`` of symmetric matrices, entry by entry: a non-finite matrix
    (a set whose bounds overflowed, e.g. diverging reach sets) has NaN eigenvalues and eigenvectors instead of
    LAPACK failing the whole batch (``LinAlgError: Eigenvalues did not converge``). The finite entries get
    exactly ``np.linalg.eigh``'s result."""
    ok = np.isfinite(S).all(axis=(-2, -1))
    if ok.all():
        return np.linalg.eigh(S)
    w = np.full(S.shape[:-1], np.nan)
    V = np.full(S.shape, np.nan)
    if ok.any():
        w[ok], V[ok] = np.linalg.eigh(S[ok])
    return w, V


def eigvalsh_batch(S: np.ndarray) -> np.ndarray:
    """``np.linalg.eigvalsh`` entry by entry, NaN for non-finite matrices (as :func:`eigh_batch`)."""
    ok = np.isfinite(S).all(axis=(-2, -1))
    if ok.all():
        return np.linalg.eigvalsh(S)
    w = np.full(S.shape[:-1], np.nan)
    if ok.any():
        w[ok] = np.linalg.eigvalsh(S[ok])
    return w


def sqrtm_psd(S: np.ndarray) -> np.ndarray:
    """PSD square root of a batch ``(..., d, d)`` of PSD matrices (closed form for ``d <= 2``)."""
    d = S.shape[-1]
    if d == 1:
        return np.sqrt(np.clip(S, 0.0, None))
    if d == 2:
        a, b, e = S[..., 0, 0], 0.5 * (S[..., 0, 1] + S[..., 1, 0]), S[..., 1, 1]
        s = np.sqrt(np.clip(a * e - b * b, 0.0, None))
        t = np.sqrt(np.clip(a + e + 2.0 * s, 0.0, None))
        ok = t > 0
        inv_t = np.where(ok, 1.0 / np.where(ok, t, 1.0), 0.0)
        out = np.empty(S.shape)
        out[..., 0, 0] = (a + s) * inv_t
        out[..., 1, 1] = (e + s) * inv_t
        out[..., 0, 1] = out[..., 1, 0] = b * inv_t
        return out
    w, V = eigh_batch(S)
    return (V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]) @ np.swapaxes(V, -1, -2)


def inv_sqrtm_pd(S: np.ndarray) -> np.ndarray:
    """``S^{-1/2}`` of a batch of positive definite matrices (closed form for ``d <= 2``)."""
    d = S.shape[-1]
    if d == 1:
        return 1.0 / np.sqrt(S)
    if d == 2:
        a, b, e = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
        det = a * e - b * b
        inv = np.empty(S.shape)
        inv[..., 0, 0] = e / det
        inv[..., 1, 1] = a / det
        inv[..., 0, 1] = inv[..., 1, 0] = -b / det
        return sqrtm_psd(inv)
    w, V = eigh_batch(S)
    return (V / np.sqrt(w)[..., None, :]) @ np.swapaxes(V, -1, -2)


def min_eigenvalue(S: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of symmetric ``(..., d, d)`` (closed form for ``d <= 2``)."""
    d = S.shape[-1]
    if d == 1:
        return S[..., 0, 0]
    if d == 2:
        a, b, e = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
        return 0.5 * (a + e) - np.sqrt(0.25 * (a - e) ** 2 + b * b)
    return np.linalg.eigvalsh(S)[..., 0]


def check_psd(name: str, S: np.ndarray) -> None:
    """Raise ``InputError`` unless ``S (..., d, d)`` is finite, symmetric and PSD (tolerances of ``checks``)."""
    if not np.all(np.isfinite(S)):
        raise InputError(f"{name}: expected finite numbers, got NaN or infinity")
    if S.size == 0:
        return
    scale = max(1.0, float(np.max(np.abs(S))))
    asym = float(np.max(np.abs(S - np.swapaxes(S, -1, -2))))
    if asym > SYMMETRY_TOL * scale:
        raise InputError(f"{name}: expected a symmetric matrix, got asymmetry {asym:.3g}")
    low = float(np.min(min_eigenvalue(S)))
    if low < -PSD_TOL * scale:
        raise InputError(f"{name}: expected a positive semi-definite matrix, got eigenvalue {low:.3g}")


def whitening(Q: np.ndarray, G: np.ndarray | None, c: np.ndarray) -> np.ndarray:
    """``W = Q_ε^{-1/2}`` (symmetric, ``(..., d, d)``) of a slightly enlarged ellipsoid shape ``Q_ε ⪰ Q``.

    Built from the eigen-decomposition (closed form for ``d = 2``) with eigenvalues raised to
    ``λ_i + 1e-13 λ_max + ε₀``, ``ε₀ = 1e-14 |G|²_F + 1e-24 (1 + |c|²)``: the addition dominates the
    round-off in ``λ_i`` (~1e-16 λ_max), so ``Q_ε ⊇ Q`` holds in floating point, the ellipsoid grows by a
    relative ~3e-7 at most, and ``W Q_ε W = I`` to ~1e-9 however singular ``Q`` is (pure zonotopes, flat
    covariances). Inverting ``Q + εI`` directly would lose ~1e-16·cond(Q) instead.
    """
    d = Q.shape[-1]
    gg = np.sum(G * G, axis=(-2, -1)) if G is not None and G.shape[-1] else 0.0
    eps0 = 1e-14 * gg + 1e-24 * (1.0 + np.sum(c * c, axis=-1))
    if d == 2:
        a, b, e = Q[..., 0, 0], 0.5 * (Q[..., 0, 1] + Q[..., 1, 0]), Q[..., 1, 1]
        mid = 0.5 * (a + e)
        rad = np.sqrt(0.25 * (a - e) ** 2 + b * b)
        l1 = mid + rad
        l2 = mid - rad
        th = 0.5 * np.arctan2(2.0 * b, a - e)
        floor = 1e-13 * np.abs(l1) + eps0
        s1 = 1.0 / np.sqrt(np.clip(l1, 0.0, None) + floor)
        s2 = 1.0 / np.sqrt(np.clip(l2, 0.0, None) + floor)
        cs, sn = np.cos(th), np.sin(th)
        W = np.empty(np.broadcast_shapes(Q.shape, np.shape(eps0) + (2, 2)))
        W[..., 0, 0] = s1 * cs * cs + s2 * sn * sn
        W[..., 1, 1] = s1 * sn * sn + s2 * cs * cs
        W[..., 0, 1] = W[..., 1, 0] = (s1 - s2) * cs * sn
        return W
    w, V = eigh_batch(Q)
    floor = 1e-13 * np.max(np.abs(w), axis=-1) + eps0
    sc = 1.0 / np.sqrt(np.clip(w, 0.0, None) + floor[..., None])
    return (V * sc[..., None, :]) @ np.swapaxes(V, -1, -2)


WHITENED_SLACK = 1e-8  # relative slack on whitened unit-disk tests (covers W's ~1e-9 round-off)


# ---------------------------------------------------------------------------------------------------
# 2-D polygon geometry (batched), shared with the exact checker
# ---------------------------------------------------------------------------------------------------
def _angle_key(e: np.ndarray) -> np.ndarray:
    """Monotone pseudo-angle of edge vectors ``(..., 2)`` over ``(−π, π]`` (cheaper than atan2). The norm is
    ``hypot``: ``sqrt(x² + y²)`` underflows to 0 for edges shorter than about 1e-154, whose key then was that of
    the +x direction, mis-sorting the Minkowski polygon (a set crossing a box was called disjoint)."""
    x, y = e[..., 0], e[..., 1]
    n = np.hypot(x, y)
    cosv = np.where(n > 0, x / np.where(n > 0, n, 1.0), 1.0)
    upper = (y > 0) | ((y == 0) & (x < 0))  # angle in (0, π]
    return np.where(upper, -cosv, cosv - 2.0)


def polygon_start_vertex(V: np.ndarray) -> np.ndarray:
    """Index ``(...)`` of the top-left vertex (max y, then min x) of polygons ``V (..., n, 2)``."""
    y = V[..., 1]
    top = y == np.max(y, axis=-1, keepdims=True)
    return np.argmin(np.where(top, V[..., 0], np.inf), axis=-1)


def minkowski_polygon_2d(V: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convex polygon ``V ⊕ Z(0, G)``: ``V (..., n, 2)`` counter-clockwise (``n >= 1``; ``n = 1`` a point),
    ``G (..., 2, g)`` -> ``(vertices, edges)``, each ``(..., n' , 2)``, CCW from the top-left vertex,
    ``n' = n + 2g`` (``2g`` for ``n = 1``); vertex ``j`` is the start of edge ``j``."""
    n = V.shape[-2]
    batch = np.broadcast_shapes(V.shape[:-2], G.shape[:-2])
    # zonotope: generators flipped into the upper half plane (angle in (0, π]); its edges in CCW order
    # are then −2g' sorted by angle followed by +2g' sorted by angle, and its top-left vertex is Σ g'.
    gx, gy = G[..., 0, :], G[..., 1, :]
    flip = (gy < 0) | ((gy == 0) & (gx > 0))
    s = np.where(flip, -1.0, 1.0)
    gp = np.stack([gx * s, gy * s], axis=-1)  # (..., g, 2)
    v0 = np.sum(gp, axis=-2)
    parts_e = []
    if G.shape[-1]:
        parts_e += [-2.0 * gp, 2.0 * gp]
    if n >= 2:
        i0 = polygon_start_vertex(V)
        Vr = np.take_along_axis(V, ((i0[..., None] + np.arange(n)) % n)[..., None], axis=-2)
        eo = np.roll(Vr, -1, axis=-2) - Vr
        parts_e.insert(0, eo)
        v0 = v0 + Vr[..., 0, :]
    else:
        v0 = v0 + V[..., 0, :]
    if not parts_e:
        return np.broadcast_to(v0[..., None, :], batch + (1, 2)), np.zeros(batch + (1, 2))
    parts_e = [np.broadcast_to(p, batch + p.shape[-2:]) for p in parts_e]
    edges = np.concatenate(parts_e, axis=-2)
    order = np.argsort(_angle_key(edges), axis=-1, kind="stable")
    edges = np.take_along_axis(edges, order[..., None], axis=-2)
    verts = np.cumsum(edges, axis=-2)
    verts -= edges
    verts += np.broadcast_to(v0, batch + (2,))[..., None, :]
    return verts, edges


def point_polygon_sqdist(
    x: np.ndarray, verts: np.ndarray, edges: np.ndarray, closest: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """Squared distance ``(...)`` from ``x (..., 2)`` to the convex CCW polygon (0 inside) and the
    closest boundary point ``(..., 2)`` (None with ``closest=False``; the polygon may then be shared by
    every point, ``verts``/``edges`` broadcasting against ``x``)."""
    rel = x[..., None, :] - verts
    ex, ey = edges[..., 0], edges[..., 1]
    cross = ex * rel[..., 1] - ey * rel[..., 0]
    ee = ex * ex + ey * ey
    # a flat polygon (segment, point) has no inside: rely on the distance alone there
    area2 = np.sum(verts[..., 0] * ey - verts[..., 1] * ex, axis=-1)
    perim2 = np.sum(np.sqrt(ee), axis=-1) ** 2
    inside = np.all(cross >= 0, axis=-1) & (area2 > 1e-12 * perim2)
    t = (rel[..., 0] * ex + rel[..., 1] * ey) / np.where(ee > 0, ee, 1.0)
    np.clip(t, 0.0, 1.0, out=t)
    dx = rel[..., 0] - t * ex
    dy = rel[..., 1] - t * ey
    d2 = dx * dx + dy * dy
    if not closest:
        return np.where(inside, 0.0, d2.min(axis=-1)), None
    j = np.argmin(d2, axis=-1)[..., None]
    best = np.take_along_axis(d2, j, axis=-1)[..., 0]
    tj = np.take_along_axis(t, j, axis=-1)
    vj = np.take_along_axis(verts, j[..., None], axis=-2)[..., 0, :]
    ej = np.take_along_axis(edges, j[..., None], axis=-2)[..., 0, :]
    closest = vj + tj * ej
    return np.where(inside, 0.0, best), closest


# ---------------------------------------------------------------------------------------------------
# the set classes
# ---------------------------------------------------------------------------------------------------
class _Workspace:
    """Two generator buffers ``(batch, d, cap)`` used alternately by ``map_add``/``reduce`` (ping-pong)."""

    __slots__ = ("bufs", "stamps")

    def __init__(self, batch: tuple[int, ...], d: int, cap: int) -> None:
        self.bufs = [np.empty(batch + (d, cap)), np.empty(batch + (d, cap))]
        self.stamps = [0, 0]

    def fits(self, batch: tuple[int, ...], d: int, g: int) -> bool:
        b = self.bufs[0]
        return b.shape[:-1] == batch + (d,) and b.shape[-1] >= g


def _as_float(name: str, value: Any, min_ndim: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected numbers, got {type(value).__name__}") from None
    if arr.ndim < min_ndim:
        want = {1: "(..., d)", 2: "(..., d, g)"}.get(min_ndim, f"{min_ndim} dims")
        raise InputError(f"{name}: expected shape {want}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: expected finite numbers, got NaN or infinity")
    return arr


def _girard_into(G: np.ndarray, keep: int, out: np.ndarray) -> None:
    """Girard's reduction of ``G (..., d, g)`` into ``out (..., d, keep + d)``: the ``keep`` generators with the
    largest ``|g|₁ − |g|∞`` (stable order, as ``np.argsort(kind="stable")``), then ``diag(Σ|g_i|)·(1 + 1e-12)`` of
    the rest. Compiled (:func:`safeguard_core.analysis.kernels.girard`, the routine reach's loop kernel also reduces
    with):
    the ~15 numpy calls of the vectorised form cost more than the arithmetic at one candidate."""
    from safeguard_core.analysis.kernels import girard

    d, g = G.shape[-2], G.shape[-1]
    Gf = np.ascontiguousarray(G, dtype=float).reshape(-1, d, g)
    of = out.reshape(-1, d, out.shape[-1])
    if np.shares_memory(of, out):
        girard(Gf, keep, of)
    else:  # out's layout does not flatten to a view: compute into a copy
        tmp = np.empty(of.shape)
        girard(Gf, keep, tmp)
        out[...] = tmp.reshape(out.shape)


class ProbZonotope(ProbabilisticSet):
    """Batch of probabilistic zonotopes ``Z(c, G, Σ)``: ``c (..., d)``, ``G (..., d, g)``, ``Σ (..., d, d)``."""

    kind: ClassVar[str] = "probzonotope"
    sound_for_bounded: ClassVar[bool] = True  # level-m set holds every c + Gβ (β in the box) ⊕ Gaussian part
    keeps_generators: ClassVar[bool] = True
    keeps_covariance: ClassVar[bool] = True
    __slots__ = ("_c", "_G", "_S", "_m", "_method", "_ws", "_slot", "_stamp")

    def __init__(self, c: np.ndarray, G: np.ndarray, S: np.ndarray, *, m: float = 3.0, method: str = "girard") -> None:
        """Internal constructor (no validation); use ``from_parts``."""
        self._c, self._G, self._S = c, G, S
        self._m, self._method = float(m), method
        self._ws: _Workspace | None = None
        self._slot = -1
        self._stamp = 0

    # -- construction -------------------------------------------------------------------------------
    @classmethod
    def from_parts(
        cls,
        center: np.ndarray,
        generators: np.ndarray | None = None,
        covariance: np.ndarray | None = None,
        *,
        m: float = 3.0,
        method: str = "girard",
        validate: bool = True,
        **options: Any,
    ) -> "ProbZonotope":
        """Build from ``c (..., d)``, ``G (..., d, g)`` or None, ``Σ (..., d, d)`` or None (validated)."""
        if options:
            raise InputError(f"{cls.kind} set: unknown option(s) {', '.join(sorted(options))}; accepted: m, method")
        if method not in REDUCTION_METHODS:
            raise InputError(f"{cls.kind} set: expected method one of {', '.join(REDUCTION_METHODS)}, got {method!r}")
        if validate:
            if not (np.isfinite(m) and m > 0):
                raise InputError(f"{cls.kind} set: expected confidence level m > 0, got {m!r}")
            c = _as_float(f"{cls.kind} center", center, 1)
            d = c.shape[-1]
            if d < 1:
                raise InputError(f"{cls.kind} center: expected shape (..., d) with d >= 1, got shape {c.shape}")
            G = (
                np.zeros(c.shape[:-1] + (d, 0))
                if generators is None
                else _as_float(f"{cls.kind} generators", generators, 2)
            )
            if G.shape[-2] != d:
                raise InputError(f"{cls.kind} generators: expected shape (..., {d}, g), got shape {G.shape}")
            S = (
                np.zeros(c.shape[:-1] + (d, d))
                if covariance is None
                else _as_float(f"{cls.kind} covariance", covariance, 2)
            )
            if S.shape[-2:] != (d, d):
                raise InputError(f"{cls.kind} covariance: expected shape (..., {d}, {d}), got shape {S.shape}")
            check_psd(f"{cls.kind} covariance", S)
            try:
                np.broadcast_shapes(c.shape[:-1], G.shape[:-2], S.shape[:-2])
            except ValueError:
                raise InputError(
                    f"{cls.kind} set: batch shapes of center {c.shape[:-1]}, generators {G.shape[:-2]} and "
                    f"covariance {S.shape[:-2]} do not broadcast"
                ) from None
            S = 0.5 * (S + np.swapaxes(S, -1, -2))
        else:
            c = np.asarray(center, dtype=float)
            d = c.shape[-1]
            G = np.zeros(c.shape[:-1] + (d, 0)) if generators is None else np.asarray(generators, dtype=float)
            S = np.zeros(c.shape[:-1] + (d, d)) if covariance is None else np.asarray(covariance, dtype=float)
        G, S = cls._convert(G, S, float(m))
        return cls(c, G, S, m=m, method=method)

    @classmethod
    def _convert(cls, G: np.ndarray, S: np.ndarray, m: float) -> tuple[np.ndarray, np.ndarray]:
        """What this set type keeps of entering ``(G, Σ)`` (identity for probabilistic zonotopes)."""
        return G, S

    def _new(self, c: np.ndarray, G: np.ndarray, S: np.ndarray) -> "ProbZonotope":
        return type(self)(c, G, S, m=self._m, method=self._method)

    # -- data access ----------------------------------------------------------------------------------
    @property
    def generators(self) -> np.ndarray:
        """``G (..., d, g)`` (raises if this set's ping-pong buffer has been reused)."""
        if self._ws is not None and self._ws.stamps[self._slot] != self._stamp:
            raise SafeguardError(
                f"{self.kind} set is stale: its generator buffer was reused by a later map_add/reduce on the "
                "same chain; call .copy() on sets you keep"
            )
        return self._G

    @property
    def covariance(self) -> np.ndarray:
        """``Σ (..., d, d)``."""
        return self._S

    @property
    def center(self) -> np.ndarray:
        """``c (..., d)``."""
        return self._c

    @property
    def dim(self) -> int:
        return self._c.shape[-1]

    @property
    def n_generators(self) -> int:
        """Number of generator columns ``g``."""
        return self._G.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Broadcast batch shape of the centre, generators and covariance."""
        return np.broadcast_shapes(self._c.shape[:-1], self._G.shape[:-2], self._S.shape[:-2])

    @property
    def m(self) -> float:
        """Confidence level used when this type encloses entering Gaussians (``zonotope``)."""
        return self._m

    def copy(self) -> "ProbZonotope":
        """Independent copy (detached from any ping-pong workspace)."""
        return self._new(self._c.copy(), np.array(self.generators), self._S.copy())

    def __getitem__(self, index: Any) -> "ProbZonotope":
        """Select along the batch dimensions."""
        b = self.batch_shape
        d, g = self.dim, self.n_generators
        c = np.broadcast_to(self._c, b + (d,))[index]
        G = np.broadcast_to(self.generators, b + (d, g))[index]
        S = np.broadcast_to(self._S, b + (d, d))[index]
        return self._new(np.array(c), np.array(G), np.array(S))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(batch={self.batch_shape}, d={self.dim}, g={self.n_generators})"

    # -- set operations -------------------------------------------------------------------------------
    def linear_map(self, M: np.ndarray) -> "ProbZonotope":
        """``{M x}``: ``M (..., d', d)`` -> ``Z(Mc, MG, MΣMᵀ)``."""
        M = self._check_map(M)
        return self._new(
            np.einsum("...ij,...j->...i", M, self._c), M @ self.generators, M @ self._S @ np.swapaxes(M, -1, -2)
        )

    def __rmatmul__(self, M: np.ndarray) -> "ProbZonotope":
        return self.linear_map(M)

    def _check_map(self, M: Any) -> np.ndarray:
        M = np.asarray(M, dtype=float)
        if M.ndim < 2 or M.shape[-1] != self.dim:
            raise InputError(f"linear map: expected M of shape (..., d', {self.dim}), got shape {M.shape}")
        return M

    def translate(self, v: np.ndarray) -> "ProbZonotope":
        """``self + v``, ``v (..., d)``."""
        v = np.asarray(v, dtype=float)
        if v.ndim < 1 or v.shape[-1] != self.dim:
            raise InputError(f"translate: expected v of shape (..., {self.dim}), got shape {v.shape}")
        return self._new(self._c + v, self.generators, self._S)

    def minkowski_sum(self, other: "ProbabilisticSet | np.ndarray") -> "ProbZonotope":
        """``self ⊕ other``: centres add, generators concatenate, covariances add (independent Gaussians).

        ``other`` may be a set (another type is converted with this type's entry rule) or a vector
        (a translation)."""
        if not isinstance(other, ProbabilisticSet):
            return self.translate(other)
        if other.dim != self.dim:
            raise InputError(f"minkowski_sum: expected a set of dimension {self.dim}, got {other.dim}")
        if isinstance(other, ProbZonotope):
            oc, oG, oS = other._c, other.generators, other._S
            if type(other) is not type(self):
                oG, oS = self._convert(oG, oS, self._m)
        else:
            oc, oG, E = other.confidence_parts(self._m)
            oS = E @ np.swapaxes(E, -1, -2) / _radius(self._m, self.dim) ** 2
            oG, oS = self._convert(oG, oS, self._m)
        return self._new(self._c + oc, _concat_gens(self.generators, oG), self._S + oS)

    def __add__(self, other: Any) -> "ProbZonotope":
        return self.minkowski_sum(other)

    __radd__ = __add__

    def add(self, generators: np.ndarray | None = None, covariance: np.ndarray | None = None) -> "ProbZonotope":
        """``self ⊕ Z(0, generators, covariance)`` (a bounded term and/or a zero-mean Gaussian)."""
        G = self.generators
        S = self._S
        if generators is not None or covariance is not None:
            nG, nS = self._entering(generators, covariance, self.dim)
            G = _concat_gens(G, nG)
            S = S + nS
        return self._new(self._c, G, S)

    def _entering(self, generators: Any, covariance: Any, d: int) -> tuple[np.ndarray, np.ndarray]:
        nG = np.zeros((d, 0)) if generators is None else np.asarray(generators, dtype=float)
        nS = np.zeros((d, d)) if covariance is None else np.asarray(covariance, dtype=float)
        if nG.ndim < 2 or nG.shape[-2] != d:
            raise InputError(f"{self.kind}: expected new generators of shape (..., {d}, g), got shape {nG.shape}")
        if nS.ndim < 2 or nS.shape[-2:] != (d, d):
            raise InputError(f"{self.kind}: expected new covariance of shape (..., {d}, {d}), got shape {nS.shape}")
        return self._convert(nG, nS, self._m)

    def map_add(
        self, M: np.ndarray, generators: np.ndarray | None = None, covariance: np.ndarray | None = None
    ) -> "ProbZonotope":
        """Fused ``M·self ⊕ Z(0, generators, covariance)`` writing ``[M G, G_new]`` into a ping-pong buffer.

        ``M (..., d', d)``, ``generators (..., d', g_new)``, ``covariance (..., d', d')``. The result shares
        a two-buffer workspace with ``self``; see the module docstring for the validity rule."""
        M = self._check_map(M)
        G = self.generators
        dp = M.shape[-2]
        nG, nS = self._entering(generators, covariance, dp)
        c = (M @ self._c[..., None])[..., 0]
        S = M @ self._S @ np.swapaxes(M, -1, -2)
        if nS.shape[-1]:
            if S.shape == nS.shape:
                S += nS
            else:
                S = S + nS
        g, gn = G.shape[-1], nG.shape[-1]
        batch = _bshape(M.shape[:-2], G.shape[:-2], nG.shape[:-2], c.shape[:-1])
        total = g + gn
        ws, slot = self._target_buffer(batch, dp, total)
        out = ws.bufs[slot][..., :total]
        if g:
            np.matmul(M, G, out=out[..., :g])
        if gn:
            out[..., g:] = nG
        return self._wrap_ws(c, out, S, ws, slot)

    def _target_buffer(self, batch: tuple[int, ...], d: int, g: int) -> tuple[_Workspace, int]:
        ws = self._ws
        if ws is None or not ws.fits(batch, d, g):
            cap = max(2 * g, 16)
            ws = _Workspace(batch, d, cap)
            slot = 0
        else:
            slot = 1 - self._slot if self._slot >= 0 else 0
        ws.stamps[slot] += 1
        return ws, slot

    def _wrap_ws(self, c: np.ndarray, G: np.ndarray, S: np.ndarray, ws: _Workspace, slot: int) -> "ProbZonotope":
        out = self._new(c, G, S)
        out._ws, out._slot, out._stamp = ws, slot, ws.stamps[slot]
        return out

    def reduce(self, order: float, method: str | None = None) -> "ProbZonotope":
        """Sound order reduction to at most ``floor(order·d)`` generators.

        ``girard`` (default): keep the ``floor(order·d) − d`` generators with the largest
        ``|g|₁ − |g|∞`` and box the rest (``diag Σ|g_i|``). ``pca``: box the rest in the principal axes of
        their own ``Σ g gᵀ`` instead (``U diag(Σ|Uᵀg|)``, U orthogonal). Both enclose the original set."""
        method = self._method if method is None else method
        if method not in REDUCTION_METHODS:
            raise InputError(f"reduce: expected method one of {', '.join(REDUCTION_METHODS)}, got {method!r}")
        d = self.dim
        if not (np.isfinite(order) and order >= 1):
            raise InputError(f"reduce: expected order >= 1, got {order!r}")
        target = int(math.floor(order * d + 1e-9))
        G = self.generators
        g = G.shape[-1]
        if g <= target:
            return self
        keep = target - d
        batch = G.shape[:-2]
        use_ws = self._ws is not None
        if use_ws:
            ws, slot = self._target_buffer(batch, d, target)
            out = ws.bufs[slot][..., :target]
        else:
            out = np.empty(batch + (d, target))
        if method == "girard":
            _girard_into(G, keep, out)
        else:
            metric = np.sum(np.abs(G), axis=-2) - np.max(np.abs(G), axis=-2)
            idx = np.argsort(metric, axis=-1, kind="stable")
            red = idx[..., : g - keep]
            Gr = np.take_along_axis(G, red[..., None, :], axis=-1)
            if keep:
                out[..., :keep] = np.take_along_axis(G, idx[..., g - keep :][..., None, :], axis=-1)
            _, U = eigh_batch(Gr @ np.swapaxes(Gr, -1, -2))
            w = np.sum(np.abs(np.swapaxes(U, -1, -2) @ Gr), axis=-1) * (1.0 + 1e-12)
            out[..., keep:] = U * w[..., None, :]
        if use_ws:
            return self._wrap_ws(self._c, out, self._S, ws, slot)
        return self._new(self._c, out, self._S)

    def project(self, dims: Sequence[int]) -> "ProbZonotope":
        """Projection onto coordinates ``dims`` (copies)."""
        try:
            idx = np.asarray(list(dims), dtype=int)
        except (TypeError, ValueError):
            raise InputError(f"project: expected a sequence of coordinate indices, got {dims!r}") from None
        if idx.ndim != 1 or idx.size == 0 or np.any(idx < -self.dim) or np.any(idx >= self.dim):
            raise InputError(f"project: expected indices in [0, {self.dim}), got {list(dims)}")
        return self._new(self._c[..., idx], self.generators[..., idx, :], self._S[..., idx[:, None], idx])

    # -- confidence queries ---------------------------------------------------------------------------
    def radius(self, m: float) -> float:
        """``r = √χ²_d⁻¹(erf(m/√2))`` for this set's dimension."""
        return _radius(m, self.dim)

    def support(self, direction: np.ndarray, m: float) -> np.ndarray:
        """``h(l) = lᵀc + |Gᵀl|₁ + r √(lᵀΣl)`` of the level-``m`` set: ``direction (..., d) -> (...)``."""
        l = np.asarray(direction, dtype=float)
        if l.ndim < 1 or l.shape[-1] != self.dim:
            raise InputError(f"support: expected direction of shape (..., {self.dim}), got shape {l.shape}")
        r = self.radius(m)
        G = self.generators
        lin = np.einsum("...i,...i->...", l, self._c)
        gen = np.sum(np.abs(np.einsum("...i,...ig->...g", l, G)), axis=-1) if G.shape[-1] else 0.0
        q = np.einsum("...i,...ij,...j->...", l, self._S, l)
        return lin + gen + r * np.sqrt(np.clip(q, 0.0, None))

    def hull_radii(self, m: float, split: int) -> tuple[np.ndarray, np.ndarray]:
        """Radii about 0 of the m-sigma interval hulls of ``x`` and of ``x[:split] + x[split:2·split]``:
        ``(|c| + Σ_j|G_ij| + m√Σ_ii  (..., d),  |c_a + c_b| + Σ_j|G_a,ij + G_b,ij| + m√(Σ_aa + Σ_bb + Σ_ab + Σ_ba)_ii
        (..., split))`` — the same numbers as ``box`` of the set and of its image under ``[I I]``, without
        forming that image (reach's linearization-error boxes, ``ê = e + ε``)."""
        G, S, c = self.generators, self._S, self._c
        d, n = c.shape[-1], split
        rad = np.abs(G).sum(axis=-1)
        Gs = G[..., :n, :] + G[..., n : 2 * n, :]
        rad_s = np.abs(Gs, out=Gs).sum(axis=-1)
        Sf = S.reshape(S.shape[:-2] + (d * d,))
        dg = Sf[..., :: d + 1]  # diag(Σ)
        var_s = dg[..., :n] + dg[..., n : 2 * n]
        var_s += Sf[..., n : n + n * (d + 1) : d + 1]  # Σ_ab diagonal (entries (i, n+i))
        var_s += Sf[..., n * d : n * d + n * (d + 1) : d + 1]  # Σ_ba diagonal (entries (n+i, i))
        np.maximum(var_s, 0.0, out=var_s)
        var = np.maximum(dg, 0.0)
        rad += m * np.sqrt(var, out=var)
        rad_s += m * np.sqrt(var_s, out=var_s)
        if c.any():
            rad += np.abs(c)
            rad_s += np.abs(c[..., :n] + c[..., n : 2 * n])
        return rad, rad_s

    def project_into(self, dims: Sequence[int], c: np.ndarray, G: np.ndarray, S: np.ndarray, k: int) -> int:
        """Write the projection onto ``dims`` into step ``k`` of preallocated ``c (..., T, p)``,
        ``G (..., T, p, g_cap)`` (zero beyond this set's ``g`` columns) and ``S (..., T, p, p)``; returns ``g``.
        The reach loop records its sets this way instead of ``project`` + ``stack``."""
        idx = _dims_index(dims)
        Gs = self.generators
        g = Gs.shape[-1]
        c[..., k, :] = self._c[..., idx]
        if g:
            G[..., k, :, :g] = Gs[..., idx, :]
        if isinstance(idx, slice):
            S[..., k, :, :] = self._S[..., idx, idx]
        else:
            S[..., k, :, :] = self._S[..., idx[:, None], idx]
        return g

    @property
    def separable(self) -> bool:
        """True when entering parts are kept as they are (no ``_convert``): then linear maps act as
        ``(Mc, MG, MΣMᵀ)``, sums add centres / concatenate generators / add covariances and ``reduce`` touches the
        generators only, so reach may run its loop on :meth:`parts` directly."""
        return type(self)._convert.__func__ is ProbZonotope._convert.__func__

    @property
    def reduces_by_girard(self) -> bool:
        """True when ``reduce`` is exactly :func:`safeguard_core.analysis.kernels.girard` (this class's ``reduce``,
        method
        ``girard``): reach may then reduce inside its compiled loop."""
        return self._method == "girard" and type(self).reduce is ProbZonotope.reduce

    def parts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw ``(c, G, Σ)`` (not copies). With ``separable`` (this class, not the converting subclasses) the
        set is exactly these parts under linear maps and sums, so reach may run its loop on them directly."""
        return self._c, self.generators, self._S

    def like(self, c: np.ndarray, G: np.ndarray, S: np.ndarray) -> "ProbZonotope":
        """A set of this type and options from raw parts (no validation, no entry conversion)."""
        return self._new(c, G, S)

    def box(self, m: float) -> tuple[np.ndarray, np.ndarray]:
        """Per-coordinate m-sigma box: ``c ± (Σ_j|G_ij| + m √Σ_ii)`` (the paper's interval hull)."""
        half = np.sum(np.abs(self.generators), axis=-1) + m * np.sqrt(
            np.clip(np.einsum("...ii->...i", self._S), 0.0, None)
        )
        return self._c - half, self._c + half

    def relevel(self, levels: np.ndarray, m: float) -> "ProbZonotope":
        """The level-``levels`` sets as level-``m`` sets: the level only scales the ellipsoid (``r(m)² Σ``), so
        ``Σ`` is scaled by ``(r(levels) / r(m))²`` per set; centre and generators are kept."""
        if not (isinstance(levels, np.ndarray) and levels.dtype.kind == "f"):  # (the risk bound's arrays: no scan)
            raw = np.asarray(levels, dtype=object)
            if any(isinstance(v, (bool, np.bool_)) for v in raw.ravel()):
                raise InputError(f"relevel: expected confidence levels in (0, {M_MAX:g}], got a boolean")
        try:
            lv = np.asarray(levels, dtype=float)
        except (TypeError, ValueError):
            raise InputError(
                f"relevel: expected confidence levels in (0, {M_MAX:g}], got {type(levels).__name__}"
            ) from None
        # (0, M_MAX]: beyond, erf(m/√2) rounds to 1 and the radius erfc-underflows to infinity near m = 38 (an
        # infinite covariance, NaN where Σ is 0)
        if not np.all(np.isfinite(lv) & (lv > 0) & (lv <= M_MAX)):
            raise InputError(f"relevel: expected confidence levels in (0, {M_MAX:g}], got {lv.ravel()[:4].tolist()}")
        try:
            lv = np.broadcast_to(lv, self.batch_shape)
        except ValueError:
            raise InputError(
                f"relevel: expected levels broadcastable to the batch shape {self.batch_shape}, got shape {lv.shape}"
            ) from None
        scale = radii(lv, self.dim) ** 2 / self.radius(m) ** 2
        return self._new(self._c, self.generators, self._S * scale[..., None, None])

    def confidence_shape(self, m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(c, G, Q)`` with the ellipsoid ``{y : yᵀQ⁻¹y <= 1}``, ``Q = r²Σ`` (no square root needed)."""
        return self._c, self.generators, self.radius(m) ** 2 * self._S

    def confidence_parts(self, m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(c, G, E)`` with ``E = r Σ^{1/2}`` (PSD square root)."""
        return self._c, self.generators, self.radius(m) * sqrtm_psd(self._S)

    def confidence_enclosure(self, m: float) -> tuple[np.ndarray, np.ndarray]:
        """Conservative zonotope ``(c, [G, r V √w])`` of the level-``m`` set (ellipsoid boxed on its axes)."""
        w, V = eigh_batch(self._S)
        axes = V * (self.radius(m) * np.sqrt(np.clip(w, 0.0, None)))[..., None, :]
        G = self.generators
        b = np.broadcast_shapes(G.shape[:-2], axes.shape[:-2])
        return self._c, np.concatenate(
            [np.broadcast_to(G, b + G.shape[-2:]), np.broadcast_to(axes, b + axes.shape[-2:])], axis=-1
        )

    def contains(self, points: np.ndarray, m: float) -> np.ndarray:
        """Whether ``points (..., d)`` lie in the level-``m`` set (exact up to a relative ~1e-6 regularization
        of singular Σ): ``-> bool (...)``. A set with non-finite data (a diverged reach set) and a non-finite
        point contain / are contained in nothing."""
        p = np.asarray(points, dtype=float)
        if p.ndim < 1 or p.shape[-1] != self.dim:
            raise InputError(f"contains: expected points of shape (..., {self.dim}), got shape {p.shape}")
        c, G, Q = self.confidence_shape(m)
        finite = (
            np.isfinite(c).all(axis=-1)
            & np.isfinite(G).all(axis=(-2, -1))
            & np.isfinite(Q).all(axis=(-2, -1))
            & np.isfinite(p).all(axis=-1)
        )
        if finite.all():
            return self._contains(p, c, G, Q)
        with np.errstate(invalid="ignore", over="ignore"):
            return self._contains(p, c, G, Q) & finite

    def _contains(self, p: np.ndarray, c: np.ndarray, G: np.ndarray, Q: np.ndarray) -> np.ndarray:
        y = p - c
        d = self.dim
        if d == 1:
            half = np.sum(np.abs(G[..., 0, :]), axis=-1) + np.sqrt(np.clip(Q[..., 0, 0], 0.0, None))
            return np.abs(y[..., 0]) <= half * (1 + 1e-12) + 1e-300
        W = whitening(Q, G, c)
        yw = np.einsum("...ij,...j->...i", W, y)
        WG = W @ G
        # Points grouped by the set they are tested against: every set's polygon / matrix is built once, not
        # once per point (validate tests (rollouts, T) points against T sets).
        yg, restore = _group_by_set(yw, WG.shape[:-2])
        Ag = WG.reshape((yg.shape[0],) + WG.shape[-2:])  # (S, d, g): the set axes, in order
        if d == 2:
            verts, edges = minkowski_polygon_2d(np.zeros((yg.shape[0], 1, 2)), Ag)
            inside = np.empty(yg.shape[:2], dtype=bool)
            for i in range(yg.shape[0]):  # one set's points against its polygon (bounded memory)
                d2, _ = point_polygon_sqdist(yg[i], verts[i], edges[i], closest=False)
                inside[i] = d2 <= 1.0 + WHITENED_SLACK
            return restore(inside)
        return restore(_contains_general(yg, Ag))

    # -- batching -------------------------------------------------------------------------------------
    @classmethod
    def stack(cls, sets: Sequence["ProbabilisticSet"]) -> "ProbZonotope":
        """Stack equal-batch sets along a new trailing batch axis (time), zero-padding generators."""
        sets = list(sets)
        if not sets:
            raise InputError("stack: expected at least one set, got none")
        if not all(isinstance(s, ProbZonotope) for s in sets):
            raise InputError(f"stack: expected {cls.__name__} sets, got {sorted({type(s).__name__ for s in sets})}")
        d = sets[0].dim
        if any(s.dim != d for s in sets):
            raise InputError(f"stack: expected sets of one dimension, got {sorted({s.dim for s in sets})}")
        try:
            b = np.broadcast_shapes(*[s.batch_shape for s in sets])
        except ValueError:
            raise InputError(f"stack: batch shapes {[s.batch_shape for s in sets]} do not broadcast") from None
        g = max(s.n_generators for s in sets)
        T = len(sets)
        c = np.empty(b + (T, d))
        G = np.zeros(b + (T, d, g))
        S = np.empty(b + (T, d, d))
        for k, s in enumerate(sets):  # loop over time steps only when assembling, not in the check
            c[..., k, :] = s._c
            G[..., k, :, : s.n_generators] = s.generators
            S[..., k, :, :] = s._S
        first = sets[0]
        return type(first)(c, G, S, m=first._m, method=first._method)


def _dims_index(dims: Sequence[int]) -> "slice | np.ndarray":
    """A contiguous ascending run of non-negative indices as a slice (views), otherwise an index array."""
    dims = list(dims)
    if (
        dims
        and all(isinstance(i, (int, np.integer)) and i >= 0 for i in dims)
        and dims == list(range(dims[0], dims[0] + len(dims)))
    ):
        return slice(int(dims[0]), int(dims[0]) + len(dims))
    return np.asarray(dims, dtype=int)


def _bshape(*shapes: tuple[int, ...]) -> tuple[int, ...]:
    """``np.broadcast_shapes`` with a fast path for equal shapes (the common case in hot loops)."""
    first = shapes[0]
    if all(s == first for s in shapes):
        return first
    return np.broadcast_shapes(*shapes)


def _concat_gens(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    if not B.shape[-1]:
        return A
    if not A.shape[-1]:
        return B
    b = np.broadcast_shapes(A.shape[:-2], B.shape[:-2])
    return np.concatenate([np.broadcast_to(A, b + A.shape[-2:]), np.broadcast_to(B, b + B.shape[-2:])], axis=-1)


def _group_by_set(y: np.ndarray, set_batch: tuple[int, ...]):
    """Points ``y (..., d)`` tested against sets of batch shape ``set_batch`` as ``(S, P, d)``: ``S`` sets, each
    with the same ``P`` points (the broadcast axes the sets do not have), and ``restore(r (S, P))`` giving
    ``r`` back in the broadcast batch shape."""
    full = np.broadcast_shapes(y.shape[:-1], set_batch)
    k = len(full)
    sbf = (1,) * (k - len(set_batch)) + tuple(set_batch)
    set_axes = [i for i in range(k) if sbf[i] != 1]
    point_axes = [i for i in range(k) if sbf[i] == 1]
    perm = set_axes + point_axes
    S = math.prod(full[i] for i in set_axes)
    P = math.prod(full[i] for i in point_axes)
    yg = np.broadcast_to(y, full + y.shape[-1:]).transpose(perm + [k]).reshape(S, P, y.shape[-1])

    def restore(r: np.ndarray) -> np.ndarray:
        return r.reshape([full[i] for i in perm]).transpose(np.argsort(perm))

    return yg, restore


def _apg_box_ls(
    y: np.ndarray,
    A: np.ndarray,
    beta: np.ndarray,
    z: np.ndarray,
    tk: float,
    its: range,
    check: Callable[[int], bool],
    inside: np.ndarray,
    outside: np.ndarray,
):
    """Accelerated projected gradient on ``min_{|β|∞<=1} ½|y − Aβ|²`` for points ``y (S, P, d)`` against
    ``A (S, d, g)``, with the primal (inside) and dual (separating direction) certificates updated in place at
    the iterations where ``check(it)``. Returns the iterate ``(beta, z, tk)`` to continue from."""
    At = np.swapaxes(A, -1, -2)
    L = eigvalsh_batch(A @ At)[..., -1]
    step = (1.0 / np.where(L > 0, L, 1.0))[:, None, None]
    for it in its:
        new = np.clip(z + step * ((y - z @ At) @ A), -1.0, 1.0)  # ∇½|y − Aβ|² = −Aᵀ(y − Aβ)
        tn = 0.5 * (1 + math.sqrt(1 + 4 * tk * tk))
        z = new + ((tk - 1) / tn) * (new - beta)
        beta, tk = new, tn
        if check(it):
            r = y - beta @ At
            inside |= np.sum(r * r, axis=-1) <= 1.0 + WHITENED_SLACK
            nr = np.linalg.norm(r, axis=-1)
            kdir = r / np.where(nr > 0, nr, 1.0)[..., None]
            h = np.sum(np.abs(kdir @ A), axis=-1) + 1.0
            outside |= (np.sum(kdir * y, axis=-1) > h * (1 + 1e-12)) & (nr > 0)
            if np.all(inside | outside):
                break
    return beta, z, tk


def _contains_general(y: np.ndarray, A: np.ndarray, iters: int = 400, grouped_iters: int = 10) -> np.ndarray:
    """Whether ``min_{|β|∞<=1} |y − Aβ|₂ <= 1`` for points ``y (S, P, d)`` against their set's ``A (S, d, g)``.

    The first ``grouped_iters`` iterations of ``_apg_box_ls`` run on every point with one matrix product
    per set; most points are decided by then. The rest continue on their own (each its own ``(1, d)`` problem),
    and points still undecided after ``iters`` iterations (within the solver tolerance of the boundary) go to
    scipy's BVLS. -> ``bool (S, P)``."""
    S, P = y.shape[:2]
    g = A.shape[-1]
    if g == 0:
        return np.sum(y * y, axis=-1) <= 1.0
    finite = np.isfinite(A).all(axis=(-2, -1))[:, None] & np.isfinite(y).all(axis=-1)
    if not finite.all():  # non-finite set data (overflowed bounds) or points: not contained (nothing is certified)
        out = np.zeros((S, P), dtype=bool)
        sets = np.flatnonzero(finite.any(axis=1))
        if sets.size:
            y_ok = np.where(finite[sets, :, None], y[sets], 0.0)
            out[sets] = _contains_general(y_ok, A[sets], iters, grouped_iters) & finite[sets]
        return out
    inside = np.zeros((S, P), dtype=bool)
    outside = np.zeros((S, P), dtype=bool)
    first = min(iters, grouped_iters)
    beta, z, tk = _apg_box_ls(
        y,
        A,
        np.zeros((S, P, g)),
        np.zeros((S, P, g)),
        1.0,
        range(first),
        lambda it: it in (first // 2 - 1, first - 1),
        inside,
        outside,
    )
    out = inside.copy()
    si, pi = np.nonzero(~(inside | outside))
    if si.size == 0:
        return out
    yu, Au = y[si, pi][:, None, :], A[si]  # the undecided points, one problem each
    ins = np.zeros((si.size, 1), dtype=bool)
    outs = np.zeros((si.size, 1), dtype=bool)
    _apg_box_ls(
        yu,
        Au,
        beta[si, pi][:, None, :],
        z[si, pi][:, None, :],
        tk,
        range(first, iters),
        lambda it: it % 20 == 19 or it == iters - 1,
        ins,
        outs,
    )
    out[si, pi] = ins[:, 0]
    undecided = np.flatnonzero(~(ins | outs)[:, 0])
    if undecided.size:
        from scipy.optimize import lsq_linear

        for u in undecided:  # rare: points within the solver tolerance of the boundary
            sol = lsq_linear(Au[u], yu[u, 0], bounds=(-1.0, 1.0), method="bvls", tol=1e-13)
            out[si[u], pi[u]] = float(np.sum((yu[u, 0] - Au[u] @ sol.x) ** 2)) <= 1.0 + WHITENED_SLACK
    return out


class Zonotope(ProbZonotope):
    """Bounded-only zonotope: an entering Gaussian is enclosed at level m by ``r_d Σ^{1/2}`` generators."""

    kind: ClassVar[str] = "zonotope"
    sound_for_bounded: ClassVar[bool] = True
    keeps_covariance: ClassVar[bool] = False
    __slots__ = ()

    @property
    def max_level(self) -> float:
        """Entering Gaussians were enclosed at level ``m``: the set covers ``erf(m/√2)`` of them and no more at a
        higher level (its confidence set does not depend on the level)."""
        return self._m

    @classmethod
    def _convert(cls, G: np.ndarray, S: np.ndarray, m: float) -> tuple[np.ndarray, np.ndarray]:
        d = S.shape[-1]
        zero = np.zeros(S.shape)
        if not np.any(S):
            return G, zero
        E = _radius(m, d) * sqrtm_psd(S)
        return _concat_gens(G, E), zero


class Gaussian(ProbZonotope):
    """Gaussian only: a generator ``g`` (β uniform on [−1, 1]) becomes covariance ``g gᵀ/3`` — unsound
    against a worst-case bias by design."""

    kind: ClassVar[str] = "gaussian"
    sound_for_bounded: ClassVar[bool] = False
    keeps_generators: ClassVar[bool] = False
    __slots__ = ()

    @classmethod
    def _convert(cls, G: np.ndarray, S: np.ndarray, m: float) -> tuple[np.ndarray, np.ndarray]:
        if not G.shape[-1]:
            return G, S
        return G[..., :0], S + (G @ np.swapaxes(G, -1, -2)) / 3.0


# ---------------------------------------------------------------------------------------------------
# factories (registered)
# ---------------------------------------------------------------------------------------------------
MAX_ORDER = 1000


class _SetTypeBase(SetType):
    set_class: type[ProbZonotope] = ProbZonotope

    def __init__(self, order: float = 10.0, method: str = "girard") -> None:
        """``order``: generators kept per dimension by reduction; ``method``: ``girard`` or ``pca``."""
        # reach keeps order·2n generators of the joint set: below 2 it refuses, far above it only costs memory
        if not is_number(order) or not (2 <= float(order) <= MAX_ORDER):
            raise InputError(f"order: expected a number in [2, {MAX_ORDER}], got {order!r}")
        order = float(order)
        if method not in REDUCTION_METHODS:
            raise InputError(f"method: expected one of {', '.join(REDUCTION_METHODS)}, got {method!r}")
        self.order = order
        self.method = method

    def wrap(
        self,
        center: np.ndarray,
        generators: np.ndarray | None = None,
        covariance: np.ndarray | None = None,
        m: float = 3.0,
    ) -> ProbZonotope:
        """Build a (validated) set of this type from probabilistic-zonotope data."""
        return self.set_class.from_parts(center, generators, covariance, m=m, method=self.method)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(order={self.order}, method={self.method!r})"


class ProbZonotopeType(_SetTypeBase):
    """Factory of ``probzonotope`` sets (the reference)."""

    set_class = ProbZonotope


class ZonotopeType(_SetTypeBase):
    """Factory of bounded ``zonotope`` sets (Gaussians enclosed at level m on entry)."""

    set_class = Zonotope


class GaussianType(_SetTypeBase):
    """Factory of covariance-only ``gaussian`` sets (unsound against worst-case bias, by design)."""

    set_class = Gaussian


@hookimpl
def safeguard_register_set_types(register) -> None:
    """Register ``probzonotope``, ``zonotope`` and ``gaussian``."""
    register("probzonotope", ProbZonotopeType)
    register("zonotope", ZonotopeType)
    register("gaussian", GaussianType)
