"""Time-interval sets: one set holding every position between two time steps, so checks and the risk bound
cover the motion between steps too (docs/math.md, "Between the time steps").

For the interval ``[k, k+1]`` the enclosure is the convex hull of the two level-``m`` step sets grown by the
dynamics' chord-deviation bound ``δ_k`` (:meth:`~safeguard_core.contract.kinds.Dynamics.chord_deviation`): the
position at fraction ``s`` is ``(1 − s) p_k + s p_{k+1} + e`` with ``|e| <= δ_k``, and the chord point lies in the
hull whenever ``p_k`` and ``p_{k+1}`` lie in their sets. The hull of ``c₁ ⊕ A₁`` and ``c₂ ⊕ A₂`` (``A`` centred,
symmetric) lies in ``½(c₁ + c₂) ⊕ [−d, d] ⊕ C`` (``d = ½(c₁ − c₂)``) for any convex ``C ⊇ A₁ ∪ A₂`` (both sets lie in
it, and it is convex). Part by part (Girard's hull of zonotopes, the Gaussian ellipsoids covered by one):

- generators: ``Z(½(G₁ + G₂)) ⊕ box(½|G₁ − G₂|)`` — column ``j`` of both sets is the same generator carried one
  step on (reach appends new generators), so ``G₁ − G₂`` is small and its box costs ``d`` columns, not ``g``;
- Gaussian part: ``Σ = max(1, λ_max(Σ₁⁻¹Σ₂)) Σ₁`` or the same from ``Σ₂``, the one of smaller trace, or ``Σ₁ + Σ₂``
  when neither covariance is well conditioned — ``Σ ⪰ Σ₁, Σ₂``, so its level-``m`` ellipsoid holds both at every
  level;
- the chord deviation ``δ_k``: ``d`` generators ``δ_k I`` (the ball's bounding box).

The enclosure is a set of the same type (``parts``/``like``), so every checker, ``relevel`` and ``contains`` work
on it unchanged. Its claim: a collision in ``[k, k+1]`` needs ``p_k`` or ``p_{k+1}`` outside its level-``λ`` set when
the level-``λ`` enclosure is clear, so the risk bound counts each step once at the smaller level of its two
intervals (:func:`step_levels`). ``δ_k`` is computed over the level-``m`` box of the state (the footing of the
linearization remainder, docs/math.md).
"""

from __future__ import annotations

import functools
from typing import Any, Protocol, cast

import numpy as np

from ..contract.errors import InputError
from ..contract.kinds import ProbabilisticSet

#: Covariances whose condition number exceeds this are covered by the sum ``Σ₁ + Σ₂`` instead of a scaled copy.
_COND_LIMIT = 1e8
#: Relative outward rounding of the scale ``λ_max``: ``1e-9`` plus ``1e-13`` times the covariance's condition (its
#: closed form, eigh and the compiled Cholesky are accurate to a few ulps times the condition).
_SCALE_SLACK = 1e-9
_ROUND_SLACK = 1e-13


class _Raw(Protocol):
    def parts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def like(self, c: np.ndarray, G: np.ndarray, S: np.ndarray) -> ProbabilisticSet: ...


def has_raw_parts(sets: ProbabilisticSet) -> bool:
    """Whether the set type offers ``parts()``/``like()`` (the reference ``probzonotope`` and ``zonotope``)."""
    return callable(getattr(sets, "parts", None)) and callable(getattr(sets, "like", None))


def _max_generalized_eig(S1: np.ndarray, S2: np.ndarray) -> np.ndarray:
    """``λ_max(S1⁻¹ S2)`` for positive definite ``S1 (..., d, d)`` (closed form in 2-D, ``eigh`` otherwise)."""
    d = S1.shape[-1]
    if d == 2:
        # M = L⁻¹ S2 L⁻ᵀ with S1 = L Lᵀ (closed-form Cholesky), symmetric; λ_max = mean + hypot(half-gap, m12):
        # a sum of non-negative terms, no cancellation (the trace/determinant form loses √eps when S2 ∝ S1)
        l11 = np.sqrt(S1[..., 0, 0])
        l21 = S1[..., 1, 0] / l11
        l22 = np.sqrt(np.maximum(S1[..., 1, 1] - l21 * l21, 0.0))
        p, q, r = S2[..., 0, 0], S2[..., 0, 1], S2[..., 1, 1]
        m11 = p / (l11 * l11)
        m12 = (q - l21 * p / l11) / (l11 * l22)
        m22 = (r - 2.0 * l21 * q / l11 + l21 * l21 * p / (l11 * l11)) / (l22 * l22)
        return 0.5 * (m11 + m22) + np.hypot(0.5 * (m11 - m22), m12)
    L = np.linalg.cholesky(S1)
    Li = np.linalg.inv(L)
    M = Li @ S2 @ np.swapaxes(Li, -1, -2)
    return np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, -1, -2)))[..., -1]


def covering_covariance(S1: np.ndarray, S2: np.ndarray) -> np.ndarray:
    """A covariance ``Σ (..., d, d)`` with ``Σ ⪰ S1`` and ``Σ ⪰ S2`` (so ``Ell(r Σ^½)`` holds both ellipsoids at
    every radius ``r``): the smaller-trace of the two scaled copies, or ``S1 + S2`` where a copy is ill-conditioned."""
    S1, S2 = np.asarray(S1, dtype=float), np.asarray(S2, dtype=float)
    out = S1 + S2  # always covers both (each is PSD)
    best = np.trace(out, axis1=-2, axis2=-1)
    eye = np.eye(S1.shape[-1])
    for A, B in ((S1, S2), (S2, S1)):
        ev = np.linalg.eigvalsh(A) if A.shape[-1] != 2 else None
        if ev is None:
            tr = A[..., 0, 0] + A[..., 1, 1]
            det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
            disc = np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
            lo, hi = 0.5 * tr - disc, 0.5 * tr + disc
        else:
            lo, hi = ev[..., 0], ev[..., -1]
        ok = (lo > 0) & (hi < _COND_LIMIT * lo)
        if not np.any(ok):
            continue
        safe_A = np.where(ok[..., None, None], A, eye)  # keep the others' arithmetic finite
        lam = np.maximum(_max_generalized_eig(safe_A, np.where(ok[..., None, None], B, eye)), 1.0)
        lam = lam * (1.0 + _SCALE_SLACK + _ROUND_SLACK * np.where(ok, hi / np.where(ok, lo, 1.0), 0.0))
        tr = lam * np.trace(A, axis1=-2, axis2=-1)
        take = ok & (tr < best)
        out = np.where(take[..., None, None], lam[..., None, None] * A, out)
        best = np.where(take, tr, best)
    return out


@functools.lru_cache(maxsize=1)
def _kernel():
    """The enclosure compiled (on first use, cached on disk), one pass: the generators as the numpy path; the
    covering scale in 2-D by the same closed form, in higher dimensions by a Cholesky ``S_a = L Lᵀ`` by hand,
    ``M = L⁻¹ S_b L⁻ᵀ`` by substitution and ``λ_max(M)`` bounded by Gershgorin's largest absolute row sum (sound;
    ``M`` is close to the identity for consecutive steps, so the bound is nearly exact)."""
    from numba import njit

    @njit(cache=True, nogil=True)
    def hull(c, G, S, delta, ci, Gi, Si):  # pragma: no cover - compiled (tests compare it with the numpy path)
        B, T, d, g = G.shape
        L = np.empty((d, d))
        Y = np.empty((d, d))
        M = np.empty((d, d))
        for b in range(B):
            for k in range(T - 1):
                for r in range(d):
                    ci[b, k, r] = 0.5 * (c[b, k, r] + c[b, k + 1, r])
                    box = 0.0
                    for j in range(g):
                        a1 = G[b, k, r, j]
                        a2 = G[b, k + 1, r, j]
                        Gi[b, k, r, j] = 0.5 * (a1 + a2)
                        box += abs(a1 - a2)
                    Gi[b, k, r, g] = 0.5 * (c[b, k, r] - c[b, k + 1, r])
                    for q in range(d):
                        Gi[b, k, r, g + 1 + q] = 0.0
                    Gi[b, k, r, g + 1 + r] = 0.5 * box + delta[b, k]
                if d == 2:  # closed form: λ_max of the whitened 2×2 by mean + hypot
                    p1, q1, r1 = S[b, k, 0, 0], S[b, k, 0, 1], S[b, k, 1, 1]
                    p2, q2, r2 = S[b, k + 1, 0, 0], S[b, k + 1, 0, 1], S[b, k + 1, 1, 1]
                    # S1 + S2 covers both; a scaled copy of either, when well conditioned, if its trace is smaller
                    op, oq, orr = p1 + p2, q1 + q2, r1 + r2
                    best = op + orr
                    for side in range(2):
                        if side == 0:
                            a, bb, cc, x, y, z = p1, q1, r1, p2, q2, r2
                        else:
                            a, bb, cc, x, y, z = p2, q2, r2, p1, q1, r1
                        tr = a + cc
                        det = a * cc - bb * bb
                        disc = math.sqrt(max(0.25 * tr * tr - det, 0.0))
                        lo, hi = 0.5 * tr - disc, 0.5 * tr + disc
                        if not (lo > 0.0 and hi < COND_LIMIT * lo):
                            continue
                        # M = L⁻¹ S_b L⁻ᵀ, S_a = L Lᵀ: λ_max = mean + hypot (no cancellation)
                        l11 = math.sqrt(a)
                        l21 = bb / l11
                        l22 = math.sqrt(max(cc - l21 * l21, 0.0))
                        if not l22 > 0.0:
                            continue
                        m11 = x / (l11 * l11)
                        m12 = (y - l21 * x / l11) / (l11 * l22)
                        m22 = (z - 2.0 * l21 * y / l11 + l21 * l21 * x / (l11 * l11)) / (l22 * l22)
                        lam = 0.5 * (m11 + m22) + math.hypot(0.5 * (m11 - m22), m12)
                        lam = max(lam, 1.0) * (1.0 + SCALE_SLACK + ROUND_SLACK * (hi / lo))
                        if lam * tr < best:
                            best = lam * tr
                            op, oq, orr = lam * a, lam * bb, lam * cc
                    Si[b, k, 0, 0] = op
                    Si[b, k, 0, 1] = oq
                    Si[b, k, 1, 0] = oq
                    Si[b, k, 1, 1] = orr
                    continue
                best = 0.0
                for r in range(d):
                    best += S[b, k, r, r] + S[b, k + 1, r, r]
                    for q in range(d):
                        Si[b, k, r, q] = S[b, k, r, q] + S[b, k + 1, r, q]
                for side in range(2):
                    ka = k if side == 0 else k + 1
                    kb = k + 1 if side == 0 else k
                    ok = True
                    pmin, pmax = np.inf, 0.0
                    for i in range(d):  # Cholesky of S_a
                        for j in range(i + 1):
                            acc = S[b, ka, i, j]
                            for q in range(j):
                                acc -= L[i, q] * L[j, q]
                            if i == j:
                                if not acc > 0.0:
                                    ok = False
                                    break
                                L[i, i] = math.sqrt(acc)
                                pmin = min(pmin, acc)
                                pmax = max(pmax, acc)
                            else:
                                L[i, j] = acc / L[j, j]
                        if not ok:
                            break
                    if not ok or pmax >= COND_LIMIT * pmin:
                        continue
                    for col in range(d):  # Y = L⁻¹ S_b (forward substitution per column)
                        for i in range(d):
                            acc = S[b, kb, i, col]
                            for q in range(i):
                                acc -= L[i, q] * Y[q, col]
                            Y[i, col] = acc / L[i, i]
                    for row in range(d):  # M = Y L⁻ᵀ = (L⁻¹ Yᵀ)ᵀ
                        for i in range(d):
                            acc = Y[row, i]
                            for q in range(i):
                                acc -= L[i, q] * M[row, q]
                            M[row, i] = acc / L[i, i]
                    lam = 0.0
                    for i in range(d):
                        rs = 0.0
                        for j in range(d):
                            rs += abs(0.5 * (M[i, j] + M[j, i]))
                        lam = max(lam, rs)
                    lam = max(lam, 1.0) * (1.0 + SCALE_SLACK + ROUND_SLACK * (pmax / pmin))
                    tr = 0.0
                    for i in range(d):
                        tr += S[b, ka, i, i]
                    if lam * tr < best:
                        best = lam * tr
                        for i in range(d):
                            for j in range(d):
                                Si[b, k, i, j] = lam * S[b, ka, i, j]

    import math

    COND_LIMIT, SCALE_SLACK, ROUND_SLACK = _COND_LIMIT, _SCALE_SLACK, _ROUND_SLACK
    return hull


def _interval_parts_numpy(
    c: np.ndarray, G: np.ndarray, S: np.ndarray, delta: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(c, G, Σ)`` of the enclosures (module docstring), batched numpy (any dimension)."""
    d, g = c.shape[-1], G.shape[-1]
    c1, c2 = c[..., :-1, :], c[..., 1:, :]
    G1, G2 = G[..., :-1, :, :], G[..., 1:, :, :]
    box = 0.5 * np.sum(np.abs(G1 - G2), axis=-1) + delta[..., None]  # (..., N, d)
    Gi = np.empty(c.shape[:-2] + (c.shape[-2] - 1, d, g + 1 + d))
    np.add(G1, G2, out=Gi[..., :g])
    Gi[..., :g] *= 0.5
    Gi[..., g] = 0.5 * (c1 - c2)
    Gi[..., g + 1 :] = box[..., :, None] * np.eye(d)
    return 0.5 * (c1 + c2), Gi, covering_covariance(S[..., :-1, :, :], S[..., 1:, :, :])


def interval_parts(
    c: np.ndarray, G: np.ndarray, S: np.ndarray, delta: np.ndarray, compiled: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw parts ``(c, G, Σ)`` of the enclosures of the steps ``(c (..., T, d), G (..., T, d, g), Σ (..., T, d, d))``
    grown by ``delta (..., T−1)``: compiled (``compiled``; in 3-D and up the Gaussian scale is Gershgorin's bound,
    slightly above numpy's exact one), numpy otherwise; both sound (the scale is rounded outward)."""
    d = c.shape[-1]
    if not (compiled and c.ndim >= 2):
        return _interval_parts_numpy(c, G, S, delta)
    batch, T, g = c.shape[:-2], c.shape[-2], G.shape[-1]
    B = int(np.prod(batch, dtype=np.int64))

    def flat(a: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
        return np.ascontiguousarray(np.broadcast_to(a, batch + tail), dtype=np.float64).reshape((B,) + tail)

    N = T - 1
    ci, Gi, Si = np.empty((B, N, d)), np.empty((B, N, d, g + 1 + d)), np.empty((B, N, d, d))
    _kernel()(flat(c, (T, d)), flat(G, (T, d, g)), flat(S, (T, d, d)), flat(delta, (N,)), ci, Gi, Si)
    return ci.reshape(batch + (N, d)), Gi.reshape(batch + (N, d, g + 1 + d)), Si.reshape(batch + (N, d, d))


def interval_sets(position: ProbabilisticSet, chord: np.ndarray | None) -> ProbabilisticSet:
    """The time-interval enclosures ``(..., N)`` of position sets ``(..., N+1)`` (time last) grown by the chord
    deviations ``chord (..., N)`` (None: 0), as sets of the same type. Needs a set type with ``parts()`` and
    ``like()`` (one ``InputError`` line otherwise)."""
    own = getattr(position, "interval_sets", None)
    if callable(own) and not has_raw_parts(position):  # the set type's own enclosures (an optional method)
        return _checked_own(position, own, chord)
    if not has_raw_parts(position):
        raise InputError(
            f"continuous checks: set type {type(position).__name__} has no parts()/like() to build time-interval "
            "sets from (the reference probzonotope and zonotope have them); set [safeguard] continuous = false"
        )
    raw = cast(_Raw, position)
    c, G, S = (np.asarray(a, dtype=float) for a in raw.parts())
    T = c.shape[-2]
    if T < 2:
        raise InputError(f"interval_sets: expected position sets over at least 2 steps, got {T}")
    d = c.shape[-1]
    batch = c.shape[:-1]
    G = np.broadcast_to(G, batch + G.shape[-2:])
    S = np.broadcast_to(S, batch + (d, d))
    want = batch[:-1] + (T - 1,)
    if chord is None:
        delta = np.zeros(want)
    else:
        delta = np.asarray(chord, dtype=float)
        if delta.shape != want or not np.all(delta >= 0):  # NaN fails too
            raise InputError(f"interval_sets: expected chord deviations >= 0 of shape {want}, got shape {delta.shape}")
    return raw.like(*interval_parts(c, G, S, delta))


def _checked_own(position: ProbabilisticSet, own: Any, chord: np.ndarray | None) -> ProbabilisticSet:
    """A set type's ``interval_sets(chord)`` answer, checked: a set of batch shape ``(..., N)``."""
    from ..contract.errors import PluginError

    c = np.shape(position.center)
    want = c[:-2] + (c[-2] - 1,)
    delta = np.zeros(want) if chord is None else np.asarray(chord, dtype=float)
    if delta.shape != want or not np.all(delta >= 0):
        raise InputError(f"interval_sets: expected chord deviations >= 0 of shape {want}, got shape {delta.shape}")
    out = own(delta)
    if not isinstance(out, ProbabilisticSet) or np.shape(out.center) != want + c[-1:]:
        got = np.shape(out.center) if isinstance(out, ProbabilisticSet) else type(out).__name__
        raise PluginError(
            f"set type {type(position).__name__}.interval_sets: expected sets with centres of shape {want + c[-1:]}, "
            f"got {got}"
        )
    return out


def step_levels(interval_levels: np.ndarray) -> np.ndarray:
    """Each step's level ``(..., N+1)`` from its intervals' certified levels ``(..., N)``: the smaller of the (one or
    two) intervals it bounds — an interval's enclosure at level ``λ`` vouches for the motion in it only while both
    its end positions lie in their level-``λ`` sets."""
    lv = np.asarray(interval_levels, dtype=float)
    if lv.shape[-1] == 0:
        raise InputError("step_levels: expected at least one interval")
    out = np.empty(lv.shape[:-1] + (lv.shape[-1] + 1,))
    out[..., 0] = lv[..., 0]
    out[..., -1] = lv[..., -1]
    np.minimum(lv[..., :-1], lv[..., 1:], out=out[..., 1:-1])
    return out
