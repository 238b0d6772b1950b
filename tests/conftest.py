"""Test configuration: hypothesis runs derandomized (fixed seeds) so a green suite stays green.

Statistical tests state their false-alarm rate in their docstrings; with fixed seeds they are deterministic
in CI, and a failure means the property is violated for that drawn case, not bad luck on this run.
Set HYPOTHESIS_PROFILE=explore locally to search with fresh random seeds.
"""

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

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


#: The 3-D toy robot plugin: the gallery's "Writing a plugin" shows and runs it, the tests install it.
TOY3D = Path(__file__).resolve().parents[1] / "examples" / "safeguard_toy3d_plugin.py"


@pytest.fixture
def toy(tmp_path, monkeypatch):
    """The 3-D toy robot (examples/safeguard_toy3d_plugin.py) installed as its own distribution, and
    the path of its scenario file (tests/test_toy_robot.py SCENARIO)."""
    from tests.plugin_dists import install_dist
    from tests.test_toy_robot import SCENARIO

    site = install_dist(
        tmp_path / "site", "safeguard-toy3d", "toy3d", "safeguard_toy3d_plugin", source=TOY3D.read_text()
    )
    monkeypatch.syspath_prepend(str(site))
    path = tmp_path / "toy.toml"
    path.write_text(SCENARIO)
    return path
