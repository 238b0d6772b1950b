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
  (:func:`_reach_parts`): generators kept as rows, covariances written in place, the ê = e + ε hull from the
  generator rows and four covariance entries instead of mapping the set;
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


def error_coordinates(n_x: int) -> tuple[np.ndarray, np.ndarray]:
    """``(T, T⁻¹)`` with ``ζ = T ξ = [e; ê − e]``."""
    eye, zero = np.eye(n_x), np.zeros((n_x, n_x))
    return np.block([[eye, zero], [-eye, eye]]), np.block([[eye, zero], [eye, eye]])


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


@functools.lru_cache(maxsize=16)
def _hull_maps(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``Hxᵀ (2n, 2n)`` with ``Hx ζ = [e; ê]`` (``Hx = [[I, 0], [I, I]]``) and ``W (4n², 2n)`` picking
    ``diag(Hx Σ Hxᵀ)`` from the flattened ``Σ``: ``Σ_ii`` and ``Σ_ii + Σ_{n+i,n+i} + Σ_{i,n+i} + Σ_{n+i,i}``."""
    d = 2 * n
    eye = np.eye(n)
    HxT = np.block([[eye, eye], [np.zeros((n, n)), eye]])
    W = np.zeros((d * d, 2 * n))
    for i in range(n):
        W[i * d + i, i] = 1.0
        for a, b in ((i, i), (n + i, n + i), (i, n + i), (n + i, i)):
            W[a * d + b, n + i] = 1.0
    HxT.setflags(write=False)
    W.setflags(write=False)
    return HxT, W


def _reach_parts(
    S: ProbabilisticSet, reference: Reference, mats: LoopMatrices, dynamics: Dynamics, m: float, n: int,
    order: float, limit: float, pos_dims: list[int], linearization: str,
) -> tuple[ProbabilisticSet, ProbabilisticSet | None]:
    """The loop of :func:`reach` on the raw parts ``(c, G, Σ)`` of a ``separable`` set (position sets only,
    ``gaussian`` or ``off`` linearization, linear sensor). Same arithmetic as the generic loop, organised
    for few numpy calls per step: generators are kept as rows (``Gᵀ``, so a map is ``Gᵀ Φᵀ`` on contiguous
    blocks and a new step appends rows), covariances of every step are written in place into one
    time-major array, and the position parts are recorded into arrays preallocated for all steps.
    Returns ``(positions in ζ (before translation), end set)``."""
    N = reference.n_steps
    batch = reference.batch_shape
    d = 2 * n
    c0, G0, S0 = S.parts()
    g = G0.shape[-1]
    q = mats.bias_gens.shape[-1]
    cap = max(g + q, int(min(g + N * q, limit + q)))
    rec_cap = max(g, int(min(g + N * q, limit)))
    GT = [np.empty(batch + (cap, d)), np.empty(batch + (cap, d))]
    cur = 0
    GT[0][..., :g, :] = np.swapaxes(G0, -1, -2)
    ps = slice(pos_dims[0], pos_dims[0] + len(pos_dims)) if pos_dims == list(
        range(pos_dims[0], pos_dims[0] + len(pos_dims))) else np.asarray(pos_dims)
    Sig = [np.empty(batch + (d, d)), np.empty(batch + (d, d))]  # ping-pong covariances
    Sig[0][...] = S0
    p_ = len(pos_dims)
    Spos = np.empty((N + 1,) + batch + (p_, p_))  # time-major position covariances
    Spos[0] = S0[..., ps, ps] if isinstance(ps, slice) else S0[..., ps[:, None], ps]
    c_zero = not np.any(c0)
    c = np.broadcast_to(c0, batch + (d,))
    p = len(pos_dims)
    Gpos = np.zeros((N + 1,) + batch + (rec_cap, p))  # generator rows of the position sets
    cpos = None if c_zero else np.empty((N + 1,) + batch + (p,))
    if cpos is not None:
        cpos[0] = c[..., ps]
    Gpos[0][..., :g, :] = GT[0][..., :g, ps]
    g_used = g
    seg = reference.segment_end
    end = S.copy() if seg == 0 else None
    lin = linearization != "off"
    if lin:
        HxT, W = _hull_maps(n)
        abs_K = mats.abs_K
        # Few candidates: the outer products M_i M_iᵀ of every step up front, so a step's linearization
        # covariance Σ_i (l_i/m)² M_i M_iᵀ is one vector-matrix product.
        outer = None
        if int(np.prod(batch, dtype=np.int64)) * N * d * d * d <= 1 << 18:
            M_lin = mats.M_lin
            outer = np.einsum("...ai,...bi->...iab", M_lin, M_lin).reshape(M_lin.shape[:-2] + (d, d * d))
            outer *= 1.0 / (m * m)  # Σ_i l_i² (M_i M_iᵀ / m²)
            outer_k = [outer[..., k, :, :] for k in range(N)]
            sq = batch + (d, d)
        else:
            J_k = [mats.J[..., k, :, :] for k in range(N)]

            def diag_view(a: np.ndarray) -> np.ndarray:  # writable diagonal of the top-left block
                return np.einsum("...ii->...i", a[..., :n, :n])
        W = W * (m * m)  # m·√v as √(m² v)
        row = (1, d)
        x_ref = reference.x[..., :-1, None, :]
        u_ref = reference.u[..., None, :]
        absK_k = [abs_K[..., k, :, :] for k in range(N)]
        x_k = [x_ref[..., k, :, :] for k in range(N)]
        u_k = [u_ref[..., k, :, :] for k in range(N)]
        inv_m = 1.0 / m
    # Per-step views, made once (indexing a (..., N, ·) view costs more than the small ops it feeds).
    Phi_k = [mats.Phi[..., k, :, :] for k in range(N)]
    # Φᵀ of every step as contiguous blocks (BLAS reads them ~2x faster than transposed views); loop_matrices
    # stores Φᵀ contiguously, so this is a view.
    PhiT_k = list(np.ascontiguousarray(np.moveaxis(mats.Phi, -3, 0).swapaxes(-1, -2)))
    if batch:  # add the noise by blocks (materializing all of noise_cov costs more than these adds)
        Qn, JQ, NN = mats.noise_blocks
        JQ_k = [JQ[..., k, :, :] for k in range(N)]
        NN_k = [NN[..., k, :, :] for k in range(N)]
    else:
        noise_k = [mats.noise_cov[..., k, :, :] for k in range(N)]
    biasT_k = [mats.bias_gens[..., k, :, :].swapaxes(-1, -2) for k in range(N)]
    flat = batch + (d * d,)
    pair = batch + (2, n)
    matmul = np.matmul
    for k in range(N):
        Gk = GT[cur][..., :g, :]
        Sk = Sig[k & 1]
        Ph, PhT = Phi_k[k], PhiT_k[k]
        out = Sig[(k + 1) & 1]
        matmul(matmul(Ph, Sk), PhT, out=out)
        if batch:
            out[..., :n, :n] += Qn
            out[..., n:, :n] -= JQ_k[k]
            out[..., :n, n:] -= JQ_k[k].swapaxes(-1, -2)
            out[..., n:, n:] += NN_k[k]
        else:
            out += noise_k[k]
        if lin:
            # interval-hull radii of e and ê = e + ε (generators + m-sigma of the covariance)
            rad = matmul(Sk.reshape(flat), W)
            np.maximum(rad, 0.0, out=rad)
            np.sqrt(rad, out=rad)
            if g:
                Ax = matmul(Gk, HxT)
                rad += np.einsum("...gi->...i", np.abs(Ax, out=Ax))
            if not c_zero:
                rad += np.abs(c @ HxT)
            du = matmul(absK_k[k], rad[..., n:, None])[..., None, :, 0]
            lfs = dynamics.remainder_bound(x_k[k], u_k[k], rad.reshape(pair), du)
            # Σ_i (l_i/m)² M_i M_iᵀ (columns with a zero bound add exact zeros)
            if outer is not None:
                out += matmul(np.square(lfs.reshape(lfs.shape[:-2] + row)), outer_k[k]).reshape(sq)
            else:
                # M_lin = [[I, 0], [−J, J]]: Σ_i s_i² M_i M_iᵀ = [[D_a, −D_a Jᵀ], [−J D_a, J (D_a + D_b) Jᵀ]]
                # with a = (l^f/m)², b = (l^f̄/m)² (no (..., N, 2n, 2n) array of M_lin needed)
                ab = np.square(lfs * inv_m)  # (..., 2, n)
                a_ = ab[..., 0, :]
                Jk = J_k[k]
                JDa = Jk * a_[..., None, :]
                diag_view(out)[...] += a_
                out[..., n:, :n] -= JDa
                out[..., :n, n:] -= JDa.swapaxes(-1, -2)
                out[..., n:, n:] += matmul(Jk * (a_ + ab[..., 1, :])[..., None, :], Jk.swapaxes(-1, -2))
        nxt = GT[1 - cur]
        if g:
            matmul(Gk, PhT, out=nxt[..., :g, :])
        if q:
            nxt[..., g : g + q, :] = biasT_k[k]
        g += q
        cur = 1 - cur
        if not c_zero:
            c = (Ph @ c[..., None])[..., 0]
        if g > limit:
            red = S.like(c, np.swapaxes(GT[cur][..., :g, :], -1, -2), out).reduce(order / 2)
            Gr = red.parts()[1]
            g = Gr.shape[-1]
            GT[cur][..., :g, :] = np.swapaxes(Gr, -1, -2)
        Gpos[k + 1][..., :g, :] = GT[cur][..., :g, ps]
        Spos[k + 1] = out[..., ps, ps] if isinstance(ps, slice) else out[..., ps[:, None], ps]
        g_used = max(g_used, g)
        if cpos is not None:
            cpos[k + 1] = c[..., ps]
        if k + 1 == seg:
            end = S.like(np.array(c), np.ascontiguousarray(np.swapaxes(GT[cur][..., :g, :], -1, -2)), out.copy())
    # (N+1, ..., ·) -> (..., N+1, ·)
    Gp = np.swapaxes(np.moveaxis(Gpos[..., :g_used, :], 0, -3), -1, -2)
    Sp = np.moveaxis(Spos, 0, -3)
    cp = np.zeros(batch + (N + 1, p)) if cpos is None else np.moveaxis(cpos, 0, -2)
    return S.like(cp, Gp, Sp), end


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
    mats = loop_matrices(reference, dynamics, sensor, estimator, controller, start.P)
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
        pos, end = _reach_parts(S, reference, mats, dynamics, m, n, order, limit, pos_dims, linearization)
        seg = reference.segment_end
        return ReachResult(pos.translate(reference.x[..., pos_dims]), None, None, mats.P,
                           ReachStart(end, mats.P[..., seg, :, :]))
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
