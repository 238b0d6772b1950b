"""Probabilistic ellipsoids: ``c ⊕ Ell(Q_1) ⊕ … ⊕ Ell(Q_k) ⊕ N(0, Σ)``, a set type that is not a zonotope.

A set holds a centre ``c (..., d)``, the shape matrices ``Q (..., k, d, d)`` of ``k`` *bounded* ellipsoids
``Ell(Q) = {y : yᵀQ⁻¹y <= 1}`` (worst cases: bias bounds, linearization remainders) and a covariance
``Σ (..., d, d)`` (the Gaussian part). Its level-``m`` set is ``c ⊕ Σ_j Ell(Q_j) ⊕ Ell(r² Σ)``,
``r = √χ²_d⁻¹(erf(m/√2))``. What is exact and what is bounded:

- ``linear_map``, ``minkowski_sum``, ``translate``, ``project``: exact (``M Ell(Q) = Ell(M Q Mᵀ)``; sums keep
  every ellipsoid as its own part — the checkers test the sum exactly, ``confidence_shapes`` hands it over).
- ``from_parts`` (zonotope generators entering, e.g. the sensor bias bound): ``Z(0, G) ⊆ Ell(Q)`` with the weighted
  Cauchy–Schwarz bound ``Q = (Σ_i |g_i|) Σ_i g_i g_iᵀ / |g_i|`` (``(Σ_i |lᵀg_i|)² <= Σ_i |g_i| · Σ_i (lᵀg_i)²/|g_i|``),
  sound, touching ``Z`` where the generators are aligned; up to ``√g`` larger than ``Z`` across them.
- ``reduce(order)``: keeps at most ``order`` ellipsoids (``n_generators = k·d``, the interface's "at most
  ``order·d`` generators"): the ``order − 1`` largest kept, the rest folded into their trace-minimal outer
  ellipsoid (:func:`safeguard_core.contract.kinds.outer_ellipsoid`), sound.
- ``contains``: exact up to the convergence of a fixed-point iteration on the outer ellipsoids' weights (a point
  is outside when one outer ellipsoid excludes it — a proof — and inside when a decomposition into the parts is
  found — a proof; both to a relative ``CONTAINS_TOL`` = 1e-6 of the set's scale, and the rare points still undecided
  after the iterations are judged by the outer ellipsoid reached).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Sequence

import numpy as np
from safeguard_core.contract.checks import check_covariance, is_number
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import M_MAX, ConfidenceShapes, ProbabilisticSet, SetType, outer_ellipsoid, sqrt_psd
from scipy.special import chdtri, erfc

#: Iterations of :meth:`ProbEllipsoid.contains`' weight update (it stops as soon as every point is decided).
CONTAINS_ITERATIONS = 200
#: Relative tolerance of ``contains`` on the boundary (a scale of the set about its centre): as the probabilistic
#: zonotope's ~1e-6 regularization of singular Σ, it absorbs the round-off of flat parts, whose eigenvalues near
#: 1e-16 of the largest are noise.
CONTAINS_TOL = 1e-6


def chi2_radius(m: float, d: int) -> float:
    """``√χ²_d⁻¹(erf(m/√2))``, computed from the tail ``erfc(m/√2)`` (accurate where erf rounds to 1)."""
    return float(np.sqrt(chdtri(d, erfc(m / math.sqrt(2.0)))))


def cauchy_schwarz_shape(G: np.ndarray) -> np.ndarray:
    """Shape matrix ``Q (..., d, d)`` of an ellipsoid holding the zonotope ``Z(0, G)``, ``G (..., d, g)``:
    ``Q = (Σ_i |g_i|) Σ_i g_i g_iᵀ / |g_i|`` (zero columns skipped). Sound: for every ``l``,
    ``h_Z(l)² = (Σ_i |lᵀg_i|)² <= (Σ_i |g_i|)(Σ_i (lᵀg_i)²/|g_i|) = lᵀQl`` (Cauchy–Schwarz with weights ``|g_i|``)."""
    norms = np.linalg.norm(G, axis=-2)  # (..., g)
    inv = np.divide(1.0, norms, out=np.zeros_like(norms), where=norms > 0)
    return np.sum(norms, axis=-1)[..., None, None] * ((G * inv[..., None, :]) @ np.swapaxes(G, -1, -2))


def _as_float(name: str, value: Any, min_ndim: int) -> np.ndarray:
    if np.asarray(value).dtype.kind == "b":
        raise InputError(f"{name}: expected an array of numbers, got booleans")
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected an array of numbers, got {type(value).__name__}") from None
    if a.ndim < min_ndim:
        raise InputError(f"{name}: expected at least {min_ndim} dimension(s), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: expected finite numbers, got NaN or infinity")
    return a


def _level(what: str, m: Any) -> float:
    if isinstance(m, (bool, np.bool_)) or not is_number(m) or not (math.isfinite(float(m)) and 0 < float(m) <= M_MAX):
        raise InputError(f"{what}: expected a confidence level m in (0, {M_MAX:g}], got {m!r}")
    return float(m)


def _argument(what: str, value: Any, d: int, batch: tuple[int, ...], tail: int = 1) -> np.ndarray:
    """``value`` as a float array whose last axis has length ``d`` and whose batch dims broadcast with ``batch``."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected an array of numbers, got {type(value).__name__}") from None
    if a.ndim < tail or a.shape[-1] != d:
        want = "(..., d', " + str(d) + ")" if tail == 2 else f"(..., {d})"
        raise InputError(f"{what}: expected shape {want}, got shape {a.shape}")
    try:
        np.broadcast_shapes(a.shape[: a.ndim - tail], batch)
    except ValueError:
        raise InputError(f"{what}: batch shape {a.shape[: a.ndim - tail]} does not broadcast with {batch}") from None
    return a


class ProbEllipsoid(ProbabilisticSet):
    """Batch of probabilistic ellipsoids ``c ⊕ Σ_j Ell(Q_j) ⊕ N(0, Σ)``: ``c (..., d)``, ``Q (..., k, d, d)``,
    ``Σ (..., d, d)``. Immutable values (operations return new sets)."""

    kind: ClassVar[str] = "probellipsoid"
    sound_for_bounded: ClassVar[bool] = True  # the level-m set holds every bounded point ⊕ the Gaussian part
    keeps_generators: ClassVar[bool] = False  # entering generators become a bounded ellipsoid
    keeps_covariance: ClassVar[bool] = True
    __slots__ = ("_c", "_Q", "_S")

    def __init__(self, c: np.ndarray, Q: np.ndarray, S: np.ndarray) -> None:
        """Internal constructor (no validation); use ``from_parts``."""
        self._c, self._Q, self._S = c, Q, S

    # -- construction -------------------------------------------------------------------------------
    @classmethod
    def from_parts(
        cls,
        center: np.ndarray,
        generators: np.ndarray | None = None,
        covariance: np.ndarray | None = None,
        *,
        m: float = 3.0,
        validate: bool = True,
        **options: Any,
    ) -> "ProbEllipsoid":
        """Build from ``c (..., d)``, ``G (..., d, g)`` or None (enclosed in one bounded ellipsoid by
        :func:`cauchy_schwarz_shape`) and ``Σ (..., d, d)`` or None (validated: shapes, finiteness, PSD)."""
        if options:
            raise InputError(f"probellipsoid set: unknown option(s) {', '.join(sorted(options))}; accepted: m")
        if validate:
            _level("probellipsoid set", m)
        c = _as_float("probellipsoid center", center, 1) if validate else np.asarray(center, dtype=float)
        d = c.shape[-1]
        if d < 1:
            raise InputError(f"probellipsoid center: expected shape (..., d) with d >= 1, got shape {c.shape}")
        if generators is None:
            G = np.zeros(c.shape[:-1] + (d, 0))
        else:
            G = _as_float("probellipsoid generators", generators, 2) if validate else np.asarray(generators, float)
            if G.shape[-2] != d:
                raise InputError(f"probellipsoid generators: expected shape (..., {d}, g), got shape {G.shape}")
        if covariance is None:
            S = np.zeros(c.shape[:-1] + (d, d))
        else:
            S = _as_float("probellipsoid covariance", covariance, 2) if validate else np.asarray(covariance, float)
            if S.shape[-2:] != (d, d):
                raise InputError(f"probellipsoid covariance: expected shape (..., {d}, {d}), got shape {S.shape}")
            if validate:
                check_covariance("probellipsoid covariance", S)
            S = 0.5 * (S + np.swapaxes(S, -1, -2))
        try:
            batch = np.broadcast_shapes(c.shape[:-1], G.shape[:-2], S.shape[:-2])
        except ValueError:
            raise InputError(
                f"probellipsoid set: batch shapes of center {c.shape[:-1]}, generators {G.shape[:-2]} and "
                f"covariance {S.shape[:-2]} do not broadcast"
            ) from None
        if G.shape[-1] and np.any(G != 0):
            with np.errstate(over="ignore", invalid="ignore"):
                Q = cauchy_schwarz_shape(G)[..., None, :, :]
            if validate and not np.all(np.isfinite(Q)):
                raise InputError(
                    "probellipsoid generators: expected generators whose ellipsoid bound is finite, got "
                    f"generators of magnitude up to {float(np.max(np.abs(G))):g} (the bound overflows)"
                )
        else:
            Q = np.zeros(G.shape[:-2] + (0, d, d))
        c = np.broadcast_to(c, batch + (d,))
        return cls(c, np.broadcast_to(Q, batch + Q.shape[-3:]), np.broadcast_to(S, batch + (d, d)))

    # -- the data -------------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return int(self._c.shape[-1])

    @property
    def center(self) -> np.ndarray:
        return self._c

    @property
    def shapes(self) -> np.ndarray:
        """Shape matrices ``Q (..., k, d, d)`` of the bounded ellipsoids."""
        return self._Q

    @property
    def covariance(self) -> np.ndarray:
        """``Σ (..., d, d)`` of the Gaussian part."""
        return self._S

    @property
    def n_generators(self) -> int:
        """``k·d``: each bounded ellipsoid counts as ``d`` generators (its factor's columns), so reach's reduction
        limit (``order·d`` generators) keeps at most ``order`` ellipsoids."""
        return int(self._Q.shape[-3] * self.dim)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self._c.shape[:-1])

    def __getitem__(self, index: Any) -> "ProbEllipsoid":
        """Index the batch dims (``sets[0]``, ``sets[:, 3]``)."""
        idx = index if isinstance(index, tuple) else (index,)
        if any(i is Ellipsis for i in idx) or len(idx) > len(self.batch_shape):
            raise InputError(f"probellipsoid: expected at most {len(self.batch_shape)} batch indices, got {index!r}")
        try:
            return type(self)(self._c[idx], self._Q[idx], self._S[idx])
        except (IndexError, TypeError) as exc:
            raise InputError(
                f"probellipsoid: bad batch index {index!r} for batch shape {self.batch_shape}: {exc}"
            ) from None

    def __repr__(self) -> str:
        return f"ProbEllipsoid(batch={self.batch_shape}, d={self.dim}, ellipsoids={self._Q.shape[-3]})"

    # -- exact operations -----------------------------------------------------------------------------
    def _matrix(self, M: Any) -> np.ndarray:
        return _argument("linear_map", M, self.dim, self.batch_shape, tail=2)

    def linear_map(self, M: np.ndarray) -> "ProbEllipsoid":
        """``{M x}``: ``c → Mc``, ``Q_j → M Q_j Mᵀ``, ``Σ → M Σ Mᵀ`` (exact)."""
        M = self._matrix(M)
        Mt = np.swapaxes(M, -1, -2)
        c = np.einsum("...ij,...j->...i", M, self._c)
        Q = M[..., None, :, :] @ self._Q @ Mt[..., None, :, :]
        return type(self)(c, Q, M @ self._S @ Mt)

    def minkowski_sum(self, other: ProbabilisticSet) -> "ProbEllipsoid":
        """``self ⊕ other`` (exact: the bounded ellipsoids of both are kept as parts, covariances add)."""
        if not isinstance(other, ProbEllipsoid):
            raise InputError(f"minkowski_sum: expected a ProbEllipsoid, got {type(other).__name__}")
        if other.dim != self.dim:
            raise InputError(f"minkowski_sum: expected a set of dimension {self.dim}, got {other.dim}")
        try:
            b = np.broadcast_shapes(self.batch_shape, other.batch_shape)
        except ValueError:
            raise InputError(
                f"minkowski_sum: batch shapes {self.batch_shape} and {other.batch_shape} do not broadcast"
            ) from None
        d = self.dim
        Q = np.concatenate(
            [np.broadcast_to(self._Q, b + self._Q.shape[-3:]), np.broadcast_to(other._Q, b + other._Q.shape[-3:])],
            axis=-3,
        )
        return type(self)(np.broadcast_to(self._c + other._c, b + (d,)), Q, self._S + other._S)

    def map_add(
        self, M: np.ndarray, generators: np.ndarray | None = None, covariance: np.ndarray | None = None
    ) -> "ProbEllipsoid":
        """``M·self ⊕ Z(0, generators, covariance)``: the entering generators become one more bounded ellipsoid
        (:func:`cauchy_schwarz_shape`), the covariance adds. Reach's hot loop: no validation, so a diverged
        candidate's non-finite data stay in its own batch entry (such sets contain nothing and are never safe)."""
        out = self.linear_map(M)
        if generators is None and covariance is None:
            return out
        zero = np.zeros(out.center.shape)
        return out.minkowski_sum(type(self).from_parts(zero, generators, covariance, validate=False))

    def translate(self, v: np.ndarray) -> "ProbEllipsoid":
        v = _argument("translate", v, self.dim, self.batch_shape)
        c = self._c + v
        b = c.shape[:-1]
        return type(self)(
            c, np.broadcast_to(self._Q, b + self._Q.shape[-3:]), np.broadcast_to(self._S, b + self._S.shape[-2:])
        )

    def interval_sets(self, chord: np.ndarray) -> "ProbEllipsoid":
        """Time-interval enclosures ``(..., N)`` of these sets ``(..., N+1)`` (time last) grown by ``chord (..., N)``
        (the optional method ``safeguard_core.analysis.intervals.interval_sets`` asks for): centre
        ``½(c_k + c_{k+1})``, the segment ``[−d, d]`` (``d = ½(c_k − c_{k+1})``) as the degenerate ellipsoid of shape
        ``d dᵀ``, each bounded ellipsoid pair covered by one shape ``⪰`` both, the chord ball ``δ² I``, and a
        covariance ``⪰`` both Gaussians (``covering_covariance``): a convex set holding both step sets, so their
        hull."""
        from safeguard_core.analysis.intervals import covering_covariance

        c, Q, S = self._c, self._Q, self._S
        T, d = c.shape[-2], c.shape[-1]
        Q = np.broadcast_to(Q, c.shape[:-1] + Q.shape[-3:])
        S = np.broadcast_to(S, c.shape[:-1] + (d, d))
        gap = 0.5 * (c[..., :-1, :] - c[..., 1:, :])
        extra = [gap[..., None, :, None] * gap[..., None, None, :]]  # (..., N, 1, d, d)
        delta = np.asarray(chord, dtype=float)
        if delta.shape != c.shape[:-2] + (T - 1,):
            raise InputError(
                f"interval_sets: expected chord deviations of shape {c.shape[:-2] + (T - 1,)}, got {delta.shape}"
            )
        extra.append((delta**2)[..., None, None, None] * np.eye(d))
        covered = covering_covariance(Q[..., :-1, :, :, :], Q[..., 1:, :, :, :]) if Q.shape[-3] else Q[..., 1:, :, :, :]
        Qi = np.concatenate([covered] + extra, axis=-3)
        return type(self)(
            0.5 * (c[..., :-1, :] + c[..., 1:, :]), Qi, covering_covariance(S[..., :-1, :, :], S[..., 1:, :, :])
        )

    def project(self, dims: Sequence[int]) -> "ProbEllipsoid":
        """The coordinates ``dims`` (exact: rows and columns of every shape matrix and of ``Σ``)."""
        try:
            idx = np.asarray(list(dims))
        except TypeError:
            raise InputError(f"project: expected a list of coordinate indices, got {dims!r}") from None
        if idx.dtype.kind not in "iu" or idx.ndim != 1 or idx.size == 0 or np.any((idx < 0) | (idx >= self.dim)):
            raise InputError(f"project: expected integer indices in [0, {self.dim}), got {list(dims)}")
        return type(self)(self._c[..., idx], self._Q[..., idx[:, None], idx], self._S[..., idx[:, None], idx])

    # -- bounded enclosure ----------------------------------------------------------------------------
    def reduce(self, order: float) -> "ProbEllipsoid":
        """At most ``max(1, floor(order))`` bounded ellipsoids: the largest (by trace) kept, the rest folded into
        their trace-minimal outer ellipsoid. Sound; unchanged when already small enough."""
        if isinstance(order, (bool, np.bool_)) or not is_number(order) or not (1 <= float(order) < math.inf):
            raise InputError(f"reduce: expected a finite order >= 1, got {order!r}")
        keep = max(1, int(math.floor(float(order) + 1e-9)))
        k = self._Q.shape[-3]
        if k <= keep:
            return self
        size = np.einsum("...kii->...k", self._Q)
        order_idx = np.argsort(-size, axis=-1)  # largest first, per set
        Q = np.take_along_axis(self._Q, order_idx[..., None, None], axis=-3)
        folded = outer_ellipsoid(Q[..., keep - 1 :, :, :])
        return type(self)(self._c, np.concatenate([Q[..., : keep - 1, :, :], folded[..., None, :, :]], -3), self._S)

    # -- confidence queries ---------------------------------------------------------------------------
    def radius(self, m: float) -> float:
        """``√χ²_d⁻¹(erf(m/√2))`` for this set's dimension (``m`` checked)."""
        return chi2_radius(_level("probellipsoid", m), self.dim)

    def confidence_shapes(self, m: float) -> ConfidenceShapes:
        """``c``, no generators, the bounded ellipsoids' factors ``Q_j^{1/2}`` and the Gaussian ``E = r Σ^{1/2}``."""
        d = self.dim
        return ConfidenceShapes(
            self._c, np.zeros(self.batch_shape + (d, 0)), sqrt_psd(self._Q), self.radius(m) * sqrt_psd(self._S)
        )

    def support(self, direction: np.ndarray, m: float) -> np.ndarray:
        """``h(l) = lᵀc + Σ_j √(lᵀQ_j l) + r √(lᵀΣl)`` (the support of a sum is the sum of supports)."""
        l = _argument("support", direction, self.dim, self.batch_shape)
        bounded = np.sqrt(np.clip(np.einsum("...i,...kij,...j->...k", l, self._Q, l), 0.0, None)).sum(-1)
        gauss = np.sqrt(np.clip(np.einsum("...i,...ij,...j->...", l, self._S, l), 0.0, None))
        return np.einsum("...i,...i->...", l, self._c) + bounded + self.radius(m) * gauss

    def box(self, m: float) -> tuple[np.ndarray, np.ndarray]:
        """Per-coordinate box ``c ± (Σ_j √Q_j,ii + m √Σ_ii)``: the bounded part exactly, the Gaussian part at m
        sigma per coordinate (the paper's interval hull, as the probabilistic zonotope's ``box``)."""
        m = _level("box", m)
        half = np.sqrt(np.clip(np.einsum("...kii->...ki", self._Q), 0.0, None)).sum(-2)
        half = half + m * np.sqrt(np.clip(np.einsum("...ii->...i", self._S), 0.0, None))
        return self._c - half, self._c + half

    def relevel(self, levels: np.ndarray, m: float) -> "ProbEllipsoid":
        """The level-``levels`` sets as level-``m`` sets: ``Σ`` scaled by ``(r(levels) / r(m))²``."""
        m = _level("relevel", m)
        try:
            lv = np.asarray(levels, dtype=float)
        except (TypeError, ValueError):
            raise InputError(
                f"relevel: expected confidence levels in (0, {M_MAX:g}], got {type(levels).__name__}"
            ) from None
        if not np.all(np.isfinite(lv) & (lv > 0) & (lv <= M_MAX)):
            raise InputError(f"relevel: expected confidence levels in (0, {M_MAX:g}], got {lv.ravel()[:4].tolist()}")
        try:
            lv = np.broadcast_to(lv, self.batch_shape)
        except ValueError:
            raise InputError(
                f"relevel: expected levels broadcastable to the batch shape {self.batch_shape}, got shape {lv.shape}"
            ) from None
        r = np.sqrt(chdtri(self.dim, erfc(lv / math.sqrt(2.0))))
        scale = (r / self.radius(m)) ** 2
        return type(self)(self._c, self._Q, self._S * scale[..., None, None])

    def contains(self, points: np.ndarray, m: float) -> np.ndarray:
        """Whether ``points (..., d)`` lie in the level-``m`` set ``c ⊕ Σ_j Ell(A_j)`` (``A`` the bounded shapes
        and ``r²Σ``). For weights ``w`` on the simplex, ``Q_w = Σ_j A_j / w_j`` holds the sum, so
        ``yᵀQ_w⁻¹y > 1`` proves ``y = p − c`` outside; ``y_j = A_j Q_w⁻¹ y / w_j`` sum to ``y``, so
        ``max_j √(y_jᵀA_j⁻¹y_j) <= 1`` proves it inside. The update ``w_j ∝ √(lᵀA_j l)``, ``l = Q_w⁻¹y`` (the
        best weights for the direction ``l``) drives both tests to the same number; the points it leaves open after
        ``CONTAINS_ITERATIONS`` (slow near the boundary of ill-conditioned sums) are decided by the concave program
        of ``_separated``. Both answers to a relative ``CONTAINS_TOL``. Non-finite points or sets: False."""
        p = _argument("contains", points, self.dim, self.batch_shape)
        d = self.dim
        batch = np.broadcast_shapes(p.shape[:-1], self.batch_shape)
        A = np.concatenate([self._Q, (self.radius(m) ** 2 * self._S)[..., None, :, :]], axis=-3)
        y = np.broadcast_to(p - self._c, batch + (d,)).reshape(-1, d)
        A = np.broadcast_to(A, batch + A.shape[-3:]).reshape((-1,) + A.shape[-3:])
        finite = np.isfinite(y).all(-1) & np.isfinite(A).all(axis=(-3, -2, -1))
        inside = np.zeros(y.shape[0], dtype=bool)
        todo = np.flatnonzero(finite)
        y, A = y[todo], A[todo]
        scale = np.einsum("nkii->n", A)
        zero = scale <= 0
        inside[todo[zero]] = np.all(y[zero] == 0, axis=-1)
        todo, y, A = todo[~zero], y[~zero], A[~zero]
        w = outer_weights(A)
        l = y.copy()
        for _ in range(CONTAINS_ITERATIONS):
            if not todo.size:
                break
            inv = np.divide(1.0, w, out=np.zeros_like(w), where=w > 0)
            Qw = np.einsum("nk,nkij->nij", inv, A)
            l = _solve_psd(Qw, y)
            out = np.einsum("ni,ni->n", y, l) > (1.0 + CONTAINS_TOL) ** 2
            a = np.sqrt(np.clip(np.einsum("ni,nkij,nj->nk", l, A, l), 0.0, None))
            parts = np.where(w > 0, a / np.maximum(w, 1e-300), 0.0)
            # the parts y_j = A_j l / w_j sum to Q_w l: a proof of "inside" only where that is y
            residual = np.linalg.norm(np.einsum("nij,nj->ni", Qw, l) - y, axis=-1)
            # (to 1e-7 of the set's size Σ_j √tr A_j: within CONTAINS_TOL of a point of the set)
            exact = residual <= 1e-7 * np.sqrt(np.clip(np.einsum("nkii->nk", A), 0.0, None)).sum(-1)
            isin = (np.max(parts, axis=-1) <= 1.0 + CONTAINS_TOL) & exact
            decided = out | isin
            inside[todo[isin & ~out]] = True
            keep = ~decided
            todo, y, A, l = todo[keep], y[keep], A[keep], l[keep]
            total = np.sum(a[keep], axis=-1, keepdims=True)
            w = np.where(total > 0, a[keep] / np.where(total > 0, total, 1.0), w[keep])
            # a part of non-zero size keeps a weight >= 1e-9 (a zero one would make Q_w infinite)
            w = np.where(np.einsum("nkii->nk", A) > 0, np.maximum(w, 1e-9), 0.0)
            w = w / np.sum(w, axis=-1, keepdims=True)
        for i in range(todo.size):  # undecided (slow convergence near the boundary): the concave program itself
            inside[todo[i]] = not _separated(y[i], A[i], l[i])
        return inside.reshape(batch)

    # -- batching -------------------------------------------------------------------------------------
    @classmethod
    def stack(cls, sets: Sequence[ProbabilisticSet]) -> "ProbEllipsoid":
        """Stack along a new trailing batch axis (time); ellipsoid counts are padded with zero ellipsoids."""
        if not isinstance(sets, (list, tuple)):
            raise InputError(f"stack: expected a list of ProbEllipsoid sets, got {type(sets).__name__}")
        sets = list(sets)
        if not sets or not all(isinstance(s, ProbEllipsoid) for s in sets):
            raise InputError(f"stack: expected ProbEllipsoid sets, got {sorted({type(s).__name__ for s in sets})}")
        pe = [s for s in sets if isinstance(s, ProbEllipsoid)]
        d = pe[0].dim
        if any(s.dim != d for s in pe):
            raise InputError(f"stack: expected sets of one dimension, got {sorted({s.dim for s in pe})}")
        try:
            b = np.broadcast_shapes(*[s.batch_shape for s in pe])
        except ValueError:
            raise InputError(f"stack: batch shapes {[s.batch_shape for s in pe]} do not broadcast") from None
        k = max(s._Q.shape[-3] for s in pe)
        Qs = []
        for s in pe:
            Q = np.zeros(b + (k, d, d))
            Q[..., : s._Q.shape[-3], :, :] = s._Q
            Qs.append(Q)
        c = np.stack([np.broadcast_to(s._c, b + (d,)) for s in pe], axis=len(b))
        S = np.stack([np.broadcast_to(s._S, b + (d, d)) for s in pe], axis=len(b))
        return cls(c, np.stack(Qs, axis=len(b)), S)


def _separated(y: np.ndarray, A: np.ndarray, l0: np.ndarray) -> bool:
    """Whether ``y (d,)`` lies outside ``Σ_j Ell(A_j)`` (``A (k, d, d)``) by more than ``CONTAINS_TOL`` of the set's
    size ``Σ_j √tr A_j`` (flat parts' round-off directions are noise at that scale): the maximum over ``|l| <= 1``
    of the concave ``φ(l) = lᵀy − Σ_j √(lᵀA_j l)`` (scipy's SLSQP, started at ``l0``; a local maximum of a concave
    function is the global one) exceeds that."""
    from scipy.optimize import minimize

    def phi(l: np.ndarray) -> tuple[float, np.ndarray]:
        q = np.sqrt(np.clip(np.einsum("i,kij,j->k", l, A, l), 1e-300, None))
        grad = y - np.einsum("kij,j,k->i", A, l, 1.0 / q)  # ∇φ: y − Σ_j A_j l / √(lᵀA_j l)
        return -(float(l @ y) - float(q.sum())), -grad

    start = l0 / max(float(np.linalg.norm(l0)), 1e-300)
    unit_ball = {"type": "ineq", "fun": lambda l: 1.0 - l @ l, "jac": lambda l: -2.0 * l}
    options = {"ftol": 1e-15, "maxiter": 500}
    best = minimize(phi, start, jac=True, method="SLSQP", constraints=[unit_ball], options=options)
    l = best.x if np.all(np.isfinite(best.x)) else start
    extent = float(np.sqrt(np.clip(np.einsum("i,kij,j->k", l, A, l), 0.0, None)).sum())
    size = float(np.sqrt(np.clip(np.einsum("kii->k", A), 0.0, None)).sum())  # the set's size, as for the residual
    gap = float(l @ y) - extent
    return gap > CONTAINS_TOL * size


def _solve_psd(Q: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``Q⁺ y`` for PSD ``Q (n, d, d)`` by its eigen-decomposition, eigenvalues below 1e-12 of the largest taken
    as 1e-12 of it: a flat ellipsoid's null directions get a huge ``yᵀQ⁺y`` (points off its span are outside)."""
    lam, V = np.linalg.eigh(Q)
    lam = np.maximum(lam, 1e-12 * np.max(lam, axis=-1, keepdims=True))
    return np.einsum("nij,nj->ni", V, np.einsum("nji,nj->ni", V, y) / lam)


def outer_weights(A: np.ndarray) -> np.ndarray:
    """Trace weights ``w_j ∝ √tr A_j`` of ``A (n, k, d, d)`` (zero parts get weight 0)."""
    size = np.sqrt(np.clip(np.einsum("nkii->nk", A), 0.0, None))
    w = np.where(size > 0, np.maximum(size, 1e-9 * np.max(size, axis=-1, keepdims=True)), 0.0)
    return w / np.sum(w, axis=-1, keepdims=True)


MAX_ORDER = 1000


class ProbEllipsoidType(SetType):
    """Factory of ``probellipsoid`` sets; ``order``: bounded ellipsoids (per dimension of generators) reach keeps."""

    set_class = ProbEllipsoid

    def __init__(self, order: float = 10.0) -> None:
        if not is_number(order) or not (2 <= float(order) <= MAX_ORDER):
            raise InputError(f"order: expected a number in [2, {MAX_ORDER}], got {order!r}")
        self.order = float(order)

    def wrap(
        self,
        center: np.ndarray,
        generators: np.ndarray | None = None,
        covariance: np.ndarray | None = None,
        m: float = 3.0,
    ) -> ProbEllipsoid:
        return ProbEllipsoid.from_parts(center, generators, covariance, m=m)

    def __repr__(self) -> str:
        return f"ProbEllipsoidType(order={self.order})"


@hookimpl
def safeguard_register_set_types(register) -> None:
    """Register ``probellipsoid``."""
    register("probellipsoid", ProbEllipsoidType)
