"""
Writing a plugin: a 3-D robot
=============================

A robot the framework has never heard of, written in full: a 3-D double integrator (state
``[x, y, z, vx, vy, vz]``, input an acceleration) with a position sensor, a task of random 3-D boxes and a
trivial planner that heads straight for the goal. It is one module, ``examples/safeguard_toy3d_plugin.py``
(shown below), which the test suite also installs as a distribution of its own; ``docs/plugins.md`` is the
author guide. The reference ``ekf``, ``lqr``, ``probzonotope`` and ``exact`` components serve it unchanged.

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
# Each kind subclasses its interface in :mod:`safeguard_core.contract.kinds`. The factory's keyword arguments are
# the scenario section's keys (its signature is the schema); ``dynamics``, ``sensor``, ``task`` and ``world``
# are injected by the framework. Parameters are validated with :mod:`safeguard_core.contract.checks`, which raise the
# one-line :class:`~safeguard_core.InputError`. Everything is batched over leading dimensions. One
# ``@hookimpl`` function per kind hands each class to the ``register(name, factory)`` callable it receives.
# The whole module:
#
# .. literalinclude:: ../../examples/safeguard_toy3d_plugin.py
#    :language: python
#    :lines: 8-
#
# It sits beside this script, so ``import`` finds it (sphinx-gallery runs the script in its folder).

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import safeguard_toy3d_plugin as toy

from safeguard_core import Session, hookimpl

# %%
# The plugin and its scenario
# ---------------------------
# A ninth hook registers scenarios by name (a path, or as here a callable returning the TOML text); it could live
# in the module too. A scenario for a new robot writes every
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


class ToyScenario:
    """The scenario hook (an object; a module with module-level ``@hookimpl`` functions, like the toy's, works
    alike)."""

    @hookimpl
    def safeguard_register_scenarios(self, register):
        register("toy-3d", lambda: SCENARIO, description="3-D double integrator among boxes")


# %%
# Register it in-process
# ----------------------
# The session still loads the installed entry points (the reference ``ekf``, ``lqr``, ``probzonotope``,
# ``exact``); the toy's components show as ``(in-process)`` where ``safeguard plugins`` would name a
# distribution. :func:`~safeguard_core.scenarios.files.resolve_scenario` finds the scenario by name, as
# ``--scenario toy-3d`` would, and ``build`` validates every section against its factory.

from safeguard_core.scenarios.files import resolve_scenario  # noqa: E402

session = Session(plugins=[toy, ToyScenario()])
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

from safeguard_core.contract.references import make_references  # noqa: E402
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
from safeguard_core.planning.safeguard import SafeguardConfig  # noqa: E402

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
# ``safeguard run`` draws, whose helpers (:mod:`safeguard_core.output.plotting`) take any 2-D or 3-D position space.

from safeguard_core.experiments.run import run_figure  # noqa: E402

run_figure(result, stack, fig=plt.figure())  # what `safeguard run --scenario toy-3d` writes as run.png
