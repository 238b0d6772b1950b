"""The box reach hands a nonlinear sensor's ``remainder_bound``: on the general path (a sensor that overrides
``remainder_bound``) ``_remainder_terms`` bounds the sensor's linearization error about ``x̃_{k+1}`` over

    e_next = |Φ_k[:n, :]| r_k + l^f_k + m √diag(Q)

(``r_k`` the radius of the level-m box of ζ_k = [e_k; ε_k]): a bound on the predicted true-state error
``|x_{k+1} ⊖ x̃_{k+1}|`` before the measurement, motion noise ``w_k ~ N(0, Q)`` included. A sensor's bound is only as
sound as the box it is handed, so the box must contain the true next states of closed-loop Monte Carlo rollouts at
the analysis' confidence level. The oracle is :func:`safeguard_core.simulation.simulate.simulate` (true nonlinear rover,
motion noise, runtime EKF, LQR, worst-case constant bias corners), not the reach code.
"""

from __future__ import annotations

import numpy as np
from safeguard_reference.sensor import PoseSensor
from scipy import stats

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.coverage import tail_probability
from safeguard_core.analysis.reach import reach
from safeguard_core.scenarios.scenario import ANALYSIS_KINDS
from safeguard_core.contract.references import make_references
from safeguard_core.simulation.simulate import simulate

M = 3.0
ROLLOUTS = 4000
ALPHA = 1e-3  # false-alarm rate of the whole test (Bonferroni over steps x coordinates)
Q_SCALE = 25.0  # motion noise x25 (standard deviations x5): the noise term then dominates the box at step 0
CLAIMED_REMAINDER = 1e-9  # the recording sensor's (tiny, nonzero) remainder bound


class RecordingPoseSensor(PoseSensor):
    """The pose sensor (linear ``h``) with an overridden ``remainder_bound``, so reach takes its general path.

    Records every box ``dx`` it is handed and returns a tiny nonzero bound (``CLAIMED_REMAINDER``, sound: the true
    remainder of a linear ``h`` is 0). ``_remainder_terms`` asks twice per step: first about the true state's box
    ``e_next``, then about the filter's ``x̄_{k+1}`` box."""

    def __init__(self, **params):
        super().__init__(**params)
        self.boxes = []

    def remainder_bound(self, x, dx):
        self.boxes.append(np.array(dx, dtype=float))
        shape = np.broadcast_shapes(np.shape(x)[:-1], np.shape(dx)[:-1]) + (self.n_z,)
        return np.full(shape, CLAIMED_REMAINDER)


def critical_count(n: int, p: float, alpha: float, tests: int) -> int:
    """Smallest count ``c`` with ``P(Bin(n, p) >= c) < alpha / tests``: a (step, coordinate) with at least ``c``
    samples outside its box rejects ``P(outside) <= p``."""
    level = alpha / tests
    c = int(stats.binom.isf(level, n, p))
    while stats.binom.sf(c - 1, n, p) >= level:
        c += 1
    return c


def test_sensor_remainder_box_contains_the_predicted_true_state_errors():
    """Per step ``k`` and state coordinate ``i``, the recorded box ``e_next`` must contain
    ``|x_{k+1} ⊖ x̃_{k+1}|_i`` of almost every rollout (4,000 rollouts, rover with motion noise Q x25).

    Why "almost every": ``e_next_i`` is at least ``m`` standard deviations of the Gaussian part of ``e_{k+1,i}``
    (``m √Σ`` of ``Φ ζ_k + w_k`` is at most ``|Φ| m √diag Σ_ζ + m √Q_ii``, triangle inequality) plus the bounded
    parts (bias generators, the linearization bound), so per coordinate at most ``erfc(3/√2) = 0.27 %`` of the
    samples may fall outside. Test: one-sided binomial per (step, coordinate), ``H0: P(outside) <= 0.0027``, rejected
    at ``c = 28`` or more of 4,000 outside (``P(Bin(4000, 0.0027) >= 28) < 1e-5``), Bonferroni over 25 steps x 4
    coordinates: false-alarm rate at most ``alpha = 1e-3`` (fixed seed: deterministic). Measured on the current
    code: at most 7 of 4,000 outside (step 0, where the box is tight: ``e_1 = A e_0 + w_0`` is nearly all noise).

    Teeth: without the noise term ``m √diag(Q)`` the step-0 box shrinks from ``[0.18, 0.18, 0.34, 0.16]`` to
    ``[0.03, 0.03, 0.01, 0.006]`` (x, y in m, heading in rad, speed in m/s) and 3,754 of 4,000 headings fall outside
    (measured). Power: the probability to reject that mutant is ``P(Bin(4000, q) >= 28)`` with ``q ≈ 0.94`` the
    mutant's step-0 exceedance, i.e. 1 to machine precision (any ``q >= 0.011`` already gives power >= 0.99).
    """
    base = load_scenario()
    Q = Q_SCALE * np.asarray(base.params("dynamics")["Q"], dtype=float)  # the diagonal the scenario writes
    stack = base.with_params("dynamics", Q=Q.tolist()).build(Session(), ANALYSIS_KINDS)
    dyn, est = stack.dynamics, stack.estimator
    np.testing.assert_allclose(np.diag(dyn.Q), Q)
    n = int(dyn.n_x)
    sensor = RecordingPoseSensor(**stack.scenario.params("sensor"))
    ref = make_references(dyn, np.asarray(stack.scenario.world.start, dtype=float), np.array([0.2, 0.5]))
    N = ref.n_steps

    reach(ref, dyn, sensor, est, stack.controller, stack.set_type, M, P0=est.P0, linearization="gaussian")
    assert len(sensor.boxes) == 2 * N, "the general path asks the sensor twice per step"
    boxes = np.stack(sensor.boxes[0::2])  # (N, n): e_next of steps 0..N-1 (the x̄ boxes are the odd calls)
    assert boxes.shape == (N, n) and np.all(np.isfinite(boxes))

    sim = simulate(
        ref, dyn, stack.sensor, est, stack.controller, est.P0, np.random.default_rng(2024), ROLLOUTS, "corners"
    )
    errors = np.abs(dyn.difference(sim.x[:, 1:], ref.x[1:]))  # (rollouts, N, n): |x_{k+1} ⊖ x̃_{k+1}|
    outside = np.sum(errors > boxes, axis=0)  # (N, n)
    p = tail_probability(M)
    c = critical_count(ROLLOUTS, p, ALPHA, N * n)
    assert c == 28  # P(Bin(4000, 0.0027) >= 28) < 1e-3 / 100 <= P(Bin(4000, 0.0027) >= 27)
    k, i = np.unravel_index(int(np.argmax(outside)), outside.shape)
    assert outside.max() < c, (
        f"step {k} coordinate {i}: {outside[k, i]} of {ROLLOUTS} predicted true-state errors lie outside the box "
        f"handed to the sensor (at most {c - 1} allowed at p = {p:.4f}); box {boxes[k].round(4).tolist()}, "
        f"largest error {errors[:, k].max(axis=0).round(4).tolist()}"
    )
    # the same fault seen directly: a box about x_{k+1} is never narrower than the step's own motion noise
    assert np.all(boxes >= M * np.sqrt(np.diag(dyn.Q)))
