"""Issue 13's acceptance: a robot the framework has never heard of runs every command through the real CLI.

The toy (examples/safeguard_toy3d_plugin.py) is a 3-D double integrator with a position sensor, a task
of random 3-D boxes and a go-to-goal planner, installed as its own distribution exactly like a third party's.
The reference ``ekf``, ``lqr``, ``probzonotope`` and ``exact`` components serve it unchanged. Each command's
output is checked for content, not only for running: 3-D position sets that contain the reference, a
safeguarded plan that re-verifies from P0 and ends at rest, Monte Carlo coverage, campaign counts.
About 20 s single-core in all (the 3-D exact check dominates).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from safeguard_core.analysis.reach import reach
from safeguard_core.analysis.safety import is_reach_safe
from safeguard_core.cli import run
from safeguard_core.contract.kinds import Reference
from safeguard_core.contract.registry import Session
from safeguard_core.scenarios.files import load_scenario

SCENARIO = """
[scenario]
name = "toy-3d"
description = "3-D double integrator among random boxes"
max_segments = 8

[world]
bounds = [[-4.0, 4.0], [-3.0, 3.0], [-3.0, 3.0]]
start = [-3.0, 0.0, 0.0, 0.0, 0.0, 0.0]
goal = { center = [3.0, 0.0, 0.0], half_sizes = [0.6, 0.8, 0.8] }
obstacles = [{ type = "box", center = [0.0, 0.0, 0.0], half_sizes = [0.4, 0.4, 0.4] }]

[simulation]
rollouts = 50
bias_model = "constant"
reference_params = [0.4, 0.1, 0.0]

[dynamics]
plugin = "double-integrator-3d"

[sensor]
plugin = "position-3d"

[estimator]
plugin = "ekf"
P0 = [1e-4, 1e-4, 1e-4, 0.0, 0.0, 0.0]

[controller]
plugin = "lqr"
Q = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
R = [1.0, 1.0, 1.0]

[set_type]
plugin = "probzonotope"
order = 4      # the 3-D exact check's separating axes grow as g² (issue 14): few generators keep it quick

[collision_checker]
plugin = "exact"

[task]
plugin = "boxes-3d"
boxes = 2

[planner]
plugin = "go-to-goal-3d"
"""


# the `toy` fixture (tests/conftest.py) installs the toy and writes SCENARIO
def _json(capsys):
    return json.loads(capsys.readouterr().out)


def test_the_toy_is_discovered_as_a_third_party_distribution(toy, capsys):
    assert run(["plugins", "--json"]) == 0
    rows = {(r["kind"], r["name"]): r["distribution"] for r in _json(capsys)}
    for key in (
        ("dynamics", "double-integrator-3d"),
        ("sensor", "position-3d"),
        ("task", "boxes-3d"),
        ("planner", "go-to-goal-3d"),
    ):
        assert rows[key] == "safeguard-toy3d"


def test_reach_gives_3d_sets_around_the_reference(toy, capsys):
    assert run(["reach", "--scenario", str(toy), "--params", "0.4,0.1,0.0", "--json"]) == 0
    data = _json(capsys)
    assert data["param_names"] == ["vx", "vy", "vz"] and data["position_names"] == ["x", "y", "z"]
    steps = data["steps"]
    assert len(steps) == 10 + 8 + 1
    centers = np.array([s["center"] for s in steps])
    assert centers.shape == (19, 3) and np.all(np.isfinite(centers))
    np.testing.assert_allclose(centers[0], [-3.0, 0.0, 0.0], atol=1e-12)
    assert centers[10, 0] > centers[0, 0] + 0.3  # it moved along +x during the segment
    assert run(["reach", "--scenario", str(toy), "--params", "0.4,0.1"]) == 2  # three parameters, named
    assert "vx" in capsys.readouterr().err
    # the reach benchmark times this robot's candidates (its own segment length, its own parameters)
    assert run(["bench", "reach", "--scenario", str(toy), "--repeats", "1", "--batch", "16", "--json"]) == 0
    bench = _json(capsys)
    assert bench["steps_per_candidate"] == 18 and bench["batch"] == 16 and len(bench["table1"]) == 5


def test_run_safeguards_the_toy_and_its_plan_reverifies(toy, tmp_path, capsys):
    out = tmp_path / "run"
    assert run(["run", "--scenario", str(toy), "--out", str(out), "--rollouts", "40", "--candidates", "40"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    plan = json.loads((out / "plan.json").read_text())
    assert (out / "run.png").read_bytes()[:4] == b"\x89PNG"
    sg = summary["safeguarded"]
    assert sg["safe_fraction"] == 1.0 and sg["faults"] == []
    assert summary["direct"]["safe_fraction"] < 1.0  # straight through the box in the middle
    assert plan["state"] == ["x", "y", "z", "vx", "vy", "vz"]
    p = plan["plans"]["safeguarded"]
    x, u = np.array(p["x_ref"]), np.array(p["u_ref"])
    assert np.abs(x[-1, 3:]).max() < 1e-9  # ends at rest
    sc = load_scenario(toy)
    st = sc.build(Session())
    res = reach(
        Reference(x, u, p["dt"], p["tail_start"]),
        st.dynamics,
        st.sensor,
        st.estimator,
        st.controller,
        st.set_type,
        sc.m,
        P0=st.estimator.P0,
        linearization=sc.linearization,
    )
    assert bool(is_reach_safe(res, st.collision_checker, sc.world.obstacles, sc.m))


def test_validate_sweep_on_the_toy(toy, capsys):
    """27 scaled scenarios (the toy declares its Q, R and bias bound as uncertainty) x one bias model."""
    assert run(["validate", "--scenario", str(toy), "--sweep", "--bias", "corners", "--rollouts", "300", "--json"]) == 0
    data = _json(capsys)
    runs = data["runs"] if isinstance(data, dict) and "runs" in data else data
    assert len(runs) == 27 and all(r["passed"] for r in runs)


def test_campaign_and_evaluate_planner_on_the_toy(toy, tmp_path, capsys):
    out = tmp_path / "campaign"
    assert (
        run(
            [
                "campaign",
                "--scenario",
                str(toy),
                "--out",
                str(out),
                "--factors",
                "1",
                "--envs",
                "2",
                "--rollouts",
                "10",
                "--candidates",
                "20",
                "--workers",
                "1",
                "--no-progress",
                "--json",
            ]
        )
        == 0
    )
    data = _json(capsys)
    assert data["units"] == 2 and data["safeguarded_collisions"] == 0
    assert data["total_rollouts_per_planner"] == 20
    assert run(["evaluate-planner", "--scenario", str(toy), "--envs", "20", "--json"]) == 0
    ev = _json(capsys)
    assert ev["envs"] == 20
    assert ev["goal_rate"] + ev["collision_rate"] + ev["out_of_world_rate"] + ev["timeout_rate"] == pytest.approx(1.0)


def test_a_short_train_on_the_toy(toy, tmp_path, capsys):
    import torch

    out = tmp_path / "toy.pt"
    assert (
        run(["train", "--scenario", str(toy), "--out", str(out), "--steps", "64", "--envs", "2", "--no-progress"]) == 0
    )
    sd = torch.load(out, weights_only=True)
    assert sd["pi.0.weight"].shape[1] == 9 + 6 * 2  # the toy task's observation
    assert any(v.shape[0] == 3 for v in sd.values() if v.ndim == 1)  # three trajectory parameters


def test_the_ppo_planner_runs_the_toy_with_weights_trained_for_it(toy, tmp_path, capsys):
    """``train`` writes a policy for the toy's observation and three parameters; the reference ``ppo`` planner
    loads it for this robot (its sizes come from the task and the dynamics) and the safeguard runs with it;
    the rover's built-in weights are refused for the toy with one line naming the shapes."""
    weights = tmp_path / "toy.pt"
    assert (
        run(["train", "--scenario", str(toy), "--out", str(weights), "--steps", "64", "--envs", "2", "--no-progress"])
        == 0
    )
    capsys.readouterr()
    out = tmp_path / "run"
    assert (
        run(
            [
                "run",
                "--scenario",
                str(toy),
                "--set",
                "planner.plugin=ppo",
                "--set",
                f"planner.weights={weights}",
                "--out",
                str(out),
                "--rollouts",
                "10",
                "--candidates",
                "10",
            ]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["safeguarded"]["safe_fraction"] == 1.0 and summary["safeguarded"]["faults"] == []
    assert run(["scenario", "show", "--scenario", str(toy), "--set", "planner.plugin=ppo"]) == 2
    assert "expected shape" in capsys.readouterr().err
