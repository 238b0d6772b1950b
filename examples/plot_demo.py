"""
The safeguarded rover demo
==========================

What ``safeguard run`` does (and ``python3 dev.py demo``): in the reference scenario's world, plan once with
the learned planner alone and once safeguarded (Algorithm 1), then track each planned reference with
closed-loop Monte Carlo rollouts under motion noise, sensor noise and a bounded sensor bias.

The planner alone takes the mode of its distribution at every segment, planned from the reference state; it
was trained without uncertainty and cuts close to the obstacles. The safeguard lets a segment through only
when its m-level position sets (Eqn 13) plus a braking tail miss every obstacle, and otherwise samples
alternatives from the planner's distribution.

**Sizes.** The built-in ``rover`` scenario (``safeguard_core/scenarios/rover.toml``) with its seed, 50 rollouts
per plan (the command's default is the scenario's 100) and the scenario's budget of 200 candidates per
segment. The full-size command is ``safeguard run --out results/demo``.
"""

# %%
# Plan both ways and simulate
# ---------------------------
# :func:`~safeguard_core.experiments.episode.run_episode` is the function ``safeguard run`` calls: it plans with
# the planner alone and safeguarded, simulates the rollouts of both plans from child streams of the generator,
# and computes each plan's metrics and certified collision-probability bound.

import matplotlib

matplotlib.use("Agg")  # no screen needed; sphinx-gallery captures the figures

import matplotlib.pyplot as plt
import numpy as np

from safeguard_core import Session, load_scenario
from safeguard_core.experiments.episode import run_episode
from safeguard_core.experiments.run import run_figure
from safeguard_core.planning.safeguard import SafeguardConfig

ROLLOUTS = 50  # per plan

scenario = load_scenario()  # the built-in reference rover scenario
stack = scenario.build(Session())  # every component, found through the entry points and validated
rng = np.random.default_rng(scenario.seed)
result = run_episode(
    stack,
    scenario.world,
    rng,
    ROLLOUTS,
    bias_model=scenario.simulation["bias_model"],
    config=SafeguardConfig.from_scenario(scenario),
)

# %%
# The summary numbers
# -------------------
# These are the ``direct`` and ``safeguarded`` entries of ``summary.json``: the fraction of rollouts that never
# entered an obstacle (*safe*) and that were safe and reached the goal box (*goal*), the plan's outcome, its
# segments, the candidates checked and the planning time per segment, and ``risk_bound``, the plan's certified
# bound on the collision probability (the union over its steps of the mass outside the largest level whose set
# still misses every obstacle).

print(f"scenario {scenario.name}, seed {scenario.seed}, {ROLLOUTS} rollouts per plan, m = {scenario.m:g}")
print(f"{'':>12} {'outcome':<12} {'safe':>6} {'goal':>6} {'segments':>8} {'cand./seg.':>10} {'ms/seg.':>8} {'risk':>8}")
for name in ("direct", "safeguarded"):
    m = result.metrics[name]
    print(
        f"{name:>12} {m['outcome']:<12} {m['safe_fraction']:6.1%} {m['goal_fraction']:6.1%} {m['segments']:>8}"
        f" {m['candidates_per_segment']:10.1f} {1e3 * m['planning_time_per_segment_s']:8.1f} {m['risk_bound']:8.2g}"
    )

# %%
# The run figure
# --------------
# The view of ``run.png`` (the paper's Fig. 3/4): obstacles (grey), the goal box (green), each plan's
# reference (black; the dot is where its braking tail starts), the m-level position set of every step coloured
# by the level m* at which it is certified clear of the obstacles, and the rollouts (blue; red = collided).
# The sets are recomputed along each executed reference from the estimator's initial covariance.
# :func:`~safeguard_core.experiments.run.run_figure` is what ``safeguard run`` draws ``run.png`` with.

run_figure(result, stack, fig=plt.figure())  # the figure of run.png, drawn into a pyplot figure

# %%
# Where each plan came from
# -------------------------
# Every segment of the safeguarded plan records how it was chosen: ``mode`` (the planner's own choice was
# verified safe), ``sample`` (an alternative from its distribution was) or ``fail-safe`` (nothing verified
# within the budget: the robot brakes along the last verified tail).

for name in ("direct", "safeguarded"):
    choices = [s.choice for s in result.plans[name].segments]
    print(f"{name:>12}: " + " ".join(choices))
