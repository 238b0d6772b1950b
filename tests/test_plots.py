"""Pictures and command output for robots other than the rover: a 3-D double integrator built here from the
test systems (position ``(px, py, pz)``, velocity, acceleration input), drawn with a 3-D view plus the top and
side views; the outlines of the set projections are support points of the sets."""

from __future__ import annotations

import io
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from safeguard_core.analysis.reach import reach
from safeguard_core.analysis.risk import PlanRisk
from safeguard_core.contract.references import make_references, param_names, position_names, state_names
from safeguard_core.contract.registry import Session
from safeguard_core.contract.world import Box, World
from safeguard_core.experiments.reach_report import reach_json, reach_text
from safeguard_core.experiments.rollouts import plot_rollouts
from safeguard_core.experiments.run import plan_json, run_figure, run_png
from safeguard_core.output.plotting import boundary_points, outline_points, support_points, wireframe_points
from safeguard_core.simulation.simulate import simulate
from safeguard_core.testing.systems import TestSystemsPlugin

M = 3.0


def double_integrator_3d(dt: float = 0.2):
    """``(A, B, K)`` of a 3-D double integrator and a stabilising LQR gain."""
    from scipy.linalg import solve_discrete_are

    I3, Z3 = np.eye(3), np.zeros((3, 3))
    A = np.block([[I3, dt * I3], [Z3, I3]])
    B = np.vstack([0.5 * dt * dt * I3, dt * I3])
    P = solve_discrete_are(A, B, np.eye(6), np.eye(3))
    K = np.linalg.solve(np.eye(3) + B.T @ P @ B, B.T @ P @ A)
    return A, B, K


@pytest.fixture(scope="module")
def stack3d():
    A, B, K = double_integrator_3d()
    session = Session(plugins=[TestSystemsPlugin()])
    dyn = session.build(
        "dynamics",
        "linear",
        {
            "A": A,
            "B": B,
            "Q": np.diag([1e-4] * 3 + [4e-4] * 3),
            "position_dims": (0, 1, 2),
            "segment_steps": 12,
            "fail_safe_steps": 6,
            "param_limit": 1.0,
        },
    )
    sen = session.build(
        "sensor",
        "linear",
        {"C": np.eye(6), "R": np.diag([4e-3] * 3 + [1e-2] * 3), "bias_bound": [0.05, 0.05, 0.05, 0, 0, 0]},
    )
    est = session.build("estimator", "ekf", {"P0": np.diag([1e-3] * 6)}, dynamics=dyn, sensor=sen, m=M)
    ctl = session.build("controller", "constant-gain", {"K": K})
    sets = session.build("set_type", "probzonotope", {})
    world = World(
        bounds=np.array([[-1.0, 3.0], [-2.0, 2.0], [0.0, 3.0]]),
        start=np.array([0.0, 0.0, 1.0, 0.5, 0.0, 0.2]),
        goal=Box(np.array([2.5, 0.0, 1.5]), np.array([0.3, 0.3, 0.3])),
        obstacles=(
            Box(np.array([1.2, 1.0, 1.0]), np.array([0.3, 0.4, 1.0])),
            Box(np.array([1.5, -1.0, 2.0]), np.array([0.2, 0.3, 0.5])),
        ),
    )
    scenario = SimpleNamespace(
        name="di3d", m=M, linearization="gaussian", world=world, simulation={"reference_params": [0.3, 0.0, 0.1]}
    )
    return SimpleNamespace(dynamics=dyn, sensor=sen, estimator=est, controller=ctl, set_type=sets, scenario=scenario)


@pytest.fixture(scope="module")
def position_sets(stack3d):
    st = stack3d
    ref = make_references(st.dynamics, st.scenario.world.start, np.array([0.3, 0.0, 0.1]))
    res = reach(ref, st.dynamics, st.sensor, st.estimator, st.controller, st.set_type, M, P0=st.estimator.P0)
    assert res.position.dim == 3
    return ref, res.position


def _is_png(data: bytes) -> bool:
    return data[:8] == b"\x89PNG\r\n\x1a\n"


def _episode(stack, ref, rng):
    sim = simulate(
        ref,
        stack.dynamics,
        stack.sensor,
        stack.estimator,
        stack.controller,
        stack.estimator.P0,
        rng,
        20,
        "constant",
        stack.scenario.world.obstacles,
    )
    metrics = {"safe_fraction": float(1 - sim.collided.mean()), "goal_fraction": 0.5, "outcome": "goal"}
    return sim, metrics


def test_run_png_of_a_3d_plan(stack3d, position_sets):
    from PIL import Image

    ref, _ = position_sets
    rng = np.random.default_rng(0)
    rest = make_references(stack3d.dynamics, stack3d.scenario.world.start, np.zeros(3))
    stopped = SimpleNamespace(x=rest.x[:1], u=rest.u[:0], dt=rest.dt, segment_end=0, n_steps=0)  # failed safe at once
    plans, rollouts, metrics, risks = {}, {}, {}, {}
    for name, r in (("direct", ref), ("safeguarded", stopped)):
        gains = stack3d.controller.gains(ref) if r is ref else np.zeros((0, stack3d.dynamics.n_u, stack3d.dynamics.n_x))
        plans[name] = SimpleNamespace(
            reference=r, outcome="goal" if r is ref else "fail-safe", segments=[], gains=gains, certificate=None
        )
        sim, met = _episode(stack3d, ref, rng)
        risks[name] = PlanRisk(np.linspace(0.0, 8.0, r.n_steps + 1), 0.5)  # sets coloured by their levels
        rollouts[name], metrics[name] = sim, dict(met, risk_bound=0.5)
    result = SimpleNamespace(plans=plans, rollouts=rollouts, metrics=metrics, risks=risks, world=stack3d.scenario.world)
    png = run_png(result, stack3d)
    if os.environ.get("SAFEGUARD_PLOT_DIR"):  # to look at it
        (Path(os.environ["SAFEGUARD_PLOT_DIR"]) / "run3d.png").write_bytes(png)
    assert _is_png(png)
    w, h = Image.open(io.BytesIO(png)).size
    assert w > h  # three views per row, two rows
    # run_figure draws the same picture into a figure it is given (a pyplot one, say), clearing what was there
    from matplotlib.figure import Figure

    target = Figure(figsize=(2.0, 2.0))
    stale = target.add_subplot(1, 1, 1)
    drawn = run_figure(result, stack3d, fig=target)
    assert drawn is target and stale not in target.axes
    assert [ax.name for ax in target.axes[:3]] == ["3d", "rectilinear", "rectilinear"]  # 3-D, top, side
    assert tuple(target.get_size_inches()) == (18.0, 10.0)  # new_grid's 6 x 5 inches per view, 3 views, 2 rows
    data = plan_json(result, stack3d)
    assert data["state"] == ["x0", "x1", "x2", "x3", "x4", "x5"]
    assert [o["half_sizes"] for o in data["obstacles"]] == [[0.3, 0.4, 1.0], [0.2, 0.3, 0.5]]


def test_simulate_png_of_a_3d_robot(stack3d, position_sets):
    ref, _ = position_sets
    sim, _ = _episode(stack3d, ref, np.random.default_rng(1))
    buf = io.BytesIO()
    plot_rollouts(buf, stack3d.scenario, sim, (0, 1, 2), names=["px", "py", "pz"])
    assert _is_png(buf.getvalue())


def _inside(sets, m, pts, centers):
    """``sets.contains`` of points ``(T, ..., d)`` pulled a hair towards the centres ``(T, 1.., d)`` (boundary
    points are on the boundary), one point per set and call."""
    q = centers + (1 - 1e-9) * (pts - centers)
    q = q.reshape(q.shape[0], -1, q.shape[-1])
    return np.stack([sets.contains(q[:, j], m) for j in range(q.shape[1])], axis=-1)


@pytest.mark.parametrize("dims", [(0, 1), (0, 2), (1, 2)])
def test_projection_outlines_are_support_points(position_sets, dims):
    _, sets = position_sets
    rng = np.random.default_rng(7)
    c = sets.center  # (T, 3)
    # the projected set's own outline: inside it, support converging to its support
    proj = sets.project(dims)
    dirs = rng.normal(size=(40, 2))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    errors = []
    for n in (12, 48, 384):
        pts = boundary_points(proj, M, n)  # (T, n, 2)
        assert np.all(_inside(proj, M, pts, proj.center[:, None, :]))
        h_poly = np.max(np.einsum("tnd,Dd->tDn", pts, dirs), axis=-1)  # (T, D)
        h_true = proj.support(np.broadcast_to(dirs, (pts.shape[0],) + dirs.shape).swapaxes(0, 1), M).T
        assert np.all(h_poly <= h_true + 1e-9)
        errors.append(float(np.max(h_true - h_poly)))
    assert errors[2] < errors[0] and errors[2] < 1e-3 * float(np.max(np.abs(pts)) + 1)
    # the drawn shadow of the level-m 3-D set: points of the set, support -> the 3-D set's support along Pᵀd
    d3 = np.zeros((384, 3))
    ang = np.linspace(0, 2 * np.pi, 384, endpoint=False)
    d3[:, list(dims)] = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    full = support_points(sets, M, d3)  # (T, 384, 3)
    assert np.all(_inside(sets, M, full, c[:, None, :]))
    shadow = outline_points(sets, M, dims, 384)
    np.testing.assert_array_equal(shadow, full[..., list(dims)])
    lifted = np.zeros((40, 3))
    lifted[:, list(dims)] = dirs
    h_shadow = np.max(np.einsum("tnd,Dd->tDn", shadow, dirs), axis=-1)
    h_set = np.stack([sets.support(np.broadcast_to(l, c.shape), M) for l in lifted], axis=-1)  # (T, D)
    assert np.all(h_shadow <= h_set + 1e-9)
    np.testing.assert_allclose(h_shadow, h_set, atol=1e-3 * float(np.max(np.abs(shadow)) + 1))
    # the projected set's level-m set lies inside the shadow (the confidence radius grows with the dimension)
    h_proj = proj.support(np.broadcast_to(dirs, (c.shape[0],) + dirs.shape).swapaxes(0, 1), M).T
    assert np.all(h_proj <= h_set + 1e-9)


def test_wireframe_points_lie_in_the_sets(position_sets):
    _, sets = position_sets
    pts = wireframe_points(sets, M)  # (T, 3, n, 3)
    assert np.all(_inside(sets, M, pts, sets.center[:, None, None, :]))


def test_2d_outline_is_boundary_points(position_sets):
    """A 2-D set's outline in its own plane is exactly ``boundary_points`` (what the rover's run.png draws)."""
    _, sets = position_sets
    flat = sets.project((0, 1))
    np.testing.assert_array_equal(outline_points(flat, M), boundary_points(flat, M))


def test_names_and_reach_output_in_3d(stack3d):
    dyn = stack3d.dynamics
    assert param_names(dyn) == ["p0", "p1", "p2"]
    assert state_names(dyn) == [f"x{i}" for i in range(6)]
    assert position_names(dyn) == ["x0", "x1", "x2"]
    data = reach_json(stack3d, np.array([0.3, 0.0, 0.1]))
    assert data["position_dims"] == [0, 1, 2]
    step = data["steps"][-1]
    assert len(step["center"]) == 3 and np.shape(step["covariance"]) == (3, 3) and len(step["generators"]) == 3
    lines = reach_text(data)
    assert lines[0].split() == ["k", "x0_ref", "x1_ref", "x2_ref", "gens", "sd_x0", "sd_x1", "sd_x2"]
    assert len(lines) == len(data["steps"]) + 1 and all(len(l.split()) == 8 for l in lines)


def test_guards_outside_the_bounds_are_not_drawn():
    """A floor slab below the world (a guard for the checker) would cover a whole top view: it is left out;
    an obstacle inside, or straddling the boundary, is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safeguard_core.contract.world import Box, Disk, World
    from safeguard_core.output.plotting import draw_world, outside_bounds

    bounds = np.array([[-6.0, 6.0], [-3.0, 3.0], [0.0, 3.0]])
    floor = Box([0.0, 0.0, -0.5], [7.0, 4.0, 0.5])
    column = Box([0.0, 0.0, 1.5], [0.3, 0.3, 1.5])
    straddle = Box([5.9, 0.0, 1.0], [0.3, 0.3, 0.3])
    ball = Disk([0.0, 0.0, 3.2], 0.1)
    assert outside_bounds(floor, bounds) and outside_bounds(ball, bounds)
    assert not outside_bounds(column, bounds) and not outside_bounds(straddle, bounds)
    world = World(bounds, np.zeros(6), Box([5.0, 0.0, 1.5], [0.5, 0.5, 0.5]), (floor, column, straddle), 0.0)
    fig, ax = plt.subplots()
    draw_world(ax, world, dims=(0, 1))
    assert len(ax.patches) == 3  # column, straddling box, goal — not the floor
    plt.close(fig)
