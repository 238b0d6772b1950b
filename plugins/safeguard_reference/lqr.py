"""The ``lqr`` controller: time-varying LQR gains from the DARE at each reference point (paper's code).

``K_k = (R + Bᵀ P B)⁻¹ Bᵀ P A`` with ``P`` the stabilizing solution of the DARE for ``(A_k, B_k)`` at
``(x̃_k, ũ_k)``, solved by ``scipy.linalg.solve_discrete_are``.

* Not stabilizable (the rover at ``v = 0``: its lateral position cannot be steered): the DARE has no
  stabilizing solution (scipy returns a meaningless one without complaint), so we solve it on the
  controllable subspace (Kalman decomposition from the SVD of ``[B, AB, …]``) and put zero gain on the
  uncontrollable directions.
* Fast path for the ``dubins`` rover with a rotation-invariant position weight (``Q_xx = Q_yy``, no
  position cross terms): with ``T(θ) = blkdiag(Rot(−θ), I)``, ``A(θ, v) = T⁻¹ A(0, v) T`` and ``T⁻¹B = B``,
  ``TᵀQT = Q``, so ``P(θ, v) = Tᵀ P(0, v) T`` and ``K(θ, v) = K_body(v) T(θ)`` exactly. ``K_body`` is
  analytic in ``v`` on each side of 0 and is tabulated by Chebyshev interpolation on ``[−v_max, 0)`` and
  ``(0, v_max]``; the table is verified against the DARE at independent points at construction and
  speeds outside the table, or where the verification fails, fall back to the DARE.

``horizon`` chooses the gains for any dynamics:

* ``"pointwise"`` (default, the paper's code): the DARE gain at each reference point, as above.
* ``"finite"``: the finite-horizon time-varying LQR along the reference, the exact optimum of
  ``Σ_{k<N} (δx_kᵀ Q δx_k + δu_kᵀ R δu_k) + δx_Nᵀ P_N δx_N`` for the deviation dynamics
  ``δx_{k+1} = A_k δx_k + B_k δu_k``: the backward Riccati difference recursion
  ``K_k = (R + B_kᵀP_{k+1}B_k)⁻¹B_kᵀP_{k+1}A_k``, ``P_k = Q + A_kᵀP_{k+1}A_k − A_kᵀP_{k+1}B_k K_k`` from the
  terminal cost ``P_N``, the DARE solution at the reference's final point (``A, B`` at ``(x̃_N, ũ_{N−1})``: the
  tail ends at rest holding its last input; on a pair that is not stabilizable the DARE on the controllable
  subspace, zero cost on the uncontrollable directions, as in :func:`dare_cost`). Terminal pairs are rounded to
  40 bits below their largest entry (:func:`terminal_pair`: tails that end at rest agree only up to rounding),
  identical rounded pairs share one DARE (a batch whose tails end in the same state costs one) and a controller
  remembers the DAREs it solved (the next segment's batch usually costs none). The recursion runs as one
  compiled loop over candidates and steps (:func:`riccati_gains`, split over threads). Generic: it reads only the
  Jacobians. For a robot whose Jacobians vary along every reference (a quadrotor) the pointwise gains cost one
  DARE per candidate and step (seconds per batch), these one DARE per batch (milliseconds). The gains differ
  from the pointwise ones (they look ahead along the reference); with a constant ``(A, B)`` they are the DARE
  gain (``P_N`` is the recursion's fixed point).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
import scipy.linalg

from safeguard_core.analysis.threads import for_each_range
from safeguard_core.contract.checks import as_covariance, as_positive_scalar
from safeguard_core.contract.errors import InputError, SafeguardError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import Controller, Dynamics, Reference

from .dynamics import Dubins

__all__ = ["HORIZONS", "LQR", "dare_cost", "dare_gain", "riccati_gains", "terminal_pair"]

# Relative singular-value threshold of the controllability matrix below which a direction counts as
# uncontrollable. For the rover σ_min/σ_max ≈ 0.214·|v|, so this treats |v| < ~1e-4 m/s as stopped: below it
# scipy's DARE (even preconditioned) no longer gives K to 1e-8 (measured: 5e-9 at 1e-5 m/s, 5e-7 at 1e-7 m/s).
CONTROLLABILITY_RTOL = 2e-5


def _controllability_svd(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left singular vectors ``U (n, n)`` and singular values ``s (n,)`` of ``[B, AB, …, Aⁿ⁻¹B]``."""
    blocks, M = [], B
    for _ in range(A.shape[0]):
        blocks.append(M)
        M = A @ M
    U, s, _ = np.linalg.svd(np.concatenate(blocks, axis=1))
    s = np.concatenate([s, np.zeros(A.shape[0] - s.size)]) if s.size < A.shape[0] else s[: A.shape[0]]
    return U, s


def _dare_reduced(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray):
    """``(P_s, A_c, B_c, V⁻¹)``: scipy's DARE on the preconditioned controllable subspace ``x = V x_s`` (see
    :func:`dare_gain`), or None when nothing is controllable."""
    U, s = _controllability_svd(A, B)
    if s[0] <= 0:
        return None
    scale = s / s[0]
    keep = scale > CONTROLLABILITY_RTOL
    V = U[:, keep] * scale[keep]  # S restricted to the controllable subspace: x = V x_s
    Vinv = (U[:, keep] / scale[keep]).T  # left inverse on that subspace
    Ac, Bc, Qc = Vinv @ A @ V, Vinv @ B, V.T @ Q @ V
    try:
        P = scipy.linalg.solve_discrete_are(Ac, Bc, Qc, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SafeguardError(f"lqr: the DARE has no stabilizing solution at this reference point ({exc})") from None
    return P, Ac, Bc, Vinv


def dare_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """LQR gain ``(n_u, n_x)`` for one ``(A, B)`` from scipy's DARE.

    Preconditioned by the change of coordinates ``x = S x_s``, ``S = U diag(σ/σ₁) Uᵀ`` built from the
    controllability matrix's SVD (exact in exact arithmetic: ``K = K_s S⁻¹``): it shrinks weakly
    controllable directions (the rover's lateral position at small speed), where the plain DARE loses up to
    8 digits. Directions with ``σ/σ₁ <= CONTROLLABILITY_RTOL`` are uncontrollable: the DARE is solved on the
    controllable subspace and those directions get zero gain.
    """
    reduced = _dare_reduced(A, B, Q, R)
    if reduced is None:
        return np.zeros((B.shape[1], A.shape[0]))
    P, Ac, Bc, Vinv = reduced
    Ks = np.linalg.solve(R + Bc.T @ P @ Bc, Bc.T @ P @ Ac)
    return Ks @ Vinv


def dare_cost(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The DARE solution ``P (n_x, n_x)`` for one ``(A, B)`` (the infinite-horizon cost-to-go ``xᵀPx``), by the
    same preconditioned route as :func:`dare_gain`: ``P = S⁻ᵀ P_s S⁻¹``. On a pair that is not stabilizable it is
    the cost-to-go of the controllable part alone (``V⁻ᵀ P_s V⁻¹`` on the controllable subspace, zero on the
    uncontrollable directions; all zero when nothing is controllable). Symmetric."""
    n = A.shape[0]
    reduced = _dare_reduced(A, B, Q, R)
    if reduced is None:
        return np.zeros((n, n))
    Ps, _, _, Vinv = reduced
    P = Vinv.T @ Ps @ Vinv
    return 0.5 * (P + P.T)


def terminal_pair(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``[A.ravel(), B.ravel()]`` per candidate, ``(C, n² + n·m)``, each entry rounded to the nearest multiple of
    ``2^(e − TERMINAL_BITS)``, ``2^e`` the power of two at or above the pair's largest entry magnitude (a grid set by
    the pair alone, so the rounded pair does not depend on the batch it comes in).

    Why: tails that end "at rest" reach the same state only up to rounding (the quadrotor's exact stop leaves a
    roll of 1e-32 and a thrust 2e-15 off ``g``), and every last bit would otherwise be a DARE of its own. The
    rounding moves an entry by at most ``2^−TERMINAL_BITS`` (≈ 1e-12) of the largest one; the terminal cost moves
    by about that times the DARE's condition number."""
    n, m = A.shape[-1], B.shape[-1]
    flat = np.concatenate([np.reshape(A, (-1, n * n)), np.reshape(B, (-1, n * m))], axis=1).astype(float)
    top = np.max(np.abs(flat), axis=1, keepdims=True)
    _, e = np.frexp(np.where(top > 0, top, 1.0))  # top < 2^e
    grid = np.ldexp(1.0, e - TERMINAL_BITS)  # a power of two: the division and the product below are exact
    return np.round(flat / grid) * grid + 0.0  # (+ 0.0: −0 and 0 become the same bytes)


def _unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(unique rows, inverse)`` of a float64 matrix, ``rows == unique[inverse]``, by an exact integer hash of each
    row's bits (wrapping products with fixed odd multipliers: equal rows, equal hashes) sorted as one 1-D array;
    a hash collision (checked) falls back to ``np.unique(axis=0)``, whose row sort is ~20x slower."""
    bits = np.ascontiguousarray(rows).view(np.uint64)
    mult = np.random.default_rng(0x5AFE).integers(1, 2**63, size=bits.shape[1], dtype=np.uint64) | np.uint64(1)
    _, first, inverse = np.unique((bits * mult).sum(axis=1, dtype=np.uint64), return_index=True, return_inverse=True)
    inverse = np.ravel(inverse)
    if np.array_equal(bits, bits[first[inverse]]):
        return rows[first], inverse
    uniq, inverse = np.unique(rows, axis=0, return_inverse=True)
    return uniq, np.ravel(inverse)


def riccati_gains(A: Any, B: Any, Q: Any, R: Any, P_terminal: Any) -> np.ndarray:
    """Finite-horizon time-varying LQR gains ``K (..., N, n_u, n_x)`` by the backward Riccati recursion
    ``K_k = (R + B_kᵀP_{k+1}B_k)⁻¹B_kᵀP_{k+1}A_k``, ``P_k = Q + A_kᵀP_{k+1}A_k − A_kᵀP_{k+1}B_k K_k`` from
    ``P_N = P_terminal``: the optimal feedback ``δu_k = −K_k δx_k`` of ``Σ_{k<N} (δx_kᵀQδx_k + δu_kᵀRδu_k) +
    δx_NᵀP_Nδx_N`` subject to ``δx_{k+1} = A_k δx_k + B_k δu_k``.

    ``A (..., N, n, n)``, ``B (..., N, n, m)``, ``P_terminal (..., n, n)`` (batch dims broadcast), ``Q (n, n)``
    symmetric PSD, ``R (m, m)`` symmetric PD, ``P_terminal`` symmetric PSD (trusted, not checked). One compiled
    loop over candidates (split over threads) and steps; the ``m x m`` solve is a Cholesky factorization.
    Raises :class:`~safeguard_core.contract.errors.SafeguardError` when ``R + BᵀPB`` is not numerically positive
    definite
    (``P`` overflowed)."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    P_terminal = np.asarray(P_terminal, dtype=float)
    Q, R = np.asarray(Q, dtype=float), np.asarray(R, dtype=float)
    n, m, N = A.shape[-1], B.shape[-1], A.shape[-3]
    if (
        A.shape[-2:] != (n, n)
        or B.shape[-3:] != (N, n, m)
        or P_terminal.shape[-2:] != (n, n)
        or Q.shape != (n, n)
        or R.shape != (m, m)
    ):
        raise InputError(
            f"riccati_gains: expected A (..., N, n, n), B (..., N, n, m), Q (n, n), R (m, m) and "
            f"P_terminal (..., n, n), got {A.shape}, {B.shape}, {Q.shape}, {R.shape} "
            f"and {P_terminal.shape}"
        )
    batch = np.broadcast_shapes(A.shape[:-3], B.shape[:-3], P_terminal.shape[:-2])
    count = math.prod(batch)
    K = np.empty((count, N, m, n))
    if count == 0 or N == 0:
        return K.reshape(batch + (N, m, n))

    def flat(a: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:  # writable C-contiguous: one specialization
        if a.shape != batch + tail:
            a = np.broadcast_to(a, batch + tail)  # a read-only view: np.require copies it
        return np.require(a, float, ["C", "W"]).reshape((count,) + tail)

    if P_terminal.ndim == 2:  # one terminal cost for every candidate: no copies
        P_end, index = np.require(P_terminal, float, ["C", "W"])[None], np.zeros(count, dtype=np.intp)
    else:
        P_end, index = flat(P_terminal, (n, n)), np.arange(count, dtype=np.intp)
    failed = np.zeros(count, dtype=np.bool_)
    for_each_range(
        count,
        _compiled_riccati(),
        ((0,) * n, (0,) * m),
        flat(A, (N, n, n)),
        flat(B, (N, n, m)),
        np.require(Q, float, ["C", "W"]),
        np.require(R, float, ["C", "W"]),
        P_end,
        index,
        K,
        failed,
    )
    if failed.any():
        raise SafeguardError(
            f"lqr: the Riccati recursion lost positive definiteness of R + BᵀPB in "
            f"{int(failed.sum())} of {count} reference(s) (the cost-to-go overflowed)"
        )
    return K.reshape(batch + (N, m, n))


# Speeds at or above this are controllable by a wide margin (the rank test fails only below ~1e-4 m/s).
SLOW_SPEED = 1e-2

#: The ``horizon`` modes: the DARE gain at each reference point, or the finite-horizon LQR along the reference.
HORIZONS = ("pointwise", "finite")
#: Terminal costs (DARE solutions) a controller remembers for the finite horizon before it starts over.
DARE_CACHE_SIZE = 4096
#: Terminal pairs are rounded to this many bits below their largest entry before the DARE (:func:`terminal_pair`).
TERMINAL_BITS = 40


class LQR(Controller):
    """Time-varying LQR tracking gains with state weight ``Q`` and input weight ``R``."""

    def __init__(
        self,
        Q: Any = (1.0, 1.0, 5.0, 50.0),
        R: Any = (5.0, 1.0),
        *,
        dynamics: Dynamics,
        fast: bool | str = "auto",
        table_nodes: int = 24,
        table_tol: float = 1e-9,
        horizon: str = "pointwise",
    ) -> None:
        if dynamics is None:
            raise InputError("lqr: needs the dynamics component (dependency dynamics=)")
        self.dynamics = dynamics
        self.Q = as_covariance("Q", Q, dynamics.n_x)
        self.R = as_covariance("R", R, dynamics.n_u, positive_definite=True)
        if not (isinstance(fast, (bool, np.bool_)) or (isinstance(fast, str) and fast == "auto")):
            raise InputError(f'fast: expected "auto", true or false, got {fast!r}')
        if not isinstance(horizon, str) or horizon not in HORIZONS:
            raise InputError(f"horizon: expected one of {', '.join(HORIZONS)}, got {horizon!r}")
        self.horizon = horizon
        if (
            isinstance(table_nodes, bool)
            or not isinstance(table_nodes, (int, np.integer))
            or not 2 <= table_nodes <= 200
        ):
            raise InputError(f"table_nodes: expected an integer in [2, 200], got {table_nodes!r}")
        self.table_nodes = int(table_nodes)
        self.table_tol = as_positive_scalar("table_tol", table_tol)
        Qp = self.Q
        # the rover's table path (pointwise gains only): "auto" takes it where it applies; true demands it
        applies = (
            horizon == "pointwise"
            and type(dynamics) is Dubins
            and Qp[0, 0] == Qp[1, 1]
            and Qp[0, 1] == 0.0
            and not np.any(Qp[0:2, 2:])
            and not np.any(Qp[2:, 0:2])
        )
        if fast is True and not applies:
            raise InputError(
                'fast: the table path exists only for the rover\'s dynamics (dubins) with horizon = "pointwise" and '
                f'Q isotropic in x, y; got {type(dynamics).__name__} with horizon = {horizon!r} (leave fast = "auto")'
            )
        self.fast = bool(applies) if isinstance(fast, str) else bool(fast) and applies
        self._table: dict[str, Any] | None = None
        self._dare_cache: dict[bytes, np.ndarray] = {}  # terminal costs of the finite horizon, per exact (A, B)

    def __repr__(self) -> str:
        return (
            f"LQR(Q={np.diag(self.Q).tolist()}, R={np.diag(self.R).tolist()}, fast={self.fast}, "
            f"horizon={self.horizon!r})"
        )

    # -- exact path -------------------------------------------------------------------------------
    def gain_at(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The DARE gain at one state/input pair."""
        A, B = self.dynamics.jacobians(np.asarray(x, dtype=float), np.asarray(u, dtype=float))
        return dare_gain(A, B, self.Q, self.R)

    def gains_exact(self, reference: Reference) -> np.ndarray:
        """``K (..., N, n_u, n_x)`` by one DARE per distinct ``(A_k, B_k)`` (the trusted reference path)."""
        A, B = self.dynamics.jacobians(reference.x[..., :-1, :], reference.u)
        n, m = A.shape[-1], B.shape[-1]
        flat = np.concatenate([A.reshape(-1, n * n), B.reshape(-1, n * m)], axis=1)
        uniq, inverse = np.unique(flat, axis=0, return_inverse=True)
        if not len(uniq):  # a reference without steps has no gains
            return np.zeros(reference.u.shape[:-1] + (m, n))
        Ks = np.stack([dare_gain(r[: n * n].reshape(n, n), r[n * n :].reshape(n, m), self.Q, self.R) for r in uniq])
        return Ks[np.ravel(inverse)].reshape(A.shape[:-2] + (m, n))

    # -- fast path (rover) ------------------------------------------------------------------------
    def _body_gain(self, v: float) -> np.ndarray:
        A, B = self.dynamics.jacobians(np.array([0.0, 0.0, 0.0, v]), np.zeros(2))
        return dare_gain(A, B, self.Q, self.R)

    def _build_table(self) -> dict[str, Any]:
        """Chebyshev tables of ``K_body(v)`` on ``[−v_max, 0)`` and ``(0, v_max]``, verified against the DARE."""
        dyn = self.dynamics
        vmax = float(max(abs(dyn.param_low[1]), abs(dyn.param_high[1])))
        n = self.table_nodes
        pieces = []
        for lo, hi in ((-vmax, 0.0), (0.0, vmax)):
            t = np.cos(np.pi * (np.arange(n) + 0.5) / n)  # Chebyshev points of the first kind
            v = 0.5 * (hi + lo) + 0.5 * (hi - lo) * t
            K = np.stack([self._body_gain(vi) for vi in v])  # (n, n_u, n_x)
            coef = np.polynomial.chebyshev.chebfit(t, K.reshape(n, -1), n - 1)  # (n, n_u*n_x)
            # Independent check at points between the nodes (and close to both ends).
            tc = np.cos(np.pi * np.arange(1, n) / n)
            vc = 0.5 * (hi + lo) + 0.5 * (hi - lo) * tc
            Kc = np.stack([self._body_gain(vi) for vi in vc]).reshape(len(vc), -1)
            err = float(np.max(np.abs(np.polynomial.chebyshev.chebval(tc, coef).T - Kc)))
            pieces.append({"lo": lo, "hi": hi, "coef": coef, "verified_error": err, "ok": err <= self.table_tol})
        stop = (self._stop_speed(-1.0), self._stop_speed(1.0))
        return {
            "vmax": vmax,
            "pieces": pieces,
            "stopped": self._body_gain(0.0),
            "stop_speeds": stop,
            "slow": [self._slow_piece(-stop[0], 0.0), self._slow_piece(0.0, stop[1])],
        }

    def _slow_piece(self, lo: float, hi: float, nodes: int = 4) -> dict[str, Any]:
        """Chebyshev table of the reduced-DARE gain on the stopped speeds ``(lo, hi)`` strictly inside (``|v|``
        below the stop speed: the controllability test fails and the DARE runs on the controllable subspace;
        braking tails end there). Verified against the DARE at interior points and within 1e-3 of both ends."""
        t = np.cos(np.pi * (np.arange(nodes) + 0.5) / nodes)
        v = 0.5 * (hi + lo) + 0.5 * (hi - lo) * t
        K = np.stack([self._body_gain(vi) for vi in v]).reshape(nodes, -1)
        coef = np.polynomial.chebyshev.chebfit(t, K, nodes - 1)
        tc = np.concatenate([np.cos(np.pi * np.arange(1, nodes) / nodes), [-0.999, 0.999]])
        vc = 0.5 * (hi + lo) + 0.5 * (hi - lo) * tc
        Kc = np.stack([self._body_gain(vi) for vi in vc]).reshape(len(vc), -1)
        err = float(np.max(np.abs(np.polynomial.chebyshev.chebval(tc, coef).T - Kc)))
        return {"lo": lo, "hi": hi, "coef": coef, "verified_error": err, "ok": err <= self.table_tol}

    def _stop_speed(self, sign: float) -> float:
        """Largest ``|v|`` (on the side ``sign``) at which the body-frame pair fails the controllability test of
        :func:`dare_gain`, by bisection: the test's ``σ_min/σ_max`` grows with ``|v|`` (≈ 0.214·|v|), so a speed
        is uncontrollable exactly when ``|v|`` is at most this. Replaces a per-point SVD for slow speeds."""

        def fails(speed: float) -> bool:
            A0, B0 = self.dynamics.jacobians(np.array([[0.0, 0.0, 0.0, sign * speed]]), np.zeros((1, 2)))
            return bool(self._uncontrollable(A0, B0)[0])

        lo, hi = 0.0, SLOW_SPEED  # fails(lo) (at rest), not fails(hi)
        if not fails(1e-300) or fails(hi):
            raise SafeguardError("lqr: the controllability test is not monotone in the speed near 0")
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid in (lo, hi):
                break
            if fails(mid):
                lo = mid
            else:
                hi = mid
        return lo

    @property
    def table(self) -> dict[str, Any]:
        """The fast path's ``K_body(v)`` tables (built on first use), with their verified error."""
        if self._table is None:
            self._table = self._build_table()
        return self._table

    def _gains_fast(self, reference: Reference) -> np.ndarray:
        """``K(θ, v) = K_body(v) T(θ)`` from the tables, compiled (``_compiled_table_gains``); speeds the
        tables do not cover (outside them, failed verification, or slow but not at rest) take the DARE."""
        table = self.table
        x = reference.x[..., :-1, :]
        th = np.require(x[..., 2], float, ["C", "W"]).reshape(-1)  # one compiled specialization
        v = np.require(x[..., 3], float, ["C", "W"]).reshape(-1)
        (p_neg, p_pos), (s_neg, s_pos), stop = table["pieces"], table["slow"], table["stop_speeds"]
        K = np.empty((v.size, 2, 4))
        todo = np.empty(v.size, dtype=np.bool_)
        stopped_gain = np.require(table["stopped"], float, ["C", "W"])
        for_each_range(
            v.size,
            _compiled_table_gains(),
            th,
            v,
            p_neg["coef"],
            p_pos["coef"],
            p_neg["lo"],
            p_pos["hi"],
            bool(p_neg["ok"]),
            bool(p_pos["ok"]),
            s_neg["coef"],
            s_pos["coef"],
            bool(s_neg["ok"]),
            bool(s_pos["ok"]),
            stop[0],
            stop[1],
            stopped_gain,
            K,
            todo,
        )
        if np.any(todo):  # exact DARE per distinct speed, rotated like the table gains
            vals, inv = np.unique(v[todo], return_inverse=True)
            Kb = np.stack([self._body_gain(float(vi)) for vi in vals])[np.ravel(inv)]
            c, s = np.cos(th[todo]), np.sin(th[todo])
            Kt = Kb.copy()
            Kt[..., 0] = Kb[..., 0] * c[:, None] - Kb[..., 1] * s[:, None]
            Kt[..., 1] = Kb[..., 0] * s[:, None] + Kb[..., 1] * c[:, None]
            K[todo] = Kt
        return K.reshape(x.shape[:-1] + (2, 4))

    @staticmethod
    def _uncontrollable(A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """Batched rank test of the controllability matrix (same threshold as :func:`dare_gain`)."""
        blocks, M = [], B
        for _ in range(A.shape[-1]):
            blocks.append(M)
            M = A @ M
        s = np.linalg.svd(np.concatenate(blocks, axis=-1), compute_uv=False)[..., : A.shape[-1]]
        return np.sum(s > CONTROLLABILITY_RTOL * s[..., :1], axis=-1) < A.shape[-1]

    # -- finite horizon ---------------------------------------------------------------------------
    def terminal_cost(self, reference: Reference) -> np.ndarray:
        """``P_N (..., n_x, n_x)``: the DARE solution (:func:`dare_cost`) at each reference's final point, with ``A, B``
        at ``(x̃_N, ũ_{N−1})`` rounded by :func:`terminal_pair` (so that final states equal up to rounding share one
        pair); one DARE per distinct rounded pair. The references need at least one step."""
        dyn = self.dynamics
        A, B = dyn.jacobians(reference.x[..., -1, :], reference.u[..., -1, :])
        n, m = A.shape[-1], B.shape[-1]
        batch = np.broadcast_shapes(A.shape[:-2], B.shape[:-2])
        flat = terminal_pair(np.broadcast_to(A, batch + (n, n)), np.broadcast_to(B, batch + (n, m)))
        if len(flat) > 1 and not (flat == flat[0]).all():
            uniq, inverse = _unique_rows(flat)
        else:  # one terminal pair (one candidate, or a batch whose tails end in the same state)
            uniq, inverse = flat[:1], np.zeros(len(flat), dtype=np.intp)
        Ps = np.stack([self._terminal_dare(r, n, m) for r in uniq])
        if len(Ps) == 1:  # shared: a read-only broadcast view
            return np.broadcast_to(Ps[0], batch + (n, n))
        return Ps[inverse].reshape(batch + (n, n))

    def _terminal_dare(self, row: np.ndarray, n: int, m: int) -> np.ndarray:
        """:func:`dare_cost` of the (rounded) pair ``row = [A.ravel(), B.ravel()]``, remembered per pair
        (consecutive segments of a plan usually end in the same state: their batches then cost no DARE at all)."""
        key = row.tobytes()
        P = self._dare_cache.get(key)
        if P is None:
            P = dare_cost(row[: n * n].reshape(n, n), row[n * n :].reshape(n, m), self.Q, self.R)
            if len(self._dare_cache) >= DARE_CACHE_SIZE:
                self._dare_cache.clear()
            self._dare_cache[key] = P
        return P

    def gains_finite(self, reference: Reference) -> np.ndarray:
        """``K (..., N, n_u, n_x)`` of the finite-horizon LQR along each reference (``horizon = "finite"``):
        :func:`riccati_gains` with ``A_k, B_k`` at ``(x̃_k, ũ_k)`` and the terminal cost :meth:`terminal_cost`."""
        dyn = self.dynamics
        n, m, N = int(dyn.n_x), int(dyn.n_u), reference.n_steps
        if N == 0:  # a reference without steps has no gains
            return np.zeros(reference.u.shape[:-1] + (m, n))
        A, B = dyn.jacobians(reference.x[..., :-1, :], reference.u)
        P_end = self.terminal_cost(reference)
        if P_end.ndim > 2 and P_end.size and all(st == 0 for st in P_end.strides[:-2]):
            P_end = P_end[(0,) * (P_end.ndim - 2)]
        K = riccati_gains(A, B, self.Q, self.R, P_end)
        batch = reference.batch_shape
        return K if K.shape[:-3] == batch else np.ascontiguousarray(np.broadcast_to(K, batch + K.shape[-3:]))

    def gains(self, reference: Reference) -> np.ndarray:
        """``K (..., N, n_u, n_x)`` along the reference(s)."""
        if self.horizon == "finite":
            return self.gains_finite(reference)
        if self.fast:
            return self._gains_fast(reference)
        return self.gains_exact(reference)


@functools.lru_cache(maxsize=1)
def _compiled_table_gains():
    """The rover's table gains as one compiled loop over reference points (compiled on first use, cached on disk):
    ``f(p_lo, p_hi, θ, v, coef_neg, coef_pos, lo, hi, ok_neg, ok_pos, slow_neg, slow_pos, ok_slow_neg,
    ok_slow_pos, stop_neg, stop_pos, K_stopped, K (P, 2, 4), todo (P,))`` for points ``p_lo … p_hi−1`` (it
    releases the GIL: shares run in threads).

    Per point, as the tables define it: stopped (``|v|`` up to the side's stop speed of the controllability test)
    and at rest (``|v| <= 1e-10``) takes the reduced-DARE gain at rest; stopped and strictly below the stop speed
    takes the verified slow table, a moving speed a verified moving table (Chebyshev sums, three-term
    recurrence); every other point is flagged in ``todo`` for the DARE. Then ``K = K_body · blkdiag(Rot(−θ), I)``."""
    from numba import njit

    @njit(cache=True, nogil=True)
    def table_gains(
        p_lo,
        p_hi,
        th,
        v,
        coef_neg,
        coef_pos,
        lo,
        hi,
        ok_neg,
        ok_pos,
        slow_neg,
        slow_pos,
        ok_slow_neg,
        ok_slow_pos,
        stop_neg,
        stop_pos,
        K_stopped,
        K,
        todo,
    ):
        for p in range(p_lo, p_hi):
            vp = v[p]
            todo[p] = False
            stopped = -vp <= stop_neg if vp < 0 else vp <= stop_pos
            if stopped and abs(vp) <= 1e-10:
                k0, k1, k2, k3 = K_stopped[0, 0], K_stopped[0, 1], K_stopped[0, 2], K_stopped[0, 3]
                k4, k5, k6, k7 = K_stopped[1, 0], K_stopped[1, 1], K_stopped[1, 2], K_stopped[1, 3]
            else:
                if stopped and vp > 0 and vp < stop_pos and ok_slow_pos:
                    coef, a, b = slow_pos, 0.0, stop_pos
                elif stopped and vp < 0 and vp > -stop_neg and ok_slow_neg:
                    coef, a, b = slow_neg, -stop_neg, 0.0
                elif not stopped and vp > 0 and vp <= hi and ok_pos:
                    coef, a, b = coef_pos, 0.0, hi
                elif not stopped and vp < 0 and vp >= lo and ok_neg:
                    coef, a, b = coef_neg, lo, 0.0
                else:
                    todo[p] = True
                    continue
                t = min(max((2.0 * vp - (b + a)) / (b - a), -1.0), 1.0)
                # Σ_j coef[j] T_j(t), T_{j+1} = 2t T_j − T_{j−1}; eight accumulators in registers
                c = coef[0]
                k0, k1, k2, k3, k4, k5, k6, k7 = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]
                t_prev, t_cur = 1.0, t
                for j in range(1, coef.shape[0]):
                    c = coef[j]
                    k0 += c[0] * t_cur
                    k1 += c[1] * t_cur
                    k2 += c[2] * t_cur
                    k3 += c[3] * t_cur
                    k4 += c[4] * t_cur
                    k5 += c[5] * t_cur
                    k6 += c[6] * t_cur
                    k7 += c[7] * t_cur
                    t_prev, t_cur = t_cur, 2.0 * t * t_cur - t_prev
            cs, sn = np.cos(th[p]), np.sin(th[p])
            Kp = K[p]
            Kp[0, 0], Kp[0, 1], Kp[0, 2], Kp[0, 3] = k0 * cs - k1 * sn, k0 * sn + k1 * cs, k2, k3
            Kp[1, 0], Kp[1, 1], Kp[1, 2], Kp[1, 3] = k4 * cs - k5 * sn, k4 * sn + k5 * cs, k6, k7

    return table_gains


@functools.lru_cache(maxsize=1)
def _compiled_riccati():
    """:func:`riccati_gains` as one compiled loop (compiled on first use, cached on disk):
    ``f(lo, hi, dims, A (C, N, n, n), B (C, N, n, m), Q, R, P_end (·, n, n), index (C,), K (C, N, m, n), failed (C,))``
    for candidates ``lo … hi−1`` (it releases the GIL: shares run in threads), starting candidate ``c`` from
    ``P_end[index[c]]``. ``dims = ((0,)·n, (0,)·m)``: the sizes are compile-time constants (their tuple lengths),
    so the small matrix loops unroll (one specialization per system size, as in ``safeguard_core.analysis.kernels``).

    Per step, with ``P = P_{k+1}`` (symmetric): ``PB = P B``, ``H = (PB)ᵀ A = BᵀPA``, ``S = R + Bᵀ(PB)``, Cholesky
    ``S = LLᵀ``, ``K = S⁻¹H`` by two triangular solves, ``P_k = Q + Aᵀ(PA) − HᵀK`` (upper triangle, mirrored)."""
    from numba import njit

    from .small_linalg import cholesky_lower, cholesky_solve, jitted

    jitted()

    @njit(cache=True, nogil=True, fastmath={"contract"})
    def riccati(lo, hi, dims, A, B, Q, R, P_end, index, K, failed):
        n, m = len(dims[0]), len(dims[1])
        N = A.shape[1]
        P, PA, Pn = np.empty((n, n)), np.empty((n, n)), np.empty((n, n))
        PB, H, S = np.empty((n, m)), np.empty((m, n)), np.empty((m, m))
        for c in range(lo, hi):
            P0 = P_end[index[c]]
            for i in range(n):
                for j in range(n):
                    P[i, j] = P0[i, j]
            for k in range(N - 1, -1, -1):
                Ak, Bk, Kk = A[c, k], B[c, k], K[c, k]
                for i in range(n):
                    for j in range(m):
                        s = 0.0
                        for l in range(n):
                            s += P[i, l] * Bk[l, j]
                        PB[i, j] = s
                    for j in range(n):
                        s = 0.0
                        for l in range(n):
                            s += P[i, l] * Ak[l, j]
                        PA[i, j] = s
                for i in range(m):
                    for j in range(m):
                        s = R[i, j]
                        for l in range(n):
                            s += Bk[l, i] * PB[l, j]
                        S[i, j] = s
                    for j in range(n):
                        s = 0.0
                        for l in range(n):
                            s += PB[l, i] * Ak[l, j]
                        H[i, j] = s
                ok = cholesky_lower(S, m)
                if not ok:
                    failed[c] = True
                    break
                for col in range(n):  # K = L⁻ᵀ L⁻¹ H, column by column
                    cholesky_solve(S, m, H[:, col], Kk[:, col])
                for i in range(n):
                    for j in range(i, n):
                        s = Q[i, j]
                        for l in range(n):
                            s += Ak[l, i] * PA[l, j]
                        for l in range(m):
                            s -= H[l, i] * Kk[l, j]
                        Pn[i, j] = s
                for i in range(n):
                    for j in range(i, n):
                        P[i, j] = Pn[i, j]
                        P[j, i] = Pn[i, j]

    return riccati


@hookimpl
def safeguard_register_controllers(register) -> None:
    """Register the reference LQR controller."""
    register("lqr", LQR)
