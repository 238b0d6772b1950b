"""
Reach sets of one candidate
===========================

What ``safeguard reach`` computes: the m-level position sets of one candidate reference — a 15-step segment
(3 s) with the trajectory parameters ``(k_omega, k_v)`` followed by its fail-safe (braking) tail — from the
scenario's start, by the recursive reachability analysis of Eqn (13) (probabilistic zonotopes through the EKF and
the LQR tracking loop). Algorithm 1 lets the candidate through only when every one of these sets, tail
included, misses every obstacle (ISREACHSAFE, Eqn 14).

**Sizes.** One candidate, ``(k_omega, k_v) = (0.2, 0.5)``, of the built-in ``rover`` scenario with its start
moved next to the first obstacle: the command line is
``safeguard reach --set "world.start=[-3.0, -1.3, 0.0, 0.0]" --params 0.2,0.5``. One analysis takes
milliseconds.
"""

# %%
# The candidate and its sets
# --------------------------
# :func:`~safeguard_core.contract.references.make_references` builds the segment plus its braking tail;
# :func:`~safeguard_core.analysis.reach.reach` propagates the sets along it from the estimator's initial covariance.
# Time is the last batch axis of the returned sets: ``sets[k]`` is step ``k``.

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Patch

from safeguard_core import Session
from safeguard_core.analysis.reach import reach_with_stack
from safeguard_core.analysis.risk import certified_levels, risk_bound
from safeguard_core.analysis.safety import is_reach_safe
from safeguard_core.contract.references import make_references
from safeguard_core.output.plotting import draw_reference, draw_sets, draw_world
from safeguard_core.scenarios.files import resolve_scenario

START = "world.start=[-3.0, -1.3, 0.0, 0.0]"  # a --set override, as on the command line
PARAMS = np.array([0.2, 0.5])  # (k_omega, k_v)

scenario = resolve_scenario(None, [START])  # the default scenario (``rover``) with the override applied
# only the kinds the analysis and the check need (the planner is not loaded)
stack = scenario.build(Session(), ("dynamics", "sensor", "estimator", "controller", "set_type", "collision_checker"))
dyn, m = stack.dynamics, scenario.m
ref = make_references(dyn, scenario.world.start, PARAMS)
res = reach_with_stack(stack, ref)  # reach() with the stack's components, at the scenario's m, from the estimator's P0
sets, end = res.position, ref.segment_end
print(f"{ref.n_steps} steps: segment 0..{end}, braking tail {end}..{ref.n_steps}; dt = {ref.dt} s")

# %%
# Is it safe?
# -----------
# ISREACHSAFE at the scenario's level ``m = 3`` (per-step probability 99.73 %), and the largest level m* at
# which each step's set is still certified clear (:func:`~safeguard_core.analysis.risk.certified_levels`); the union
# bound over the steps is the candidate's certified collision-probability bound.

obstacles = scenario.world.obstacles
safe = bool(is_reach_safe(res, stack.collision_checker, obstacles, m))
levels = certified_levels(sets, stack.collision_checker, obstacles)
worst = int(np.argmin(levels))
print(f"safe at m = {m:g}: {safe}")
print(f"smallest certified level m* = {levels[worst]:.2f} at step {worst}; P(collision) <= {risk_bound(levels):.2g}")

# %%
# Per-step extent
# ---------------
# The half-widths of each m-level set along x and y, from its support function (``safeguard reach`` prints the
# standard deviations of the sets' Gaussian part per step instead). The sets grow while the rover turns and
# accelerates, and keep growing along the braking tail: the tail must be checked too.

ex, ey = np.eye(2)
half_x = 0.5 * (sets.support(ex, m) + sets.support(-ex, m))
half_y = 0.5 * (sets.support(ey, m) + sets.support(-ey, m))
print(f"{'k':>3} {'x_ref':>7} {'y_ref':>7} {'half-x':>7} {'half-y':>7} {'m*':>5}")
for k in range(0, ref.n_steps + 1, 5):
    print(f"{k:>3} {ref.x[k, 0]:7.3f} {ref.x[k, 1]:7.3f} {half_x[k]:7.3f} {half_y[k]:7.3f} {levels[k]:5.2f}")

# %%
# The picture
# -----------
# Left: the level-1 and level-3 sets of the segment (blue) and of the braking tail (orange) next to the
# obstacle (grey). Right: the half-widths per step; the dotted line is where the tail starts.

fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5), layout="constrained")
draw_world(ax, scenario.world)
for part, colour, dark in ((sets[: end + 1], "tab:blue", "navy"), (sets[end:], "tab:orange", "saddlebrown")):
    draw_sets(ax, part, m, facecolor=colour, edgecolor=colour, alpha=0.15)  # level m: filled
    draw_sets(ax, part, 1.0, facecolor="none", edgecolor=dark, alpha=0.5)  # level 1: outlines
draw_reference(ax, ref, (0, 1))
ax.set_xlim(-3.5, -0.5)
ax.set_ylim(-2.0, 0.5)
ax.legend(
    handles=[
        Patch(facecolor="tab:blue", alpha=0.4, label=f"segment, level {m:g} (outlines: level 1)"),
        Patch(facecolor="tab:orange", alpha=0.4, label=f"braking tail, level {m:g} (outlines: level 1)"),
    ],
    loc="lower right",
)
kw, kv = PARAMS
ax.set_title(f"(k_omega, k_v) = ({kw:g}, {kv:g}): safe at m = {m:g}: {safe}; smallest m* = {levels.min():.2f}")
k = np.arange(ref.n_steps + 1)
ax2.plot(k, half_x, label="half-width in x")
ax2.plot(k, half_y, label="half-width in y")
ax2.axvline(end, color="k", ls=":", lw=1)
ax2.set_xlabel("step k")
ax2.set_ylabel(f"level-{m:g} half-width [m]")
ax2.set_title("segment | braking tail")
ax2.legend()
