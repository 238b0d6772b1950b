"""Recursive reachability analysis, Eqn (13), in deviation coordinates, batched over candidate references.

The joint deviation ``ξ_k = [x_k − x̃_k; x̂_k − x̃_k] ∈ R^{2n}`` evolves as (DESIGN §5)

    ξ_{k+1} = Φ_k ξ_k ⊕ [I; LC] W ⊕ [0; L] V ⊕ [I; LC] L^f ⊕ [0; I−LC] L^f̄ ⊕ [0; L] L^h ⊕ [0; −L] L^h̄
    Φ_k     = [[A, −BK], [LCA, A − BK − LCA]]      (A=A_k, B=B_k, K=K_k, L=L_{k+1}, C=C_{k+1})

with ``W = Z(0, ∅, Q)`` and ``V = Z(0, diag(b̄), R)``. Only step-k and step-(k+1) quantities appear, so the
cost per step is constant and a segment starts from the stored set at the previous segment's end.

Everything that does not depend on the set (Φ_k, the noise maps, their covariances, the bias generators) is
computed for all time steps at once; the loop over time steps does one fused map-and-add per step, a
linearization-error bound from the set's interval hull, and a sound order reduction.

Linearization errors (``linearization=``):
- ``"zonotope"`` (default): the Lagrange-remainder bound over the set's m-sigma box enters as bounded
  generators — sound, and on the rover it is tiny (only ``v cos θ``, ``v sin θ`` are nonlinear), so the
  soundness costs almost nothing;
- ``"gaussian"``: the paper's choice, a zero-mean Gaussian with ``σ = bound / m``;
- ``"off"``: ignore them (for linear systems and for the Table I timing baseline).
"""
from __future__ import annotations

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


def initial_start(set_type: SetType, P0: np.ndarray, m: float, n_x: int) -> ReachStart:
    """``ξ_0 = Z(0, ∅, blkdiag(P0, 0))``: the true state is uncertain, the estimate starts on the reference."""
    P0 = np.asarray(P0, dtype=float)
    if P0.shape[-2:] != (n_x, n_x):
        raise InputError(f"P0: expected shape (..., {n_x}, {n_x}), got {P0.shape}")
    cov = np.zeros(P0.shape[:-2] + (2 * n_x, 2 * n_x))
    cov[..., :n_x, :n_x] = P0
    return ReachStart(set_type.wrap(np.zeros(P0.shape[:-2] + (2 * n_x,)), None, cov, m=m), P0)


@dataclass(frozen=True)
class LoopMatrices:
    """Set-independent matrices of Eqn (13) for every step: computed once per reference batch."""

    Phi: np.ndarray  # (..., N, 2n, 2n)
    noise_cov: np.ndarray  # (..., N, 2n, 2n): M_w Q M_wᵀ + M_v R M_vᵀ
    bias_gens: np.ndarray  # (..., N, 2n, g_b): M_v diag(b̄_{k+1}) (all-zero columns dropped)
    M_w: np.ndarray  # (..., N, 2n, n): [I; LC]
    M_fbar: np.ndarray  # (..., N, 2n, n): [0; I − LC]
    M_v: np.ndarray  # (..., N, 2n, n_z): [0; L]
    K: np.ndarray  # (..., N, n_u, n)
    A_cl: np.ndarray  # (..., N, n, n): A − BK
    P: np.ndarray  # (..., N+1, n, n)


def loop_matrices(
    reference: Reference, dynamics: Dynamics, sensor: Sensor, estimator: Estimator, controller: Controller,
    P0: np.ndarray,
) -> LoopMatrices:
    """Φ_k, the noise maps and the bias generators for all ``k`` at once (batched over candidates and time)."""
    x, u = reference.x, reference.u
    n = dynamics.n_x
    A, B = dynamics.jacobians(x[..., :-1, :], u)
    C = sensor.jacobian(x[..., 1:, :])
    K = controller.gains(reference)
    L, P = estimator.gains(reference, P0)
    BK = B @ K
    LC = L @ C
    LCA = LC @ A
    A_cl = A - BK
    shape = A.shape[:-2]
    Phi = np.empty(shape + (2 * n, 2 * n))
    Phi[..., :n, :n] = A
    Phi[..., :n, n:] = -BK
    Phi[..., n:, :n] = LCA
    Phi[..., n:, n:] = A_cl - LCA
    eye = np.broadcast_to(np.eye(n), shape + (n, n))
    M_w = np.concatenate([eye, LC], axis=-2)
    M_v = np.concatenate([np.zeros(L.shape), L], axis=-2)
    M_fbar = np.concatenate([np.zeros(shape + (n, n)), eye - LC], axis=-2)
    Q = np.asarray(dynamics.Q, dtype=float)
    R = np.asarray(sensor.R, dtype=float)
    noise_cov = M_w @ Q @ np.swapaxes(M_w, -1, -2) + M_v @ R @ np.swapaxes(M_v, -1, -2)
    b = sensor.bias_bound(x[..., 1:, :])  # (..., N, n_z)
    active = np.any(b != 0, axis=tuple(range(b.ndim - 1)))
    bias_gens = M_v[..., :, active] * b[..., None, active]
    return LoopMatrices(Phi, noise_cov, bias_gens, M_w, M_fbar, M_v, K, A_cl, P)


def _remainder_terms(
    S: ProbabilisticSet, k: int, reference: Reference, mats: LoopMatrices, dynamics: Dynamics, sensor: Sensor,
    m: float, n: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Linearization-error maps and bounds at step ``k``: ``(M (..., 2n, q), bound (..., q))``, so that the
    error set is ``M · {δ : |δ| <= bound}``."""
    lo, hi = S.box(m)
    rad = np.maximum(np.abs(lo), np.abs(hi))
    e_rad, ehat_rad = rad[..., :n], rad[..., n:]
    K = mats.K[..., k, :, :]
    du_rad = np.abs(K) @ ehat_rad[..., None]
    du_rad = du_rad[..., 0]
    xk, uk = reference.x[..., k, :], reference.u[..., k, :]
    lf = dynamics.remainder_bound(xk, uk, e_rad, du_rad)
    lfbar = dynamics.remainder_bound(xk, uk, ehat_rad, du_rad)
    maps = [mats.M_w[..., k, :, :], mats.M_fbar[..., k, :, :]]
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
    linearization: str = "zonotope",
    keep: Sequence[str] = ("position",),
    order: float | None = None,
) -> ReachResult:
    """Eqn (13) along ``reference`` (batch shape ``(...)``) from ``start`` (default ``ξ_0`` built from ``P0``).

    ``keep`` selects which per-step sets to return besides positions: ``"state"``, ``"joint"``.
    ``order`` overrides the set type's reduction order.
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
    mats = loop_matrices(reference, dynamics, sensor, estimator, controller, start.P)
    N = reference.n_steps
    pos_dims = list(dynamics.position_dims)
    state_dims = list(range(n))
    # Broadcast the start set over the candidate batch.
    batch = reference.batch_shape
    S = start.joint
    if S.center.shape[:-1] != batch:
        S = S.translate(np.zeros(batch + (2 * n,)))
    positions = [S.project(pos_dims)]
    states = [S.project(state_dims)] if "state" in keep else None
    joints = [S] if "joint" in keep else None
    end = S if reference.segment_end == 0 else None
    for k in range(N):
        if linearization != "off":
            M_lin, bound = _remainder_terms(S, k, reference, mats, dynamics, sensor, m, n)
            active = np.any(bound > 0, axis=tuple(range(bound.ndim - 1)))
        else:
            active = None
        gens = mats.bias_gens[..., k, :, :]
        cov = mats.noise_cov[..., k, :, :]
        if active is not None and np.any(active):
            M_lin, bound = M_lin[..., active], bound[..., active]
            if linearization == "zonotope":
                gens = np.concatenate([gens, M_lin * bound[..., None, :]], axis=-1)
            else:
                sig = bound / m
                Ml = M_lin * sig[..., None, :]
                cov = cov + Ml @ np.swapaxes(Ml, -1, -2)
        S = S.map_add(mats.Phi[..., k, :, :], gens, cov).reduce(order)
        positions.append(S.project(pos_dims))
        if states is not None:
            states.append(S.project(state_dims))
        if joints is not None:
            joints.append(S)
        if k + 1 == reference.segment_end:
            end = S
    set_cls = type(positions[0])
    pos = set_cls.stack(positions).translate(reference.x[..., pos_dims])
    state = set_cls.stack(states).translate(reference.x) if states is not None else None
    joint = set_cls.stack(joints) if joints is not None else None
    seg = reference.segment_end
    return ReachResult(pos, state, joint, mats.P, ReachStart(end, mats.P[..., seg, :, :]))
