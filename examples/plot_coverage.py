"""
Monte Carlo coverage of the reach sets
======================================

What ``safeguard validate`` tests: an m-level reach set claims that at every step the true state lies inside
it with probability at least ``p = erf(m/√2)`` (99.73 % for ``m = 3``). We simulate closed-loop rollouts of the
true nonlinear rover with the runtime EKF and the LQR tracker along one fixed reference, count per step the
rollouts inside the state and the position sets, and test every count against ``p`` with a one-sided binomial
test (Bonferroni over the steps of both set families; false-alarm rate at most ``alpha``).

**Sizes.** The built-in ``rover`` scenario's fixed reference (``[simulation] reference_params = [0.2, 0.5]``:
a 15-step segment and its 10-step braking tail), 2 000 rollouts per bias model (the command's default), two
bias models (``constant``: a uniform bias fixed per rollout, ``corners``: the worst-case corners ``±b̄``) and
``alpha = 1e-3``. The full command is ``safeguard validate`` (all four bias models); ``safeguard validate --sweep``
repeats it for the 27 uncertainty scenarios of the paper.
"""

# %%
# Sets and rollouts
# -----------------
# The sets come from :func:`~safeguard_core.analysis.reach.reach` (``keep=("state",)`` also returns the full-state
# sets), the rollouts from :func:`~safeguard_core.simulation.simulate.simulate`, the counts and the test from
# :func:`~safeguard_core.analysis.coverage.coverage`.

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.coverage import coverage
from safeguard_core.analysis.reach import reach_with_stack
from safeguard_core.contract.references import make_references
from safeguard_core.simulation.simulate import simulate

ROLLOUTS = 2000
BIAS_MODELS = ("constant", "corners")
ALPHA = 1e-3

scenario = load_scenario()
stack = scenario.build(Session(), ("dynamics", "sensor", "estimator", "controller", "set_type"))
dyn, m, P0 = stack.dynamics, scenario.m, stack.estimator.P0
ref = make_references(dyn, scenario.world.start, np.asarray(scenario.simulation["reference_params"]))
res = reach_with_stack(stack, ref, keep=("state",))  # reach() with the stack's components, also keeping the state sets

reports = {}
for seed, model in enumerate(BIAS_MODELS):
    rollouts = simulate(
        ref, dyn, stack.sensor, stack.estimator, stack.controller, P0, np.random.default_rng(seed), ROLLOUTS, model
    )
    reports[model] = coverage(
        rollouts.x,
        res.state,
        res.position,
        list(dyn.position_dims),
        m,
        ALPHA,
        angle_dims=tuple(dyn.angle_dims),
    )

# %%
# The verdict
# -----------
# ``min_coverage`` is the worst step's fraction over both set families; ``lower_bound`` the one-sided
# Clopper–Pearson bound of that step's true coverage at the test's level. The analysis is tight, not loose:
# the worst steps sit a little below ``p`` by chance alone, and the test accepts them.

for model, rep in reports.items():
    print(
        f"bias {model:<8} {'passed' if rep.passed else 'FAILED'}: min coverage {rep.min_coverage:.4f}"
        f" ({rep.worst} set, step {rep.worst_step}), nominal {rep.nominal:.4f}, lower bound {rep.lower_bound:.4f},"
        f" smallest p-value {rep.min_p_value:.3g}"
    )

# %%
# Coverage per step
# -----------------
# The fraction of rollouts inside each step's position set (solid) and state set (dashed) against the claimed
# probability ``p`` (black). Below the dotted line the binomial test would reject that step: it is the smallest
# count that passes at level ``alpha / tests``, divided by the number of rollouts.

T = ref.n_steps + 1
tests = 2 * T  # state and position sets at every step
# coverage_test passes a count c when P(Bin(N, p) <= c) >= alpha / tests, i.e. when c >= the binomial quantile
threshold = stats.binom.ppf(ALPHA / tests, ROLLOUTS, reports[BIAS_MODELS[0]].nominal) / ROLLOUTS
k = np.arange(T)
fig, ax = plt.subplots(figsize=(9, 4.8), layout="constrained")
for (model, rep), colour in zip(reports.items(), ("tab:blue", "tab:orange")):
    ax.plot(k, 100 * rep.position_coverage, "o-", color=colour, ms=3, label=f"position sets, bias {model}")
    ax.plot(k, 100 * rep.state_coverage, "--", color=colour, lw=1, label=f"state sets, bias {model}")
ax.axhline(100 * reports[BIAS_MODELS[0]].nominal, color="k", lw=1, label=f"claimed p = erf({m:g}/√2)")
ax.axhline(100 * threshold, color="k", ls=":", lw=1, label=f"rejection threshold (alpha = {ALPHA:g}, Bonferroni)")
ax.axvline(ref.segment_end, color="0.5", lw=0.8)
ax.text(ref.segment_end + 0.2, 100.02, "braking tail →", fontsize=8, color="0.4")
ax.set_ylim(100 * threshold - 0.3, 100.1)
ax.set_xlabel("step k")
ax.set_ylabel("rollouts inside the m-level set [%]")
ax.set_title(f"Coverage of the m = {m:g} sets by {ROLLOUTS} closed-loop rollouts")
ax.legend(fontsize=8, loc="lower left")
