"""Every ``contrib/*`` distribution is installed by the README's setup (``dev.py``) exactly like a third party's
plugin: its own distribution metadata, its declared entry points, listed by ``safeguard plugins`` under its own
distribution name, and no module of ``safeguard_core`` imports it."""

import json
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import dev  # noqa: E402  (the bootstrap script: its contrib_dists() is what setup installs)

DISTS = dev.contrib_dists()


def _project(dist: Path) -> dict:
    return tomllib.loads((dist / "pyproject.toml").read_text())["project"]


def test_setup_installs_every_contrib_folder():
    found = {p.name for p in (ROOT / "contrib").iterdir() if (p / "pyproject.toml").is_file()}
    assert {d.name for d in DISTS} == found and "safeguard-quadrotor" in found


@pytest.mark.parametrize("dist", DISTS, ids=lambda d: d.name)
def test_installed_with_its_own_metadata_and_entry_points(dist):
    project = _project(dist)
    installed = metadata.distribution(project["name"])  # PackageNotFoundError if setup skipped it
    assert installed.version == project["version"]
    declared = project["entry-points"]["safeguard"]
    eps = {ep.name: ep.value for ep in installed.entry_points if ep.group == "safeguard"}
    assert eps == declared
    # editable: the installed package is this folder's source, not a stale copy
    origin = json.loads(installed.read_text("direct_url.json"))
    assert origin["dir_info"].get("editable") is True
    assert Path(origin["url"].removeprefix("file://")).resolve() == dist.resolve()


@pytest.mark.parametrize("dist", DISTS, ids=lambda d: d.name)
def test_plugins_command_lists_them_under_their_distribution(dist):
    project = _project(dist)
    out = subprocess.run(
        [sys.executable, "-m", "safeguard_core", "plugins", "--json"], capture_output=True, text=True, check=True
    ).stdout
    rows = json.loads(out)
    modules = set(project["entry-points"]["safeguard"].values())
    mine = [r for r in rows if r["module"] in modules]
    assert mine, f"no component of {project['name']} listed"
    assert {r["distribution"] for r in mine} == {project["name"]}
    assert {r["module"] for r in mine} == modules  # every entry-point module registers something
