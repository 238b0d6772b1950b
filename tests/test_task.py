"""Issue 13, item 1: the ``task`` kind. The reference ``rover-boxes`` task samples valid worlds, the same for
the same seed; and ``evaluate-planner``, the gymnasium env and ``train`` run a 3-D toy robot through the task
interface alone (no rover state, no two boxes, no 12-number observation in the framework)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safeguard_core.contract.errors import InputError
from safeguard_core.contract.kinds import GOAL, Task
from safeguard_core.contract.registry import Session
from safeguard_core.contract.world import Box, World
from safeguard_core.experiments import env as E
from safeguard_core.scenarios.files import load_scenario
from safeguard_core.scenarios.scenario import scenario_from_dict


# -- the reference task --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rover():
    stack = load_scenario().build(Session(), kinds=("dynamics", "task", "planner"))
    return stack


def test_the_reference_scenario_names_its_task_and_the_planner_receives_it(rover):
    assert rover.scenario.plugin("task") == "rover-boxes"
    assert isinstance(rover.task, Task) and rover.task.observation_dim == 12
    assert rover.planner.task is rover.task


@pytest.mark.parametrize("seed", [0, 7, 12345])
def test_rover_sample_is_deterministic_per_seed_and_valid(rover, seed):
    task, sc = rover.task, rover.scenario
    a = task.sample(np.random.default_rng(seed), 300)
    b = task.sample(np.random.default_rng(seed), 300)
    c = task.sample(np.random.default_rng(seed + 1), 300)
    assert len(a) == 300 and all(isinstance(w, World) for w in a)
    for wa, wb in zip(a, b):
        np.testing.assert_array_equal(wa.start, wb.start)
        for oa, ob in zip(wa.obstacles, wb.obstacles):
            np.testing.assert_array_equal(oa.center, ob.center)
            np.testing.assert_array_equal(oa.half_sizes, ob.half_sizes)
    assert not np.array_equal(np.stack([w.start for w in a]), np.stack([w.start for w in c]))
    for w in a:
        assert w.start.shape == (4,) and w.start[3] == 0.0
        p = w.start[:2]
        assert np.all(p >= w.bounds[:, 0]) and np.all(p <= w.bounds[:, 1])
        assert len(w.obstacles) == 2 and all(isinstance(o, Box) for o in w.obstacles)
        assert not any(bool(o.contains(p, w.footprint)) for o in w.obstacles)
        np.testing.assert_array_equal(w.bounds, sc.world.bounds)
        np.testing.assert_array_equal(w.goal.center, sc.world.goal.center)
        obs = task.observe(w, w.start)
        assert obs.shape == (12,) and obs.dtype == np.float64 and np.all(np.isfinite(obs))
    assert task.sample(np.random.default_rng(seed), 0) == []


def test_rover_task_parameters_come_from_the_task_section():
    sc = scenario_from_dict({"task": {"plugin": "rover-boxes", "start_x": [-6.5, -6.5]}})
    task = sc.build(Session(), kinds=("task",)).task
    assert all(w.start[0] == -6.5 for w in task.sample(np.random.default_rng(0), 20))
    assert task.ranges["start_y"] == (-1.0, 1.0)  # the defaults are the paper's (the old [environments] keys)
    with pytest.raises(InputError, match="Generator"):
        task.sample(0, 3)


# -- a 3-D toy robot, installed like a third party's plugin (examples/safeguard_toy3d_plugin.py) -----------
def test_evaluate_planner_runs_a_3d_robot_through_the_task_only(toy, capsys):
    from safeguard_core.cli import run

    assert run(["evaluate-planner", "--scenario", str(toy), "--envs", "6", "--seed", "3", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["envs"] == 6 and res["goal_rate"] + res["collision_rate"] + res["out_of_world_rate"] + res[
        "timeout_rate"
    ] == pytest.approx(1.0)
    assert res["goal_rate"] > 0  # the go-to-goal planner gets there in the worlds it does not collide in
    # the same seed, the same worlds and results
    assert run(["evaluate-planner", "--scenario", str(toy), "--envs", "6", "--seed", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == res


def test_gym_env_and_training_run_a_3d_robot_through_the_task_only(toy):
    gym = pytest.importorskip("gymnasium")  # noqa: F841
    pytest.importorskip("stable_baselines3")
    from gymnasium.utils.env_checker import check_env

    from safeguard_core.experiments.train import train

    sc = load_scenario(toy)
    stack = sc.build(Session(), kinds=("dynamics", "task", "planner"))
    env = E.TaskEnv(task=stack.task, dynamics=stack.dynamics, scenario=sc)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (stack.task.observation_dim,) == (21,)
    # the safeguard-free baseline gets the task's observation and goal test
    from safeguard_core.planning.safeguard import plan_direct

    seen = []
    real = stack.task.observe
    stack.task.observe = lambda world, x_ref: seen.append(x_ref) or real(world, x_ref)
    plan = plan_direct(stack, stack.task.sample(np.random.default_rng(0), 1)[0])
    assert seen and plan.outcome in ("goal", "max-segments")
    res = train(64, seed=0, n_envs=2, progress=False, scenario=sc, task=stack.task, dynamics=stack.dynamics)
    assert res.state_dict["pi.0.weight"].shape == (64, 21)
    # evaluation with the outcome codes of the interface
    out = E.evaluate_planner(stack.planner, 4, seed=0, scenario=sc)
    assert out["envs"] == 4 and set(out["outcomes"]) <= {"goal", "collision", "out_of_world", "timeout"}
    assert GOAL == 1


@pytest.mark.parametrize("bad", ["moving", "inside", "short", "count", "not-a-world"])
def test_worlds_a_task_samples_are_checked_before_any_experiment(rover, bad):
    """A task whose worlds the robot cannot start in (moving, inside an obstacle, the wrong state size), or
    that returns the wrong number of them, is one PluginError naming the world: never a silent experiment."""
    from dataclasses import replace

    from safeguard_core.contract.errors import PluginError
    from safeguard_core.experiments.env import sample_worlds

    inner = rover.task

    class Bad(Task):
        observation_dim = inner.observation_dim

        def sample(self, rng, n):
            worlds = inner.sample(rng, n)
            w = worlds[-1]
            if bad == "moving":
                worlds[-1] = replace(w, start=np.concatenate([w.start[:3], [0.3]]))
            elif bad == "inside":
                worlds[-1] = replace(w, start=np.concatenate([w.obstacles[0].center, [0.0, 0.0]]))
            elif bad == "short":
                worlds[-1] = replace(w, start=w.start[:3])
            elif bad == "count":
                worlds = worlds[:-1]
            else:
                worlds[-1] = "a world"
            return worlds

        def observe(self, world, x_ref):
            return inner.observe(world, x_ref)

        def evaluate_segment(self, worlds, x_start, xs):
            return inner.evaluate_segment(worlds, x_start, xs)

    with pytest.raises(PluginError, match=r"Bad\.sample: (world 2|expected a list of 3 worlds)"):
        sample_worlds(Bad(), rover.dynamics, np.random.default_rng(0), 3)
    with pytest.raises(PluginError, match=r"Bad\.sample"):
        E.evaluate_planner(rover.planner, 3, seed=0, task=Bad(), dynamics=rover.dynamics)


@pytest.mark.parametrize(
    "bad",
    [
        "reward-nan",
        "reward-shape",
        "outcome-code",
        "outcome-float",
        "observe-nan",
        "observe-short",
        "raises",
        "mode-outside",
        "mode-nan",
    ],
)
def test_evaluation_checks_what_the_task_and_planner_answer(rover, bad):
    """evaluate-planner and training step through TaskBatch: a task's NaN reward, an outcome code that does not
    exist, a short or NaN observation, an exception, or a planner mode outside the limits is one PluginError
    naming the plugin (not a silent mean_return of NaN, a float cast to a code, or a clipped planner)."""
    from safeguard_core.contract.errors import PluginError

    inner = rover.task

    class Bad(Task):
        observation_dim = inner.observation_dim

        def sample(self, rng, n):
            return inner.sample(rng, n)

        def observe(self, world, x_ref):
            obs = inner.observe(world, x_ref)
            if bad == "observe-nan":
                obs = obs.copy()
                obs[0] = np.nan
            return obs[:-1] if bad == "observe-short" else obs

        def evaluate_segment(self, worlds, x_start, xs):
            r, o = inner.evaluate_segment(worlds, x_start, xs)
            if bad == "raises":
                raise RuntimeError("scoring failed")
            if bad == "reward-nan":
                r = np.full_like(r, np.nan)
            elif bad == "reward-shape":
                r = r[:1]
            elif bad == "outcome-code":
                o = np.full_like(o, 9)
            elif bad == "outcome-float":
                o = o + 0.5
            return r, o

    class Raw:  # a distribution that hands its mode out as it is
        def mode(self):
            return np.array([np.nan, 0.1]) if bad == "mode-nan" else np.array([0.0, 5.0])

    class Wild:
        dynamics, task = rover.dynamics, Bad()

        def propose(self, observation):
            return Raw()

    planner = Wild() if bad.startswith("mode") else rover.planner
    match = "planner mode" if bad.startswith("mode") else r"task Bad\."
    with pytest.raises(PluginError, match=match):
        E.evaluate_planner(planner, 4, seed=0, task=Bad(), dynamics=rover.dynamics)
