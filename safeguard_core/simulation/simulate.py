"""Closed-loop Monte Carlo along a reference: the true nonlinear system, the runtime estimator, the tracker.

All rollouts advance together (a loop over time steps only). Per step ``k``::

    u_k     = ũ_k − K_k (x̂_k ⊖ x̃_k)
    x_{k+1} = f(x_k, u_k) + w_k,            w_k ~ N(0, Q)
    z_{k+1} = h(x_{k+1}) + b_{k+1} + ε_{k+1}, ε ~ N(0, R), |b| <= b̄(x_{k+1})
    x̂_{k+1}, P_{k+1} = estimator.step(x̂_k, P_k, u_k, z_{k+1})

with ``x̂_0 = x̃_0`` and ``x_0 ~ N(x̃_0, P0)``. Bias models (``b = β ⊙ b̄(x)``, ``|β| <= 1`` so the bound always
holds, also for state-dependent ``b̄``): ``constant`` (β uniform, fixed per rollout), ``corners`` (β = ±1,
fixed per rollout: the worst-case corners), ``white`` (β uniform, redrawn each step), ``walk`` (clipped
random walk, step ``walk_step``), ``none``. Randomness only from the explicit ``numpy.random.Generator``.

Internally the per-step arrays are component-major (``(n, rollouts)``); the interfaces see ordinary
``(rollouts, n)`` views of them, so contiguous rows reach plugins that compute component-wise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..contract.checks import as_nonnegative, check_covariance
from ..contract.errors import InputError
from ..contract.kinds import Controller, Dynamics, Estimator, Reference, Sensor, declares_intra_step
from ..contract.world import MovingObstacle, Obstacle, any_contains, bound_obstacles

__all__ = ["BIAS_MODELS", "Rollouts", "simulate", "covariance_factor"]

BIAS_MODELS = ("constant", "corners", "white", "walk", "none")


@dataclass(frozen=True)
class Rollouts:
    """Monte Carlo result: ``x``, ``x_hat (n, T+1, n_x)``, ``u (n, T, n_u)``, ``z``, ``bias (n, T, n_z)``
    (``z[:, k]`` is measured at step ``k+1``), ``collided (n,)`` and the first colliding index (−1: none; a collision
    between steps ``k`` and ``k+1`` counts at ``k``). ``sub_positions (n, T, S−1, d)``: the true positions at the
    fractions ``j/S`` of each step (``substeps = S``; None unless kept)."""

    reference: Reference
    x: np.ndarray
    x_hat: np.ndarray
    u: np.ndarray
    z: np.ndarray
    bias: np.ndarray
    collided: np.ndarray
    first_collision: np.ndarray
    bias_model: str
    substeps: int = 1
    sub_positions: np.ndarray | None = None

    @property
    def n_rollouts(self) -> int:
        return self.x.shape[0]

    @property
    def collision_fraction(self) -> float:
        return float(np.mean(self.collided))

    def deviation(self, dynamics: Dynamics) -> np.ndarray:
        """True-state deviation ``x ⊖ x̃`` ``(n, T+1, n_x)``."""
        return dynamics.difference(self.x, self.reference.x)

    def max_position_deviation(self, dynamics: Dynamics) -> np.ndarray:
        """Largest Euclidean position distance from the reference per rollout ``(n,)``."""
        d = self.deviation(dynamics)[..., list(dynamics.position_dims)]
        return np.sqrt(np.max(np.sum(d * d, axis=-1), axis=-1))


def covariance_factor(name: str, cov: np.ndarray) -> np.ndarray:
    """``S`` with ``S Sᵀ = cov`` for a PSD ``cov`` (eigen-decomposition, so singular covariances work)."""
    cov = check_covariance(name, np.asarray(cov, dtype=float))
    w, V = np.linalg.eigh(cov)
    return V * np.sqrt(np.clip(w, 0.0, None))


def _mix(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``M @ X`` for a small ``M (a, b)`` and a wide ``X (b, n)`` without BLAS: a wide GEMM makes OpenBLAS
    spin up threads, which costs more than the product on a busy machine. Diagonal ``M``: a row scaling."""
    if M.shape[0] == M.shape[1] and not np.any(M - np.diag(np.diagonal(M))):
        return np.diagonal(M)[:, None] * X
    return np.einsum("ij,jn->in", M, X)


def _soa(a: np.ndarray) -> np.ndarray:
    """``(n, d)`` -> ``(d, n)`` view (contiguous when ``a`` is component-major)."""
    return np.moveaxis(a, -1, 0)


def simulate(
    reference: Reference,
    dynamics: Dynamics,
    sensor: Sensor,
    estimator: Estimator,
    controller: Controller | None,
    P0: np.ndarray,
    rng: np.random.Generator,
    n_rollouts: int,
    bias_model: str = "constant",
    obstacles: Sequence[Obstacle] = (),
    footprint: float = 0.0,
    *,
    gains: np.ndarray | None = None,
    motion_noise: bool = True,
    sensor_noise: bool = True,
    initial_noise: bool = True,
    walk_step: float = 0.1,
    substeps: int = 1,
    keep_substeps: bool = False,
) -> Rollouts:
    """Simulate ``n_rollouts`` closed-loop rollouts tracking one ``reference`` (batch shape ``()``).

    ``gains`` overrides ``controller.gains(reference)`` (``(N, n_u, n_x)``). ``obstacles`` may be time-indexed
    (``Obstacle.at(k)``); a rollout collides when a disk of radius ``footprint`` around its true position
    touches one at any index ``0..T``, or when its true state stops being finite. The noise switches exist for tests
    (all off: the rollout is the reference).

    ``substeps = S > 1``: each step is also followed at the fractions ``j/S`` (``j = 1..S−1``) along the dynamics'
    declared intra-step motion (``Dynamics.intra_step``) plus ``(j/S)·w_k`` of the step's process noise, and a
    collision there counts too, a moving obstacle (:class:`~safeguard_core.contract.world.MovingObstacle`) taken where
    it is at that time; ``keep_substeps`` returns those positions (``Rollouts.sub_positions``). A moving obstacle is
    its occupancy (nominal path grown by its prediction error): the rollouts count a collision wherever the
    obstacle may be.
    """
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    if bias_model not in BIAS_MODELS:
        raise InputError(f"bias_model: expected one of {', '.join(BIAS_MODELS)}, got {bias_model!r}")
    if isinstance(n_rollouts, bool) or not isinstance(n_rollouts, (int, np.integer)) or n_rollouts < 1:
        raise InputError(f"n_rollouts: expected an integer >= 1, got {n_rollouts!r}")
    if reference.batch_shape != ():
        raise InputError(f"simulate: expected one reference (batch shape ()), got batch shape {reference.batch_shape}")
    nx, nu, nz = int(dynamics.n_x), int(dynamics.n_u), int(sensor.n_z)
    if reference.x.shape[-1] != nx or reference.u.shape[-1] != nu:
        raise InputError(
            f"simulate: reference has n_x={reference.x.shape[-1]}, n_u={reference.u.shape[-1]}; "
            f"dynamics expects {nx}, {nu}"
        )
    footprint = float(as_nonnegative("footprint", [footprint], 1)[0])
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or not 1 <= substeps <= 1000:
        raise InputError(f"substeps: expected an integer in [1, 1000], got {substeps!r}")
    S = int(substeps)
    obstacles = bound_obstacles(obstacles, float(dynamics.dt))
    if S > 1 and not declares_intra_step(dynamics):
        raise InputError(
            f"substeps: dynamics {type(dynamics).__name__} declares no intra-step motion (intra_step and "
            "chord_deviation, or max_speed; docs/kinds/dynamics.md); set [simulation] substeps = 1"
        )
    walk_step = float(as_nonnegative("walk_step", [walk_step], 1)[0])
    n, T = int(n_rollouts), reference.n_steps
    if gains is not None:
        K = np.asarray(gains, dtype=float)
    elif T == 0:  # a plan that failed safe at once: the robot stays at rest, no controller is asked
        K = np.zeros((0, nu, nx))
    elif controller is None:
        raise InputError("simulate: expected a controller or gains=, got neither")
    else:
        K = controller.gains(reference)
    if K.shape != (T, nu, nx):
        raise InputError(f"gains: expected shape ({T}, {nu}, {nx}), got shape {K.shape}")
    P0 = np.asarray(P0, dtype=float)
    if P0.ndim == 1:
        P0 = np.diag(P0)
    if P0.shape != (nx, nx):
        raise InputError(f"P0: expected shape ({nx}, {nx}), got shape {P0.shape}")
    S0 = covariance_factor("P0", P0)
    Sq = covariance_factor("Q", dynamics.Q)
    Sr = covariance_factor("R", sensor.R)
    pos = list(dynamics.position_dims)

    # Storage, component-major: X[k] is (n_x, n).
    X = np.empty((T + 1, nx, n))
    Xh = np.empty((T + 1, nx, n))
    U = np.empty((T, nu, n))
    Z = np.empty((T, nz, n))
    Bs = np.empty((T, nz, n))
    xr, ur = reference.x, reference.u
    X[0] = xr[0][:, None]
    if initial_noise:
        X[0] += _mix(S0, rng.standard_normal((nx, n)))
    Xh[0] = xr[0][:, None]
    Pb = np.empty((nx, nx, n))
    Pb[...] = P0[:, :, None]
    P = np.moveaxis(Pb, (0, 1), (-2, -1))
    x, x_hat = X[0].T, Xh[0].T

    if bias_model in ("constant", "walk"):
        beta = rng.uniform(-1.0, 1.0, (nz, n))
    elif bias_model == "corners":
        beta = rng.integers(0, 2, (nz, n)).astype(float) * 2.0 - 1.0
    else:
        beta = np.zeros((nz, n))

    collided = np.zeros(n, dtype=bool)
    first = np.full(n, -1, dtype=np.int64)
    fractions = np.arange(1, S) / S
    moving = [o for o in obstacles if isinstance(o, MovingObstacle)]
    fixed = [o for o in obstacles if not isinstance(o, MovingObstacle)]
    sub = np.empty((n, T, S - 1, len(pos))) if keep_substeps and S > 1 else None

    def check(k: int, xk: np.ndarray) -> None:
        # A state that is not finite (a diverged estimator, an overflowing model) is nowhere in particular:
        # it counts as a collision, never as safe (NaN compares False against every obstacle).
        hit = ~np.all(np.isfinite(xk), axis=-1)
        if obstacles:
            hit |= any_contains(obstacles, xk[..., pos], footprint, k)
        new = hit & ~collided
        first[new] = k
        collided[:] |= hit

    check(0, x)
    for k in range(T):
        d = _soa(dynamics.difference(x_hat, xr[k]))
        uk = U[k]
        np.subtract(ur[k][:, None], np.einsum("ij,jn->in", K[k], d), out=uk)
        u = uk.T
        xn = _soa(dynamics.step(x, u))
        w = _mix(Sq, rng.standard_normal((nx, n))) if motion_noise else None
        if S > 1:
            inner = np.asarray(dynamics.intra_step(x, u, fractions), dtype=float)  # (n, S−1, d)
            if inner.shape != (n, S - 1, len(pos)):
                raise InputError(
                    f"dynamics {type(dynamics).__name__}.intra_step: expected positions of shape "
                    f"{(n, S - 1, len(pos))}, got shape {inner.shape}"
                )
            if w is not None:
                inner = inner + fractions[:, None] * w[pos].T[:, None, :]
            if sub is not None:
                sub[:, k] = inner
            hit = ~np.all(np.isfinite(inner), axis=(-2, -1))
            if fixed:  # every sub-step at once against the obstacles that do not move within the step
                hit |= np.any(any_contains(fixed, inner, footprint, k), axis=-1)
            for j, frac in enumerate(fractions):  # a moving obstacle where it is at the sub-step's time
                for o in moving:
                    hit |= o.at_time((k + frac) * float(dynamics.dt)).contains(inner[:, j], footprint)
            new = hit & ~collided
            first[new] = k
            collided |= hit
        if w is not None:
            np.add(xn, w, out=X[k + 1])
        else:
            X[k + 1] = xn
        x = X[k + 1].T
        if bias_model == "white":
            beta = rng.uniform(-1.0, 1.0, (nz, n))
        elif bias_model == "walk" and k > 0:
            beta = np.clip(beta + walk_step * rng.standard_normal((nz, n)), -1.0, 1.0)
        bk = Bs[k]
        if bias_model != "none":
            np.multiply(beta, _soa(sensor.bias_bound(x)), out=bk)
        else:
            bk[...] = 0.0
        zk = Z[k]
        np.add(_soa(sensor.h(x)), bk, out=zk)
        if sensor_noise:
            zk += _mix(Sr, rng.standard_normal((nz, n)))
        xh, P = estimator.step(x_hat, P, u, zk.T)
        Xh[k + 1] = _soa(xh)
        x_hat = Xh[k + 1].T
        check(k + 1, x)

    return Rollouts(
        reference=reference,
        x=np.moveaxis(X, (0, 1), (1, 2)),
        x_hat=np.moveaxis(Xh, (0, 1), (1, 2)),
        u=np.moveaxis(U, (0, 1), (1, 2)),
        z=np.moveaxis(Z, (0, 1), (1, 2)),
        bias=np.moveaxis(Bs, (0, 1), (1, 2)),
        collided=collided,
        first_collision=first,
        bias_model=bias_model,
        substeps=S,
        sub_positions=sub,
    )
