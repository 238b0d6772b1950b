"""Plugin discovery: entry points of installed distributions, autoload switch, allow-list, duplicates."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from safeguard_core import PluginError, Session, hookimpl
from safeguard_core.contract.hooks import HOOK_OF_KIND
from tests.plugin_dists import install_dist

REFERENCE = {
    ("dynamics", "dubins"),
    ("sensor", "pose"),
    ("sensor", "beacons"),
    ("estimator", "ekf"),
    ("controller", "lqr"),
    ("set_type", "probzonotope"),
    ("set_type", "zonotope"),
    ("set_type", "gaussian"),
    ("collision_checker", "exact"),
    ("collision_checker", "fcl"),
    ("planner", "ppo"),
}


@pytest.fixture
def toy_site(tmp_path, monkeypatch):
    site = install_dist(tmp_path / "site", "safeguard-toy-plugin", "toy", "safeguard_toy_plugin")
    monkeypatch.syspath_prepend(str(site))
    return site


def _keys(session: Session) -> set[tuple[str, str]]:
    return {(c.kind, c.name) for c in session.list_components()}


def test_reference_plugins_come_from_entry_points_of_the_distribution():
    comps = {(c.kind, c.name): c for c in Session().list_components()}
    missing = REFERENCE - set(comps)
    assert not missing, f"reference components not discovered: {sorted(missing)}"
    for key in REFERENCE:
        assert comps[key].distribution == "safeguard-core"
        assert comps[key].module.startswith("safeguard_reference.")


def test_out_of_tree_distribution_is_discovered(toy_site):
    comp = Session().get("dynamics", "toy")
    assert comp.distribution == "safeguard-toy-plugin"
    assert comp.module == "safeguard_toy_plugin"
    assert comp.defaults() == {"dt": 0.1, "gain": 1.0}


def test_out_of_tree_distribution_in_cli_json(toy_site):
    env_path = f"{toy_site}"
    out = subprocess.run(
        [sys.executable, "-m", "safeguard_core", "plugins", "--json"],
        capture_output=True,
        text=True,
        env={**__import__("os").environ, "PYTHONPATH": env_path},
    )
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    assert all(set(r) == {"kind", "name", "distribution", "module"} for r in rows)
    assert {
        "kind": "dynamics",
        "name": "toy",
        "distribution": "safeguard-toy-plugin",
        "module": "safeguard_toy_plugin",
    } in rows


def test_autoload_disabled_loads_no_entry_points(toy_site, monkeypatch):
    monkeypatch.setenv("SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD", "1")
    session = Session()
    assert session.list_components() == []
    with pytest.raises(PluginError, match=r"unknown dynamics 'dubins'; installed: none"):
        session.get("dynamics", "dubins")


def test_autoload_disabled_still_accepts_in_process_plugins(monkeypatch):
    monkeypatch.setenv("SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD", "1")

    class Plugin:
        @hookimpl
        def safeguard_register_sensors(self, register):
            register("fake", dict)

    comps = Session(plugins=[Plugin()]).list_components()
    assert [(c.kind, c.name, c.distribution) for c in comps] == [("sensor", "fake", "(in-process)")]


def test_allow_list_restricts_entry_points(toy_site, monkeypatch):
    monkeypatch.setenv("SAFEGUARD_PLUGINS", "toy, pose")
    assert _keys(Session()) == {("dynamics", "toy"), ("sensor", "pose")}
    monkeypatch.setenv("SAFEGUARD_PLUGINS", "dubins")
    assert _keys(Session()) == {("dynamics", "dubins")}


def test_each_session_has_its_own_plugin_manager(toy_site):
    a, b = Session(), Session(autoload=False)
    assert a.pm is not b.pm
    assert ("dynamics", "toy") in _keys(a) and _keys(b) == set()


def test_duplicate_component_names_both_distributions(tmp_path, monkeypatch):
    site = install_dist(tmp_path / "site", "safeguard-clash-plugin", "clash", "safeguard_clash_plugin")
    monkeypatch.syspath_prepend(str(site))
    with pytest.raises(PluginError) as err:
        Session().list_components()
    msg = str(err.value)
    assert "duplicate dynamics 'dubins'" in msg
    assert "safeguard-core" in msg and "safeguard-clash-plugin" in msg


def test_duplicate_in_process_registration_is_rejected():
    class P1:
        @hookimpl
        def safeguard_register_planners(self, register):
            register("same", object)

    class P2(P1):
        pass

    with pytest.raises(PluginError, match="duplicate planner 'same'"):
        Session(autoload=False, plugins=[P1(), P2()]).list_components()


def test_unknown_kind_and_name_list_what_exists():
    s = Session()
    with pytest.raises(PluginError, match="unknown component kind 'dynamix'; expected one of dynamics"):
        s.get("dynamix", "dubins")
    with pytest.raises(PluginError, match=r"unknown dynamics 'dubbins'; installed: dubins"):
        s.get("dynamics", "dubbins")


def test_broken_plugin_names_its_distribution(tmp_path, monkeypatch):
    site = install_dist(tmp_path / "site", "safeguard-broken-plugin", "broken", "safeguard_broken_plugin")
    monkeypatch.syspath_prepend(str(site))
    with pytest.raises(
        PluginError, match=r"plugin 'broken' from distribution safeguard-broken-plugin failed to load.*boom"
    ):
        Session()


def test_every_kind_has_a_hook():
    assert set(HOOK_OF_KIND) == {
        "dynamics",
        "sensor",
        "estimator",
        "controller",
        "set_type",
        "collision_checker",
        "task",
        "planner",
        "sampler",
    }


def test_allow_list_names_must_exist(monkeypatch):
    with pytest.raises(PluginError, match=r"allow: unknown entry point\(s\) 'nope'; installed: .*dubins"):
        Session(allow=["dubins", "nope"])
    monkeypatch.setenv("SAFEGUARD_PLUGINS", "dubins,nope")
    with pytest.raises(PluginError, match=r"SAFEGUARD_PLUGINS: unknown entry point\(s\) 'nope'"):
        Session()


@pytest.mark.parametrize(
    "value, autoload", [("1", False), ("TRUE", False), (" on ", False), ("0", True), ("off", True), ("", True)]
)
def test_autoload_switch_accepts_the_usual_words(monkeypatch, value, autoload):
    monkeypatch.setenv("SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD", value)
    assert bool(Session().plugin_names) is autoload


def test_autoload_switch_rejects_other_words(monkeypatch):
    from safeguard_core import InputError

    monkeypatch.setenv("SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD", "maybe")
    with pytest.raises(InputError, match="SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD: expected one of 1, true"):
        Session()


def test_a_failing_hook_or_constructor_is_a_plugin_error_naming_the_plugin():
    class Hook:
        @hookimpl
        def safeguard_register_planners(self, register):
            raise KeyError("oops")

    with pytest.raises(PluginError, match=r"failed in safeguard_register_planners: KeyError: 'oops'"):
        Session(autoload=False, plugins=[Hook()]).list_components()

    class Crashes:
        def __init__(self, n: int = 1):
            raise ValueError(f"bad n={n}\nsecond line")

    class Ctor:
        @hookimpl
        def safeguard_register_planners(self, register):
            register("crashes", Crashes)

    with pytest.raises(PluginError) as err:
        Session(autoload=False, plugins=[Ctor()]).build("planner", "crashes", {"n": 2})
    assert "[planner] crashes: the plugin" in str(err.value) and "ValueError: bad n=2 second line" in str(err.value)


def test_a_lookup_failure_says_which_switch_restricted_discovery(monkeypatch):
    monkeypatch.setenv("SAFEGUARD_PLUGINS", "dubins")
    with pytest.raises(PluginError, match=r"unknown sensor 'pose'; installed: none \(SAFEGUARD_PLUGINS='dubins'"):
        Session().get("sensor", "pose")
