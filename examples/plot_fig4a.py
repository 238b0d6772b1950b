"""
Fig. 4(a): both planners over uncertainty scenarios
===================================================

What ``safeguard campaign`` computes, at a tiny size: the paper's simulation study (Sec. VI-B). Each of the
motion noise Q, the sensor noise R and the sensor-bias bound b̄ is scaled by each factor, giving one
uncertainty scenario per combination. In every scenario the same random environments are planned once with
the learned planner alone (the mode of every segment, planned from the reference state) and once safeguarded,
and each plan is tracked by Monte Carlo rollouts to its end (goal and braking, or the fail-safe).

**Sizes.** Factors 1 and 3 (2³ = 8 scenarios instead of the paper's 27), 2 random environments (seed 0, the
scenario's) instead of 50, 40 rollouts per plan instead of 100, a budget of 100 candidates per segment instead
of the scenario's 200, one process. At this size the fractions move by whole environments: read the picture
for its shape, not its numbers. The full-size command is ``safeguard campaign --out DIR`` (27 scenarios × 50
environments × 100 rollouts, about 2 minutes on two idle cores); ``docs/campaign.md`` has its full numbers (no
safeguarded rollout collided among 135 000; 2.4 % of the planner alone's did).
"""

# %%
# Run the campaign
# ----------------
# :func:`~safeguard_core.experiments.campaign.run_campaign` is the library call behind the command. It writes
# ``campaign.json``, ``campaign.csv``, ``fig4a.png`` and its resumable journal to ``out``; here that is a
# temporary directory, and we use the ``campaign.json`` data it returns.

import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from safeguard_core.experiments.campaign import run_campaign

FACTORS = (1, 3)
ENVS = 2
ROLLOUTS = 40
CANDIDATES = 100  # per segment (the mode not counted)

with tempfile.TemporaryDirectory() as tmp:
    data = run_campaign(
        factors=FACTORS,
        envs=ENVS,
        rollouts=ROLLOUTS,
        candidates=CANDIDATES,
        workers=1,
        out=Path(tmp) / "campaign",
        progress=False,
    )
print(f"{data['units']} units (scenarios × environments), seed {data['seed']}, {data['elapsed_s']:.1f} s")

# %%
# Per scenario
# ------------
# The rows of ``safeguard campaign``'s table, ordered by total uncertainty ``q + r + b``: the safe and goal
# fractions of all rollouts over the environments, the fraction of environments whose safeguarded plan
# ended in the fail-safe, and the safeguarded plans' outcomes (``max-segments``: 20 segments without reaching
# the goal).

scenarios = sorted(data["scenarios"], key=lambda s: (s["total"], s["q"], s["r"], s["b"]))
print(
    f"{'q':>3} {'r':>3} {'b':>3}  {'safe alone':>10} {'safe safeg.':>11} {'goal alone':>10} {'goal safeg.':>11}"
    f" {'f-s':>4}  outcomes"
)
for s in scenarios:
    d, g = s["direct"], s["safeguarded"]
    print(
        f"{s['q']:>3g} {s['r']:>3g} {s['b']:>3g}  {d['safe_fraction']:>10.1%} {g['safe_fraction']:>11.1%}"
        f" {d['goal_fraction']:>10.1%} {g['goal_fraction']:>11.1%} {g['failsafe_fraction']:>4.0%}"
        f"  {', '.join(f'{k} {v}' for k, v in g['outcomes'].items())}"
    )
print(
    f"collided rollouts: planner alone {data['direct_collisions']}, safeguarded {data['safeguarded_collisions']}"
    f" of {data['total_rollouts_per_planner']} each"
)

# %%
# The picture
# -----------
# Fig. 4(a) (``fig4a.png``) shows the safe fractions; here the goal fractions are beside them. The planner alone
# plans without uncertainty, so its plan is the same in every scenario and only its rollouts change; the
# safeguarded planner adapts its plan to the scenario's sets, and pays for safety with longer paths or a
# fail-safe stop, which lowers its goal fraction in some scenarios. Here the second environment is the hard
# one: the planner alone's rollouts collide there at high uncertainty, and the safeguarded plan avoids that
# by detours that run out of segments or end in the fail-safe; with two environments that halves its goal
# fraction. Over 50 environments (``docs/campaign.md``) the safeguarded goal fraction stays within a few
# percent of the planner alone's.

x = np.arange(len(scenarios))
labels = [f"{s['q']:g},{s['r']:g},{s['b']:g}" for s in scenarios]
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), layout="constrained")
for ax, key, what in zip(axes, ("safe_fraction", "goal_fraction"), ("safe", "goal reached (and safe)")):
    values = {name: np.array([100 * s[name][key] for s in scenarios]) for name in ("direct", "safeguarded")}
    for k, (name, label, colour) in enumerate(
        (("direct", "planner alone", "tab:red"), ("safeguarded", "safeguarded", "tab:blue"))
    ):
        ax.bar(x + (k - 0.5) * 0.4, values[name], 0.4, label=label, color=colour)
    ax.set_xticks(x, labels, rotation=45)
    ax.set_xlabel("scenario (Q, R, b̄ factors), ordered by total uncertainty")
    ax.set_ylabel(f"{what} rollouts [%]")
    span = max(1.0, 100 - min(v.min() for v in values.values()))
    ax.set_ylim(max(0.0, 100 - 1.5 * span), 100 + 0.2 * span)  # zoomed as in fig4a.png: the axis may not start at 0
    ax.axhline(100, color="k", lw=0.6)
    ax.set_title(f"{what} rollouts")
axes[1].legend(loc="lower left")
fig.suptitle(f"Fig. 4(a), tiny: {ENVS} environments × {ROLLOUTS} rollouts per scenario and planner")
