"""The probellipsoid's suite runs like the core's: hypothesis derandomized (fixed seeds), so a green suite stays
green. The set type comes from its entry point once this distribution is installed (``python3 dev.py setup``);
from a source tree it is registered in-process."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings
from safeguard_core.contract.registry import Session

import safeguard_probellipsoid.sets as sets_module

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    max_examples=60,
    print_blob=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile("explore", deadline=None, max_examples=500, database=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def make_session() -> Session:
    """A ``Session`` with the installed plugins and the ``probellipsoid`` (in-process if not installed)."""
    session = Session()
    if "probellipsoid" not in session.components["set_type"]:
        session.register_plugin(sets_module)
    return session


@pytest.fixture(scope="session")
def session() -> Session:
    return make_session()
