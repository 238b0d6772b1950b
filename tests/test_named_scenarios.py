"""Named scenarios (``safeguard_register_scenarios``), ``--scenario NAME|FILE``, ``--set SECTION.KEY=VALUE``, and
the uncertainty sweep over what components declare (issue 13, items 2-4)."""

from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np
import pytest
from safeguard_reference.dynamics import Dubins
from safeguard_reference.sensor import PoseSensor

from safeguard_core import Session, hookimpl, load_scenario
from safeguard_core.cli import main, run
from safeguard_core.contract.errors import InputError, PluginError, ScenarioError
from safeguard_core.scenarios.files import apply_overrides, parse_override, resolve_scenario
from safeguard_core.scenarios.scenario import scenario_from_dict

from .plugin_dists import install_dist

ROVER = Path(__file__).resolve().parents[1] / "safeguard_core" / "scenarios" / "rover.toml"


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    code = run(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


class ScenarioPlugin:
    """An in-process plugin registering scenarios by path and by text loader."""

    def __init__(self, **sources):
        self.sources = sources

    @hookimpl
    def safeguard_register_scenarios(self, register):
        for name, source in self.sources.items():
            register(name, source)


# -- named scenarios ---------------------------------------------------------------------------------------------
def test_scenario_list_json_names_rover_from_the_reference_plugin(capsys):
    code, out, err = cli(capsys, "scenario", "list", "--json")
    assert code == 0, err
    rows = {r["name"]: r for r in json.loads(out)}
    assert set(rows["rover"]) == {"name", "distribution", "module", "path", "description"}
    assert rows["rover"]["distribution"] == "safeguard-core"
    assert rows["rover"]["module"] == "safeguard_reference.dynamics"
    assert Path(rows["rover"]["path"]).resolve() == ROVER.resolve()
    assert rows["rover"]["description"].startswith("Dubins rover")


def test_scenario_list_text(capsys):
    code, out, err = cli(capsys, "scenario", "list")
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].split() == ["NAME", "DISTRIBUTION", "PATH", "DESCRIPTION"]
    assert any(line.startswith("rover ") and "safeguard-core" in line for line in lines[1:])


def test_the_default_is_rover_by_name_and_equals_the_packaged_file():
    by_name, default, packaged = resolve_scenario("rover"), resolve_scenario(None), load_scenario()
    assert by_name.source == default.source == "scenario 'rover'"
    for sc in (by_name, default):
        assert sc.components == packaged.components and sc.raw == packaged.raw and sc.name == packaged.name


def test_without_plugins_the_default_is_the_packaged_copy():
    sc = resolve_scenario(None, session=Session(autoload=False))
    assert sc.source == "<built-in rover.toml>" and sc.components == load_scenario().components
    with pytest.raises(ScenarioError, match=r"rover: .*registered: none \(entry points not loaded: autoload=False\)"):
        resolve_scenario("rover", session=Session(autoload=False))


def test_an_existing_file_wins_over_a_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("rover").write_text('[scenario]\nname = "my-file"\n')
    assert resolve_scenario("rover").name == "my-file"
    assert resolve_scenario(str(ROVER)).name == "rover-reference"


def test_plugins_register_paths_and_text_loaders(tmp_path):
    f = tmp_path / "tight.toml"
    f.write_text('[scenario]\nname = "tight"\ndescription = "a tight one"\nm = 2.0\n')
    session = Session(plugins=[ScenarioPlugin(tight=f, loaded=lambda: '[scenario]\nname = "loaded"\n')])
    assert {"rover", "tight", "loaded"} <= set(session.scenarios)
    assert resolve_scenario("tight", session=session).m == 2.0
    assert resolve_scenario("loaded", session=session).name == "loaded"
    assert session.scenarios["tight"].describe()["description"] == "a tight one"
    assert session.scenarios["loaded"].describe()["path"] == "(loader)"
    assert session.scenarios["tight"].distribution == "(in-process)"


def _registered() -> str:
    """What the error must list: every installed name, from `scenario list --json` (another code path)."""
    import json
    import subprocess
    import sys

    rows = json.loads(
        subprocess.run(
            [sys.executable, "-m", "safeguard_core", "scenario", "list", "--json"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    names = sorted(r["name"] for r in rows)
    assert "rover" in names
    return "registered: " + ", ".join(names)


def test_unknown_name_lists_the_registered_ones(capsys):
    code, out, err = cli(capsys, "reach", "--scenario", "rovr")
    assert code == 2 and out == ""
    assert err.strip().endswith("no such file exists and no scenario has that name; " + _registered())
    code, _, err = cli(capsys, "scenario", "show", "rovr")
    assert code == 2 and err.strip().endswith(_registered())


@pytest.mark.parametrize("source", [42, None])
def test_registering_a_non_source_is_a_plugin_error(source):
    with pytest.raises(PluginError, match="expected a path or a callable returning the TOML text"):
        Session(autoload=False, plugins=[ScenarioPlugin(bad=source)]).scenarios


def test_duplicate_scenario_names_name_both_distributions(tmp_path, monkeypatch):
    site = tmp_path / "site"
    src = (
        "from safeguard_core import hookimpl\n\n@hookimpl\ndef safeguard_register_scenarios(register):\n"
        '    register("shared", __file__)\n'
    )
    install_dist(site, "safeguard-one", "one", "safeguard_one_scen", source=src)
    install_dist(site, "safeguard-two", "two", "safeguard_two_scen", source=src)
    monkeypatch.syspath_prepend(str(site))
    with pytest.raises(PluginError) as info:
        Session().scenarios
    msg = str(info.value)
    assert msg.startswith("duplicate scenario 'shared': registered by ")
    assert "safeguard-one (safeguard_one_scen)" in msg and "safeguard-two (safeguard_two_scen)" in msg


def test_a_name_registered_twice_in_process_is_a_duplicate():
    with pytest.raises(PluginError, match="duplicate scenario 'rover': registered by safeguard-core"):
        Session(plugins=[ScenarioPlugin(rover=ROVER)]).scenarios


# -- --set parsing ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, parts, value",
    [
        ("scenario.m=2.5", ("scenario", "m"), 2.5),
        ("scenario.seed=7", ("scenario", "seed"), 7),
        ("sensor.bias_bound=[0.3,0.3,0]", ("sensor", "bias_bound"), [0.3, 0.3, 0]),
        ("sensor.R = [ 0.02, 0.02, 0.002 ]", ("sensor", "R"), [0.02, 0.02, 0.002]),
        ("world.goal={center=[5,0],half_sizes=[1,1]}", ("world", "goal"), {"center": [5, 0], "half_sizes": [1, 1]}),
        ("world.goal.center=[4.0,0.5]", ("world", "goal", "center"), [4.0, 0.5]),
        ("planner.std=inf", ("planner", "std"), float("inf")),
        ("set_type.plugin=zonotope", ("set_type", "plugin"), "zonotope"),
        ("collision_checker.plugin=exact", ("collision_checker", "plugin"), "exact"),
        ("simulation.bias_model=walk", ("simulation", "bias_model"), "walk"),
        ('scenario.name="two words"', ("scenario", "name"), "two words"),
        ("scenario.name='x=y'", ("scenario", "name"), "x=y"),
        ("planner.weights=/tmp/w.pt", ("planner", "weights"), "/tmp/w.pt"),
        ("scenario.m=true", ("scenario", "m"), True),  # valid TOML: a bool (validation rejects it for m)
    ],
)
def test_set_values_are_toml(text, parts, value):
    assert parse_override(text) == (parts, value)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("sensor.R", "--set sensor.R: expected SECTION.KEY=VALUE with a TOML value"),
        ("sensor.R=[0.1,", "--set sensor.R=[0.1,: expected SECTION.KEY=VALUE with a TOML value"),
        ("sensor.R=", "--set sensor.R=: expected SECTION.KEY=VALUE"),
        ("sensor.R=0.1 0.2", "got '0.1 0.2', which is not one"),
        ("sensor.R=1e-2x", "got '1e-2x', which is not one"),
        ("scenario.name=./w.pt", "got './w.pt', which is not one"),
        ("scenario.m=3\nseed = 4", "expected SECTION.KEY=VALUE"),
        ("m=3", "expected SECTION.KEY before '='"),
        (".m=3", "expected SECTION.KEY before '='"),
        ("sensor..R=3", "expected SECTION.KEY before '='"),
        ("sensr.R=3", "unknown section 'sensr'; expected one of scenario, world"),
    ],
)
def test_set_errors_are_one_line_naming_the_key_and_syntax(text, fragment):
    with pytest.raises(InputError) as info:
        parse_override(text)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_set_on_a_plugin_replaces_the_section_in_any_order():
    base = {"set_type": {"plugin": "probzonotope", "order": 16}}
    for sets in (["set_type.plugin=zonotope", "set_type.order=8"], ["set_type.order=8", "set_type.plugin=zonotope"]):
        assert apply_overrides(base, sets)["set_type"] == {"plugin": "zonotope", "order": 8}
    assert apply_overrides(base, ["set_type.plugin=zonotope"])["set_type"] == {"plugin": "zonotope"}
    # the same plugin keeps the file's keys
    assert apply_overrides(base, ["set_type.plugin=probzonotope"])["set_type"] == base["set_type"]
    assert base == {"set_type": {"plugin": "probzonotope", "order": 16}}  # the input is not changed


def test_set_starts_missing_sections_from_the_default():
    data = apply_overrides({}, ["sensor.R=[0.02,0.02,0.002]", "world.goal.center=[4.0,0.5]"])
    assert data["sensor"] == {"plugin": "pose", "R": [0.02, 0.02, 0.002], "bias_bound": [0.1, 0.1, 0.0]}
    sc = scenario_from_dict(data)
    np.testing.assert_allclose(sc.world.goal.center, [4.0, 0.5])
    np.testing.assert_allclose(sc.world.goal.half_sizes, [1.0, 2.0])  # kept from the default goal


def test_set_unknown_key_is_caught_by_the_usual_validation():
    with pytest.raises(ScenarioError, match=r"\[simulation\]: unknown key\(s\) 'rolouts'"):
        resolve_scenario(None, ["simulation.rolouts=3"])


def test_set_changes_what_a_command_computes(capsys):
    code, base, err = cli(capsys, "reach", "--json")
    assert code == 0, err
    code, wider, err = cli(capsys, "reach", "--json", "--set", "sensor.bias_bound=[0.3,0.3,0]")
    assert code == 0, err
    g0 = np.abs(np.asarray(json.loads(base)["steps"][-1]["generators"])).sum()
    g1 = np.abs(np.asarray(json.loads(wider)["steps"][-1]["generators"])).sum()
    assert g1 > g0
    code, out, err = cli(
        capsys, "scenario", "show", "rover", "--json", "--set", "set_type.plugin=zonotope", "--set", "scenario.m=2"
    )
    assert code == 0, err
    data = json.loads(out)
    assert data["set_type"]["plugin"] == "zonotope" and data["scenario"]["m"] == 2


def _scenario_commands(group: click.Group, prefix: tuple[str, ...] = ()):
    for name, cmd in sorted(group.commands.items()):
        if isinstance(cmd, click.Group):
            yield from _scenario_commands(cmd, prefix + (name,))
        elif any(p.name == "scenario_path" for p in cmd.params):
            yield prefix + (name,), cmd


SCENARIO_COMMANDS = list(_scenario_commands(main))


def test_every_command_with_scenario_has_set():
    names = {" ".join(n) for n, _ in SCENARIO_COMMANDS}
    assert {"run", "reach", "validate", "simulate", "campaign", "train", "evaluate-planner", "bench simulate"} <= names
    for name, cmd in SCENARIO_COMMANDS:
        params = {p.name: p for p in cmd.params}
        assert "scenario_sets" in params and params["scenario_sets"].multiple, name


@pytest.mark.parametrize("name", [" ".join(n) for n, _ in SCENARIO_COMMANDS] + ["scenario show"])
def test_set_applies_on_every_command(name, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = name.split()
    if name in ("run", "simulate", "campaign"):
        argv += ["--out", "OUT"]
    if name == "train":
        argv += ["--out", "w.pt"]
    if name == "compare":
        argv += ["--out", "OUT", "--variant", "estimator.plugin=ekf"]
    if name == "verify":
        argv += ["plan.json"]  # no such file: the scenario is checked first
    code, out, err = cli(capsys, *argv, "--set", "scenario.m=abc")
    assert (code, out) == (2, ""), err
    assert err == "error: [scenario] m: expected a number in (0, 8], got 'abc'\n"
    code, out, err = cli(capsys, *argv, "--scenario", "rovr")
    assert code == 2 and "registered: " in err and "rover" in err.rsplit("registered: ", 1)[1]
    assert list(tmp_path.iterdir()) == []  # nothing written


# -- the sweep scales declared uncertainty -------------------------------------------------------------------------
def test_rover_declares_its_uncertainty():
    session = Session()
    assert session.get("dynamics", "dubins").uncertainty() == {"motion_noise": ("Q",)}
    assert session.get("sensor", "pose").uncertainty() == {
        "sensor_noise": ("R",),
        "bias_bound": ("bias_bound", "bias_regions[].bias_bound"),
    }
    assert session.get("estimator", "ekf").uncertainty() == {}


def test_rover_sweep_matches_the_hard_wired_scaling():
    sc, session = load_scenario(), Session()
    for q, r, b in [(1, 1, 1), (2, 1, 3), (3, 3, 3), (0.5, 1, 2)]:
        out = sc.scaled_uncertainty(q, r, b, session)
        assert out.params("dynamics")["Q"] == (np.array(sc.params("dynamics")["Q"]) * q).tolist()
        assert out.params("sensor")["R"] == (np.array(sc.params("sensor")["R"]) * r).tolist()
        assert out.params("sensor")["bias_bound"] == (np.array(sc.params("sensor")["bias_bound"]) * b).tolist()
        for kind in ("estimator", "controller", "set_type", "collision_checker", "planner"):
            assert out.components[kind] == sc.components[kind]
        assert out.name == f"rover-reference (Q x{q:g}, R x{r:g}, b x{b:g})"
    assert sc.params("dynamics")["Q"] == [1e-4, 1e-4, 5e-4, 1e-4]  # unchanged


class NoisySensor(PoseSensor):
    """A sensor whose noise parameter has another name: the declaration, not the name, decides."""

    uncertainty = {"sensor_noise": "noise"}

    def __init__(self, noise=(0.04, 0.04, 0.004), bias_bound=(0.1, 0.1, 0.0)):
        super().__init__(R=noise, bias_bound=bias_bound)


class DeclaresJunk(Dubins):
    uncertainty = ["Q"]


class DeclaresMissing(Dubins):
    uncertainty = {"motion_noise": "Qm"}


class Components:
    @hookimpl
    def safeguard_register_sensors(self, register):
        register("noisy", NoisySensor)

    @hookimpl
    def safeguard_register_dynamics(self, register):
        register("junk", DeclaresJunk)
        register("missing", DeclaresMissing)


def test_the_sweep_scales_a_declared_parameter_of_any_name_and_its_default():
    session = Session(plugins=[Components()])
    sc = scenario_from_dict({"sensor": {"plugin": "noisy"}})
    out = sc.scaled_uncertainty(1, 2, 1, session)
    assert out.params("sensor") == {"noise": [0.08, 0.08, 0.008]}  # the default, scaled
    stack = out.build(session, ("dynamics", "sensor"))
    np.testing.assert_allclose(np.diag(stack.sensor.R), [0.08, 0.08, 0.008])
    with pytest.raises(
        ScenarioError,
        match="cannot scale bias_bound by 3 .*declare only motion_noise "
        r"\(dynamics 'dubins' Q\), sensor_noise \(sensor 'noisy' noise\)",
    ):
        sc.scaled_uncertainty(1, 1, 3, session)


@pytest.mark.parametrize(
    "plugin, fragment",
    [
        ("junk", "uncertainty: expected a mapping such as {'motion_noise': 'Q'}"),
        ("missing", "uncertainty: motion_noise names 'Qm', which is not a parameter of the factory"),
    ],
)
def test_a_bad_declaration_is_a_plugin_error(plugin, fragment):
    session = Session(plugins=[Components()])
    sc = scenario_from_dict({"dynamics": {"plugin": plugin}})
    with pytest.raises(PluginError, match=f"dynamics '{plugin}' .*" + fragment.replace("(", r"\(").replace(")", r"\)")):
        sc.scaled_uncertainty(2, 1, 1, session)


def test_campaign_checks_the_sweep_before_touching_out(tmp_path, monkeypatch):
    from safeguard_core.experiments import campaign

    class Quiet(Dubins):
        uncertainty = {}

    class QuietPose(PoseSensor):
        uncertainty = {}

    class Mute:
        @hookimpl
        def safeguard_register_dynamics(self, register):
            register("quiet", Quiet)

        @hookimpl
        def safeguard_register_sensors(self, register):
            register("quietpose", QuietPose)

    monkeypatch.setattr(campaign, "_WORKER", {})
    sc = scenario_from_dict({"dynamics": {"plugin": "quiet"}, "sensor": {"plugin": "quietpose"}})
    with pytest.raises(ScenarioError, match="nothing to scale in scenario 'rover-reference'"):
        campaign.run_campaign(
            sc,
            (1.0, 2.0),
            envs=1,
            rollouts=1,
            workers=1,
            out=tmp_path / "OUT",
            progress=False,
            session=Session(plugins=[Mute()]),
        )
    assert not (tmp_path / "OUT").exists()


@pytest.mark.parametrize("factor", [0, -1, float("nan"), float("inf"), "2"])
def test_bad_factors_are_refused(factor):
    with pytest.raises(ScenarioError, match="motion_noise: expected a positive finite scale factor"):
        load_scenario().scaled_uncertainty(factor, 1, 1)


def test_the_sweep_scales_region_bias_bounds_too():
    """The pose sensor's bias bound inside ``bias_regions`` is bias too: "b x3" scales it with the rest
    (it stayed at x1, so a campaign row labelled b x3 kept the region bias at x1)."""
    from safeguard_core.scenarios.files import resolve_scenario

    sc = resolve_scenario(None, ["sensor.bias_regions=[{center=[0,0],half_sizes=[2,2],bias_bound=[0.3,0.3,0]}]"])
    scaled = sc.scaled_uncertainty(1, 1, 3).components["sensor"]
    np.testing.assert_allclose(scaled["bias_regions"][0]["bias_bound"], [0.9, 0.9, 0.0])
    np.testing.assert_allclose(scaled["bias_bound"], [0.3, 0.3, 0.0])
    assert sc.scaled_uncertainty(2, 2, 1).components["sensor"]["bias_regions"][0]["bias_bound"] == [0.3, 0.3, 0]
    # no regions written: nothing is added to the scenario (its fingerprint, and so resuming, is unchanged)
    assert "bias_regions" not in resolve_scenario(None, []).scaled_uncertainty(1, 1, 3).components["sensor"]


def test_world_start_angles_must_lie_in_minus_pi_pi(capsys):
    """A start angle outside [−π, π] is refused (at 1e16 rad a perturbation rounds away, so no analysis describes
    the robot there); within it, the same start builds."""
    code, out, err = cli(capsys, "reach", "--set", "world.start=[-6.0,0.0,3.2,0.0]")
    assert code == 2 and out == "" and "expected angles (state dims [2]) within [−π, π], got 3.2" in err
    assert "wrapped: -3.08319" in err
    code, out, err = cli(capsys, "reach", "--set", "world.start=[-6.0,0.0,3.14,0.0]", "--json")
    assert code == 0, err
