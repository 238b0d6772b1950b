"""
Writing a plugin: a 3-D robot
=============================

A robot the framework has never heard of, written here in full: a 3-D double integrator (state
``[x, y, z, vx, vy, vz]``, input an acceleration) with a position sensor, a task of random 3-D boxes and a
trivial planner that heads straight for the goal. It is the toy robot of the test suite
(``tests/toy_plugin/safeguard_toy3d_plugin.py``); ``docs/plugins.md`` is the author guide. The reference
``ekf``, ``lqr``, ``probzonotope`` and ``exact`` components serve it unchanged.

A plugin is an object with hook implementations. Shipped to others it is a module named by an entry point in
the group ``safeguard`` (``docs/plugins.md``, section 2); in a script, a notebook or a test it can be registered
in-process instead, with ``Session(plugins=[...])``, which is what this page does.

**Sizes.** The conformance checks of ``safeguard_core.testing`` at their default sizes (30 random cases of
200 points each for the dynamics and the sensor, 2 random references for the estimator), a Monte Carlo
soundness check with the rollout count it sizes itself (power 0.9 against a coverage shortfall of one
percentage point) for two bias models, and one safeguarded plan with 40 rollouts per planner.
"""

# %%
# The components
# --------------
# Each kind subclasses its interface in :mod:`safeguard_core.interfaces`. The factory's keyword arguments are
# the scenario section's keys (its signature is the schema); ``dynamics``, ``sensor``, ``task`` and ``world``
# are injected by the framework. Parameters are validated with :mod:`safeguard_core.checks`, which raise the
# one-line :class:`~safeguard_core.InputError`. Everything is batched over leading dimensions.

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from safeguard_core import Session, hookimpl
from safeguard_core.checks import as_covariance, as_nonnegative, as_positive_scalar
from safeguard_core.interfaces import (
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
from safeguard_core.obstacles import Box
from safeguard_core.scenario import World


class DoubleIntegrator3D(Dynamics):
    """``p+ = p + dt v + dt²/2 u``, ``v+ = v + dt u``. A segment drives toward a desired velocity (the three
    trajectory parameters) with ``|u_i| <= accel_limit``; the fail-safe brakes to rest the same way."""

    n_x, n_u, n_params = 6, 3, 3
    position_dims = (0, 1, 2)  # what the collision checker and the goal test see
    angle_dims = ()  # no angles to wrap
    param_names = ("vx", "vy", "vz")
    state_names = ("x", "y", "z", "vx", "vy", "vz")
    remainder_uses_du = False  # the bound does not read the input interval
    uncertainty = {"motion_noise": "Q"}  # what `validate --sweep` and `campaign` scale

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


class Toward(TrajectoryDistribution):
    """The planner's distribution over the parameters: its mode, and samples around it within the limits."""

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
        return Toward(self.low, self.high, np.clip(v, self.low, self.high))


# %%
# The plugin and its scenario
# ---------------------------
# One hook per kind, each receiving a ``register(name, factory)`` callable; a ninth hook registers scenarios by
# name (a path, or as here a callable returning the TOML text). A scenario for a new robot writes every
# section: a section left out would be the rover's.

SCENARIO = """
[scenario]
name = "toy-3d"
description = "3-D double integrator among boxes"
max_segments = 8

[world]
bounds = [[-4.0, 4.0], [-3.0, 3.0], [-3.0, 3.0]]
start = [-3.0, 0.0, 0.0, 0.0, 0.0, 0.0]
goal = { center = [3.0, 0.0, 0.0], half_sizes = [0.6, 0.8, 0.8] }
obstacles = [{ type = "box", center = [0.0, 0.0, 0.0], half_sizes = [0.4, 0.4, 0.4] }]

[simulation]
rollouts = 40
bias_model = "constant"
reference_params = [0.4, 0.1, 0.0]

[safeguard]
max_candidates = 100
batch_size = 50

[dynamics]
plugin = "double-integrator-3d"

[sensor]
plugin = "position-3d"

[estimator]
plugin = "ekf"
P0 = [1e-4, 1e-4, 1e-4, 0.0, 0.0, 0.0]

[controller]
plugin = "lqr"
Q = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
R = [1.0, 1.0, 1.0]

[set_type]
plugin = "probzonotope"
order = 4      # few generators keep the 3-D exact check quick

[collision_checker]
plugin = "exact"

[task]
plugin = "boxes-3d"
boxes = 2

[planner]
plugin = "go-to-goal-3d"
"""


class Toy3DPlugin:
    """The hook implementations (an object; a module with module-level ``@hookimpl`` functions works alike)."""

    @hookimpl
    def safeguard_register_dynamics(self, register):
        register("double-integrator-3d", DoubleIntegrator3D)

    @hookimpl
    def safeguard_register_sensors(self, register):
        register("position-3d", PositionSensor3D)

    @hookimpl
    def safeguard_register_tasks(self, register):
        register("boxes-3d", Boxes3D)

    @hookimpl
    def safeguard_register_planners(self, register):
        register("go-to-goal-3d", GoToGoal)

    @hookimpl
    def safeguard_register_scenarios(self, register):
        register("toy-3d", lambda: SCENARIO, description="3-D double integrator among boxes")


# %%
# Register it in-process
# ----------------------
# The session still loads the installed entry points (the reference ``ekf``, ``lqr``, ``probzonotope``,
# ``exact``); the toy's components show as ``(in-process)`` where ``safeguard plugins`` would name a
# distribution. :func:`~safeguard_core.scenario.resolve_scenario` finds the scenario by name, as
# ``--scenario toy-3d`` would, and ``build`` validates every section against its factory.

from safeguard_core.scenario import resolve_scenario  # noqa: E402

session = Session(plugins=[Toy3DPlugin()])
for c in session.list_components():
    if c.distribution == "(in-process)":
        print(f"{c.kind:<10} {c.name:<22} {c.distribution}")
scenario = resolve_scenario("toy-3d", session=session)
stack = scenario.build(session)
print(f"scenario {scenario.name}: {type(stack.dynamics).__name__}, {type(stack.sensor).__name__},", end=" ")
print(f"{type(stack.estimator).__name__}, {type(stack.controller).__name__}, {type(stack.collision_checker).__name__}")

# %%
# Conformance checks
# ------------------
# :mod:`safeguard_core.testing` is the kit a plugin's own test suite runs (one line per check); each raises
# ``AssertionError`` naming the case that failed. ``check_dynamics`` compares the Jacobians with finite
# differences, samples the linearization error against ``remainder_bound`` and checks that every fail-safe
# ends at rest; ``check_sensor`` does the same for the sensor; ``check_estimator`` holds the reference EKF's
# analysis gains and runtime step to their contract on this robot's references; ``check_reach_soundness`` is
# the Monte Carlo coverage test of ``safeguard validate`` (binomial, Bonferroni over the steps).

from safeguard_core.references import make_references  # noqa: E402
from safeguard_core.testing import check_dynamics, check_estimator, check_reach_soundness, check_sensor  # noqa: E402

dyn, sensor = stack.dynamics, stack.sensor
check_dynamics(dyn)
print("check_dynamics: passed")
xs, _ = dyn.segment(np.zeros((8, 6)), np.random.default_rng(0).uniform(dyn.param_low, dyn.param_high, (8, 3)))
check_sensor(sensor, xs.reshape(-1, 6))
print("check_sensor: passed")
check_estimator(stack.estimator, dyn, sensor, x0=scenario.world.start)
print("check_estimator (reference ekf on the toy): passed")
ref = make_references(dyn, scenario.world.start, np.asarray(scenario.simulation["reference_params"]))
reports = check_reach_soundness(
    ref,
    dyn,
    sensor,
    stack.estimator,
    stack.controller,
    stack.set_type,
    scenario.m,
    stack.estimator.P0,
    bias_models=("constant", "corners"),
)
for model, rep in zip(("constant", "corners"), reports):
    print(
        f"check_reach_soundness, bias {model}: passed with {rep.rollouts} rollouts,"
        f" min coverage {rep.min_coverage:.4f} (nominal {rep.nominal:.4f})"
    )

# %%
# A safeguarded plan
# ------------------
# The same episode ``safeguard run --scenario toy-3d`` runs (:func:`~safeguard_core.experiments.episode.run_episode`):
# the go-to-goal planner alone flies straight through the box; the safeguard verifies each segment's 3-D sets
# (plus the braking tail) with the exact checker and takes a sampled detour where the mode is unsafe.

from safeguard_core.experiments.episode import run_episode  # noqa: E402
from safeguard_core.safeguard import SafeguardConfig  # noqa: E402

result = run_episode(
    stack, scenario.world, np.random.default_rng(scenario.seed), 40, config=SafeguardConfig.from_scenario(scenario)
)
for name in ("direct", "safeguarded"):
    m = result.metrics[name]
    print(
        f"{name:>12}: {m['outcome']:<12} safe {m['safe_fraction']:6.1%}  goal {m['goal_fraction']:6.1%}"
        f"  segments {m['segments']}  choices {' '.join(s.choice for s in result.plans[name].segments)}"
    )

# %%
# Its reach sets
# --------------
# The level-m position sets along both executed references (3-D wireframes, and their shadows on the top
# and side views), coloured by the level m* at which each is certified clear, with the rollouts: the picture
# ``safeguard run`` draws, whose helpers (:mod:`safeguard_core.plotting`) take any 2-D or 3-D position space.

from safeguard_core.cli.cmd_run import run_figure  # noqa: E402

run_figure(result, stack, fig=plt.figure())  # what `safeguard run --scenario toy-3d` writes as run.png
