"""Monte Carlo soundness of reach's compiled fast path (``_reach_compiled``) on its own.

The compiled loop runs for the default rover stack (probabilistic zonotope, gaussian linearization, linear pose
sensor, position sets only) and is otherwise checked only for equality with the generic loop: a fault in the inputs
both share, or one the comparison test's set type hides, would go unseen. Here the oracle is the closed loop itself
(:func:`safeguard_core.simulation.simulate.simulate`: true nonlinear rover, motion and sensor noise, runtime EKF, LQR,
worst-case constant bias corners), counted against the sets with their own ``contains``.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

import safeguard_core.analysis.reach as reach_module
from safeguard_core import Session, load_scenario
from safeguard_core.analysis.coverage import nominal_probability
from safeguard_core.scenarios.scenario import ANALYSIS_KINDS
from safeguard_core.contract.references import make_references
from safeguard_core.simulation.simulate import simulate

M = 3.0
ROLLOUTS = 4000
ALPHA = 1e-3  # false-alarm rate of the whole test (Bonferroni over the steps)
CHUNK = 2000  # rollouts per contains call (bounds its memory)


def test_compiled_reach_position_sets_cover_closed_loop_rollouts(monkeypatch):
    """Per step, the level-3 position set from the compiled path must contain the true positions of the rollouts at
    ``p = erf(3/√2) = 0.9973``: one-sided binomial test of each step's covered count against ``Bin(4000, p)``,
    rejected when ``P(Bin(4000, p) <= count) < alpha / 26`` (i.e. 3,973 or fewer of 4,000 covered), Bonferroni over
    the 26 steps. False-alarm rate at most ``alpha = 1e-3`` (the integer counts give 6.1e-4:
    ``stats.false_alarm_rate``); fixed seed.

    The scenario is the rover with the sensor noise x0.25 and the bias bound x3 (``scaled_uncertainty(1, 0.25, 3)``):
    a trusted, biased sensor, so the bias generators dominate the late sets. Rollouts draw the bias at the corners
    ``±b̄`` (constant per rollout), which only the bounded part of the set covers.

    Power: against one step whose true coverage is ``p − 0.01``, 0.9999 (``stats.power(4000, p, 1e-3, 0.01, 26)``).
    Against the bias halved in the compiled path's inputs (``LoopInputs.bias × 0.5``) the measured coverage (40,000
    rollouts, another seed) falls from 0.994 at step 18 to 0.979 at step 25 (the braking tail), so the test
    rejects with probability ≈ 1 (``1 − Π_k P(Bin(4000, q_k) > 3973)``; the last step alone: ``P(Bin(4000, 0.979)
    <= 3973)`` > 0.999999). Measured with this seed: the current code's worst step covers 3,986 of 4,000 (step 4), the
    halved bias's last step 3,902 (p-value 2e-58).
    """
    calls = []
    compiled = reach_module._reach_compiled

    def spy(*args, **kwargs):
        calls.append(1)
        return compiled(*args, **kwargs)

    monkeypatch.setattr(reach_module, "_reach_compiled", spy)
    stack = load_scenario().scaled_uncertainty(1, 0.25, 3).build(Session(), ANALYSIS_KINDS)
    dyn, est = stack.dynamics, stack.estimator
    assert stack.scenario.linearization == "gaussian"
    ref = make_references(dyn, np.asarray(stack.scenario.world.start, dtype=float), np.array([0.2, 0.5]))
    res = reach_module.reach(ref, dyn, stack.sensor, est, stack.controller, stack.set_type, M, P0=est.P0)
    assert len(calls) == 1, "the default rover stack must take the compiled path"

    sim = simulate(ref, dyn, stack.sensor, est, stack.controller, est.P0, np.random.default_rng(7), ROLLOUTS, "corners")
    points = sim.x[..., list(dyn.position_dims)]  # (rollouts, N+1, 2)
    T = ref.n_steps + 1
    assert points.shape[1] == T == 26
    covered = sum(
        np.asarray(res.position.contains(points[i : i + CHUNK], M)).sum(axis=0) for i in range(0, ROLLOUTS, CHUNK)
    )  # (T,) covered rollouts per step
    p = nominal_probability(M)
    p_values = stats.binom.cdf(covered, ROLLOUTS, p)
    k = int(np.argmin(p_values))
    assert p_values[k] >= ALPHA / T, (
        f"compiled reach sets not sound: step {k} covers {covered[k]} of {ROLLOUTS} "
        f"({covered[k] / ROLLOUTS:.4f} < nominal {p:.4f}, p-value {p_values[k]:.2e} < {ALPHA / T:.1e}); "
        f"coverage per step {np.round(covered / ROLLOUTS, 4).tolist()}"
    )
