"""The quadrotor through the real CLI with its shipped weights: the demo (`run`), the planner alone, the weights."""

import json

import numpy as np
from safeguard_core.analysis.reach import reach
from safeguard_core.analysis.safety import is_reach_safe
from safeguard_core.cli import run
from safeguard_core.contract.kinds import Reference
from safeguard_core.contract.registry import Session
from safeguard_core.scenarios.files import resolve_scenario


def _json(capsys):
    return json.loads(capsys.readouterr().out)


def test_shipped_weights_load_weights_only_with_the_task_shapes():
    """The planner loads the shipped state dict with torch's weights_only loader and checks every shape against
    the task's observation and the dynamics' parameters (a stale file from another observation layout fails)."""
    session = Session()
    sc = resolve_scenario("quadrotor", session=session)
    st = sc.build(session, kinds=("dynamics", "task", "planner"))
    assert st.planner.params["pi.0.weight"].shape == (64, st.task.observation_dim)
    assert st.planner.params["mean.weight"].shape == (3, 32)
    obs = st.task.observe(sc.world, np.asarray(sc.world.start, float))
    mode = st.planner.propose(obs).mode()
    assert mode.shape == (3,) and np.all(mode >= st.dynamics.param_low) and np.all(mode <= st.dynamics.param_high)


def test_demo_run_is_safe_and_its_plan_reverifies(tmp_path, capsys):
    """`safeguard run --scenario quadrotor`: every safeguarded rollout is safe, the executed plan ends at rest and
    re-verifies from P0 with the real components (reach + the exact checker), and the 3-D picture is written."""
    out = tmp_path / "run"
    assert run(["run", "--scenario", "quadrotor", "--out", str(out), "--rollouts", "40"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    plan = json.loads((out / "plan.json").read_text())
    assert (out / "run.png").read_bytes()[:4] == b"\x89PNG"
    sg = summary["safeguarded"]
    assert sg["safe_fraction"] == 1.0 and sg["faults"] == []
    assert plan["state"][:3] == ["x", "y", "z"] and len(plan["state"]) == 10
    p = plan["plans"]["safeguarded"]
    x, u = np.array(p["x_ref"]), np.array(p["u_ref"])
    assert np.abs(x[-1, 3:6]).max() < 1e-9 and abs(x[-1, 9] - 9.81) < 1e-9  # ends hovering
    session = Session()
    sc = resolve_scenario("quadrotor", session=session)
    st = sc.build(session)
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
    assert bool(is_reach_safe(res, st.collision_checker, sc.world.obstacles, sc.m, footprint=sc.world.footprint))


def test_planner_alone_reaches_most_goals(capsys):
    """The shipped policy on 100 random forests without uncertainty (the closing note reports 500): it must keep
    reaching most goals — a regression check of the weights against the task and dynamics they were trained on."""
    assert run(["evaluate-planner", "--scenario", "quadrotor", "--envs", "100", "--json"]) == 0
    ev = _json(capsys)
    assert ev["envs"] == 100
    assert ev["goal_rate"] >= 0.6 and ev["collision_rate"] <= 0.25, ev
