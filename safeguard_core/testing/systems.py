"""Small test systems for soundness checks: linear (or mildly nonlinear) dynamics, a linear biased sensor,
a constant-gain controller, and a hypothesis strategy that draws random stable closed loops.

They implement the same interfaces as the reference plugins, so ``reach``, ``simulate`` and the reference
EKF run on them unchanged.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from ..contract.checks import as_array, as_covariance, as_nonnegative
from ..contract.hooks import hookimpl
from ..contract.kinds import Controller, Dynamics, Reference, Sensor


@functools.lru_cache(maxsize=1)
def _compiled_sine_remainder():
    """:meth:`LinearDynamics.remainder_bound` as a ``remainder_kernel`` (``params = [|ε|]``)."""
    from numba import njit

    from ..analysis.kernels import REMAINDER_SIGNATURE

    @njit(REMAINDER_SIGNATURE, cache=True)
    def sine_remainder(x, u, dx, du, params, out):  # noqa: ARG001
        for b in range(dx.shape[0]):
            for r in range(2):
                for i in range(dx.shape[2]):
                    out[b, r, i] = 0.5 * params[0] * dx[b, r, i] ** 2

    return sine_remainder


class LinearDynamics(Dynamics):
    """``f(x, u) = A x + B u + ε·sin(x)`` (elementwise, ``ε = nonlinearity``): linear for ``ε = 0``.

    The sine term's Lagrange remainder is bounded by ``ε δ²/2`` per component (``|sin''| <= 1``).
    Segments hold ``u = params`` constant; the fail-safe holds ``u = 0``. ``compiled_remainder`` also provides
    that bound as a compiled ``remainder_kernel`` (reach then evaluates it inside its loop kernel).

    Intra-step motion: the chord between the two positions plus a bulge ``4 s(1 − s)·bulge`` along the first
    position axis (``chord_deviation = bulge``, exact at ``s = ½``): a declared motion that leaves the chord, for
    testing time-interval sets.
    """

    chord_deviation_dims: tuple[int, ...] = ()

    def __init__(
        self,
        A: Any,
        B: Any,
        Q: Any,
        dt: float = 0.1,
        position_dims: tuple[int, ...] = (0, 1),
        nonlinearity: float = 0.0,
        segment_steps: int = 10,
        fail_safe_steps: int = 5,
        param_limit: float = 1.0,
        compiled_remainder: bool = False,
        bulge: float = 0.0,
    ) -> None:
        self.A = as_array("A", A, (None, None))
        n = self.A.shape[0]
        self.B = as_array("B", B, (n, None))
        self.Q = as_covariance("Q", Q, n)
        self.n_x, self.n_u = n, self.B.shape[1]
        self.dt = float(dt)
        self.position_dims = tuple(position_dims)
        self.eps = float(nonlinearity)
        self.n_params = self.n_u
        self.param_low = -np.full(self.n_u, float(param_limit))
        self.param_high = np.full(self.n_u, float(param_limit))
        self.segment_steps, self.fail_safe_steps = int(segment_steps), int(fail_safe_steps)
        if compiled_remainder:
            self.remainder_kernel = (_compiled_sine_remainder(), np.array([abs(self.eps)]))
        self.bulge = float(bulge)

    def intra_step(self, x: np.ndarray, u: np.ndarray, s: np.ndarray) -> np.ndarray:
        pos = list(self.position_dims)
        x = np.asarray(x, dtype=float)
        a, b = x[..., pos], self.step(x, u)[..., pos]
        s = np.asarray(s, dtype=float)[:, None]
        out = a[..., None, :] + s * (b - a)[..., None, :]
        out[..., 0] += 4.0 * self.bulge * (s[:, 0] * (1.0 - s[:, 0]))
        return out

    def chord_deviation(self, x: np.ndarray, u: np.ndarray, dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        shape = np.broadcast_shapes(np.shape(x)[:-1], np.shape(u)[:-1], np.shape(dx)[:-1], np.shape(du)[:-1])
        return np.full(shape, self.bulge)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        out = x @ self.A.T + u @ self.B.T
        return out + self.eps * np.sin(x) if self.eps else out

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shape = np.broadcast_shapes(np.shape(x)[:-1], np.shape(u)[:-1])
        A = np.broadcast_to(self.A, shape + self.A.shape).copy()
        if self.eps:
            A = A + self.eps * np.cos(x)[..., None, :] * np.eye(self.n_x)
        return A, np.broadcast_to(self.B, shape + self.B.shape)

    def remainder_bound(self, x: np.ndarray, u: np.ndarray, dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        shape = np.broadcast_shapes(np.shape(x), np.shape(dx))
        return np.broadcast_to(0.5 * abs(self.eps) * np.asarray(dx) ** 2, shape).copy()

    def _roll(self, x0: np.ndarray, u: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        shape = np.broadcast_shapes(x0.shape[:-1], u.shape[:-1])
        xs = np.empty(shape + (steps + 1, self.n_x))
        xs[..., 0, :] = x0
        us = np.broadcast_to(u[..., None, :], shape + (steps, self.n_u)).copy()
        for k in range(steps):
            xs[..., k + 1, :] = self.step(xs[..., k, :], us[..., k, :])
        return xs, us

    def segment(self, x0: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._roll(np.asarray(x0, float), np.asarray(params, float), self.segment_steps)

    def fail_safe(self, x_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x_end = np.asarray(x_end, float)
        return self._roll(x_end, np.zeros(x_end.shape[:-1] + (self.n_u,)), self.fail_safe_steps)


class LinearSensor(Sensor):
    """``z = C x + b + ε`` with ``|b| <= bias_bound``."""

    def __init__(self, C: Any, R: Any, bias_bound: Any) -> None:
        self.C = as_array("C", C, (None, None))
        self.n_z = self.C.shape[0]
        self.R = as_covariance("R", R, self.n_z, positive_definite=True)
        self._b = as_nonnegative("bias_bound", bias_bound, self.n_z)

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x) @ self.C.T

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.C, np.shape(x)[:-1] + self.C.shape)

    def bias_bound(self, x: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self._b, np.shape(x)[:-1] + (self.n_z,))


class ConstantGain(Controller):
    """``K_k = K`` at every step."""

    def __init__(self, K: Any) -> None:
        self.K = as_array("K", K, (None, None))

    def gains(self, reference: Reference) -> np.ndarray:
        return np.broadcast_to(self.K, reference.u.shape[:-1] + self.K.shape)


def random_closed_loop(
    rng: np.random.Generator, n: int = 3, n_u: int = 2, nonlinearity: float = 0.0, bias_scale: float = 0.05
) -> dict[str, Any]:
    """A random stable plant with a position-measuring biased sensor and a stabilising constant gain.

    ``A`` is a random rotation-ish matrix with spectral radius in [0.85, 1.02] (mildly unstable allowed,
    the feedback stabilises it); ``K`` is the DARE gain from scipy (so ``A − BK`` is stable).
    """
    from scipy.linalg import solve_discrete_are

    M = rng.normal(size=(n, n))
    A = M / max(np.abs(np.linalg.eigvals(M))) * rng.uniform(0.85, 1.02)
    B = rng.normal(size=(n, n_u)) * 0.5
    P = solve_discrete_are(A, B, np.eye(n), np.eye(n_u))
    K = np.linalg.solve(np.eye(n_u) + B.T @ P @ B, B.T @ P @ A)
    q = rng.uniform(1e-4, 1e-3, size=n)
    n_z = n
    r = rng.uniform(1e-3, 1e-2, size=n_z)
    b = rng.uniform(0.0, bias_scale, size=n_z)
    C = np.eye(n)[:n_z]
    return {
        "A": A,
        "B": B,
        "Q": np.diag(q),
        "C": C,
        "R": np.diag(r),
        "bias_bound": b,
        "K": K,
        "P0": np.diag(rng.uniform(1e-5, 1e-3, size=n)),
        "nonlinearity": nonlinearity,
    }


class TestSystemsPlugin:
    """Registers the test systems as components ``linear`` (dynamics, sensor) and ``constant-gain``
    (controller): ``Session(plugins=[TestSystemsPlugin()])`` makes them available to scenarios."""

    @hookimpl
    def safeguard_register_dynamics(self, register):
        register("linear", LinearDynamics)

    @hookimpl
    def safeguard_register_sensors(self, register):
        register("linear", LinearSensor)

    @hookimpl
    def safeguard_register_controllers(self, register):
        register("constant-gain", ConstantGain)
