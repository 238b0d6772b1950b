"""The conformance kit on the quadrotor's own stack, one line per check, as a plugin author writes them: the whole
analysis (quadrotor + gnss-imu + the reference ekf, lqr, probzonotope) against Monte Carlo under every bias model,
and the exact 3-D collision check against the kit's exact oracle on the scenario's set type."""

import numpy as np
import pytest
from safeguard_core.contract.references import make_references
from safeguard_core.contract.registry import Session
from safeguard_core.scenarios.files import resolve_scenario
from safeguard_core.testing import (
    check_checker_brute_force,
    check_checker_gauge_3d,
    check_estimator,
    check_reach_soundness,
)

ANALYSIS = ("dynamics", "sensor", "estimator", "controller", "set_type", "collision_checker")


@pytest.fixture(scope="module")
def quad():
    session = Session()
    scenario = resolve_scenario("quadrotor", session=session)
    return scenario, scenario.build(session, kinds=ANALYSIS)


def _reference(quad, start, params):
    scenario, s = quad
    return make_references(s.dynamics, s.dynamics.hover(start)[None], np.array([params], float))[0]


# Two references: straight into the forest band (where the GNSS bias region doubles the bias: the reference
# crosses its boundary), and a climbing turn that yaw-free ZYX attitude couples in all three axes.
REFERENCES = {
    "into-the-canopy": ([-4.2, 0.0, 1.5], [1.0, 0.2, 0.0]),
    "climbing-turn": ([0.0, -1.0, 1.0], [0.6, 1.0, 0.5]),
}


@pytest.mark.parametrize("name", REFERENCES)
def test_the_ekf_meets_the_estimator_contract_on_the_quadrotor(quad, name):
    """The runtime EKF at each reference step applies the analysis gain and covariance (10 states, 6 measurements)."""
    scenario, s = quad
    check_estimator(s.estimator, s.dynamics, s.sensor, reference=_reference(quad, *REFERENCES[name])[None])


@pytest.mark.parametrize("name", REFERENCES)
def test_reach_is_sound_under_every_bias_model(quad, name):
    """Every position and state set holds the rollouts at >= erf(m/√2): false alarm <= 1e-3 per bias model,
    power >= 0.9 against a one-point coverage shortfall at any one step (the kit sizes the rollouts)."""
    scenario, s = quad
    ref = _reference(quad, *REFERENCES[name])
    check_reach_soundness(ref, s.dynamics, s.sensor, s.estimator, s.controller, s.set_type, scenario.m, s.estimator.P0)


def test_the_soundness_check_catches_shrunken_sets(quad):
    """The test of the test: the same check on sets whose generators and covariance are shrunk (radius × 0.8)
    must fail."""
    scenario, s = quad

    class Shrunk(type(s.set_type)):
        def wrap(self, center, generators=None, covariance=None, m=3.0):
            G = None if generators is None else 0.8 * np.asarray(generators)
            S = None if covariance is None else 0.64 * np.asarray(covariance)
            return super().wrap(center, G, S, m)

    shrunk = Shrunk(order=s.set_type.order)
    ref = _reference(quad, *REFERENCES["into-the-canopy"])
    with pytest.raises(AssertionError, match="not sound"):
        check_reach_soundness(
            ref,
            s.dynamics,
            s.sensor,
            s.estimator,
            s.controller,
            shrunk,
            scenario.m,
            s.estimator.P0,
            bias_models=("corners",),
        )


def test_exact_3d_checker_against_the_exact_oracle(quad):
    """No false 'disjoint' and no missed separation on random 3-D sets of the scenario's set type."""
    _, s = quad
    check_checker_gauge_3d(s.collision_checker, s.set_type)


def test_exact_3d_checker_against_brute_force(quad):
    _, s = quad
    check_checker_brute_force(s.collision_checker, s.set_type, n_sets=3000, d=3)
