"""A toy robot shaped like a third party's plugin: a 3-D double integrator (state ``[p (3), v (3)]``, input an
acceleration) with a position sensor, a world of 3-D boxes as its task, and a trivial planner that heads for the
goal. The gallery's "Writing a plugin" shows and runs it (``plot_writing_a_plugin.py``); the test suite installs
it as its own distribution to prove that every command runs for a robot the framework has never heard of (issue
13): nothing in ``safeguard_core`` knows its state, its parameters or its world. The reference ``ekf``, ``lqr``,
``probzonotope`` and ``exact`` components serve it unchanged."""

from __future__ import annotations

import numpy as np

from safeguard_core import hookimpl
from safeguard_core.contract.checks import as_covariance, as_nonnegative, as_positive_scalar
from safeguard_core.contract.kinds import (
    COLLISION,
    GOAL,
    OUT_OF_WORLD,
    RUNNING,
    Dynamics,
    Planner,
    Sensor,
    Task,
    TrajectoryDistribution,
)
from safeguard_core.contract.world import Box, World


class DoubleIntegrator3D(Dynamics):
    """``p+ = p + dt v + dt²/2 u``, ``v+ = v + dt u``. A segment drives toward a desired velocity (the three
    trajectory parameters) with ``|u_i| <= accel_limit``; the fail-safe brakes to rest the same way."""

    n_x, n_u, n_params = 6, 3, 3
    position_dims = (0, 1, 2)
    angle_dims = ()
    param_names = ("vx", "vy", "vz")
    state_names = ("x", "y", "z", "vx", "vy", "vz")
    remainder_uses_du = False
    uncertainty = {"motion_noise": "Q"}  # what the sweep scales

    def __init__(
        self,
        dt: float = 0.2,
        accel_limit: float = 0.5,
        speed_limit: float = 0.5,
        segment_steps: int = 10,
        fail_safe_steps: int = 8,
        Q=(1e-5, 1e-5, 1e-5, 1e-4, 1e-4, 1e-4),
    ):
        self.dt = as_positive_scalar("dt", dt)
        self.accel_limit = as_positive_scalar("accel_limit", accel_limit)
        speed = as_positive_scalar("speed_limit", speed_limit)
        self.segment_steps, self.fail_safe_steps = int(segment_steps), int(fail_safe_steps)
        self.Q = as_covariance("Q", Q, 6)
        self.param_low, self.param_high = -np.full(3, speed), np.full(3, speed)
        dt = self.dt
        self._A = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
        self._B = np.vstack([0.5 * dt * dt * np.eye(3), dt * np.eye(3)])

    def step(self, x, u):
        x, u = np.asarray(x, float), np.asarray(u, float)
        return x @ self._A.T + u @ self._B.T

    def jacobians(self, x, u):
        shape = np.broadcast_shapes(np.shape(x)[:-1], np.shape(u)[:-1])
        return np.broadcast_to(self._A, shape + (6, 6)).copy(), np.broadcast_to(self._B, shape + (6, 3)).copy()

    def remainder_bound(self, x, u, dx, du):  # linear: no linearization error
        return np.zeros(np.broadcast_shapes(np.shape(x)[:-1], np.shape(dx)[:-1]) + (6,))

    # Between steps the acceleration is held: p(s) = p + s·dt·v + ½(s·dt)²·u, which leaves the chord by
    # dt²|u|/8 at s = ½. The applied input is the tracking loop's, so the bound reads the input box du.
    chord_deviation_dims = ()
    chord_uses_du = True

    def intra_step(self, x, u, s):
        x, u, s = np.asarray(x, float), np.asarray(u, float), np.asarray(s, float)[:, None]
        t = s * self.dt
        return x[..., None, :3] + t * x[..., None, 3:] + 0.5 * t * t * u[..., None, :]

    def chord_deviation(self, x, u, dx, du):
        worst = np.linalg.norm(np.abs(np.asarray(u, float)) + np.asarray(du, float), axis=-1)
        return self.dt * self.dt / 8.0 * worst * (1.0 + 1e-12)

    def _roll(self, x0, target_v, steps):
        xs, us = [np.asarray(x0, float)], []
        for _ in range(steps):
            u = np.clip((target_v - xs[-1][..., 3:]) / self.dt, -self.accel_limit, self.accel_limit)
            us.append(u)
            xs.append(self.step(xs[-1], u))
        return np.stack(xs, axis=-2), np.stack(us, axis=-2)

    def segment(self, x0, params):
        x0, params = np.asarray(x0, float), np.asarray(params, float)
        shape = np.broadcast_shapes(x0.shape[:-1], params.shape[:-1])
        return self._roll(np.broadcast_to(x0, shape + (6,)), np.broadcast_to(params, shape + (3,)), self.segment_steps)

    def fail_safe(self, x_end):
        x_end = np.asarray(x_end, float)
        return self._roll(x_end, np.zeros(x_end.shape[:-1] + (3,)), self.fail_safe_steps)


class PositionSensor3D(Sensor):
    """``z = p + b + ε``: position with Gaussian noise ``R`` and a bounded bias ``|b| <= bias_bound``."""

    n_z = 3
    uncertainty = {"sensor_noise": "R", "bias_bound": "bias_bound"}

    def __init__(self, R=(1e-3, 1e-3, 1e-3), bias_bound=(0.02, 0.02, 0.02)):
        self.R = as_covariance("R", R, 3, positive_definite=True)
        self._b = as_nonnegative("bias_bound", bias_bound, 3)
        self._C = np.hstack([np.eye(3), np.zeros((3, 3))])

    def h(self, x):
        return np.asarray(x, float)[..., :3]

    def jacobian(self, x):
        return np.broadcast_to(self._C, np.shape(x)[:-1] + (3, 6)).copy()

    def bias_bound(self, x):
        return np.broadcast_to(self._b, np.shape(x)[:-1] + (3,)).copy()


class Boxes3D(Task):
    """Worlds of ``boxes`` random 3-D boxes between a start region and the ``[world]`` goal; the planner sees
    its reference state, the goal centre and every box (centre, half sizes)."""

    def __init__(
        self,
        boxes: int = 2,
        start_low=(-3.5, -1.0, -1.0),
        start_high=(-2.5, 1.0, 1.0),
        box_low=(-1.0, -1.5, -1.5),
        box_high=(1.0, 1.5, 1.5),
        half_size=(0.3, 0.6),
        *,
        world,
        dynamics,
    ):
        self.boxes, self.world = int(boxes), world
        self.start_low, self.start_high = np.asarray(start_low, float), np.asarray(start_high, float)
        self.box_low, self.box_high = np.asarray(box_low, float), np.asarray(box_high, float)
        self.half_size = np.asarray(half_size, float)
        self.n_x = int(dynamics.n_x)
        self.observation_dim = 9 + 6 * self.boxes

    def sample(self, rng, n):
        starts = rng.uniform(self.start_low, self.start_high, (n, 3))
        centres = rng.uniform(self.box_low, self.box_high, (n, self.boxes, 3))
        halves = rng.uniform(self.half_size[0], self.half_size[1], (n, self.boxes, 3))
        return [
            World(
                self.world.bounds,
                np.concatenate([starts[i], np.zeros(self.n_x - 3)]),
                self.world.goal,
                tuple(Box(c, h) for c, h in zip(centres[i], halves[i])),
                self.world.footprint,
            )
            for i in range(n)
        ]

    def observe(self, world, x_ref):
        """Always ``observation_dim`` floats: the first ``boxes`` obstacles, padded with empty boxes."""
        rows = np.zeros((self.boxes, 6))
        for i, o in enumerate(world.obstacles[: self.boxes]):
            rows[i] = np.concatenate([o.center, o.half_sizes])
        return np.concatenate([np.asarray(x_ref, float), world.goal.center, rows.ravel()])

    def observation_bounds(self):
        return np.full(self.observation_dim, -20.0), np.full(self.observation_dim, 20.0)

    def evaluate_segment(self, worlds, x_start, xs):
        goal = np.stack([w.goal.center for w in worlds])
        p, end = xs[..., :3], xs[:, -1, :3]
        hit = np.array(
            [any(bool(np.any(o.contains(p[i]))) for o in w.obstacles) for i, w in enumerate(worlds)], dtype=bool
        )
        b = np.stack([w.bounds for w in worlds])
        out = np.any((end < b[..., 0]) | (end > b[..., 1]), axis=-1)
        at = np.array([bool(w.goal.contains(end[i])) for i, w in enumerate(worlds)], dtype=bool)
        outcome = np.where(hit, COLLISION, np.where(out, OUT_OF_WORLD, np.where(at, GOAL, RUNNING)))
        progress = np.linalg.norm(x_start[:, :3] - goal, axis=-1) - np.linalg.norm(end - goal, axis=-1)
        return progress + 5.0 * (outcome == GOAL) - 5.0 * (outcome == COLLISION), outcome


class _Toward(TrajectoryDistribution):
    def __init__(self, low, high, mode):
        super().__init__(low, high)
        self._mode = mode

    def mode(self):
        return self._mode

    def sample(self, rng, n):
        return np.clip(self._mode + 0.3 * rng.standard_normal((n, self._mode.size)), self.low, self.high)


class GoToGoal(Planner):
    """Head for the goal at full speed along the straight line (it ignores the boxes: the safeguard must not)."""

    def __init__(self, *, dynamics, task):
        self.low, self.high = np.asarray(dynamics.param_low), np.asarray(dynamics.param_high)
        self.task = task

    def propose(self, observation):
        d = observation[6:9] - observation[:3]
        v = self.high * d / max(float(np.max(np.abs(d))), 1e-9)
        return _Toward(self.low, self.high, np.clip(v, self.low, self.high))


@hookimpl
def safeguard_register_tasks(register):
    register("boxes-3d", Boxes3D)


@hookimpl
def safeguard_register_planners(register):
    register("go-to-goal-3d", GoToGoal)


@hookimpl
def safeguard_register_dynamics(register):
    register("double-integrator-3d", DoubleIntegrator3D)


@hookimpl
def safeguard_register_sensors(register):
    register("position-3d", PositionSensor3D)
