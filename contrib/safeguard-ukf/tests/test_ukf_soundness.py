"""Monte Carlo soundness of the whole analysis with the ukf as the estimator: the rover stack (dubins, pose, lqr,
probzonotope) with ``[estimator] plugin = "ukf"``; reach analyses the ukf's own ``gains`` (and, once the framework
reads ``Estimator.error_model``, widens the filter-side linearization boxes by its sigma-point spread — tiny
with the pose sensor, so these tests hold either way) and the rollouts run the ukf's runtime ``step``.

Each test rejects when some step's covered count c has P(Bin(n, p) <= c) < alpha / tests (one-sided binomial,
Bonferroni over its steps and set families), p = erf(3/√2); seeds are fixed, so each test is deterministic."""

from __future__ import annotations

import numpy as np
import pytest
from safeguard_core.analysis import stats
from safeguard_core.analysis.coverage import nominal_probability
from safeguard_core.contract.references import make_references
from safeguard_core.scenarios.files import load_scenario
from safeguard_core.testing import check_reach_soundness
from safeguard_core.testing.soundness import BIAS_MODELS, sized_rollouts

ALPHA = 1e-3
P_NOMINAL = nominal_probability(3.0)
ANALYSIS = ("dynamics", "sensor", "estimator", "controller", "set_type")


def _assert_size_and_power(n, tests, at_least):
    assert stats.false_alarm_rate(n, P_NOMINAL, ALPHA, tests) <= ALPHA
    assert stats.power(n, P_NOMINAL, ALPHA, 0.01, tests) >= at_least


def test_rover_with_the_ukf_is_sound_under_every_bias_model(rover):
    """DESIGN §6 reference (x₀ = (−5, 0, 0, 0), kω = 0.2, kv = 0.5; 26 steps), state and position sets (52 tests)
    under the constant, corners, white and walk bias models, rollouts sized by the kit (1,765 each). Per bias
    model: false-alarm rate <= 1e-3 (Bonferroni bound 5.4e-4), power 0.90 against a one-step coverage of
    p − 0.01 (0.21 at p − 0.005)."""
    ref = make_references(rover.dynamics, np.array([-5.0, 0.0, 0.0, 0.0]), np.array([0.2, 0.5]))
    n = sized_rollouts(rover.m, ALPHA, 2 * (ref.n_steps + 1))
    assert n == 1765
    _assert_size_and_power(n, 52, 0.9)
    reports = check_reach_soundness(
        ref,
        rover.dynamics,
        rover.sensor,
        rover.ukf,
        rover.controller,
        rover.set_type,
        rover.m,
        rover.ukf.P0,
        bias_models=BIAS_MODELS,
        alpha=ALPHA,
        seed=21,
    )
    assert len(reports) == 4 and all(r.rollouts == n and r.passed for r in reports)


def test_rover_with_the_ukf_is_sound_with_tripled_uncertainty_on_a_sharp_turn(session):
    """Q, R and b̄ ×3 (the sweep's largest scenario), a sharp turn from a moving start (kω = −0.5, kv = 0.5) and a
    larger start covariance, corners bias: 52 tests on 4,000 rollouts. False-alarm rate <= 1e-3 (Bonferroni bound
    4.6e-4); power 1.000 against a one-step coverage of p − 0.01 (0.72 at p − 0.005)."""
    scenario = (
        load_scenario()
        .scaled_uncertainty(3, 3, 3, session=session)
        .with_component("estimator", "ukf", P0=[1e-3, 1e-3, 2e-4, 1e-4])
    )
    s = scenario.build(session, ANALYSIS)
    ref = make_references(s.dynamics, np.array([-5.0, 0.5, 0.3, 0.3]), np.array([-0.5, 0.5]))
    n = 4000
    _assert_size_and_power(n, 2 * (ref.n_steps + 1), 0.999)
    (rep,) = check_reach_soundness(
        ref,
        s.dynamics,
        s.sensor,
        s.estimator,
        s.controller,
        s.set_type,
        scenario.m,
        s.estimator.P0,
        bias_models=("corners",),
        n_rollouts=n,
        alpha=ALPHA,
        seed=5,
    )
    assert rep.passed and rep.rollouts == n


def test_the_soundness_check_catches_shrunken_sets_with_the_ukf(rover):
    """The test of the test: the same analysis with every set shrunk (radius × 0.8) must be rejected."""

    class Shrunk(type(rover.set_type)):
        def wrap(self, center, generators=None, covariance=None, m=3.0):
            G = None if generators is None else 0.8 * np.asarray(generators)
            S = None if covariance is None else 0.64 * np.asarray(covariance)
            return super().wrap(center, G, S, m)

    ref = make_references(rover.dynamics, np.array([-5.0, 0.0, 0.0, 0.0]), np.array([0.2, 0.5]))
    with pytest.raises(AssertionError, match="not sound"):
        check_reach_soundness(
            ref,
            rover.dynamics,
            rover.sensor,
            rover.ukf,
            rover.controller,
            Shrunk(order=rover.set_type.order),
            rover.m,
            rover.ukf.P0,
            bias_models=("corners",),
        )
