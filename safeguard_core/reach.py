"""Recursive reachability analysis, Eqn (13), in deviation coordinates, batched over candidate references.

The joint deviation ``ξ_k = [x_k − x̃_k; x̂_k − x̃_k] ∈ R^{2n}`` evolves as (DESIGN §5)

    ξ_{k+1} = Φ_k ξ_k ⊕ [I; LC] W ⊕ [0; L] V ⊕ [I; LC] L^f ⊕ [0; I−LC] L^f̄ ⊕ [0; L] L^h ⊕ [0; −L] L^h̄
    Φ_k     = [[A, −BK], [LCA, A − BK − LCA]]      (A=A_k, B=B_k, K=K_k, L=L_{k+1}, C=C_{k+1})

with ``W = Z(0, ∅, Q)`` and ``V = Z(0, diag(b̄), R)``. Only step-k and step-(k+1) quantities appear, so the
cost per step is constant and a segment starts from the stored set at the previous segment's end.

Internally the joint set is kept in estimation-error coordinates ``ζ = [e; ε]`` with ``ε = ê − e``
(``ζ = T ξ``, ``T = [[I, 0], [−I, I]]``), where the loop is block-triangular (the separation principle):

    Φ^ζ_k = T Φ_k T⁻¹ = [[A − BK, −BK], [0, (I − LC) A]].

This is the same set (an exact change of coordinates), but Girard's axis-aligned reduction in ζ keeps the
strong correlation between ``e`` and ``ê``; reducing in ξ re-boxes that correlation away at every step and
the sets of a 20-segment run grow without bound (the wrapping effect; see docs/math.md). Results are
returned in ξ (``ReachResult.joint``); ``ReachStart.joint`` is stored in ζ.

Everything that does not depend on the set (Φ_k, the noise maps, their covariances, the bias generators) is
computed for all time steps at once (time-major internally, so a step's matrices are one contiguous block);
the loop over time steps does one fused map-and-add per step, a linearization-error bound from the set's
interval hull (both bounds ``l^f``, ``l^f̄`` in one ``remainder_bound`` call), and a sound order reduction.

Fast paths (same sets; tests/test_reach_fastpaths.py runs both against a set type that hides them):
- a ``separable`` set (``ProbZonotope``: entering parts kept as they are) with position-only output,
  ``gaussian``/``off`` linearization and a linear sensor runs the loop on its raw parts ``(c, G, Σ)``
  (:func:`_reach_parts`): carried in ξ (hulls of e and ê are row sums, Girard still in ζ), noise and
  linearization errors in one ``[ΦΣ | E D] [Φ | E]ᵀ`` product per step (:class:`XiSteps`), two passes for one
  or a few candidates and one interleaved pass for batches;
- otherwise the generic loop uses the set's optional ``hull_radii`` (interval hulls of ζ and ê) and
  ``project_into``/``like`` (per-step projections written into preallocated arrays) when present, and
  ``box``/``linear_map``/``project``/``stack`` when not.

Linearization errors (``linearization=``):
- ``"gaussian"`` (default, the paper's choice): a zero-mean Gaussian with ``σ = bound / m``;
- ``"zonotope"``: the Lagrange-remainder bound over the set's m-sigma box enters as bounded generators —
  a sound bound at each step, but the remainder is quadratic in the box and the box includes the
  worst-case bias sequences, so over chained segments the two feed each other: on the rover the sets
  diverge within about 6 segments (measured; docs/math.md). Use it for short horizons;
- ``"off"``: ignore them (for linear systems and for the Table I timing baseline).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .errors import InputError
from .interfaces import Controller, Dynamics, Estimator, ProbabilisticSet, Reference, Sensor, SetType

LINEARIZATION_MODES = ("zonotope", "gaussian", "off")


@dataclass(frozen=True)
class ReachStart:
    """Where a segment's analysis starts: the joint deviation set ``ξ`` and the estimator covariance ``P``."""

    joint: ProbabilisticSet
    P: np.ndarray


@dataclass(frozen=True)
class ReachResult:
    """Per-step sets along a (batch of) reference(s); time is the last batch axis (``N+1`` steps).

    ``position``/``state`` are in absolute coordinates (centred on the reference); ``joint`` is the joint
    deviation set ``ξ_k`` (kept only when asked for). ``P (..., N+1, n, n)`` is the estimator covariance.
    ``end`` is the start of the next segment (the set at ``reference.segment_end``).
    """

    position: ProbabilisticSet
    state: ProbabilisticSet | None
    joint: ProbabilisticSet | None
    P: np.ndarray
    end: ReachStart


@functools.lru_cache(maxsize=16)
def error_coordinates(n_x: int) -> tuple[np.ndarray, np.ndarray]:
    """``(T, T⁻¹)`` with ``ζ = T ξ = [e; ê − e]`` (read-only, cached)."""
    eye, zero = np.eye(n_x), np.zeros((n_x, n_x))
    T, Tinv = np.block([[eye, zero], [-eye, eye]]), np.block([[eye, zero], [eye, eye]])
    T.setflags(write=False)
    Tinv.setflags(write=False)
    return T, Tinv


def initial_start(set_type: SetType, P0: np.ndarray, m: float, n_x: int) -> ReachStart:
    """``ξ_0 = Z(0, ∅, blkdiag(P0, 0))`` (the true state is uncertain, the estimate starts on the reference),
    stored in ζ coordinates: ``Σ_ζ = [[P0, −P0], [−P0, P0]]``."""
    P0 = np.asarray(P0, dtype=float)
    if P0.shape[-2:] != (n_x, n_x):
        raise InputError(f"P0: expected shape (..., {n_x}, {n_x}), got {P0.shape}")
    cov = np.zeros(P0.shape[:-2] + (2 * n_x, 2 * n_x))
    cov[..., :n_x, :n_x] = P0
    cov[..., n_x:, n_x:] = P0
    cov[..., :n_x, n_x:] = -P0
    cov[..., n_x:, :n_x] = -P0
    return ReachStart(set_type.wrap(np.zeros(P0.shape[:-2] + (2 * n_x,)), None, cov, m=m), P0)


class LoopMatrices:
    """Set-independent matrices of Eqn (13) in ζ coordinates for every step, computed once per batch.

    ``Phi``, ``noise_cov``, ``bias_gens``, ``K``, ``A_cl`` and ``P`` are computed by :func:`loop_matrices`; the
    noise maps ``M_f``, ``M_fbar``, ``M_v`` (and ``M_lin = [M_f, M_fbar]``, ``abs_K``) are derived from
    ``J = I − LC`` and ``L`` on first access (the recursive loop needs only ``M_lin``).
    """

    Phi: np.ndarray  # (..., N, 2n, 2n): [[A − BK, −BK], [0, (I − LC) A]]
    bias_gens: np.ndarray  # (..., N, 2n, g_b): [0; L] diag(b̄_{k+1}) (all-zero columns dropped)
    K: np.ndarray  # (..., N, n_u, n)
    A_cl: np.ndarray  # (..., N, n, n): A − BK
    P: np.ndarray  # (..., N+1, n, n)
    J: np.ndarray  # (..., N, n, n): I − LC
    L: np.ndarray  # (..., N, n, n_z)

    def __init__(self, Phi, noise_blocks, bias_gens, K, A_cl, P, J, L) -> None:
        self.Phi, self.bias_gens = Phi, bias_gens
        self.K, self.A_cl, self.P, self.J, self.L = K, A_cl, P, J, L
        # (Q (n, n), JQ = (I−LC)Q, NN = (I−LC)Q(I−LC)ᵀ + LRLᵀ), the last two (..., N, n, n): noise_cov's blocks
        self.noise_blocks = noise_blocks

    @functools.cached_property
    def noise_cov(self) -> np.ndarray:
        """``(..., N, 2n, 2n)``: T (M_w Q M_wᵀ + M_v R M_vᵀ) Tᵀ = [[Q, −Q(I−LC)ᵀ], [−(I−LC)Q, (I−LC)Q(I−LC)ᵀ + LRLᵀ]]."""
        Q, JQ, NN = self.noise_blocks
        n = Q.shape[-1]
        tm = JQ.ndim > 3
        JQt, NNt = (np.moveaxis(JQ, -3, 0), np.moveaxis(NN, -3, 0)) if tm else (JQ, NN)
        out = np.empty(JQt.shape[:-2] + (2 * n, 2 * n))
        out[..., :n, :n] = Q
        np.negative(JQt, out=out[..., n:, :n])
        out[..., :n, n:] = np.swapaxes(out[..., n:, :n], -1, -2)
        out[..., n:, n:] = NNt
        return np.moveaxis(out, 0, -3) if tm else out

    @functools.cached_property
    def M_f(self) -> np.ndarray:
        """``(..., N, 2n, n)``: T [I; LC] = [I; LC − I]   (motion noise and l^f)."""
        n = self.J.shape[-1]
        out = np.empty(self.J.shape[:-2] + (2 * n, n))
        out[..., :n, :] = np.eye(n)
        np.negative(self.J, out=out[..., n:, :])
        return out

    @functools.cached_property
    def M_fbar(self) -> np.ndarray:
        """``(..., N, 2n, n)``: T [0; I − LC] = [0; I − LC]."""
        n = self.J.shape[-1]
        out = np.zeros(self.J.shape[:-2] + (2 * n, n))
        out[..., n:, :] = self.J
        return out

    @functools.cached_property
    def M_v(self) -> np.ndarray:
        """``(..., N, 2n, n_z)``: T [0; L] = [0; L]."""
        n = self.J.shape[-1]
        out = np.zeros(self.L.shape[:-2] + (2 * n, self.L.shape[-1]))
        out[..., n:, :] = self.L
        return out

    @functools.cached_property
    def M_lin(self) -> np.ndarray:
        """``(..., N, 2n, 2n)``: ``[M_f, M_fbar] = [[I, 0], [−J, J]]`` (maps of ``[l^f; l^f̄]``)."""
        n = self.J.shape[-1]
        Jt = np.moveaxis(self.J, -3, 0) if self.J.ndim > 3 else self.J  # time-major, like the other loop arrays
        out = np.empty(Jt.shape[:-2] + (2 * n, 2 * n))
        out[..., :n, :n] = np.eye(n)
        out[..., :n, n:] = 0.0
        np.negative(Jt, out=out[..., n:, :n])
        out[..., n:, n:] = Jt
        return np.moveaxis(out, 0, -3) if out.ndim > 3 else out

    @functools.cached_property
    def abs_K(self) -> np.ndarray:
        return np.abs(self.K)


def loop_matrices(
    reference: Reference, dynamics: Dynamics, sensor: Sensor, estimator: Estimator, controller: Controller,
    P0: np.ndarray,
) -> LoopMatrices:
    """Φ^ζ_k, the noise maps and the bias generators for all ``k`` at once (batched over candidates and time)."""
    x, u = reference.x, reference.u
    n = dynamics.n_x
    # Time-major internally ((N, ..., ·) contiguous): the reach loop reads one time step of every array per
    # iteration, which is then one contiguous block. The fields are (..., N, ·) views of these arrays.
    tm = x.ndim > 2  # a batch: go time-major (one candidate already is)
    xt, ut = (np.moveaxis(x, -2, 0), np.moveaxis(u, -2, 0)) if tm else (x, u)
    A, B = dynamics.jacobians(xt[:-1], ut)
    C = sensor.jacobian(xt[1:])
    K = controller.gains(reference)
    L, P = estimator.gains(reference, P0)
    Kt, Lt = (np.moveaxis(K, -3, 0), np.moveaxis(L, -3, 0)) if tm else (K, L)
    shape = A.shape[:-2]
    if not (B.shape[:-2] == Kt.shape[:-2] == Lt.shape[:-2] == C.shape[:-2] == shape):
        shape = np.broadcast_shapes(A.shape[:-2], B.shape[:-2], Kt.shape[:-2], Lt.shape[:-2], C.shape[:-2])
    BK = B @ Kt
    LC = Lt @ C
    d = 2 * n
    # Stored as Φᵀ blocks (Phi is a transposed view): the loop's generator rows are mapped by Gᵀ Φᵀ, which BLAS
    # reads fastest from contiguous Φᵀ; products with Φ itself take the transposed view at no cost.
    Phi = np.empty(shape + (d, d)).swapaxes(-1, -2)
    np.subtract(A, BK, out=Phi[..., :n, :n])
    np.negative(BK, out=Phi[..., :n, n:])
    Phi[..., n:, :n] = 0.0
    J = np.subtract(np.eye(n), LC, out=LC)  # I − LC
    if J.shape[:-2] != shape:
        J = np.ascontiguousarray(np.broadcast_to(J, shape + (n, n)))
    np.matmul(J, A, out=Phi[..., n:, n:])
    Q = np.asarray(dynamics.Q, dtype=float)
    R = np.asarray(sensor.R, dtype=float)
    # M_f Q M_fᵀ + M_v R M_vᵀ by blocks: [[Q, −Q(I−LC)ᵀ], [−(I−LC)Q, (I−LC)Q(I−LC)ᵀ + L R Lᵀ]].
    # Products with the constant Q and R as one 2-D GEMM over all stacked rows.
    JQ = (J.reshape(-1, n) @ Q).reshape(J.shape)
    Lb = Lt if Lt.shape[:-2] == shape and Lt.flags.c_contiguous else np.ascontiguousarray(
        np.broadcast_to(Lt, shape + L.shape[-2:]))
    LR = (Lb.reshape(-1, Lb.shape[-1]) @ R).reshape(Lb.shape)
    NN = np.matmul(JQ, np.swapaxes(J, -1, -2))
    NN += np.matmul(LR, np.swapaxes(Lb, -1, -2))
    b = sensor.bias_bound(xt[1:])  # (N, ..., n_z)
    active = np.any(b != 0, axis=tuple(range(b.ndim - 1)))
    bias_gens = np.zeros(shape + (d, int(np.count_nonzero(active))))
    bias_gens[..., n:, :] = Lb[..., :, active] * b[..., None, active]

    def back(a: np.ndarray) -> np.ndarray:  # (N, ..., r, c) -> (..., N, r, c) view
        return np.moveaxis(a, 0, -3) if a.ndim > 3 else a

    return LoopMatrices(back(Phi), (Q, back(JQ), back(NN)), back(bias_gens), K, back(Phi[..., :n, :n]), P, back(J),
                        back(Lb))


def _remainder_terms(
    S: ProbabilisticSet, k: int, reference: Reference, mats: LoopMatrices, dynamics: Dynamics, sensor: Sensor,
    m: float, n: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Linearization-error maps and bounds at step ``k``: ``(M (..., 2n, q), bound (..., q))``, so that the
    error set is ``M · {δ : |δ| <= bound}`` (the general path, with sensor remainders)."""
    lo, hi = S.box(m)  # in ζ = [e; ε]
    rad = np.maximum(np.abs(lo), np.abs(hi))
    e_rad = rad[..., :n]
    ehat_rad = _sum_hull_radius(S, m, n)
    K = mats.K[..., k, :, :]
    du_rad = np.abs(K) @ ehat_rad[..., None]
    du_rad = du_rad[..., 0]
    xk, uk = reference.x[..., k, :], reference.u[..., k, :]
    lf = dynamics.remainder_bound(xk, uk, e_rad, du_rad)
    lfbar = dynamics.remainder_bound(xk, uk, ehat_rad, du_rad)
    maps = [mats.M_f[..., k, :, :], mats.M_fbar[..., k, :, :]]
    bounds = [lf, lfbar]
    # Sensor remainders (zero for linear h, e.g. the pose sensor): about x̃_{k+1} over the predicted boxes.
    x_next = reference.x[..., k + 1, :]
    Phi = mats.Phi[..., k, :, :]
    e_next = (np.abs(Phi[..., :n, :]) @ rad[..., None])[..., 0] + lf + m * np.sqrt(np.diag(dynamics.Q))
    xbar_next = (np.abs(mats.A_cl[..., k, :, :]) @ ehat_rad[..., None])[..., 0] + lfbar
    lh = sensor.remainder_bound(x_next, e_next)
    lhbar = sensor.remainder_bound(x_next, xbar_next)
    if np.any(lh) or np.any(lhbar):
        M_v = mats.M_v[..., k, :, :]
        maps += [M_v, -M_v]
        bounds += [lh, lhbar]
    M = np.concatenate(maps, axis=-1)
    bound = np.concatenate([np.broadcast_to(b, np.broadcast_shapes(b.shape, bounds[0].shape)) for b in bounds], axis=-1)
    return M, bound


def _sum_hull_radius(S: ProbabilisticSet, m: float, n: int) -> np.ndarray:
    """Radius ``(..., n)`` of the interval hull of ``ê = e + ε`` (generic: map the set, take its box)."""
    lo_h, hi_h = S.linear_map(np.hstack([np.eye(n), np.eye(n)])).box(m)
    return np.maximum(np.abs(lo_h), np.abs(hi_h))


def _hull_radii(S: ProbabilisticSet, m: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(rad (..., 2n), rad_ê (..., n))``: radii about 0 of the interval hulls of ζ and of ``ê = e + ε``.

    Uses the set's optional fast ``hull_radii(m, n)`` when present (same numbers)."""
    fast = getattr(S, "hull_radii", None)
    if fast is not None:
        return fast(m, n)
    lo, hi = S.box(m)
    return np.maximum(np.abs(lo), np.abs(hi)), _sum_hull_radius(S, m, n)


class _Recorder:
    """Collects the per-step projections of the loop's sets. Generic: a list and ``stack``; sets with the
    optional ``project_into`` / ``like`` methods write into arrays preallocated for all steps instead."""

    def __init__(self, S: ProbabilisticSet, dims: list[int], steps: int, g_cap: int) -> None:
        self.dims = dims
        self.fast = hasattr(S, "project_into") and hasattr(S, "like")
        if self.fast:
            batch = S.center.shape[:-1]
            p = len(dims)
            self.c = np.empty(batch + (steps, p))
            self.G = np.zeros(batch + (steps, p, g_cap))
            self.S = np.empty(batch + (steps, p, p))
            self.g_used = 0
            self.k = 0
            self.proto = S
        else:
            self.sets: list[ProbabilisticSet] = []

    def add(self, S: ProbabilisticSet) -> None:
        if self.fast:
            g = S.project_into(self.dims, self.c, self.G, self.S, self.k)
            self.g_used = max(self.g_used, g)
            self.k += 1
        else:
            self.sets.append(S.project(self.dims))

    def result(self) -> ProbabilisticSet:
        if self.fast:
            G = self.G if self.g_used == self.G.shape[-1] else np.ascontiguousarray(self.G[..., : self.g_used])
            return self.proto.like(self.c, G, self.S)
        return type(self.sets[0]).stack(self.sets)


def _time_major(a: np.ndarray, lead: tuple[int, ...], batch_ndim: int) -> np.ndarray:
    """``(..., N, r, c) -> (N, ..., r, c)``, broadcast to ``lead = (N, ...)`` and contiguous (free when the
    producer already stored it time-major, as the reference EKF and LQR do)."""
    t = np.moveaxis(a, -3, 0) if batch_ndim and a.ndim > 3 else a
    if t.shape[:-2] != lead:
        t = np.broadcast_to(t, lead + a.shape[-2:])
    return np.ascontiguousarray(t)


def _constant_matrix(C: np.ndarray) -> np.ndarray | None:
    """The single matrix behind ``C (..., r, c)`` when every batch entry is the same view of it, else None."""
    if C.ndim == 2:
        return C
    if all(st == 0 for st in C.strides[:-2]):
        return C[(0,) * (C.ndim - 2)]
    return None


# Whole-horizon precomputation of the fast loop's matrices up to this many (step x candidate) matrices; above it
# each step is assembled just before use into a reused, cache-resident buffer (whole-horizon arrays of 1000
# candidates measured ~2x slower per element on the rover).
_PRECOMPUTE_LIMIT = 2048
# Up to this many candidates the fast loop runs in two passes (all generators first, then the covariances; fewer
# numpy calls per step), above it in one interleaved pass (smaller working set). Measured on the rover, min of
# alternating runs, two-pass vs interleaved: 1 candidate 0.89 vs 1.05 ms, 4: 2.65 vs 2.84 ms, 16: 3.41 vs
# 3.43 ms, 50: 6.68 vs 6.02 ms.
_TWO_PASS_MAX_BATCH = 8


@functools.lru_cache(maxsize=32)
def _noise_layout(Q_bytes: bytes, R_bytes: bytes, n: int, n_z: int):
    """Column layout of ``E`` and the constant part of ``D`` for noise covariances ``Q``, ``R`` (see
    :class:`XiSteps`): ``(q_diagonal, U_q, U_r, D0, f, v, width)``; cached per (Q, R)."""
    Q = np.frombuffer(Q_bytes).reshape(n, n)
    R = np.frombuffer(R_bytes).reshape(n_z, n_z)
    q_diagonal = not np.any(Q - np.diag(np.diag(Q)))
    r_diagonal = not np.any(R - np.diag(np.diag(R)))
    lam_r, Ur = (np.diag(R).copy(), None) if r_diagonal else np.linalg.eigh(R)
    lam_q, Uq = (np.diag(Q).copy(), None) if q_diagonal else np.linalg.eigh(Q)
    d = 2 * n
    # column offsets in E: [M_w U_q (non-diagonal Q only)] M_f, M_f̄, M_v U_r
    f = d if q_diagonal else d + n
    v = f + 2 * n
    width = v + n_z
    D0 = np.zeros(width - d)
    D0[:n] = np.clip(lam_q, 0.0, None)
    D0[v - d:] = np.clip(lam_r, 0.0, None)
    for a in (Uq, Ur, D0):
        if a is not None:
            a.setflags(write=False)
    return q_diagonal, Uq, Ur, D0, f, v, width


class XiSteps:
    """Set-independent matrices of the fast loop in ξ = [e; ê] coordinates, per step ``k``, for a batch of
    candidates flattened to one axis (``B``).

    ``W(k) = [Φ_k | E_k]`` ``(B, 2n, 2n + w)`` with ``Φ = [[A, −BK], [LCA, A − BK − LCA]]`` and the maps of
    every Gaussian entering the step, ``E = [M_w U_q?, M_f, M_f̄, M_v U_r]`` (``M_w = M_f = [I; LC]``,
    ``M_f̄ = [0; I − LC]``, ``M_v = [0; L]``; ``U_q``, ``U_r`` the eigenvectors of ``Q``, ``R``), so that

        Σ_{k+1} = Φ Σ Φᵀ + E diag(D) Eᵀ,   D = [λ_q?, (l^f/m)², (l^f̄/m)², λ_r]

    carries motion noise, sensor noise and the linearization errors in one product. With a diagonal ``Q``
    (``U_q = I``) the motion noise shares the ``M_f`` columns: ``D = [q + (l^f/m)², (l^f̄/m)², λ_r]``.
    ``bias[k] = L diag(b̄)`` (ê rows of the bias generators, active columns; their e rows are zero) and
    ``abs_K[k] = |K_k|``. Small batches precompute ``W`` for every step at once (from contiguous block arrays);
    large ones assemble step ``k`` on demand into one reused buffer (same arithmetic)."""

    def __init__(self, reference: Reference, dynamics: Dynamics, sensor: Sensor, estimator: Estimator,
                 controller: Controller, P0: np.ndarray) -> None:
        x, u = reference.x, reference.u
        n, nb = dynamics.n_x, len(reference.batch_shape)
        N = reference.n_steps
        self.B = math.prod(reference.batch_shape)
        lead = (N,) + reference.batch_shape
        xt, ut = (np.moveaxis(x, -2, 0), np.moveaxis(u, -2, 0)) if nb else (x, u)
        A, Bm = dynamics.jacobians(xt[:-1], ut)
        C = sensor.jacobian(xt[1:])
        K = controller.gains(reference)
        L, self.P = estimator.gains(reference, P0)

        def flat(a: np.ndarray) -> np.ndarray:  # (N, ..., r, c) -> (N, B, r, c)
            return a.reshape((N, self.B) + a.shape[-2:])

        self.A, self.Bm = flat(_time_major(A, lead, 0)), flat(_time_major(Bm, lead, 0))
        self.Kneg = np.negative(flat(_time_major(K, lead, nb)))
        self.L = flat(_time_major(L, lead, nb))
        self.C_const = _constant_matrix(C)
        self.C = None if self.C_const is not None else flat(_time_major(C, lead, 0))
        self.abs_K = np.abs(self.Kneg)
        n_z = self.L.shape[-1]
        d = 2 * n
        self.n, self.d, self.n_z = n, d, n_z
        Q = np.asarray(dynamics.Q, dtype=float)
        R = np.asarray(sensor.R, dtype=float)
        (self.q_diagonal, self.Uq, self.Ur, self.D0, self.f, self.v, self.width) = _noise_layout(
            Q.tobytes(), R.tobytes(), n, n_z)
        self.lin_slice = slice(self.f - d, self.f - d + 2 * n)  # where (l^f/m)², (l^f̄/m)² are added in D
        b = sensor.bias_bound(xt[1:])  # (N, ..., n_z)
        active = np.any(b != 0, axis=tuple(range(b.ndim - 1)))
        bb = np.broadcast_to(b, lead + b.shape[-1:]).reshape(N, self.B, -1)
        self.bias = self.L[..., :, active] * bb[:, :, None, active]  # (N, B, n, q)
        self.precomputed = N * self.B <= _PRECOMPUTE_LIMIT
        self.W_all = None
        if self.precomputed:
            self._blocks()
            self.W_all = self._buffer((N, self.B))
            self._assemble(self.W_all, slice(None), slice(None))

    def _buffer(self, rows: tuple[int, ...]) -> np.ndarray:
        """A ``W`` buffer with its constant blocks written (``I``, ``0``, ``U_q``)."""
        n, d = self.n, self.d
        W = np.zeros(rows + (d, self.width))
        W[..., :n, self.f: self.f + n] = np.eye(n)
        if not self.q_diagonal:
            W[..., :n, d: d + n] = self.Uq
        return W

    def _blocks(self) -> None:
        """The blocks of ``W`` for every step as contiguous arrays (products and sums on whole arrays; writing
        them into ``W``'s strided blocks is then a copy each, the cheapest strided operation)."""
        n = self.n
        self.negBK = np.matmul(self.Bm, self.Kneg)  # −BK
        C = self.C_const if self.C is None else self.C
        self.LC = np.matmul(self.L, C)
        self.LCA = np.matmul(self.LC, self.A)
        self.BR = self.A + self.negBK
        self.BR -= self.LCA  # A − BK − LCA
        self.J = np.subtract(np.eye(n), self.LC)  # I − LC
        self.LU = self.L if self.Ur is None else np.matmul(self.L, self.Ur)
        self.LCU = None if self.q_diagonal else np.matmul(self.LC, self.Uq)

    def _assemble_step(self, W: np.ndarray, k: int) -> None:
        """Write the step-dependent blocks of ``W`` for step ``k`` of every candidate straight from the plugin
        arrays (large batches: whole-horizon block arrays of 1000 candidates measured ~10% slower overall)."""
        n, d, f = self.n, self.d, self.f
        A, Bm, Kneg, L = self.A[k], self.Bm[k], self.Kneg[k], self.L[k]
        LC = W[..., n:, f: f + n]
        np.matmul(L, self.C_const if self.C is None else self.C[k], out=LC)
        W[..., :n, :n] = A
        np.matmul(Bm, Kneg, out=W[..., :n, n:d])  # −BK
        np.matmul(LC, A, out=W[..., n:, :n])  # LCA
        np.add(A, W[..., :n, n:d], out=W[..., n:, n:d])
        W[..., n:, n:d] -= W[..., n:, :n]  # A − BK − LCA
        np.subtract(np.eye(n), LC, out=W[..., n:, f + n: f + 2 * n])  # I − LC
        if self.Ur is None:
            W[..., n:, self.v:] = L
        else:
            np.matmul(L, self.Ur, out=W[..., n:, self.v:])
        if not self.q_diagonal:
            np.matmul(LC, self.Uq, out=W[..., n:, d: d + n])

    def _assemble(self, W: np.ndarray, k: "int | slice", cs: slice) -> None:
        """Write the step-dependent blocks of ``W`` for time index ``k`` (a step, or all) and candidates ``cs``
        from the contiguous block arrays of :meth:`_blocks`."""
        n, d, f = self.n, self.d, self.f
        W[..., :n, :n] = self.A[k, cs]
        W[..., :n, n:d] = self.negBK[k, cs]
        W[..., n:, :n] = self.LCA[k, cs]
        W[..., n:, n:d] = self.BR[k, cs]
        W[..., n:, f: f + n] = self.LC[k, cs]
        W[..., n:, f + n: f + 2 * n] = self.J[k, cs]
        W[..., n:, self.v:] = self.LU[k, cs]
        if self.LCU is not None:
            W[..., n:, d: d + n] = self.LCU[k, cs]

    def stepper(self):
        """``W(k)`` for step ``k`` of every candidate: a view of the precomputed array, or the step assembled into
        one reused buffer (valid until the next call)."""
        if self.precomputed:
            return self.W_all.__getitem__
        buf = self._buffer((self.B,))

        def W(k: int) -> np.ndarray:
            self._assemble_step(buf, k)
            return buf

        return W


def _generator_schedule(g0: int, q: int, N: int, limit: float, order: float, d: int) -> list[tuple[int, bool]]:
    """``(g after step k, reduced at step k)`` for k = 1..N: the count is the same for every candidate (each step
    adds ``q`` bias generators; over ``limit`` Girard reduces to ``floor(order/2 · d)``)."""
    target = int(np.floor(order / 2 * d + 1e-9))
    out, g = [], g0
    for _ in range(N):
        g += q
        red = g > limit and g > target
        if red:
            g = target
        out.append((g, red))
    return out


class _Hull:
    """Rows of ξ whose interval hulls the remainder bound reads (``Dynamics.remainder_dims``, in e and in ê):
    ``view(G)`` selects them from ``G (B, 2n, ·)`` (a strided view when they form one range), ``add(r, v)`` adds
    row sums ``v`` into ``r (B, 2n)``."""

    def __init__(self, dynamics: Dynamics, n: int) -> None:
        rd = getattr(dynamics, "remainder_dims", None)
        rd = list(range(n)) if rd is None else sorted(set(int(i) for i in rd))
        self.n, self.rows = n, np.array(rd + [n + i for i in rd], dtype=np.intp)
        self.h = len(self.rows)
        self.range = (rd[0], rd[0] + len(rd)) if rd == list(range(rd[0], rd[0] + len(rd))) else None
        self.shape = (2, len(rd)) if self.range else (self.h,)

    def view(self, G: np.ndarray) -> np.ndarray:
        if self.range:
            a, b = self.range
            return G.reshape(G.shape[:-2] + (2, self.n, G.shape[-1]))[..., a:b, :]
        return G[..., self.rows, :]

    def add(self, r: np.ndarray, v: np.ndarray) -> None:
        if self.range:
            a, b = self.range
            r.reshape(r.shape[:-1] + (2, self.n))[..., a:b] += v
        else:
            r[..., self.rows] += v


def _reach_parts(
    S: ProbabilisticSet, reference: Reference, mats: XiSteps, dynamics: Dynamics, m: float, n: int,
    order: float, limit: float, pos_dims: list[int], linearization: str,
) -> tuple[ProbabilisticSet, ProbabilisticSet | None]:
    """The loop of :func:`reach` on the raw parts ``(c, G, Σ)`` of a ``separable`` set (position sets only,
    ``gaussian`` or ``off`` linearization, linear sensor). Same sets as the generic loop, organised for few,
    large numpy calls:

    - the set is carried in ξ = [e; ê], where the interval hulls of e and ê that the remainder bound needs are
      row sums of ``|G|`` and the diagonal of Σ; Girard reductions still act in ζ = [e; ê − e] (converted for
      the reduction only), so the sets equal the generic ζ loop up to rounding;
    - ``Σ' = Φ Σ Φᵀ + E D Eᵀ = [ΦΣ | E D] · [Φ | E]ᵀ`` carries noise and linearization errors in one product;
    - in Gaussian (or no) linearization the generators never depend on the covariance; the generator count after
      each step is the same for every candidate (:func:`_generator_schedule`). One or a few candidates run in
      two passes (all generators, then the covariances), batches in one interleaved pass (see
      :data:`_TWO_PASS_MAX_BATCH`).
    Returns ``(positions in ξ (before translation), end set in ζ)``."""
    N = reference.n_steps
    batch = reference.batch_shape
    B = mats.B
    d = 2 * n
    c0, G0, S0 = S.parts()
    g0 = G0.shape[-1]
    q = mats.bias.shape[-1]
    schedule = _generator_schedule(g0, q, N, limit, order, d)
    cap = max([g0] + [g for g, _ in schedule]) + q
    g_used = max([g0] + [g for g, _ in schedule])
    p = len(pos_dims)
    ps = slice(pos_dims[0], pos_dims[0] + p) if pos_dims == list(range(pos_dims[0], pos_dims[0] + p)) \
        else np.asarray(pos_dims)
    ps2 = (Ellipsis, ps, ps) if isinstance(ps, slice) else (Ellipsis, ps[:, None], ps)
    c0 = np.broadcast_to(c0, batch + (d,)).reshape(B, d)
    G0 = np.broadcast_to(G0, batch + (d, g0)).reshape(B, d, g0)
    S0 = np.broadcast_to(S0, batch + (d, d)).reshape(B, d, d)
    c_zero = not np.any(c0)
    seg = reference.segment_end
    k = _Kernel(S, reference, mats, dynamics, m, n, order, schedule, cap, g_used, ps, ps2, linearization)
    if B <= _TWO_PASS_MAX_BATCH and mats.precomputed:
        k.two_pass(c0, G0, S0, c_zero)
    else:
        k.interleaved(c0, G0, S0, c_zero)
    # (N+1, B, ·) -> (..., N+1, ·)
    Gp = np.moveaxis(k.Gpos, 0, 1).reshape(batch + k.Gpos.shape[:1] + k.Gpos.shape[2:])
    Sp = np.moveaxis(k.Spos, 0, 1).reshape(batch + k.Spos.shape[:1] + k.Spos.shape[2:])
    cp = np.zeros(batch + (N + 1, p)) if k.cpos is None else np.moveaxis(k.cpos, 0, 1).reshape(batch + (N + 1, p))
    g_end = g0 if seg == 0 else schedule[seg - 1][0]
    end = S.like(k.c_end.reshape(batch + (d,)), k.G_end.reshape(batch + (d, g_end)), k.S_end.reshape(batch + (d, d)))
    return S.like(cp, Gp, Sp), end


class _Kernel:
    """State and outputs of one fast-loop run (see :func:`_reach_parts`): the two loop organisations share it."""

    def __init__(self, S, reference, mats, dynamics, m, n, order, schedule, cap, g_used, ps, ps2, linearization):
        self.S, self.mats, self.dynamics, self.n, self.order = S, mats, dynamics, n, order
        self.schedule, self.cap, self.g_used, self.ps, self.ps2 = schedule, cap, g_used, ps, ps2
        self.lin = linearization != "off"
        B, N, d = mats.B, reference.n_steps, 2 * n
        self.B, self.N, self.d, self.q = B, N, d, mats.bias.shape[-1]
        self.seg = reference.segment_end
        p = len(range(d)[ps]) if isinstance(ps, slice) else len(ps)
        self.Gpos = np.empty((N + 1, B, p, g_used))
        self.Spos = np.empty((N + 1, B, p, p))
        self.cpos = None
        g_end = schedule[self.seg - 1][0] if self.seg else None
        self.c_end, self.S_end = np.zeros((B, d)), np.empty((B, d, d))
        self.G_end = None if g_end is None else np.empty((B, d, g_end))
        self.T, self.Tinv = error_coordinates(n)
        self.hull = _Hull(dynamics, n)
        self.uses_du = getattr(dynamics, "remainder_uses_du", True)
        xf = reference.x.reshape((B,) + reference.x.shape[-2:])
        uf = reference.u.reshape((B,) + reference.u.shape[-2:])
        self.x_ref = xf[:, :-1, None, :]  # (B, N, 1, n): both bounds in one call
        self.u_ref = uf[:, :, None, :]
        # Covariances are carried scaled by m² (Σ̃ = m²Σ): the hull's m·√Σ_ii is then √Σ̃_ii, and a
        # linearization error l enters D̃ as l² (its variance (l/m)² times m²). Outputs are scaled back.
        self.m2 = m * m
        self.D0 = mats.D0 * self.m2
        self.D0_lin = self.D0[mats.lin_slice]

    # -- shared pieces ------------------------------------------------------------------------------
    def to_zeta(self, G: np.ndarray) -> np.ndarray:
        """Generators ``ξ -> ζ`` (copies): rows n: −= rows :n."""
        Gz = np.array(G)
        Gz[:, self.n:, :] -= Gz[:, : self.n, :]
        return Gz

    def reduce(self, G: np.ndarray) -> np.ndarray:
        """Girard in ζ of the generators ``G (B, d, g)`` in ξ; returns the reduced generators in ξ."""
        n, B, d = self.n, self.B, self.d
        Gr = self.S.like(np.zeros((B, d)), self.to_zeta(G), np.zeros((B, d, d))).reduce(self.order / 2).parts()[1]
        Gr = np.array(Gr)
        Gr[:, n:, :] += Gr[:, :n, :]
        return Gr

    def start(self, c0, G0, S0, c_zero):
        """Start parts in ξ: ``(c or None, G, Σ̃)``; the end set when the segment ends at step 0."""
        n = self.n
        Sig0 = np.matmul(np.matmul(self.Tinv, S0 * self.m2), self.Tinv.T)  # Σ̃₀ in ξ
        c = None if c_zero else c0 @ self.Tinv.T
        if c is not None:
            self.cpos = np.empty(self.Gpos.shape[:2] + (self.Gpos.shape[2],))
        G = np.array(G0)
        G[:, n:, :] += G0[:, :n, :]
        if self.seg == 0:
            self.G_end = np.array(G0)
            self.S_end[...] = S0
            self.c_end[...] = c0
        return c, G, Sig0

    def end_at(self, c, G, Sg) -> None:
        T = self.T
        self.G_end[...] = self.to_zeta(G)
        np.matmul(np.matmul(T, Sg), T.T / self.m2, out=self.S_end)
        if c is not None:
            self.c_end[...] = c @ T.T

    @staticmethod
    def covariance_step(Wk: np.ndarray, Sk: np.ndarray, Dvec: np.ndarray, Y: np.ndarray, out: np.ndarray) -> None:
        """``Σ̃' = [ΦΣ̃ | E D̃] · [Φ | E]ᵀ = Φ Σ̃ Φᵀ + E D̃ Eᵀ`` into ``out`` (``Y`` is scratch)."""
        d = Sk.shape[-1]
        np.matmul(Wk[..., :d], Sk, out=Y[..., :d])
        np.multiply(Wk[..., d:], Dvec[..., None, :], out=Y[..., d:])
        np.matmul(Y, Wk.swapaxes(-1, -2), out=out)

    def linearization_variances(self, k, rad, lin_D, du0):
        """``D̃``'s linearization entries ``m²q + (l^f)², (l^f̄)²`` at step ``k`` from the hull radii ``rad``."""
        mats, n, B = self.mats, self.n, self.B
        du = du0 if du0 is not None else np.matmul(mats.abs_K[k], rad[:, n:, None])[:, None, :, 0]
        lfs = self.dynamics.remainder_bound(self.x_ref[:, k], self.u_ref[:, k], rad.reshape(B, 2, n), du)
        np.add(self.D0_lin, np.square(lfs).reshape(B, 2 * n), out=lin_D)  # (the plugin's array may be read-only)

    # -- one or a few candidates: two passes --------------------------------------------------------
    def two_pass(self, c0, G0, S0, c_zero):
        mats, n, d, N, B, q, cap = self.mats, self.n, self.d, self.N, self.B, self.q, self.cap
        W = mats.W_all
        c, G, Sig0 = self.start(c0, G0, S0, c_zero)
        # pass 1: generators (and centres) of every step, in ξ; unused columns stay zero
        g = G.shape[-1]
        Gall = np.zeros((N + 1, B, d, cap))
        Gall[0, :, :, :g] = G
        call = None if c is None else np.empty((N + 1, B, d))
        if call is not None:
            call[0] = c
        matmul = np.matmul
        for k in range(N):
            nxt = Gall[k + 1]
            if g:
                matmul(W[k, :, :, :d], Gall[k, :, :, :g], out=nxt[:, :, :g])
            if q:
                nxt[:, n:, g: g + q] = mats.bias[k]
            g += q
            if call is not None:
                call[k + 1] = (W[k, :, :, :d] @ call[k][..., None])[..., 0]
            if self.schedule[k][1]:
                Gr = self.reduce(nxt[:, :, :g])
                nxt[:, :, Gr.shape[-1]: g] = 0.0
                g = Gr.shape[-1]
                nxt[:, :, :g] = Gr
            if k + 1 == self.seg:
                self.G_end[...] = self.to_zeta(nxt[:, :, :g])
                if call is not None:
                    self.c_end[...] = call[k + 1] @ self.T.T
        self.Gpos[...] = Gall[:, :, self.ps, : self.g_used]
        if call is not None:
            self.cpos[...] = call[:, :, self.ps]
        if self.lin:  # interval-hull radii of the generators (and centre offsets), every step at once
            radG = np.zeros((N + 1, B, d))
            if cap:
                hs = np.abs(self.hull.view(Gall)).reshape(-1, cap) @ np.ones(cap)
                self.hull.add(radG, hs.reshape((N + 1, B) + self.hull.shape))
            if call is not None:
                radG += np.abs(call)
        # pass 2: covariances (scaled by m²) of every step, with the linearization feedback
        Sall = np.empty((N + 1, B, d, d))
        Sall[0] = Sig0
        diag = np.einsum("...ii->...i", Sall)  # (N+1, B, d) view
        Y = np.empty((B, d, mats.width))
        Dvec = np.empty((B, mats.width - d))
        Dvec[...] = self.D0
        lin_D = Dvec[:, mats.lin_slice]
        rad = np.empty((B, d))
        du0 = None if self.uses_du else np.zeros((B, 1, mats.abs_K.shape[-2]))
        for k in range(N):
            Wk = W[k]
            if self.lin:
                np.maximum(diag[k], 0.0, out=rad)  # |c| + Σ_j |G_ij| + m √Σ_ii = ... + √Σ̃_ii
                np.sqrt(rad, out=rad)
                rad += radG[k]
                self.linearization_variances(k, rad, lin_D, du0)
            self.covariance_step(Wk, Sall[k], Dvec, Y, Sall[k + 1])
        np.multiply(Sall[self.ps2], 1.0 / self.m2, out=self.Spos)
        if self.seg:
            np.matmul(np.matmul(self.T, Sall[self.seg]), self.T.T / self.m2, out=self.S_end)

    # -- batches: one interleaved pass --------------------------------------------------------------
    def interleaved(self, c0, G0, S0, c_zero):
        mats, n, d, N, B, q, cap = self.mats, self.n, self.d, self.N, self.B, self.q, self.cap
        hull, ps, g_used = self.hull, self.ps, self.g_used
        W_at = mats.stepper()
        c, G, Sig0 = self.start(c0, G0, S0, c_zero)
        g = G.shape[-1]
        # Invariant: in both buffers the e rows of every column at or beyond the current count are zero, so a
        # step writes only the ê rows of its bias columns (kept through reductions below).
        Gb = [np.zeros((B, d, cap)), np.zeros((B, d, cap))]
        Gb[0][:, :, :g] = G
        cur = 0
        absbuf = np.empty(B * hull.h * cap)
        hsum = np.empty(B * hull.h)
        hsum_v = hsum.reshape((B,) + hull.shape)
        ones = np.ones(cap)
        Sig = [Sig0, np.empty((B, d, d))]
        Y = np.empty((B, d, mats.width))
        Dvec = np.empty((B, mats.width - d))
        Dvec[...] = self.D0
        lin_D = Dvec[:, mats.lin_slice]
        diag = np.einsum("...ii->...i", Sig[0]), np.einsum("...ii->...i", Sig[1])
        rad = np.empty((B, d))
        du0 = None if self.uses_du else np.zeros((B, 1, mats.abs_K.shape[-2]))
        inv_m2 = 1.0 / self.m2

        def record(k: int, G: np.ndarray, g: int, Sg: np.ndarray) -> None:
            self.Gpos[k, :, :, :g] = G[:, ps, :g]
            if g < g_used:
                self.Gpos[k, :, :, g:] = 0.0
            np.multiply(Sg[self.ps2], inv_m2, out=self.Spos[k])
            if c is not None:
                self.cpos[k] = c[:, ps]

        record(0, Gb[0], g, Sig[0])
        matmul = np.matmul
        for k in range(N):
            Wk = W_at(k)
            Phi = Wk[..., :d]
            Gk = Gb[cur][:, :, :g]
            Sk, out = Sig[k & 1], Sig[(k + 1) & 1]
            if self.lin:
                np.maximum(diag[k & 1], 0.0, out=rad)  # |c| + Σ_j |G_ij| + m √Σ_ii = ... + √Σ̃_ii
                np.sqrt(rad, out=rad)
                if g:  # row sums of |G| as one matrix-vector product over all (candidate, row) pairs
                    sub = absbuf[: B * hull.h * g].reshape((B,) + hull.shape + (g,))
                    np.abs(hull.view(Gk), out=sub)
                    matmul(sub.reshape(-1, g), ones[:g], out=hsum)
                    hull.add(rad, hsum_v)
                if c is not None:
                    rad += np.abs(c)
                self.linearization_variances(k, rad, lin_D, du0)
            self.covariance_step(Wk, Sk, Dvec, Y, out)
            nxt = Gb[1 - cur]
            if g:
                matmul(Phi, Gk, out=nxt[:, :, :g])
            if q:
                nxt[:, n:, g: g + q] = mats.bias[k]
            g += q
            cur = 1 - cur
            if c is not None:
                c = (Phi @ c[..., None])[..., 0]
            if self.schedule[k][1]:
                Gr = self.reduce(Gb[cur][:, :, :g])
                g_old, g = g, Gr.shape[-1]
                Gb[cur][:, :, :g] = Gr
                Gb[cur][:, :n, g:g_old] = 0.0
                Gb[1 - cur][:, :n, g:g_old] = 0.0
            record(k + 1, Gb[cur], g, out)
            if k + 1 == self.seg:
                self.end_at(c, Gb[cur][:, :, :g], out)


def reach(
    reference: Reference,
    dynamics: Dynamics,
    sensor: Sensor,
    estimator: Estimator,
    controller: Controller,
    set_type: SetType,
    m: float,
    start: ReachStart | None = None,
    P0: np.ndarray | None = None,
    linearization: str = "gaussian",
    keep: Sequence[str] = ("position",),
    order: float | None = None,
) -> ReachResult:
    """Eqn (13) along ``reference`` (batch shape ``(...)``) from ``start`` (default ``ξ_0`` built from ``P0``).

    ``keep`` selects which per-step sets to return besides positions: ``"state"``, ``"joint"`` (in ξ).
    ``order`` overrides the set type's reduction order: when a step leaves more than ``order · 2n``
    generators, Girard reduction brings them down to ``order · n``.
    """
    if linearization not in LINEARIZATION_MODES:
        raise InputError(f"linearization: expected one of {', '.join(LINEARIZATION_MODES)}, got {linearization!r}")
    n = dynamics.n_x
    if reference.x.shape[-1] != n or reference.u.shape[-1] != dynamics.n_u:
        raise InputError(
            f"reference: expected states (..., N+1, {n}) and inputs (..., N, {dynamics.n_u}), "
            f"got {reference.x.shape} and {reference.u.shape}"
        )
    if not (np.all(np.isfinite(reference.x)) and np.all(np.isfinite(reference.u))):
        raise InputError("reference: expected finite states and inputs, got NaN or infinity")
    if start is None:
        if P0 is None:
            raise InputError("reach: expected a start set or an initial covariance P0, got neither")
        start = initial_start(set_type, P0, m, n)
    order = float(set_type.order if order is None else order)
    if not order >= 2:
        raise InputError(f"order: expected a reduction order >= 2, got {order}")
    limit = order * 2 * n
    N = reference.n_steps
    pos_dims = list(dynamics.position_dims)
    state_dims = list(range(n))
    # Broadcast the start set over the candidate batch.
    batch = reference.batch_shape
    S = start.joint
    if S.center.shape[:-1] != batch:
        S = S.translate(np.zeros(batch + (2 * n,)))
    general = linearization != "off" and type(sensor).remainder_bound is not Sensor.remainder_bound
    if (getattr(S, "separable", False) and tuple(keep) == ("position",) and not general
            and linearization in ("gaussian", "off")):
        mats = XiSteps(reference, dynamics, sensor, estimator, controller, start.P)
        pos, end = _reach_parts(S, reference, mats, dynamics, m, n, order, limit, pos_dims, linearization)
        seg = reference.segment_end
        return ReachResult(pos.translate(reference.x[..., pos_dims]), None, None, mats.P,
                           ReachStart(end, mats.P[..., seg, :, :]))
    mats = loop_matrices(reference, dynamics, sensor, estimator, controller, start.P)
    # Generators added per step (bias, and the linearization bounds as generators) bound the recorded count.
    q = mats.bias_gens.shape[-1] + (2 * n if linearization == "zonotope" else 0)
    g0 = S.n_generators
    g_cap = max(g0, int(min(g0 + N * q, limit)))
    positions = _Recorder(S, pos_dims, N + 1, g_cap)
    positions.add(S)
    states = _Recorder(S, state_dims, N + 1, g_cap) if "state" in keep else None
    if states is not None:
        states.add(S)
    joints = [S] if "joint" in keep else None
    end = S.copy() if reference.segment_end == 0 else None
    # Linear sensors (the base class's zero remainder) need no sensor-remainder terms: the fused path below.
    if linearization != "off" and not general:
        M_lin = mats.M_lin  # (..., N, 2n, 2n): [M_f, M_fbar]
        abs_K = mats.abs_K
        x_ref = reference.x[..., :-1, None, :]  # (..., N, 1, n): both bounds in one call
        u_ref = reference.u[..., None, :]
        dxb = np.empty(batch + (2, n))
    Phi, noise_cov, bias_gens = mats.Phi, mats.noise_cov, mats.bias_gens
    inv_m = 1.0 / m
    for k in range(N):
        gens = bias_gens[..., k, :, :]
        cov = noise_cov[..., k, :, :]
        if general:
            M_l, bound = _remainder_terms(S, k, reference, mats, dynamics, sensor, m, n)
            active = np.any(bound > 0, axis=tuple(range(bound.ndim - 1)))
            if np.any(active):
                M_l, bound = M_l[..., active], bound[..., active]
                if linearization == "zonotope":
                    gens = np.concatenate([gens, M_l * bound[..., None, :]], axis=-1)
                else:
                    Ml = M_l * (bound / m)[..., None, :]
                    cov = cov + Ml @ np.swapaxes(Ml, -1, -2)
        elif linearization != "off":
            rad, rad_h = _hull_radii(S, m, n)  # ζ and ê = e + ε
            dxb[..., 0, :] = rad[..., :n]
            dxb[..., 1, :] = rad_h
            du = (abs_K[..., k, :, :] @ rad_h[..., :, None])[..., None, :, 0]  # (..., 1, n_u)
            lfs = dynamics.remainder_bound(x_ref[..., k, :, :], u_ref[..., k, :, :], dxb, du)  # (..., 2, n)
            bound = lfs.reshape(lfs.shape[:-2] + (2 * n,))
            if linearization == "zonotope":
                active = np.any(bound > 0, axis=tuple(range(bound.ndim - 1)))
                if np.any(active):
                    gens = np.concatenate([gens, (M_lin[..., k, :, :] * bound[..., None, :])[..., active]], axis=-1)
            elif bound.any():
                # Σ_i (l_i/m)² M_i M_iᵀ; columns with a zero bound add exact zeros.
                Ml = M_lin[..., k, :, :] * (bound * inv_m)[..., None, :]
                cov = cov + Ml @ np.swapaxes(Ml, -1, -2)
        S = S.map_add(Phi[..., k, :, :], gens, cov)
        if S.n_generators > limit:
            # Hysteresis: reduce to half the limit, so a generator is re-boxed rarely (less wrapping) and
            # the reduction's sort runs every few steps rather than every step.
            S = S.reduce(order / 2)
        positions.add(S)
        if states is not None:
            states.add(S)
        if joints is not None:
            joints.append(S.copy())  # the loop's sets share buffers: keep independent copies
        if k + 1 == reference.segment_end:
            end = S.copy()
    pos = positions.result().translate(reference.x[..., pos_dims])
    state = states.result().translate(reference.x) if states is not None else None
    joint = type(joints[0]).stack(joints).linear_map(error_coordinates(n)[1]) if joints is not None else None
    seg = reference.segment_end
    return ReachResult(pos, state, joint, mats.P, ReachStart(end, mats.P[..., seg, :, :]))
