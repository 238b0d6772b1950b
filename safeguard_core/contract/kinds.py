"""The component kinds. One small interface each; everything numeric is float64 and batched.

Batching rule (all kinds): leading dimensions are batch dimensions. ``x: (..., n_x)``, ``u: (..., n_u)``,
``A: (..., n_x, n_x)``; the trailing dimensions are the ones named in each docstring. Implementations must
broadcast over the leading dimensions and must not loop over them in Python.

A plugin registers a *factory* (usually the class itself) per kind. The framework calls it with the
scenario's parameters as keyword arguments; factories may also declare the keyword-only dependencies
``dynamics``, ``sensor``, ``task`` (built before the planner), ``world`` (the scenario's ``[world]``, a
``safeguard_core.contract.world.World``) and ``m`` (the scenario's confidence level), which the framework injects.
Parameter defaults are read from the factory's signature, so ``safeguard scenario show`` can print them.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .world import Obstacle, World


def wrap_angle(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Wrap angles to ``[−π, π)`` (a floor instead of ``%``: about 3x faster on large batches)."""
    return a - (2 * np.pi) * np.floor((a + np.pi) * (0.5 / np.pi))


def wrapped_difference(
    a: NDArray[np.float64], b: NDArray[np.float64], angle_dims: Sequence[int]
) -> NDArray[np.float64]:
    """``a − b`` with the components ``angle_dims`` wrapped to ``[−π, π)`` (a slice when they are contiguous)."""
    d = np.asarray(a, dtype=np.float64) - b
    if angle_dims:
        dims = [int(i) for i in angle_dims]
        idx: Any = slice(dims[0], dims[-1] + 1) if dims == list(range(dims[0], dims[-1] + 1)) else dims
        d[..., idx] = wrap_angle(d[..., idx])
    return d


# Keyword arguments a factory may declare to receive already-built components (and the scenario's
# confidence level ``m``) instead of scenario parameters.
DEPENDENCY_ARGS = ("dynamics", "sensor", "task", "world", "m")

#: Confidence levels ``m`` are accepted in ``(0, M_MAX]``: beyond about 8.3 the claimed probability ``erf(m/sqrt 2)``
#: rounds to 1 in float64 and every chi-square radius computed from it is infinite
#: (:func:`safeguard_core.analysis.coverage.nominal_probability`).
M_MAX = 8.0


@dataclass(frozen=True)
class Reference:
    """A reference trajectory (or a batch of them): states ``x (..., N+1, n_x)``, inputs ``u (..., N, n_u)``.

    ``segment_end`` is the index of the state where the planned segment ends and the fail-safe tail
    begins; ``x[..., segment_end, :]`` is where the next segment starts.
    """

    #: States ``(..., N+1, n_x)``.
    x: np.ndarray
    #: Inputs ``(..., N, n_u)``.
    u: np.ndarray
    #: Time step (s).
    dt: float
    #: Index of the state where the planned segment ends and the fail-safe tail begins.
    segment_end: int

    def __post_init__(self) -> None:
        if self.x.shape[:-2] != self.u.shape[:-2] or self.x.shape[-2] != self.u.shape[-2] + 1:
            from .errors import InputError

            raise InputError(
                f"Reference: expected x (..., N+1, n_x) and u (..., N, n_u), got {self.x.shape} and {self.u.shape}"
            )

    @property
    def n_steps(self) -> int:
        return int(self.u.shape[-2])

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.x.shape[:-2]

    def __getitem__(self, index: Any) -> "Reference":
        """Select candidates along the batch dimensions (time and state dims are kept)."""
        return Reference(self.x[index], self.u[index], self.dt, self.segment_end)


class Dynamics(abc.ABC):
    """Discrete-time motion model ``x_{k+1} = f(x_k, u_k) + w``, its linearization and its manoeuvres."""

    #: State dimension.
    n_x: int
    #: Input dimension.
    n_u: int
    #: Time step (s).
    dt: float
    #: The state coordinates that are the robot's position (obstacles and sets live in these), e.g. ``(0, 1)``.
    position_dims: tuple[int, ...]
    #: The state coordinates that are angles (``difference`` wraps them to ``[−π, π)``).
    angle_dims: tuple[int, ...] = ()
    #: Process-noise covariance ``(n_x, n_x)``.
    Q: np.ndarray
    #: Dimension of the planner's trajectory parameters.
    n_params: int
    #: Lower bounds of the trajectory parameters ``(n_params,)``.
    param_low: np.ndarray
    #: Upper bounds of the trajectory parameters ``(n_params,)``.
    param_high: np.ndarray
    #: Steps per planned segment.
    segment_steps: int
    #: Steps of the fail-safe tail (fixed, so batches stay rectangular).
    fail_safe_steps: int
    #: Optional: the state coordinates ``remainder_bound`` depends on (None: all of them). With
    #: ``remainder_uses_du`` false, reach computes interval hulls for those coordinates only and may pass anything
    #: (e.g. zeros) elsewhere (``du = |K| r_ê`` needs every row, so with ``du`` all rows are formed).
    #: ``safeguard_core.testing.check_dynamics`` verifies the claim.
    remainder_dims: tuple[int, ...] | None = None
    #: Optional: whether ``remainder_bound`` reads ``du`` at all (``check_dynamics`` verifies a ``False``).
    remainder_uses_du: bool = True
    #: Optional: ``(fn, params)`` with ``fn`` an ``@numba.njit(safeguard_core.analysis.kernels.REMAINDER_SIGNATURE)``
    #: function computing ``remainder_bound`` for a block of states and their two boxes each, ``fn(x (b, n),
    #: u (b, n_u), dx (b, 2, n), du (b, n_u), params, out (b, 2, n))``. reach then evaluates the bound inside its
    #: compiled loop; without it reach calls ``remainder_bound`` once per step for the whole batch.
    #: ``check_dynamics`` verifies the two agree.
    remainder_kernel: tuple[Any, np.ndarray] | None = None
    #: Optional: names of the trajectory parameters (default ``p0, p1, ...``), used by commands, JSON and plots.
    param_names: tuple[str, ...] | None = None
    #: Optional: names of the state coordinates (default ``x0, x1, ...``), used by commands, JSON and plots.
    state_names: tuple[str, ...] | None = None
    #: Whether the built-in scenario's component sections (the reference rover's: its sensor, EKF, LQR gains, task
    #: and planner) apply to this dynamics, so that a scenario may leave them out. False for every other robot: a
    #: missing section is then an error naming it, not the rover's numbers taken silently.
    rover_defaults: bool = False

    @abc.abstractmethod
    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x, u)``: ``(..., n_x), (..., n_u) -> (..., n_x)``, noise-free."""

    @abc.abstractmethod
    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B) = (df/dx, df/du)`` at ``(x, u)``: ``(..., n_x, n_x), (..., n_x, n_u)``."""

    @abc.abstractmethod
    def remainder_bound(self, x: np.ndarray, u: np.ndarray, dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        """Sound componentwise bound ``(..., n_x)`` on ``|f(x+δx, u+δu) − f(x,u) − A δx − B δu|``
        over the box ``|δx| <= dx``, ``|δu| <= du`` (``dx (..., n_x)``, ``du (..., n_u)`` non-negative)."""

    @abc.abstractmethod
    def segment(self, x0: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trajectory parameterization: ``x0 (..., n_x)``, ``params (..., n_params)`` ->
        ``xs (..., segment_steps+1, n_x)``, ``us (..., segment_steps, n_u)``."""

    @abc.abstractmethod
    def fail_safe(self, x_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fail-safe tail from ``x_end (..., n_x)``: ``xs (..., fail_safe_steps+1, n_x)`` (``xs[...,0]`` is
        ``x_end``) and ``us (..., fail_safe_steps, n_u)``; once stopped it holds still."""

    def difference(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``a − b`` with the angle dimensions wrapped to ``[−π, π)``."""
        return wrapped_difference(a, b, self.angle_dims)

    # -- intra-step motion (time-interval sets, sub-stepped rollouts; docs/kinds/dynamics.md) -------------------
    #: Optional: a bound on the robot's speed ``|ṗ|`` (m/s) along any motion between two steps. Declaring only this
    #: gives the generic intra-step model: the position moves along the chord in the rollouts and the analysis
    #: allows ``max_speed · dt / 2`` off it (a path of speed <= v from ``p_k`` to ``p_{k+1}`` within ``dt`` stays
    #: within ``2 v dt s(1 − s) <= v dt / 2`` of the chord at fraction ``s``).
    max_speed: float | None = None
    #: Optional: the state coordinates :meth:`chord_deviation` reads (None: all of them; ``()`` for a bound that
    #: depends on the reference only). reach forms the level-``m`` interval hulls of these coordinates only.
    chord_deviation_dims: tuple[int, ...] | None = None
    #: Optional: whether :meth:`chord_deviation` reads ``du`` (the input box ``|K| r_ê`` of the tracking loop). Reach
    #: forms it only then (on its general path); a motion that depends on the applied input must say True.
    chord_uses_du: bool = False

    def intra_step(self, x: np.ndarray, u: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Positions ``(..., S, d)`` at the fractions ``s (S,)`` of ``[0, 1]`` of the step from ``x (..., n_x)``
        under the held input ``u (..., n_u)``, noise-free: the motion ``f`` stands for between two time steps.
        ``s = 0`` gives ``x``'s position and ``s = 1`` that of ``step(x, u)`` (the kit checks both). Process noise
        accrues at a constant rate over the step (the rollouts add ``s·w``).

        Default (a dynamics that declares ``max_speed`` only): the chord between the two positions."""
        if self.max_speed is None:
            raise NotImplementedError(
                f"{type(self).__name__} declares no intra-step motion (intra_step and chord_deviation, or max_speed)"
            )
        pos = list(self.position_dims)
        x = np.asarray(x, dtype=float)
        a, b = x[..., pos], np.asarray(self.step(x, u), dtype=float)[..., pos]
        frac = np.asarray(s, dtype=float)[:, None]
        out: np.ndarray = a[..., None, :] + frac * (b - a)[..., None, :]
        return out

    def chord_deviation(self, x: np.ndarray, u: np.ndarray, dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        """Sound bound ``(...)`` on the distance of the intra-step position from the chord,
        ``|p(s) − ((1 − s) p(0) + s p(1))|`` over ``s ∈ [0, 1]`` (``p = intra_step``), for every state in the box
        ``|δx| <= dx`` about ``x (..., n_x)`` and every input in ``|δu| <= du`` about ``u (..., n_u)`` (only the
        ``chord_deviation_dims`` rows of ``dx`` are meaningful; ``du`` only with ``chord_uses_du``, else zeros).
        The time-interval set of the step grows by it.

        Default (a dynamics that declares ``max_speed`` only): ``max_speed · dt / 2``."""
        if self.max_speed is None:
            raise NotImplementedError(
                f"{type(self).__name__} declares no intra-step motion (intra_step and chord_deviation, or max_speed)"
            )
        batch = np.broadcast_shapes(np.shape(x)[:-1], np.shape(u)[:-1], np.shape(dx)[:-1], np.shape(du)[:-1])
        return np.full(batch, 0.5 * float(self.max_speed) * float(self.dt))


def declares_intra_step(dynamics: Dynamics) -> bool:
    """Whether ``dynamics`` declares its motion between steps: its own ``intra_step`` and ``chord_deviation``, or a
    ``max_speed`` for the generic chord model (what continuous checks and sub-stepped rollouts need)."""
    # through the instance: a wrapper that forwards to a dynamics (``__getattr__``) declares what it forwards
    step, dev = getattr(dynamics, "intra_step", None), getattr(dynamics, "chord_deviation", None)
    if callable(step) and callable(dev):
        if getattr(step, "__func__", step) is not Dynamics.intra_step:
            if getattr(dev, "__func__", dev) is not Dynamics.chord_deviation:
                return True
    return getattr(dynamics, "max_speed", None) is not None


class Sensor(abc.ABC):
    """Measurement model ``z = h(x) + b + ε`` with ``ε ~ N(0, R)`` and bounded bias ``|b| <= b̄(x)``."""

    #: Measurement dimension.
    n_z: int
    #: Measurement-noise covariance ``(n_z, n_z)``.
    R: np.ndarray
    #: Optional: the measurement components that are angles (``difference`` wraps them).
    angle_dims: tuple[int, ...] = ()

    @abc.abstractmethod
    def h(self, x: np.ndarray) -> np.ndarray:
        """``(..., n_x) -> (..., n_z)``."""

    @abc.abstractmethod
    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """``C = dh/dx``: ``(..., n_x) -> (..., n_z, n_x)``."""

    @abc.abstractmethod
    def bias_bound(self, x: np.ndarray) -> np.ndarray:
        """``b̄(x)``, non-negative: ``(..., n_x) -> (..., n_z)`` (may depend on the region of the map)."""

    def remainder_bound(self, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """Sound bound ``(..., n_z)`` on ``|h(x+δx) ⊖ h(x) − C δx|`` over ``|δx| <= dx`` (``⊖`` is ``difference``: angle
        components wrapped); 0 for linear ``h``. ``safeguard_core.testing.check_sensor`` checks it by sampling."""
        return np.zeros(np.broadcast_shapes(np.shape(x)[:-1], np.shape(dx)[:-1]) + (self.n_z,))

    def difference(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Innovation ``a − b`` with the ``angle_dims`` components wrapped to ``[−π, π)``."""
        d = wrapped_difference(a, b, self.angle_dims)
        if d.ndim < 1 or d.shape[-1] != int(self.n_z):
            from .errors import InputError

            raise InputError(
                f"{type(self).__name__}.difference: expected measurements of shape "
                f"(..., {int(self.n_z)}), got shape {d.shape}"
            )
        return d

    def reference_notes(self, x: np.ndarray) -> list[str]:
        """Optional: plain-language notes on a reference ``x (N+1, n_x)`` where this sensor's model is singular or
        uninformative (the reference passes over a range-bearing beacon, say). Algorithm 1 adds them to a segment
        that ends in the fail-safe because no candidate was verified safe, so the user learns the cause; the
        default has none."""
        return []

    def overbounded_R(self, x: np.ndarray, m: float) -> np.ndarray:
        """``R̂`` of the paper: diagonal ``((b̄_i + m√R_ii)/m)²``, ``(..., n_z, n_z)`` (bias folded into noise)."""
        b = self.bias_bound(x)
        sd = (b + m * np.sqrt(np.diag(self.R))) / m
        return sd[..., :, None] * np.eye(self.n_z) * sd[..., None, :]


@dataclass(frozen=True)
class ErrorModel:
    """A filter's ``step`` linearized at the reference, for Eqn (13) (``Estimator.error_model``).

    Per step ``k`` (arrays ``(..., N, ·)``, batch dims that broadcast to the reference's), with ``ê = x̂ − x̃``,
    ``δu = u − ũ`` and ``z`` the measurement of step ``k+1``::

        x̂_{k+1} − x̃_{k+1} = offset_k + F_k ê_k + B_k δu_k + L_k (z ⊖ h(x̃_{k+1})) + (filter-side remainder)

    ``F = ∂x̂⁺/∂x̂`` and ``B = ∂x̂⁺/∂u`` at ``(x̃_k, P_k, ũ_k, h(x̃_{k+1}))``; ``L`` is ``gains(...)[0]`` (``∂x̂⁺/∂z``).
    A field left ``None`` takes its Kalman-form value — ``F = (I − L C) A``, ``B = (I − L C) B_f``, ``offset = 0``
    (``A``, ``B_f`` the plant's Jacobians at ``(x̃_k, ũ_k)``, ``C`` the sensor's at ``x̃_{k+1}``) — for which the error
    dynamics are ``ε_{k+1} = (I − LC) A ε_k + …`` (the separation principle). Other values couple ``ε`` to ``e``:
    reach then uses the full ``Φ`` (docs/math.md). The filter-side remainder is bounded from the plant's and
    sensor's ``remainder_bound`` (``(I − LC) l^f̄ − L l^h̄``), which is sound for a filter that predicts with ``f``
    and ``h``; a filter that supplies its own ``F`` or ``B`` must be affine in ``x̂`` and ``u`` beyond them
    (``safeguard_core.testing.check_estimator`` checks all of this against ``step`` by finite differences).

    ``spread (..., N, n_x)``, ``measurement_spread`` and ``weight``: for filters that evaluate ``f`` at points
    ``x̂_k + s_i`` spread around their estimate and average them with weights ``w_i`` (sigma points, cubature points),
    with ``Σ w_i = 1`` and ``Σ w_i s_i = 0``: ``spread_k >= max_i |s_i|`` componentwise and ``weight >= Σ |w_i|`` (so
    ``weight >= 1``). The measurement is predicted either at the propagated points ``f(x̂_k + s_i)``
    (``measurement_spread=None``) or at points ``x̄ + s'_j`` redrawn around the predicted mean (filterpy's UKF), with
    ``measurement_spread_k >= max_j |s'_j|`` and the same weights. Reach then bounds the filter-side errors over
    boxes widened by the spreads: ``|l^f̄| <= weight · r_f(x̃, |ê| + spread, |δu|)`` and ``|l^h̄| <= weight ·
    r_h(x̃_{k+1}, box)`` with ``box = |A − BK| |ê| + |A| spread + r_f(...)`` (propagated points) or ``|A − BK| |ê| +
    |l^f̄| + measurement_spread`` (redrawn points). ``spread=None``: the filter evaluates ``f`` and ``h`` at its
    estimate (``measurement_spread`` needs a ``spread``). The spreads are those of the analysis covariances
    ``P_k``; a runtime filter that recomputes its covariance at its own estimate spreads its points with that
    one (on ``rover-beacons`` up to 4 % wider, measured) — the same second-order gap as its gains, not bounded.
    """

    #: ``∂x̂⁺/∂x̂`` per step ``(..., N, n_x, n_x)``; None: the Kalman form's.
    F: np.ndarray | None = None
    #: ``∂x̂⁺/∂u`` per step ``(..., N, n_x, n_u)``; None: the Kalman form's.
    B: np.ndarray | None = None
    #: Prediction offset per step ``(..., N, n_x)`` (a centre shift of the error); None: zero.
    offset: np.ndarray | None = None
    #: Half-widths of the points' spread around the estimate ``(..., N, n_x)``, non-negative; None: no points.
    spread: np.ndarray | None = None
    #: Half-widths of the redrawn measurement points' spread ``(..., N, n_x)``, non-negative; None: propagated.
    measurement_spread: np.ndarray | None = None
    #: A bound on ``Σ |w_i|`` of the points' weights (at least 1).
    weight: float = 1.0


class Estimator(abc.ABC):
    """State estimator: a batched runtime filter for the simulator/robot and the linear analysis Eqn (13) needs.

    What the analysis assumes of a filter (``safeguard_core.testing.check_estimator`` verifies it): the
    *Kalman form* — predict with the model, correct with a gain times the innovation,
    ``x̂_{k+1} = x̄ + L_k (z_{k+1} ⊖ ẑ)`` with ``x̄ ≈ f(x̂_k, u_k)`` and ``ẑ ≈ h(x̄)`` — where the gains and
    covariances that ``step`` applies at the reference (``x̂_k = x̃_k``, ``P_k`` from ``gains``) are exactly those
    ``gains`` returns. At run time a filter may recompute its gains at its own estimate (the EKF's Jacobians at
    ``x̂``); that difference is second order and, as in the paper, not bounded. A filter whose error dynamics are
    not ``(I − LC) A``, or that averages ``f`` over points around its estimate, says so in :meth:`error_model`.
    ``step`` sees the true state only through ``z``, so its sensitivities ``∂x̂⁺/∂x̂``, ``∂x̂⁺/∂u`` and
    ``∂x̂⁺/∂z = L`` at the reference determine the linearized error dynamics completely.

    ``P0`` (required attribute): the initial estimation-error covariance ``(n_x, n_x)``, symmetric positive
    semi-definite (``x_0 − x̂_0 ~ N(0, P0)``). The framework reads it, never sets it: the ``Safeguard`` (start
    set of the first segment, checked there with ``check_covariance``), the episode and ``run`` rollouts
    (``simulate(..., P0, ...)``), and ``reach``/``simulate`` commands (``ξ_0`` of Eqn (13) and the rollouts'
    initial estimate). It is the ``P0`` that ``gains`` receives for the first segment of a plan; later segments
    pass the covariance carried from the previous segment's end (``ReachStart.P``), so ``gains`` must use its
    argument, not this attribute (a *stale* ``P0``: the paper's public code had that bug).
    """

    P0: np.ndarray  # (n_x, n_x)

    @abc.abstractmethod
    def step(self, x_hat: np.ndarray, P: np.ndarray, u: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One predict+correct, batched: ``x̂ (..., n_x), P (..., n_x, n_x), u (..., n_u), z (..., n_z)`` ->
        ``(x̂, P)``: the estimate after applying ``u`` from ``x̂`` and fusing the measurement ``z`` of the next state."""

    @abc.abstractmethod
    def gains(self, reference: Reference, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Analysis gains along a reference: ``L (..., N, n_x, n_z)`` where ``L[k]`` is the gain used at
        step ``k+1``, and corrected covariances ``P (..., N+1, n_x, n_x)`` with ``P[0] = P0`` (the argument)."""

    def error_model(self, reference: Reference, L: np.ndarray, P: np.ndarray) -> ErrorModel | None:
        """Optional: the filter's error dynamics along ``reference`` given its own ``gains`` ``(L, P)``; ``None``
        (the default) is the Kalman form ``ε_{k+1} = (I − LC) A ε_k + …`` (see :class:`ErrorModel`)."""
        return None


class Controller(abc.ABC):
    """Tracking controller ``u = ũ_k − K_k (x̂ − x̃_k)`` (angle-wrapped difference)."""

    @abc.abstractmethod
    def gains(self, reference: Reference) -> np.ndarray:
        """``K (..., N, n_u, n_x)`` along the reference."""


class ConfidenceShapes(NamedTuple):
    """A level-``m`` confidence set ``c ⊕ Z(0, G) ⊕ Ell(F_1) ⊕ … ⊕ Ell(F_k) ⊕ Ell(E)`` with each part labelled by
    what it stands for (``Ell(F) = {F u : |u|₂ <= 1}``). *Bounded* parts hold worst cases (bias bounds,
    linearization remainders): ``generators`` (a zonotope) and ``ellipsoids``; the *Gaussian* part is the
    ellipsoid ``gaussian`` ``E = r Σ^{1/2}`` (``r`` the χ²_d radius of level ``m``), the only part that grows with
    ``m``."""

    #: ``c (..., d)``.
    center: np.ndarray
    #: Bounded zonotope generators ``G (..., d, g)``: ``{G β : |β|∞ <= 1}``.
    generators: np.ndarray
    #: Bounded ellipsoids' factors ``F (..., k, d, d)`` (``k`` may be 0).
    ellipsoids: np.ndarray
    #: The Gaussian part at level ``m``: ``E (..., d, d)``.
    gaussian: np.ndarray


def every_ellipsoid(ellipsoids: np.ndarray, gaussian: np.ndarray) -> np.ndarray:
    """The bounded ellipsoids' factors ``(..., k, d, d)`` and the Gaussian part ``E (..., d, d)`` of
    :class:`ConfidenceShapes` as one stack ``(..., k+1, d, d)``, the Gaussian one last (batch dims broadcast): the
    set's ellipsoidal summands, for consumers that treat them alike (support points, boxes, outer bounds)."""
    F, E = np.asarray(ellipsoids, dtype=float), np.asarray(gaussian, dtype=float)
    b = np.broadcast_shapes(F.shape[:-3], E.shape[:-2])
    every = [np.broadcast_to(F, b + F.shape[-3:]), np.broadcast_to(E, b + E.shape[-2:])[..., None, :, :]]
    return np.concatenate(every, axis=-3)


def outer_ellipsoid(shapes: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Shape matrix ``Q (..., d, d)`` of an ellipsoid ``{y : yᵀQ⁻¹y <= 1}`` holding the Minkowski sum of the
    ellipsoids of shape matrices ``shapes (..., k, d, d)`` (``Q_j = F_j F_jᵀ`` for ``Ell(F_j)``):
    ``Q = Σ_j Q_j / w_j`` for weights ``w > 0`` summing to 1 (Cauchy–Schwarz: ``(Σ_j a_j)² <= Σ_j a_j² / w_j``,
    equality at ``w_j ∝ a_j``, so every weight gives a sound bound and the sum's support in a direction ``l`` is
    the least of them, reached at ``w_j ∝ √(lᵀQ_j l)``). Default weights ``w_j ∝ √tr Q_j``: the trace-minimal
    bound. ``weights (..., k)`` broadcast with the batch (several weightings of one sum in one call)."""
    try:
        Q = np.asarray(shapes, dtype=float)
        w_in = None if weights is None else np.asarray(weights, dtype=float)
    except (TypeError, ValueError):
        raise InputError("outer_ellipsoid: expected arrays of numbers (shape matrices, weights)") from None
    if Q.ndim < 3 or Q.shape[-1] != Q.shape[-2]:
        raise InputError(f"outer_ellipsoid: expected shape matrices of shape (..., k, d, d), got shape {Q.shape}")
    size = np.einsum("...kii->...k", Q)
    trace_weights = np.sqrt(np.clip(size, 0.0, None))
    if w_in is None:
        w = trace_weights
    else:
        w = w_in
        try:
            both = np.broadcast_shapes(size.shape, w.shape)
        except ValueError:
            raise InputError(
                f"outer_ellipsoid: expected weights broadcastable to {size.shape}, got shape {w.shape}"
            ) from None
        size, trace_weights, w = (np.broadcast_to(a, both) for a in (size, trace_weights, w))
        # non-finite weights count as 0; weights that give no non-zero part a weight are no weighting at all (every
        # direction's best weights can be all zero in round-off): the trace weights instead, so the bound stays sound
        w = np.where(np.isfinite(w), np.abs(w), 0.0)
        given = np.sum(np.where(size > 0, w, 0.0), axis=-1, keepdims=True)
        w = np.where(given > 0, w, trace_weights)
    # a zero ellipsoid takes no weight (its term is 0); any other keeps a positive one (floored at 1e-6 of the
    # total: the bound stays sound, and finite); all zero: the sum is the point 0
    total = np.sum(np.where(size > 0, w, 0.0), axis=-1, keepdims=True)
    w = np.where(size > 0, np.maximum(w, 1e-6 * total), 0.0)
    w = w / np.where(total > 0, np.sum(w, axis=-1, keepdims=True), 1.0)
    inv = np.divide(1.0, w, out=np.zeros_like(w), where=w > 0)
    return np.asarray(np.einsum("...k,...kij->...ij", inv, Q), dtype=float)


class ProbabilisticSet(abc.ABC):
    """A batch of sets in ``R^d``: arrays with leading batch dims. Instances are immutable values.

    Every set type is built from probabilistic-zonotope data ``Z(c, G, Σ)`` (``from_parts``) and decides on
    entry what it keeps: a bounded zonotope encloses Σ at level m, a Gaussian turns G into a covariance, an
    ellipsoid type encloses G in a bounded ellipsoid. It describes its level-``m`` set by
    :meth:`confidence_shapes` (labelled parts, bounded ellipsoids included) or :meth:`confidence_parts` (the
    three-part form ``c + Gβ + E u``); it implements at least one, and the other derives from it.
    """

    #: The family's name in messages (the probabilistic zonotope's is ``"probzonotope"``).
    kind: ClassVar[str] = ""

    @classmethod
    @abc.abstractmethod
    def from_parts(
        cls,
        center: np.ndarray,
        generators: np.ndarray | None = None,
        covariance: np.ndarray | None = None,
        **options: Any,
    ) -> "ProbabilisticSet":
        """Build from ``c (..., d)``, ``G (..., d, g)`` (or None) and ``Σ (..., d, d)`` (or None)."""

    @property
    @abc.abstractmethod
    def dim(self) -> int: ...

    @property
    @abc.abstractmethod
    def center(self) -> np.ndarray: ...

    @property
    def n_generators(self) -> int:
        """Number of bounded generators (generic fallback: from ``confidence_parts``)."""
        return int(self.confidence_parts(3.0)[1].shape[-1])

    @abc.abstractmethod
    def linear_map(self, M: np.ndarray) -> "ProbabilisticSet":
        """``{M x}``: ``M (..., d', d)``."""

    @abc.abstractmethod
    def minkowski_sum(self, other: "ProbabilisticSet") -> "ProbabilisticSet":
        """``self ⊕ other`` (same set type, broadcastable batch dims)."""

    @abc.abstractmethod
    def translate(self, v: np.ndarray) -> "ProbabilisticSet":
        """``self + v``, ``v (..., d)``."""

    @abc.abstractmethod
    def reduce(self, order: float) -> "ProbabilisticSet":
        """A sound enclosure with at most ``order · d`` generators."""

    @abc.abstractmethod
    def project(self, dims: Sequence[int]) -> "ProbabilisticSet":
        """Projection onto the listed coordinates."""

    @abc.abstractmethod
    def support(self, direction: np.ndarray, m: float) -> np.ndarray:
        """Support function of the level-``m`` confidence set: ``direction (..., d) -> (...)``."""

    def relevel(self, levels: np.ndarray, m: float) -> "ProbabilisticSet | None":
        """Optional: sets of this batch's shape whose level-``m`` confidence sets are this batch's level-``levels``
        sets (``levels`` broadcasts to the batch shape). With it the plan risk bound
        (:mod:`safeguard_core.analysis.risk`)
        bisects every step's level in one collision-checker call per round; ``None`` (the default) makes it call
        the checker once per distinct level instead. ``safeguard_core.testing.sets.check_relevel`` checks it."""
        return None

    @property
    def max_level(self) -> float | None:
        """Optional: the largest level ``m`` whose claim ``P(x ∈ level-m set) >= erf(m/√2)`` these sets vouch for;
        None (the default): every level. A set type whose confidence sets stop growing with ``m`` (a bounded
        zonotope that enclosed the entering Gaussians at one level) returns that level: the plan risk bound
        (:mod:`safeguard_core.analysis.risk`) never certifies a step above it."""
        return None

    @abc.abstractmethod
    def contains(self, points: np.ndarray, m: float) -> np.ndarray:
        """Whether ``points (..., d)`` lie in the level-``m`` confidence set: ``-> bool (...)``."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        base = ProbabilisticSet
        # ABCMeta has not set __abstractmethods__ yet: a class with an abstract method left is not checked
        abstract = any(getattr(getattr(cls, name, None), "__isabstractmethod__", False) for name in dir(cls))
        if (
            not abstract
            and cls.confidence_parts is base.confidence_parts
            and cls.confidence_shapes is base.confidence_shapes
        ):
            raise TypeError(
                f"{cls.__name__}: a ProbabilisticSet implements confidence_shapes or confidence_parts (got neither)"
            )

    def confidence_shapes(self, m: float) -> ConfidenceShapes:
        """The level-``m`` set as labelled parts (:class:`ConfidenceShapes`). Exact checkers and plots consume it.
        Generic default, for a type that implements :meth:`confidence_parts`: its ``(c, G, E)`` and no bounded
        ellipsoid."""
        c, G, E = (np.asarray(a, dtype=float) for a in self.confidence_parts(m))
        d = int(c.shape[-1])
        batch = np.broadcast_shapes(c.shape[:-1], G.shape[:-2], E.shape[:-2])
        return ConfidenceShapes(c, G, np.zeros(batch + (0, d, d)), E)

    def confidence_parts(self, m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The level-``m`` set, or a sound enclosure of it, as ``{c + G β + E u : |β|∞ <= 1, |u|₂ <= 1}``:
        ``c (..., d)``, ``G (..., d, g)``, ``E (..., d, d)`` (``E = r Σ^{1/2}`` with ``r = √χ²_d⁻¹(erf(m/√2))``).
        Generic default, for a type that implements :meth:`confidence_shapes`: its bounded ellipsoids and its
        Gaussian ellipsoid folded into one trace-minimal outer ellipsoid (:func:`outer_ellipsoid`), exact when there
        is no bounded ellipsoid. Consumers that need no exactness (``box``, finiteness tests) read this."""
        c, G, F, E = (np.asarray(a, dtype=float) for a in self.confidence_shapes(m))
        if F.shape[-3] == 0:
            return c, G, E
        every = every_ellipsoid(F, E)
        return c, G, sqrt_psd(outer_ellipsoid(every @ np.swapaxes(every, -1, -2)))

    def sample_bounded(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` points ``(n, ..., d)`` of the bounded (worst-case) part of the random vector these sets stand for,
        the first half extreme points (vertices, boundary points): the conformance kit pushes them through each
        operation and checks that the result holds their images. Generic default, from
        :meth:`confidence_shapes`: ``c + G β + Σ_j F_j u_j``, the first half with ``β`` at box vertices and every
        ``u_j`` on its sphere, then ``β`` uniform in the box and ``u_j`` uniform in the ball. A type whose bounded
        part is some other shape overrides it."""
        _check_draws("sample_bounded", n)
        c, G, F, _ = self.confidence_shapes(1.0)
        batch = np.broadcast_shapes(np.shape(c)[:-1], np.shape(G)[:-2], np.shape(F)[:-3])
        half = (n + 1) // 2
        beta = rng.uniform(-1.0, 1.0, size=(n,) + batch + (np.shape(G)[-1],))
        beta[:half] = np.where(beta[:half] < 0, -1.0, 1.0)
        out = c + np.einsum("...dg,n...g->n...d", G, beta)
        k, d = np.shape(F)[-3], np.shape(F)[-1]
        if k:
            u = rng.normal(size=(n,) + batch + (k, d))
            u /= np.linalg.norm(u, axis=-1, keepdims=True)
            u[half:] *= rng.uniform(size=(n - half,) + batch + (k, 1)) ** (1.0 / d)  # uniform in the ball
            out = out + np.einsum("...kde,n...ke->n...d", F, u)
        return np.asarray(out, dtype=float)

    def sample_gaussian(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` draws ``(n, ..., d)`` of the zero-mean Gaussian part of the random vector these sets stand for.
        Generic default: ``E z / r`` from ``confidence_shapes(1.0)`` (``E = r Σ^{1/2}``, ``r`` the χ²_d radius of
        level 1), ``z`` standard normal."""
        from scipy.stats import chi2  # only the kit samples: keep the contract's import light

        _check_draws("sample_gaussian", n)
        c, _, _, E = self.confidence_shapes(1.0)
        d = int(np.shape(c)[-1])
        r = float(np.sqrt(chi2.ppf(math.erf(1.0 / math.sqrt(2.0)), d)))
        batch = np.broadcast_shapes(np.shape(c)[:-1], np.shape(E)[:-2])
        z = rng.normal(size=(n,) + batch + (d,))
        return np.asarray(np.einsum("...de,n...e->n...d", E, z) / r, dtype=float)

    def map_add(
        self, M: np.ndarray, generators: np.ndarray | None = None, covariance: np.ndarray | None = None
    ) -> "ProbabilisticSet":
        """``M·self ⊕ Z(0, generators, covariance)`` in one call — the reach hot loop; override to fuse it
        (e.g. write into preallocated generator buffers). ``generators (..., d', g)``, ``covariance (..., d', d')``."""
        out = self.linear_map(M)
        if generators is None and covariance is None:
            return out
        zero = np.zeros(out.center.shape)
        return out.minkowski_sum(type(self).from_parts(zero, generators, covariance))

    def box(self, m: float) -> tuple[np.ndarray, np.ndarray]:
        """Interval hull ``(lo, hi)`` (each ``(..., d)``) used to bound linearization errors. Generic
        fallback: the support function in ±unit directions (sound). Probabilistic zonotopes override it with
        the per-coordinate m-sigma box of the paper."""
        eye = np.eye(self.dim)
        hi = np.stack([self.support(eye[i], m) for i in range(self.dim)], axis=-1)
        lo = -np.stack([self.support(-eye[i], m) for i in range(self.dim)], axis=-1)
        return lo, hi

    def copy(self) -> "ProbabilisticSet":
        """An independent copy. Implementations that reuse buffers in ``map_add``/``reduce`` (the reference
        probabilistic zonotope does) must return one that stays valid; immutable ones may return ``self``."""
        return self

    @classmethod
    def stack(cls, sets: Sequence["ProbabilisticSet"]) -> "ProbabilisticSet":
        """Stack equal-batch sets along a new trailing batch axis (time); generator counts are zero-padded."""
        raise NotImplementedError(f"{cls.__name__}.stack")

    def confidence_enclosure(self, m: float) -> tuple[np.ndarray, np.ndarray]:
        """A conservative zonotope ``(c, G)`` of the level-``m`` set: every ellipsoid of :meth:`confidence_shapes`
        (bounded and Gaussian) boxed along its eigen-axes."""
        c, G, F, E = (np.asarray(a, dtype=float) for a in self.confidence_shapes(m))
        # F F^T's eigen-decomposition boxes each ellipsoid along its axes
        shapes = every_ellipsoid(F, E)
        w, V = np.linalg.eigh(shapes @ np.swapaxes(shapes, -1, -2))
        axes = V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]  # (..., k+1, d, d)
        axes = np.swapaxes(axes, -3, -2).reshape(axes.shape[:-3] + (axes.shape[-2], -1))
        b = np.broadcast_shapes(G.shape[:-2], axes.shape[:-2])
        return c, np.concatenate([np.broadcast_to(G, b + G.shape[-2:]), np.broadcast_to(axes, b + axes.shape[-2:])], -1)


def _check_draws(name: str, n: Any) -> None:
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"{name}: expected a number of draws n >= 1, got {n!r}")


def sqrt_psd(Q: np.ndarray) -> np.ndarray:
    """Symmetric PSD square root of ``Q (..., d, d)`` (negative round-off eigenvalues clipped to 0)."""
    w, V = np.linalg.eigh(np.asarray(Q, dtype=float))
    return np.asarray((V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]) @ np.swapaxes(V, -1, -2), dtype=float)


class SetType(abc.ABC):
    """Factory for one family of sets (registered under the ``set_type`` kind).

    ``wrap(c, G, Σ)`` turns probabilistic-zonotope data into this family's set; ``order`` is the
    reduction order reach analysis keeps.
    """

    #: The :class:`ProbabilisticSet` subclass this type builds.
    set_class: type[ProbabilisticSet]
    #: The reduction order reach analysis keeps (generators per dimension).
    order: float = 20.0

    def wrap(
        self,
        center: np.ndarray,
        generators: np.ndarray | None = None,
        covariance: np.ndarray | None = None,
        m: float = 3.0,
    ) -> ProbabilisticSet:
        return self.set_class.from_parts(center, generators, covariance, m=m)


class CollisionChecker(abc.ABC):
    """Decides whether level-``m`` position sets are disjoint from obstacles (sound: never a false "disjoint")."""

    #: Optional: the position dimensions ``disjoint`` accepts (e.g. ``(2, 3)``); a scenario whose dynamics has
    #: another number of position dimensions is then refused when it is built, not at every planned segment.
    position_dimensions: ClassVar[tuple[int, ...] | None] = None

    @abc.abstractmethod
    def disjoint(
        self,
        sets: ProbabilisticSet,
        obstacles: Sequence[Obstacle],
        m: float,
        time_indices: np.ndarray | None = None,
        footprint: float = 0.0,
    ) -> np.ndarray:
        """``sets`` has batch shape ``(..., T)`` (candidates × time steps); returns ``bool (..., T)``, True
        where the step's set, grown by a disk of radius ``footprint``, misses every obstacle.
        ``time_indices (T,)`` selects time-indexed obstacles (default ``0..T-1``)."""

    def warm_up(self, dim: int) -> None:
        """Optional: load or compile what :meth:`disjoint` needs for ``dim``-D position sets, so that the first
        timed segment does not pay for it (``Safeguard.warm_up`` calls it, untimed). Default: nothing."""


@dataclass
class TrajectoryDistribution(abc.ABC):
    """What a planner proposes for one segment: a distribution over trajectory parameters."""

    #: Lower bounds of the parameters ``(n_params,)``.
    low: np.ndarray
    #: Upper bounds of the parameters ``(n_params,)``.
    high: np.ndarray

    @abc.abstractmethod
    def mode(self) -> np.ndarray:
        """Most likely parameters ``(n_params,)``."""

    @abc.abstractmethod
    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` parameter samples ``(n, n_params)`` inside ``[low, high]``."""


class Planner(abc.ABC):
    """A (learned) planner: observation -> distribution over trajectory parameters.

    The observation is the task's (``Task.observe(world, x_ref)``); a planner that needs its size or layout
    declares the keyword-only dependency ``task``. Optional: ``propose_batch(observations (B, n_obs))`` -> one
    batched distribution (``mode() (B, n_params)``), used by ``evaluate-planner`` when present."""

    @abc.abstractmethod
    def propose(self, observation: np.ndarray) -> TrajectoryDistribution:
        """``observation (n_obs,)`` -> distribution for the next segment."""


class CandidateStream(abc.ABC):
    """One segment's draws of a :class:`Sampler` (a fresh object per segment, so an abandoned segment's late calls
    never disturb the next one)."""

    @abc.abstractmethod
    def propose(self, n: int) -> np.ndarray:
        """The next ``n`` candidates ``(n, n_params)``, inside the dynamics' ``param_low/high`` (checked: anything
        else is a fault that ends in the verified fail-safe)."""

    def update(self, params: np.ndarray, safe: np.ndarray, distance: np.ndarray) -> None:
        """Feedback once a batch is checked: ``params (n, n_params)``, ``safe bool (n)`` and each candidate's
        ``distance (n)`` to the mode (the selection rule's; ``inf`` where unsafe). Read-only copies."""


class Sampler(abc.ABC):
    """How Algorithm 1 draws candidates once the planner's mode is unsafe (registered under the ``sampler`` kind,
    chosen in the scenario's ``[safeguard]`` section). Whatever it proposes is checked by the same reach and
    collision check, and the safe candidate closest to the mode is taken: a sampler changes which candidates are
    tried, never what is accepted."""

    @abc.abstractmethod
    def begin(
        self, distribution: "TrajectoryDistribution", mode: np.ndarray, rng: np.random.Generator
    ) -> CandidateStream:
        """A stream of candidates for one segment: the planner's ``distribution``, its (unsafe) ``mode
        (n_params,)`` and the plan's random generator (the only source of randomness)."""


# Outcome of one training/evaluation segment (``Task.evaluate_segment``) and of an episode.
RUNNING, GOAL, COLLISION, OUT_OF_WORLD, TIMEOUT = 0, 1, 2, 3, 4
OUTCOME_NAMES = {
    RUNNING: "running",
    GOAL: "goal",
    COLLISION: "collision",
    OUT_OF_WORLD: "out_of_world",
    TIMEOUT: "timeout",
}


def earliest_outcome(
    hit: NDArray[np.bool_], out: NDArray[np.bool_], goal: NDArray[np.bool_]
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The first event along a segment from per-sample masks ``(B, T)`` (in collision, outside the world, at the
    goal): ``(outcome (B,), index (B,))``. A collision beats leaving the world, and both beat the goal, at the
    same sample; ``RUNNING`` with index ``T−1`` when nothing happens. For ``Task.evaluate_segment``."""
    B, T = map(int, hit.shape)

    def first(mask: NDArray[np.bool_]) -> NDArray[np.intp]:
        return np.where(mask.any(1), mask.argmax(1), T)

    k_hit, k_out, k_goal = first(hit), first(out), first(goal)
    k_bad = np.minimum(k_hit, k_out)
    outcome = np.full(B, RUNNING)
    index = np.full(B, T - 1)
    is_goal = k_goal < k_bad
    is_bad = (k_bad < T) & ~is_goal
    outcome[is_goal] = GOAL
    index[is_goal] = k_goal[is_goal]
    coll = is_bad & (k_hit <= k_out)
    outcome[coll] = COLLISION
    outcome[is_bad & ~coll] = OUT_OF_WORLD
    index[is_bad] = k_bad[is_bad]
    return outcome, index


class Task(abc.ABC):
    """One planning problem for a robot: the distribution of its worlds, the planner's observation of a world
    and reference state, the goal test, and the reward and termination used for training.

    A *world* is a ``safeguard_core.contract.world.World`` (bounds, start state, goal box, obstacles, footprint).
    The experiments (``campaign``, ``evaluate-planner``, ``train``, the gymnasium env) and the safeguard use
    only this interface; nothing else in the framework knows what the worlds or observations look like.
    """

    #: Length of the observation vector.
    observation_dim: int

    @abc.abstractmethod
    def sample(self, rng: np.random.Generator, n: int) -> list[World]:
        """``n`` random worlds (a list of ``World``) drawn with ``rng`` only (same seed, same worlds)."""

    @abc.abstractmethod
    def observe(self, world: World, x_ref: np.ndarray) -> np.ndarray:
        """The planner's observation ``(observation_dim,)`` (float64) in ``world`` at reference state
        ``x_ref (n_x,)``."""

    def observe_batch(self, worlds: Sequence[World], x_refs: np.ndarray) -> np.ndarray:
        """Observations ``(B, observation_dim)`` of ``B`` worlds at ``x_refs (B, n_x)``; override to vectorise."""
        if len(worlds) == 0:
            return np.zeros((0, int(self.observation_dim)))
        return np.stack([np.asarray(self.observe(w, x), dtype=float) for w, x in zip(worlds, x_refs)])

    def at_goal(self, world: World, position: np.ndarray) -> np.ndarray:
        """Whether positions ``(..., d)`` are at the goal: ``-> bool (...)``. Default: inside ``world.goal``."""
        return world.goal.contains(position)

    @abc.abstractmethod
    def evaluate_segment(
        self, worlds: Sequence[World], x_start: np.ndarray, xs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reward and outcome of one planned segment per world (training and ``evaluate-planner``):
        ``x_start (B, n_x)``, segment states ``xs (B, T+1, n_x)`` -> ``reward (B,)`` float and ``outcome (B,)``
        int, one of ``RUNNING``, ``GOAL``, ``COLLISION``, ``OUT_OF_WORLD`` (anything but ``RUNNING`` ends the
        episode; the framework truncates after ``max_segments`` with ``TIMEOUT``)."""

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of the observation space (the gymnasium env clips to it); default unbounded."""
        n = int(self.observation_dim)
        return np.full(n, -np.inf), np.full(n, np.inf)


KINDS: dict[str, type] = {
    "dynamics": Dynamics,
    "sensor": Sensor,
    "estimator": Estimator,
    "controller": Controller,
    "set_type": SetType,
    "collision_checker": CollisionChecker,
    "task": Task,
    "planner": Planner,
    "sampler": Sampler,
}
