"""The earlier, non-recursive analysis ([14], Eqn 31): the Table I baseline.

Each set is written as a function of *all* uncertainties since time 0,

    ξ_k = T(k,0) ξ_0 ⊕ ⊕_{j<k} T(k,j+1) ([I; LC]_j W ⊕ [0; L]_j V_j ⊕ linearization_j),
    T(k,j) = Φ_{k−1} ⋯ Φ_j,

and recomputed over the whole run for every new segment, so its cost grows with the run's length (every
step multiplies all earlier transition products) while ``reach.reach`` stays flat. It uses the same inputs
and the same set-independent matrices (``reach.loop_matrices``); it keeps every generator (no reduction).
"""

from __future__ import annotations

import numpy as np

from ..contract.errors import InputError
from ..contract.kinds import Controller, Dynamics, Estimator, Reference, Sensor, SetType
from .reach import LINEARIZATION_MODES, LoopMatrices, ReachResult, ReachStart, error_coordinates, loop_matrices


def _remainder(
    c: np.ndarray,
    G: np.ndarray,
    S: np.ndarray,
    k: int,
    reference: Reference,
    mats: LoopMatrices,
    dynamics: Dynamics,
    m: float,
    n: int,
) -> tuple[np.ndarray, np.ndarray]:
    def hull(cc: np.ndarray, GG: np.ndarray, var: np.ndarray) -> np.ndarray:
        return np.abs(cc) + np.sum(np.abs(GG), axis=-1) + m * np.sqrt(np.clip(var, 0, None))

    diag = np.diagonal(S, axis1=-2, axis2=-1)
    e_rad = hull(c[..., :n], G[..., :n, :], diag[..., :n])
    # ζ = [e; ε] and ê = e + ε: the interval hull of ê itself, as reach.reach computes it.
    cross = np.diagonal(S[..., :n, n:], axis1=-2, axis2=-1)
    ehat_rad = hull(c[..., :n] + c[..., n:], G[..., :n, :] + G[..., n:, :], diag[..., :n] + diag[..., n:] + 2 * cross)
    K = mats.K[..., k, :, :]
    du = (np.abs(K) @ ehat_rad[..., None])[..., 0]
    xk, uk = reference.x[..., k, :], reference.u[..., k, :]
    lf = dynamics.remainder_bound(xk, uk, e_rad, du)
    lfbar = dynamics.remainder_bound(xk, uk, ehat_rad, du)
    M = np.concatenate([mats.M_f[..., k, :, :], mats.M_fbar[..., k, :, :]], axis=-1)
    return M, np.concatenate([lf, lfbar], axis=-1)


def reach_nonrecursive(
    reference: Reference,
    dynamics: Dynamics,
    sensor: Sensor,
    estimator: Estimator,
    controller: Controller,
    set_type: SetType,
    m: float,
    P0: np.ndarray,
    linearization: str = "off",
) -> ReachResult:
    """Sets along the whole run ``reference`` (from time 0) by the explicit sums of [14].

    Same outputs as ``reach.reach`` with ``keep=("state", "joint")`` (``joint`` in ξ, ``end`` in ζ). Sensor
    linearization errors are not modelled (the baseline is run on the rover, whose sensor is linear).
    """
    if linearization not in LINEARIZATION_MODES:
        raise InputError(f"linearization: expected one of {', '.join(LINEARIZATION_MODES)}, got {linearization!r}")
    n = dynamics.n_x
    P0 = np.asarray(P0, dtype=float)
    mats = loop_matrices(reference, dynamics, sensor, estimator, controller, P0)
    if mats.offset is not None or mats.spread is not None:
        raise InputError(
            f"reach_nonrecursive: the baseline models filters that evaluate f and h at their estimate "
            f"with no offset; {type(estimator).__name__}.error_model declares "
            f"{'an offset' if mats.offset is not None else 'a spread'}"
        )
    N = reference.n_steps
    batch = reference.batch_shape
    d = 2 * n
    # Same coordinates as reach.reach (ζ = [e; ê − e]); no reduction, so the choice changes nothing here.
    Tz, Tinv = error_coordinates(n)
    S0: np.ndarray = Tz @ np.pad(P0, [(0, 0)] * (P0.ndim - 2) + [(0, n), (0, n)]) @ Tz.T
    S0 = np.broadcast_to(S0, batch + (d, d))
    eye = np.broadcast_to(np.eye(d), batch + (d, d))
    # T[..., j] = T(k, j) for j = 0..k; the sources entering at step j are mapped by T(k, j+1).
    T = np.empty(batch + (N + 1, d, d))
    T[..., 0, :, :] = eye
    q = mats.bias_gens.shape[-1] + (2 * n if linearization == "zonotope" else 0)
    src_gen = np.zeros(batch + (N, d, q))
    src_cov = np.empty(batch + (N, d, d))
    centers, gens, covs = [np.zeros(batch + (d,))], [np.zeros(batch + (d, 0))], [S0]
    for k in range(N):
        # Advance every transition product by Φ_k: T(k+1, j) = Φ_k T(k, j), j <= k; T(k+1, k+1) = I.
        T[..., : k + 1, :, :] = mats.Phi[..., k, None, :, :] @ T[..., : k + 1, :, :]
        T[..., k + 1, :, :] = eye
        g = mats.bias_gens[..., k, :, :]
        c_cov = mats.noise_cov[..., k, :, :]
        if linearization != "off":
            M, bound = _remainder(centers[-1], gens[-1], covs[-1], k, reference, mats, dynamics, m, n)
            if linearization == "zonotope":
                g = np.concatenate([g, M * bound[..., None, :]], axis=-1)
            else:
                Ml = M * (bound / m)[..., None, :]
                c_cov = c_cov + Ml @ np.swapaxes(Ml, -1, -2)
        src_gen[..., k, :, :] = g
        src_cov[..., k, :, :] = c_cov
        # The set at k+1 from all sources since time 0 (nothing is carried over from step k).
        T0 = T[..., 0, :, :]
        Tj = T[..., 1 : k + 2, :, :]
        S = T0 @ S0 @ np.swapaxes(T0, -1, -2) + np.sum(
            Tj @ src_cov[..., : k + 1, :, :] @ np.swapaxes(Tj, -1, -2), axis=-3
        )
        Gk = np.moveaxis(Tj @ src_gen[..., : k + 1, :, :], -3, -2).reshape(batch + (d, (k + 1) * q))
        centers.append(np.zeros(batch + (d,)))
        gens.append(Gk)
        covs.append(S)
    g_max = gens[-1].shape[-1]
    G = np.zeros(batch + (N + 1, d, g_max))
    for k, G_k in enumerate(gens):
        G[..., k, :, : G_k.shape[-1]] = G_k
    joint = set_type.wrap(np.stack(centers, axis=-2), G, np.stack(covs, axis=-3), m=m).linear_map(Tinv)
    pos_dims = list(dynamics.position_dims)
    pos = joint.project(pos_dims).translate(reference.x[..., pos_dims])
    state = joint.project(list(range(n))).translate(reference.x)
    seg = reference.segment_end
    end = set_type.wrap(centers[seg], gens[seg], covs[seg], m=m)
    return ReachResult(pos, state, joint, mats.P, ReachStart(end, mats.P[..., seg, :, :]))
