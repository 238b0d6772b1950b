"""The ukf's suite runs like the core's: hypothesis derandomized (fixed seeds), so a green suite stays green.

Fixtures build every component through a ``Session`` (a contrib distribution finds the reference components by
their registered names, never by importing ``plugins/*``). The ``ukf`` comes from its entry point once this
distribution is installed (``python3 dev.py setup``); from a source tree it is registered in-process."""

from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from safeguard_core.contract.registry import Session
from safeguard_core.scenarios.files import load_scenario
from safeguard_core.testing import TestSystemsPlugin

import safeguard_ukf.ukf as ukf_module

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    max_examples=60,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile("explore", deadline=None, max_examples=500)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

ANALYSIS = ("dynamics", "sensor", "estimator", "controller", "set_type")


def make_session(*plugins: object) -> Session:
    """A ``Session`` with the installed plugins, ``plugins`` and the ``ukf`` (in-process if not installed)."""
    session = Session(plugins=plugins)
    if "ukf" not in session.components["estimator"]:
        session.register_plugin(ukf_module)
    return session


@pytest.fixture(scope="session")
def session() -> Session:
    return make_session(TestSystemsPlugin())


@pytest.fixture(scope="session")
def rover(session):
    """The reference rover scenario with ``[estimator] plugin = "ukf"`` (its defaults: the rover's ``P0``, α = 1,
    β = 2, κ = 0), built as an analysis stack; ``rover.ekf`` is the scenario's own EKF for comparisons."""
    scenario = load_scenario().with_component("estimator", "ukf")
    stack = scenario.build(session, ANALYSIS)
    ekf = load_scenario().build(session, ("estimator", "dynamics", "sensor")).estimator
    return SimpleNamespace(scenario=scenario, m=scenario.m, ekf=ekf, ukf=stack.estimator, **stack.parts)


@pytest.fixture(scope="session")
def linear(session):
    """``linear(seed, n, nonlinearity, **ukf_params) -> (dynamics, sensor, ukf, ekf, params)``: a random stable
    closed loop (``safeguard_core.testing.random_closed_loop``) with the ``linear`` test systems, the ukf and the
    reference ekf, all built through the session."""
    from safeguard_core.testing import random_closed_loop

    def build(seed: int = 3, n: int = 3, nonlinearity: float = 0.0, **ukf_params):
        params = random_closed_loop(np.random.default_rng(seed), n=n, n_u=2, nonlinearity=nonlinearity)
        return (*_build_linear(session, params, **ukf_params), params)

    return build


def _build_linear(session: Session, params: dict, **ukf_params):
    dyn = session.build(
        "dynamics",
        "linear",
        {
            "A": params["A"],
            "B": params["B"],
            "Q": params["Q"],
            "nonlinearity": params["nonlinearity"],
            "position_dims": (0, 1),
        },
    )
    sen = session.build("sensor", "linear", {"C": params["C"], "R": params["R"], "bias_bound": params["bias_bound"]})
    ukf = session.build("estimator", "ukf", {"P0": params["P0"], **ukf_params}, dynamics=dyn, sensor=sen, m=3.0)
    ekf = session.build("estimator", "ekf", {"P0": params["P0"]}, dynamics=dyn, sensor=sen, m=3.0)
    return dyn, sen, ukf, ekf
