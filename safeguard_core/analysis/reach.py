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
  ``gaussian``/``off`` linearization and a linear sensor runs the loop on its raw parts ``(c, G, Σ)`` in ζ in
  a compiled kernel (``_reach_compiled``, :mod:`safeguard_core.analysis.kernels`): blocks of candidates carried
  through the whole horizon in cache, the noise in closed form, the remainder bound and Girard's reduction
  inside the kernel when the plugins provide compiled forms, candidates split over threads;
- otherwise the generic loop uses the set's optional ``hull_radii`` (interval hulls of ζ and ê) and
  ``project_into``/``like`` (per-step projections written into preallocated arrays) when present, and
  ``box``/``linear_map``/``project``/``stack`` when not.

Set types: the loop uses only the set API (``map_add``, ``reduce``, ``box``/``hull_radii``, ``project``), so any
registered type runs; what a type keeps of the entering parts is its own business (a bounded ``zonotope``
encloses each entering covariance by ``2n`` generators, a ``gaussian`` turns generators into covariance), and
the buffers recording the per-step sets grow to the generator counts the type actually produces. A type whose
sets diverge (the bounded zonotope on the rover: worst-case noise and the quadratic remainder bound feed each
other) overflows to non-finite sets in the candidates concerned only; those sets are never safe.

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
from typing import Any, Protocol, Sequence, cast

import numpy as np

from ..contract.errors import InputError, PluginError, SafeguardError
from ..contract.kinds import (
    Controller,
    Dynamics,
    ErrorModel,
    Estimator,
    ProbabilisticSet,
    Reference,
    Sensor,
    SetType,
    declares_intra_step,
)
from .threads import for_each_range

LINEARIZATION_MODES = ("gaussian", "zonotope", "off")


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
    ``end`` is the start of the next segment (the set at ``reference.segment_end``). ``K (..., N, n_u, n)`` are the
    controller gains the analysis used (checked plugin output): what the robot must run for these sets to hold.
    ``chord (..., N)`` (only when reach is asked for it) bounds each step's intra-step distance from the chord
    (``Dynamics.chord_deviation`` over the level-``m`` state box): the time-interval sets' growth
    (:mod:`safeguard_core.analysis.intervals`).
    """

    position: ProbabilisticSet
    state: ProbabilisticSet | None
    joint: ProbabilisticSet | None
    P: np.ndarray
    end: ReachStart
    K: np.ndarray | None = None
    chord: np.ndarray | None = None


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

    offset: np.ndarray | None  # (..., N, 2n): [0; offset] of the estimator's ErrorModel (None: zero)
    spread: np.ndarray | None  # (..., N, n): the ErrorModel's sigma-point spread (None: zero)
    measurement_spread: np.ndarray | None  # (..., N, n): spread of redrawn measurement points (None: propagated)
    weight: float  # the ErrorModel's Σ|w_i| (1 without a spread)

    def __init__(
        self,
        Phi,
        noise_blocks,
        bias_gens,
        K,
        A_cl,
        P,
        J,
        L,
        offset=None,
        spread=None,
        measurement_spread=None,
        weight=1.0,
    ) -> None:
        self.Phi, self.bias_gens = Phi, bias_gens
        self.K, self.A_cl, self.P, self.J, self.L = K, A_cl, P, J, L
        self.offset, self.spread, self.weight = offset, spread, float(weight)
        self.measurement_spread = measurement_spread
        # (Q (n, n), JQ = (I−LC)Q, NN = (I−LC)Q(I−LC)ᵀ + LRLᵀ), the last two (..., N, n, n): noise_cov's blocks
        self.noise_blocks = noise_blocks

    @functools.cached_property
    def noise_cov(self) -> np.ndarray:
        """``(..., N, 2n, 2n)``: T (M_w Q M_wᵀ + M_v R M_vᵀ) Tᵀ
        = [[Q, −Q(I−LC)ᵀ], [−(I−LC)Q, (I−LC)Q(I−LC)ᵀ + LRLᵀ]]."""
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


def _broadcasts_to(shape: tuple[int, ...], batch: tuple[int, ...]) -> bool:
    """Whether batch dims ``shape`` broadcast *to* ``batch`` (not merely with it: a leading 1 for one reference, or
    3 rows for a batch of 1, would give the loop arrays another batch shape than the reference's)."""
    try:
        return np.broadcast_shapes(shape, batch) == batch
    except ValueError:
        return False


def plugin_gains(
    reference: Reference,
    dynamics: Dynamics,
    sensor: Sensor,
    estimator: Estimator,
    controller: Controller,
    P0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``K, L, P`` from the controller and estimator plugins, checked as untrusted input: arrays of the shapes
    their interfaces promise (batch dims that broadcast to the reference's) and finite. A gain that is NaN only
    at a step no set depends on would otherwise pass unnoticed; anything wrong is a
    :class:`~safeguard_core.contract.errors.PluginError`."""
    N, n, n_u, n_z = reference.n_steps, int(dynamics.n_x), int(dynamics.n_u), int(sensor.n_z)
    K = controller.gains(reference)
    L, P = estimator.gains(reference, P0)
    for who, name, arr, tail in (
        (type(controller).__name__, "K", K, (N, n_u, n)),
        (type(estimator).__name__, "L", L, (N, n, n_z)),
        (type(estimator).__name__, "P", P, (N + 1, n, n)),
    ):
        shape = np.shape(arr)
        ok = type(arr) is np.ndarray and arr.dtype == np.float64 and shape[-3:] == tail  # no subclasses
        ok = ok and _broadcasts_to(shape[:-3], reference.batch_shape)
        if not ok:
            raise PluginError(
                f"{who}.gains: expected {name} as a float64 array of shape "
                f"(..., {', '.join(map(str, tail))}) "
                f"for references of batch shape {reference.batch_shape}, got "
                f"{'shape ' + str(shape) if type(arr) is np.ndarray else type(arr).__name__}"
            )
        if not np.isfinite(np.einsum("...ij->...", arr)).all():  # one sum per matrix: NaN and inf survive it
            raise PluginError(f"{who}.gains: expected finite {name}, got NaN or infinity")
    return K, L, P


def has_error_model(estimator: Estimator) -> bool:
    """Whether the estimator's class overrides ``error_model`` (reach then runs the generic loop on its answer)."""
    method = getattr(type(estimator), "error_model", None)  # duck-typed estimators may not have it at all
    return method is not None and method is not Estimator.error_model


def plugin_error_model(
    reference: Reference, dynamics: Dynamics, estimator: Estimator, L: np.ndarray, P: np.ndarray
) -> ErrorModel | None:
    """The estimator's ``error_model`` checked as untrusted input: ``None`` or an ``ErrorModel`` whose arrays are
    finite float64 of the documented shapes (batch dims that broadcast to the reference's), a non-negative spread
    and a weight >= 1; anything else is a :class:`~safeguard_core.contract.errors.PluginError`."""
    if not has_error_model(estimator):
        return None
    who = type(estimator).__name__
    model = estimator.error_model(reference, L, P)
    if model is None:
        return None
    if type(model) is not ErrorModel:
        raise PluginError(f"{who}.error_model: expected an ErrorModel or None, got {type(model).__name__}")
    N, n, n_u = reference.n_steps, int(dynamics.n_x), int(dynamics.n_u)
    if model.measurement_spread is not None and model.spread is None:
        raise PluginError(
            f"{who}.error_model: expected a spread with the measurement_spread (the points the filter "
            f"predicts with), got measurement_spread alone"
        )
    for name, tail in (
        ("F", (N, n, n)),
        ("B", (N, n, n_u)),
        ("offset", (N, n)),
        ("spread", (N, n)),
        ("measurement_spread", (N, n)),
    ):
        arr = getattr(model, name)
        if arr is None:
            continue
        shape = np.shape(arr)
        ok = type(arr) is np.ndarray and arr.dtype == np.float64 and shape[len(shape) - len(tail) :] == tail
        ok = ok and _broadcasts_to(shape[: len(shape) - len(tail)], reference.batch_shape)
        if not ok:
            raise PluginError(
                f"{who}.error_model: expected {name} as a float64 array of shape (..., "
                f"{', '.join(map(str, tail))}) for references of batch shape {reference.batch_shape}, "
                "got "
                f"{'shape ' + str(shape) if type(arr) is np.ndarray else type(arr).__name__}"
            )
        if not np.isfinite(arr).all():
            raise PluginError(f"{who}.error_model: expected finite {name}, got NaN or infinity")
        if name.endswith("spread") and (arr < 0).any():
            raise PluginError(f"{who}.error_model: expected a non-negative {name}, got {float(arr.min())!r}")
    w = model.weight
    if not (isinstance(w, (int, float, np.floating)) and math.isfinite(float(w)) and float(w) >= 1.0 - 1e-12):
        raise PluginError(
            f"{who}.error_model: expected a finite weight >= 1 (the sum of the absolute mean weights, "
            f"which sum to 1), got {w!r}"
        )
    return model


def loop_matrices(
    reference: Reference,
    dynamics: Dynamics,
    sensor: Sensor,
    estimator: Estimator,
    controller: Controller,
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
    K, L, P = plugin_gains(reference, dynamics, sensor, estimator, controller, P0)
    model = plugin_error_model(reference, dynamics, estimator, L, P)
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
    offset = spread = measurement_spread = None
    weight = 1.0
    if model is not None:
        # The filter's sensitivities F = ∂x̂⁺/∂x̂, B̂ = ∂x̂⁺/∂u differ from the Kalman form's (I − LC)A, (I − LC)B by
        # ΔF, ΔB: then ε_{k+1} = (ΔF − ΔB K) e_k + ((I − LC)A + ΔF − ΔB K) ε_k + … (docs/math.md).
        N = reference.n_steps

        def time_major(a: np.ndarray) -> np.ndarray:  # (..., N, r, c) broadcast to the batch, then (N, ..., r, c)
            a = np.broadcast_to(a, reference.batch_shape + a.shape[-3:])
            return np.moveaxis(a, -3, 0) if tm else a

        coupling = np.zeros(shape + (n, n))
        if model.F is not None:
            coupling += time_major(model.F) - Phi[..., n:, n:]
        if model.B is not None:
            coupling -= (time_major(model.B) - J @ B) @ Kt
        if model.F is not None or model.B is not None:
            Phi[..., n:, :n] = coupling
            Phi[..., n:, n:] += coupling
        if model.offset is not None:
            off = np.broadcast_to(model.offset, reference.batch_shape + (N, n))
            offset = np.zeros(reference.batch_shape + (N, d))
            offset[..., n:] = off
        if model.spread is not None:
            spread = np.ascontiguousarray(np.broadcast_to(model.spread, reference.batch_shape + (N, n)))
        if model.measurement_spread is not None:
            measurement_spread = np.ascontiguousarray(
                np.broadcast_to(model.measurement_spread, reference.batch_shape + (N, n))
            )
        weight = float(model.weight)
    Q = np.asarray(dynamics.Q, dtype=float)
    R = np.asarray(sensor.R, dtype=float)
    # M_f Q M_fᵀ + M_v R M_vᵀ by blocks: [[Q, −Q(I−LC)ᵀ], [−(I−LC)Q, (I−LC)Q(I−LC)ᵀ + L R Lᵀ]].
    # Products with the constant Q and R as one 2-D GEMM over all stacked rows.
    JQ = (J.reshape(-1, n) @ Q).reshape(J.shape)
    Lb = (
        Lt
        if Lt.shape[:-2] == shape and Lt.flags.c_contiguous
        else np.ascontiguousarray(np.broadcast_to(Lt, shape + L.shape[-2:]))
    )
    LR = (Lb.reshape(-1, Lb.shape[-1]) @ R).reshape(Lb.shape)
    NN = np.matmul(JQ, np.swapaxes(J, -1, -2))
    NN += np.matmul(LR, np.swapaxes(Lb, -1, -2))
    b = sensor.bias_bound(xt[1:])  # (N, ..., n_z)
    active = np.any(b != 0, axis=tuple(range(b.ndim - 1)))
    bias_gens = np.zeros(shape + (d, int(np.count_nonzero(active))))
    bias_gens[..., n:, :] = Lb[..., :, active] * b[..., None, active]

    def back(a: np.ndarray) -> np.ndarray:  # (N, ..., r, c) -> (..., N, r, c) view
        return np.moveaxis(a, 0, -3) if a.ndim > 3 else a

    return LoopMatrices(
        back(Phi),
        (Q, back(JQ), back(NN)),
        back(bias_gens),
        K,
        back(Phi[..., :n, :n]),
        P,
        back(J),
        back(Lb),
        offset,
        spread,
        measurement_spread,
        weight,
    )


def _remainder_terms(
    S: ProbabilisticSet,
    k: int,
    reference: Reference,
    mats: LoopMatrices,
    dynamics: Dynamics,
    sensor: Sensor,
    m: float,
    n: int,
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
    Phi = mats.Phi[..., k, :, :]
    x_next = reference.x[..., k + 1, :]
    # The filter's prediction: f at x̂ (spread 0) or averaged over points x̂ + s_i, |s_i| <= spread (ErrorModel).
    spread = None if mats.spread is None else mats.spread[..., k, :]
    if spread is None:
        lfbar_point = dynamics.remainder_bound(xk, uk, ehat_rad, du_rad)
        lfbar = lfbar_point
        xbar_next = (np.abs(mats.A_cl[..., k, :, :]) @ ehat_rad[..., None])[..., 0] + lfbar_point
    else:
        lfbar_point = dynamics.remainder_bound(xk, uk, ehat_rad + spread, du_rad)
        lfbar = mats.weight * lfbar_point
        mean_box = (np.abs(mats.A_cl[..., k, :, :]) @ ehat_rad[..., None])[..., 0]
        if mats.measurement_spread is None:  # h at the propagated points f(x̂ + s_i)
            A = Phi[..., :n, :n] - Phi[..., :n, n:]  # (A − BK) − (−BK)
            xbar_next = mean_box + (np.abs(A) @ spread[..., None])[..., 0] + lfbar_point
        else:  # h at points redrawn around the predicted mean x̄
            xbar_next = mean_box + lfbar + mats.measurement_spread[..., k, :]
    maps = [mats.M_f[..., k, :, :], mats.M_fbar[..., k, :, :]]
    bounds = [lf, lfbar]
    # Sensor remainders (zero for linear h, e.g. the pose sensor): about x̃_{k+1} over the predicted boxes.
    e_next = (np.abs(Phi[..., :n, :]) @ rad[..., None])[..., 0] + lf + m * np.sqrt(np.diag(dynamics.Q))
    lh = sensor.remainder_bound(x_next, e_next)
    lhbar = sensor.remainder_bound(x_next, xbar_next)
    if spread is not None:
        lhbar = mats.weight * lhbar
    if np.any(lh) or np.any(lhbar):
        M_v = mats.M_v[..., k, :, :]
        maps += [M_v, -M_v]
        bounds += [lh, lhbar]
    M = np.concatenate(maps, axis=-1)
    batch = np.broadcast_shapes(*(b.shape[:-1] for b in bounds))  # the bounds are (..., n_x) and (..., n_z)
    bound = np.concatenate([np.broadcast_to(b, batch + b.shape[-1:]) for b in bounds], axis=-1)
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


class _FastSet(Protocol):
    """Optional methods of a set type that reach's fast paths use when its sets have them (the reference
    ``ProbZonotope`` does): its raw parts ``(c, G, Σ)`` (a ``separable`` type), a set of its type and options from raw
    parts, and its projection written into preallocated per-step arrays (see ``_Recorder``)."""

    def parts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def like(self, c: np.ndarray, G: np.ndarray, S: np.ndarray) -> ProbabilisticSet: ...

    def project_into(self, dims: Sequence[int], c: np.ndarray, G: np.ndarray, S: np.ndarray, k: int) -> int: ...


def _fast(S: ProbabilisticSet) -> _FastSet:
    """``S`` seen through its optional fast-path methods: the caller has checked that its type has those it calls
    (``separable`` promises ``parts`` and ``like``; ``_Recorder`` looks for ``project_into`` and ``like``)."""
    return cast(_FastSet, S)


class _Recorder:
    """Collects the per-step projections of the loop's sets. Generic: a list and ``stack``; sets with the
    optional ``project_into`` / ``like`` methods write into arrays preallocated for all steps instead.

    ``g_cap`` is only the initial generator capacity (reach's estimate from the bias and linearization
    generators entering per step, exact for a ``probzonotope``); a set type that adds more per step (a
    ``zonotope`` encloses every entering covariance by generators) grows the buffer, doubling up to
    ``g_hint`` (the reduction limit) or to the set's own count when that is larger. Nothing here assumes a
    set type's layout."""

    def __init__(self, S: ProbabilisticSet, dims: list[int], steps: int, g_cap: int, g_hint: int = 0) -> None:
        self.dims = dims
        self.g_hint = g_hint
        self.fast = hasattr(S, "project_into") and hasattr(S, "like")
        if self.fast:
            batch = S.center.shape[:-1]
            p = len(dims)
            self.c: np.ndarray = np.empty(batch + (steps, p))
            self.G: np.ndarray = np.zeros(batch + (steps, p, g_cap))
            self.S: np.ndarray = np.empty(batch + (steps, p, p))
            self.g_used = 0
            self.k = 0
            self.proto = S
        else:
            self.sets: list[ProbabilisticSet] = []

    def _grow(self, g: int) -> None:
        cap = self.G.shape[-1]
        new_cap = max(g, min(2 * cap, self.g_hint))
        G = np.zeros(self.G.shape[:-1] + (new_cap,))
        G[..., : self.k, :, :cap] = self.G[..., : self.k, :, :]
        self.G = G

    def add(self, S: ProbabilisticSet) -> None:
        if self.fast:
            if S.n_generators > self.G.shape[-1]:
                self._grow(S.n_generators)
            g = _fast(S).project_into(self.dims, self.c, self.G, self.S, self.k)
            self.g_used = max(self.g_used, g)
            self.k += 1
        else:
            self.sets.append(S.project(self.dims))

    def result(self) -> ProbabilisticSet:
        if self.fast:
            G = self.G if self.g_used == self.G.shape[-1] else np.ascontiguousarray(self.G[..., : self.g_used])
            return _fast(self.proto).like(self.c, G, self.S)
        return type(self.sets[0]).stack(self.sets)


def _constant_matrix(C: np.ndarray) -> np.ndarray | None:
    """The single matrix behind ``C (..., r, c)`` when every batch entry is the same view of it, else None."""
    if C.ndim == 2:
        return C
    if all(st == 0 for st in C.strides[:-2]):
        return C[(0,) * (C.ndim - 2)]
    return None


def _candidate_major(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` broadcast to ``shape`` as a C-contiguous, writable float64 array (the layout the compiled loop reads:
    one candidate's steps are adjacent in memory); free when the producer already stored it that way."""
    if a.shape != shape:
        a = np.broadcast_to(a, shape)
    if a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64, order="C")


class LoopInputs:
    """Set-independent per-step inputs of the compiled loop (:mod:`safeguard_core.analysis.kernels`) for a batch of
    candidates flattened to one axis ``B``, candidate-major ``(B, N, r, c)``: ``A``, ``Bm`` (Jacobians at the
    reference), ``K`` (controller gains), ``L`` and ``P`` (estimator gains and covariances), ``C`` (sensor
    Jacobian at ``x̃_{k+1}``; ``(1, 1, n_z, n)`` when the same for every step) and ``bias = L diag(b̄)`` (the ê rows
    of the bias generators, active columns only)."""

    def __init__(
        self,
        reference: Reference,
        dynamics: Dynamics,
        sensor: Sensor,
        estimator: Estimator,
        controller: Controller,
        P0: np.ndarray,
    ) -> None:
        x, u = reference.x, reference.u
        n, n_u, N = dynamics.n_x, dynamics.n_u, reference.n_steps
        self.B = B = math.prod(reference.batch_shape)
        lead = reference.batch_shape + (N,)
        A, Bm = dynamics.jacobians(x[..., :-1, :], u)
        C = sensor.jacobian(x[..., 1:, :])
        K, L, self.P = plugin_gains(reference, dynamics, sensor, estimator, controller, P0)
        n_z = L.shape[-1]

        def flat(a: np.ndarray, r: int, c: int) -> np.ndarray:
            return _candidate_major(a, lead + (r, c)).reshape(B, N, r, c)

        self.gains = K  # as the controller answered (checked), for ReachResult.K
        self.A, self.Bm, self.K, self.L = flat(A, n, n), flat(Bm, n, n_u), flat(K, n_u, n), flat(L, n, n_z)
        Cc = _constant_matrix(C)
        self.C = flat(C, n_z, n) if Cc is None else _candidate_major(Cc, (1, 1, n_z, n))
        b = sensor.bias_bound(x[..., 1:, :])  # (..., N, n_z)
        active = np.any(b != 0, axis=tuple(range(b.ndim - 1)))
        bb = np.broadcast_to(b, lead + b.shape[-1:]).reshape(B, N, n_z)
        self.bias = np.ascontiguousarray(self.L[..., :, active] * bb[:, :, None, active])  # (B, N, n, q)
        self.Q = np.asarray(dynamics.Q, dtype=float)
        self.R = np.asarray(sensor.R, dtype=float)


def _generator_schedule(g0: int, q: int, N: int, limit: float, target: int) -> list[tuple[int, bool]]:
    """``(g after step k, reduced at step k)`` for k = 1..N: the count is the same for every candidate (each step
    adds ``q`` bias generators; over ``limit`` Girard reduces to ``target = floor(order/2 · d)``)."""
    out, g = [], g0
    for _ in range(N):
        g += q
        red = g > limit and g > target
        if red:
            g = target
        out.append((g, red))
    return out


def _remainder_kernel(dynamics: Dynamics):
    """``(function, params)`` of the dynamics' compiled remainder bound, or ``(None, _)`` when it has none."""
    kern = getattr(dynamics, "remainder_kernel", None)
    if kern is None:
        return None, np.zeros(1)
    fn, params = kern
    from .kernels import first_class

    return first_class(fn), _candidate_major(np.atleast_1d(np.asarray(params, dtype=float)), (np.size(params),))


def _reach_compiled(
    S: ProbabilisticSet,
    reference: Reference,
    mats: LoopInputs,
    dynamics: Dynamics,
    m: float,
    n: int,
    order: float,
    limit: float,
    pos_dims: list[int],
    linearization: str,
) -> tuple[ProbabilisticSet, ProbabilisticSet]:
    """The loop of :func:`reach` on the raw parts ``(c, G, Σ)`` (in ζ) of a ``separable`` set, compiled
    (:func:`safeguard_core.analysis.kernels.advance`): position sets only, ``gaussian`` or ``off`` linearization, linear
    sensor. Same sets as the generic loop up to rounding.

    - In Gaussian (or no) linearization the generators never depend on the covariance, so the generator count
      after each step is the same for every candidate (``_generator_schedule``). A set type whose reduction
      is the kernels' Girard (``reduces_by_girard``) is reduced inside the kernel (one call for the horizon);
      otherwise the kernel runs the steps between reductions in one call and the set type's ``reduce`` acts
      in between; a reduce that returns fewer than ``floor(order/2 · 2n)`` generators is padded with zero
      columns (the same set), one that returns more is an error.
    - With the dynamics' compiled ``remainder_kernel`` the linearization bounds are computed inside the kernel;
      without it the kernel runs one step per call and the plugin's numpy ``remainder_bound`` is called once per
      step for the whole batch, on the hull radii from :func:`safeguard_core.analysis.kernels.hull_radii`.
    Returns ``(positions (before translation), end set in ζ)``."""
    from . import kernels

    N, batch, B, d = reference.n_steps, reference.batch_shape, mats.B, 2 * n
    c0, G0, S0 = _fast(S).parts()
    g0, q = G0.shape[-1], mats.bias.shape[-1]
    target = int(np.floor(order / 2 * d + 1e-9))  # generators after a reduction
    schedule = _generator_schedule(g0, q, N, limit, target)
    g_used = max([g0] + [g for g, _ in schedule])
    p, ps = len(pos_dims), np.asarray(pos_dims, dtype=np.intp)
    m2 = m * m
    # state, carried scaled Σ̃ = m²Σ (the hull's m·√Σ_ii is then √Σ̃_ii and a bound l enters Σ̃ as l²)
    c = np.array(np.broadcast_to(c0, batch + (d,)).reshape(B, d))
    c_nonzero = bool(np.any(c))
    G = np.empty((B, d, g_used + q))
    G[:, :, :g0] = np.broadcast_to(G0, batch + (d, g0)).reshape(B, d, g0)
    Sg = np.broadcast_to(S0, batch + (d, d)).reshape(B, d, d) * m2
    # outputs
    Gpos, Spos = np.empty((B, N + 1, p, g_used)), np.empty((B, N + 1, p, p))
    cpos = np.empty((B, N + 1 if c_nonzero else 1, p))
    seg = reference.segment_end
    g_end = g0 if seg == 0 else schedule[seg - 1][0]
    G_end, S_end, c_end = np.empty((B, d, g_end)), np.empty((B, d, d)), np.empty((B, d))
    rd = getattr(dynamics, "remainder_dims", None)
    uses_du = bool(getattr(dynamics, "remainder_uses_du", True))
    # rows whose hulls are formed: the ones the bound reads, or all when it reads du = |K| r_ê
    rd = np.array(range(n) if rd is None or uses_du else sorted(set(int(i) for i in rd)), dtype=np.intp)
    lin = linearization != "off"
    fn, params = _remainder_kernel(dynamics) if lin else (None, np.zeros(1))
    x_ref = _candidate_major(reference.x, reference.x.shape).reshape(B, N + 1, n)
    u_ref = _candidate_major(reference.u, reference.u.shape).reshape(B, N, -1)
    Qt, Rt = _candidate_major(mats.Q * m2, mats.Q.shape), _candidate_major(mats.R * m2, mats.R.shape)
    dims = kernels.size_tag(n, mats.K.shape[2], mats.L.shape[3])
    per_step = lin and fn is None
    lin_in = np.zeros((B if per_step else 1, 2, n))
    b_step = B if per_step else 0  # the remainder's inputs, formed per step only without a compiled remainder
    dx, du = np.empty((b_step, 2, n)), np.empty((b_step, mats.K.shape[2]))

    in_kernel = bool(getattr(S, "reduces_by_girard", False))
    reduce_at = np.array([red and in_kernel for _, red in schedule], dtype=np.bool_)
    keep = target - d

    def part(lo: int, hi: int, k0: int, k1: int, last: bool, g: int) -> None:
        kernels.advance(
            dims,
            lo,
            hi,
            k0,
            k1,
            last,
            seg,
            g,
            mats.A,
            mats.Bm,
            mats.K,
            mats.L,
            mats.C,
            mats.bias,
            Qt,
            Rt,
            rd,
            lin,
            uses_du,
            x_ref,
            u_ref,
            fn,
            params,
            lin_in,
            reduce_at,
            keep,
            c,
            c_nonzero,
            G,
            Sg,
            ps,
            1.0 / m2,
            Gpos,
            Spos,
            cpos,
            G_end,
            S_end,
            c_end,
        )

    def run(k0: int, k1: int, last: bool, g: int) -> int:
        """Steps ``k0 … k1−1`` (every candidate); returns the generator count after them."""
        for_each_range(B, part, k0, k1, last, g)
        return schedule[k1 - 1][0] if in_kernel and k1 > k0 else g + q * (k1 - k0)

    # Chunks: the set type's own reduce runs between kernel calls (a reduction after step k makes state k+1 the
    # start of the next chunk), unless the kernel reduces (reduces_by_girard); per-step remainders: one step a call.
    cuts = [] if in_kernel else [k + 1 for k, (_, red) in enumerate(schedule) if red]
    g = g0
    chunks = list(zip([0] + cuts, cuts + [N]))
    for i, (k0, k1) in enumerate(chunks):
        last = i == len(chunks) - 1
        if per_step:
            for k in range(k0, k1):
                kernels.hull_radii(dims, k, rd, c, c_nonzero, G, g, Sg, mats.K, uses_du, dx, du)
                lin_in[...] = dynamics.remainder_bound(x_ref[:, k, None, :], u_ref[:, k, None, :], dx, du[:, None, :])
                g = run(k, k + 1, last and k + 1 == k1, g)
            if k0 == k1 and last:
                run(k0, k1, True, g)
        else:
            g = run(k0, k1, last, g)
        if k1 in cuts:
            Gr = _fast(_fast(S).like(np.zeros((B, d)), G[:, :, :g], np.zeros((B, d, d))).reduce(order / 2)).parts()[1]
            if Gr.shape[-2] != d or Gr.shape[-1] > target:
                raise SafeguardError(
                    f"{type(S).__name__}.reduce({order / 2}): expected at most {target} generators "
                    f"of dimension {d}, got shape {Gr.shape[-2:]}"
                )
            g = target
            G[:, :, :g] = 0.0  # fewer generators than the target: zero columns (the same set)
            G[:, :, : Gr.shape[-1]] = Gr
    cp = cpos.reshape(batch + (N + 1, p)) if c_nonzero else np.zeros(batch + (N + 1, p))
    raw = _fast(S)
    pos = raw.like(cp, Gpos.reshape(batch + Gpos.shape[1:]), Spos.reshape(batch + Spos.shape[1:]))
    end = raw.like(c_end.reshape(batch + (d,)), G_end.reshape(batch + (d, g_end)), S_end.reshape(batch + (d, d)))
    return pos, end


def _reach_no_steps(
    S: ProbabilisticSet, start: ReachStart, reference: Reference, keep: Sequence[str], n: int, pos_dims: list[int]
) -> ReachResult:
    """``reach`` of a reference with no steps: the start set at step 0 (no plugin is called)."""
    batch = reference.batch_shape
    P = np.broadcast_to(np.asarray(start.P, dtype=float)[..., None, :, :], batch + (1, n, n)).copy()

    def recorded(dims: list[int]) -> ProbabilisticSet:
        rec = _Recorder(S, dims, 1, S.n_generators)
        rec.add(S)
        return rec.result()

    pos = recorded(pos_dims).translate(reference.x[..., pos_dims])
    state = recorded(list(range(n))).translate(reference.x) if "state" in keep else None
    joint = type(S).stack([S]).linear_map(error_coordinates(n)[1]) if "joint" in keep else None
    chord = np.zeros(batch + (0,))
    return ReachResult(pos, state, joint, P, ReachStart(S.copy(), P[..., 0, :, :]), chord=chord)


def chord_dims_of(dynamics: Dynamics) -> list[int]:
    """The state rows ``chord_deviation`` reads (``chord_deviation_dims``; all when None), checked."""
    if not declares_intra_step(dynamics):
        raise InputError(
            f"dynamics {type(dynamics).__name__} declares no intra-step motion (intra_step and chord_deviation, or "
            "max_speed; docs/kinds/dynamics.md), which continuous checks and sub-stepped rollouts need; "
            "set [safeguard] continuous = false to check the time steps only"
        )
    n = int(dynamics.n_x)
    cd = getattr(dynamics, "chord_deviation_dims", None)
    dims = list(range(n)) if cd is None else sorted({int(i) for i in cd})
    if any(not 0 <= i < n for i in dims):
        raise PluginError(
            f"dynamics {type(dynamics).__name__}: chord_deviation_dims: expected indices in 0..{n - 1}, got {cd}"
        )
    return dims


def _box_radii(deviation: ProbabilisticSet | None, dims: list[int], reference: Reference, m: float) -> np.ndarray:
    """``dx (..., N, n)``: the level-``m`` box radii of the state deviations ``deviation`` (rows ``dims``, steps
    ``0..N``; None when ``dims`` is empty: zeros) at the steps ``0..N−1``."""
    dx = np.zeros(reference.x[..., :-1, :].shape)
    if deviation is not None and dims:
        lo, hi = deviation.box(m)
        dx[..., dims] = np.maximum(np.abs(lo), np.abs(hi))[..., :-1, :]
    return dx


def _chord(dynamics: Dynamics, reference: Reference, dx: np.ndarray, du: np.ndarray | None) -> np.ndarray:
    """``chord_deviation`` per step ``(..., N)`` over the boxes ``dx (..., N, n)`` and ``du (..., N, n_u)`` (None:
    zeros), checked: finite and >= 0."""
    x, u = reference.x[..., :-1, :], reference.u
    du = np.zeros(u.shape) if du is None else du
    who = f"dynamics {type(dynamics).__name__}.chord_deviation"
    try:
        out = np.asarray(dynamics.chord_deviation(x.copy(), u.copy(), dx, du), dtype=float)
    except (InputError, PluginError):
        raise
    except Exception as exc:  # noqa: BLE001 - a plugin's failure is a fault with its name
        raise PluginError(f"{who}: raised {type(exc).__name__}: {exc}") from None
    want = reference.batch_shape + (reference.n_steps,)
    if out.shape != want:
        raise PluginError(f"{who}: expected bounds of shape {want}, got shape {out.shape}")
    if not np.all(out >= 0) or not np.all(np.isfinite(out)):
        raise PluginError(f"{who}: expected finite bounds >= 0, got {out[~(np.isfinite(out) & (out >= 0))][:3]}")
    return out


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
    chord: bool = False,
) -> ReachResult:
    """Eqn (13) along ``reference`` (batch shape ``(...)``) from ``start`` (default ``ξ_0`` built from ``P0``).

    ``keep`` selects which per-step sets to return besides positions: ``"state"``, ``"joint"`` (in ξ).
    ``order`` overrides the set type's reduction order: when a step leaves more than ``order · 2n``
    generators, Girard reduction brings them down to ``order · n``. ``chord``: also bound each step's intra-step
    deviation from the chord (``ReachResult.chord``, for time-interval sets).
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
    if not 0 <= reference.segment_end <= reference.n_steps:  # else no end set (the next segment's start)
        raise InputError(
            f"reference segment_end: expected an index in 0..{reference.n_steps}, got {reference.segment_end}"
        )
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
    cdims = chord_dims_of(dynamics) if chord else []
    chord_du = chord and bool(getattr(dynamics, "chord_uses_du", False))
    # Broadcast the start set over the candidate batch.
    batch = reference.batch_shape
    S = start.joint
    if S.center.shape[:-1] != batch:
        S = S.translate(np.zeros(batch + (2 * n,)))
    if N == 0:  # one state (a plan that failed safe at once): the start set is the whole result
        return _reach_no_steps(S, start, reference, keep, n, pos_dims)
    # The general path bounds sensor remainders and the estimator's ErrorModel terms; the fast paths assume a
    # linear sensor and a Kalman-form filter evaluated at its estimate.
    custom_filter = has_error_model(estimator)
    general = linearization != "off" and (type(sensor).remainder_bound is not Sensor.remainder_bound or custom_filter)
    if (
        getattr(S, "separable", False)
        and tuple(keep) == ("position",)
        and not general
        and not custom_filter
        and linearization in ("gaussian", "off")
        and not chord_du
    ):
        inputs = LoopInputs(reference, dynamics, sensor, estimator, controller, start.P)
        # the chord bound's state rows are recorded beside the positions (one projection, split below)
        rec = pos_dims + cdims
        pos, at_end = _reach_compiled(S, reference, inputs, dynamics, m, n, order, limit, rec, linearization)
        p = len(pos_dims)
        chord_dev = None
        if chord:
            extra = pos.project(list(range(p, len(rec)))) if cdims else None
            chord_dev = _chord(dynamics, reference, _box_radii(extra, cdims, reference, m), None)
            if cdims:
                pos = pos.project(list(range(p)))
        seg = reference.segment_end
        return ReachResult(
            pos.translate(reference.x[..., pos_dims]),
            None,
            None,
            inputs.P,
            ReachStart(at_end, inputs.P[..., seg, :, :]),
            inputs.gains,
            chord_dev,
        )
    mats = loop_matrices(reference, dynamics, sensor, estimator, controller, start.P)
    # Initial capacity of the recorded generators: the bias generators (and the linearization bounds as
    # generators) entering per step, up to the reduction limit. A set type may add more per step on entry (a
    # zonotope encloses each entering covariance by generators): the recorder then grows its buffers.
    q = mats.bias_gens.shape[-1] + (2 * n if linearization == "zonotope" else 0)
    g0 = S.n_generators
    g_cap = max(g0, int(min(g0 + N * q, limit)))
    positions = _Recorder(S, pos_dims, N + 1, g_cap, int(limit))
    positions.add(S)
    states = _Recorder(S, state_dims, N + 1, g_cap, int(limit)) if "state" in keep else None
    if states is not None:
        states.add(S)
    chord_dx = np.zeros(batch + (N, n))  # the chord bound's boxes, per step from the set the step starts from
    chord_du_box = np.zeros(batch + (N, dynamics.n_u)) if chord_du else None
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
    # A set type whose sets diverge (the bounded zonotope on long nonlinear runs: worst-case noise and the
    # quadratic remainder bound feed each other) overflows to inf/NaN in the affected candidates only; such
    # sets are never safe (safety.is_reach_safe) and contain nothing. That is the result, not a fault: no
    # floating-point warnings for it.
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(N):
            gens = bias_gens[..., k, :, :]
            cov = noise_cov[..., k, :, :]
            if chord and (cdims or chord_du):
                rad_k, rad_hk = _hull_radii(S, m, n)
                chord_dx[..., k, cdims] = rad_k[..., cdims]
                if chord_du_box is not None:
                    chord_du_box[..., k, :] = (mats.abs_K[..., k, :, :] @ rad_hk[..., :, None])[..., 0]
            if general:
                M_l, bound = _remainder_terms(S, k, reference, mats, dynamics, sensor, m, n)
                active = np.any(bound != 0, axis=tuple(range(bound.ndim - 1)))  # NaN (diverged) stays in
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
                    active = np.any(bound != 0, axis=tuple(range(bound.ndim - 1)))
                    if np.any(active):
                        gens = np.concatenate([gens, (M_lin[..., k, :, :] * bound[..., None, :])[..., active]], axis=-1)
                elif bound.any():
                    # Σ_i (l_i/m)² M_i M_iᵀ; columns with a zero bound add exact zeros.
                    Ml = M_lin[..., k, :, :] * (bound * inv_m)[..., None, :]
                    cov = cov + Ml @ np.swapaxes(Ml, -1, -2)
            S = S.map_add(Phi[..., k, :, :], gens, cov)
            if mats.offset is not None:
                S = S.translate(mats.offset[..., k, :])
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
    assert end is not None  # recorded at step segment_end, checked above to be a step of the reference
    chord_dev = _chord(dynamics, reference, chord_dx, chord_du_box) if chord else None
    return ReachResult(pos, state, joint, mats.P, ReachStart(end, mats.P[..., seg, :, :]), mats.K, chord_dev)


def reach_with_stack(
    stack: Any, reference: Reference, m: float | None = None, *, controller: Controller | None = None, **options: Any
) -> ReachResult:
    """:func:`reach` of ``reference`` with the components of a built ``stack`` (``Scenario.build``'s, or any
    object with the same attributes): at level ``m`` (the scenario's by default), from ``P0 = estimator.P0``
    unless a ``start`` or ``P0`` is given, with the scenario's ``linearization`` unless one is given, and the
    stack's controller unless ``controller`` is given (a plan's gain schedule,
    :class:`safeguard_core.analysis.certificate.ScheduledGains`); the other keywords go to :func:`reach` as they are."""
    if options.get("start") is None:
        options.setdefault("P0", stack.estimator.P0)
    options.setdefault("linearization", stack.scenario.linearization)
    level = stack.scenario.m if m is None else m
    ctrl = stack.controller if controller is None else controller
    return reach(reference, stack.dynamics, stack.sensor, stack.estimator, ctrl, stack.set_type, level, **options)
