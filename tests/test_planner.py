"""Issue 6: random environments (the ``rover-boxes`` task), the gym env, PPO training, the ``ppo`` planner
plugin and its commands."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from safeguard_core.contract.errors import InputError, SafeguardError, WeightsError
from safeguard_core.contract.registry import Session
from safeguard_core.contract.world import Box
from safeguard_core.experiments import env as E
from safeguard_core.scenarios.files import load_scenario

gym = pytest.importorskip("gymnasium")
planner_mod = pytest.importorskip("safeguard_reference.planner")
T = pytest.importorskip("safeguard_reference.task")
PPOPlanner = planner_mod.PPOPlanner

# Goal rate of the shipped weights on the 50 environments of evaluation seed 0 (measured: see
# docs/planner.md); asserted a little below the measured value.
SHIPPED_GOAL_RATE_MIN = 0.90
SHIPPED_COLLISION_RATE_MAX = 0.06


@pytest.fixture(scope="module")
def scenario():
    return load_scenario()


@pytest.fixture(scope="module")
def built(scenario):
    return E.build_task(scenario)


@pytest.fixture(scope="module")
def dynamics(built):
    return built[0]


@pytest.fixture(scope="module")
def task(built):
    return built[1]


@pytest.fixture(scope="module")
def planner(dynamics, task):
    return PPOPlanner(dynamics=dynamics, task=task)


def arrays(worlds):
    """Starts ``(n, 4)`` and obstacle rows ``(n, 2, 4)`` of rover-boxes worlds."""
    return (
        np.stack([w.start for w in worlds]),
        np.stack([[np.r_[o.center, o.half_sizes] for o in w.obstacles] for w in worlds]),
    )


# -- environments -------------------------------------------------------------------------------------------
def test_random_environments_follow_the_scenario_ranges(scenario, task):
    assert isinstance(task, T.RoverBoxesTask) and scenario.plugin("task") == "rover-boxes"
    worlds = task.sample(np.random.default_rng(3), 2000)
    r = scenario.params("task")
    s, o = arrays(worlds)
    assert s.shape == (2000, 4) and o.shape == (2000, 2, 4)
    for col, key in ((0, "start_x"), (1, "start_y"), (2, "start_theta")):
        assert r[key][0] <= s[:, col].min() and s[:, col].max() <= r[key][1]
    assert np.all(s[:, 3] == 0.0)
    assert np.all((o[:, :, 0] >= -3.5) & (o[:, :, 0] <= 3.5))
    assert np.all((o[:, 0, 1] >= -0.25) & (o[:, 0, 1] <= 3.0))
    assert np.all((o[:, 1, 1] >= -3.0) & (o[:, 1, 1] <= 0.25))
    assert np.all((o[:, :, 2:] >= 0.75) & (o[:, :, 2:] <= 0.85))
    assert np.all(np.abs(o[:, 0, 0] - o[:, 1, 0]) >= 2.0)
    for w in worlds[:50]:
        np.testing.assert_array_equal(np.r_[w.goal.center, w.goal.half_sizes], [5.0, 0.0, 1.0, 2.0])
        np.testing.assert_array_equal(w.bounds, scenario.world.bounds)
    # explicit generator: same seed, same environments
    again = task.sample(np.random.default_rng(3), 2000)
    np.testing.assert_array_equal(arrays(again)[1], o)
    np.testing.assert_array_equal(arrays(again)[0], s)


def test_sample_environments_requires_a_generator(task):
    with pytest.raises(InputError, match="Generator"):
        task.sample(3, 5)


def test_check_env_passes(dynamics):
    from gymnasium.utils.env_checker import check_env

    env = E.TaskEnv(dynamics=dynamics)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (12,) and env.observation_space.contains(obs)


def test_env_terminates_on_collision_goal_and_world(dynamics, task, scenario):
    from dataclasses import replace

    far = np.array([[[0.0, 4.5, 0.8, 0.3], [0.0, -4.5, 0.8, 0.3]]])

    def one(start, obstacles):
        return [
            replace(
                scenario.world,
                start=np.array(start, float),
                obstacles=tuple(Box(o[:2], o[2:]) for o in np.asarray(obstacles, float)[0]),
            )
        ]

    def run(worlds, params):
        b = E.TaskBatch(1, task=task, dynamics=dynamics, scenario=scenario)
        b.load(worlds)
        return b.step(np.array([params]))

    # straight into a box 1 m ahead: collision on the first segment, with the penalty
    _, r, term, trunc, out = run(one([-5, 0, 0, 0.5], [[[-3.8, 0.0, 0.8, 0.8], [3.0, -3.0, 0.8, 0.8]]]), [0.0, 0.5])
    assert out[0] == E.COLLISION and term[0] and not trunc[0] and r[0] < -T.COLLISION_PENALTY + 2
    # just in front of the goal: goal with the bonus
    _, r, term, _, out = run(one([3.5, 0, 0, 0.5], far), [0.0, 0.5])
    assert out[0] == E.GOAL and term[0] and r[0] > T.GOAL_BONUS - 1
    # driving out of the world
    _, r, term, _, out = run(one([-7.5, 0, np.pi, 0.5], far), [0.0, 0.5])
    assert out[0] == E.OUT_OF_WORLD and term[0] and r[0] < 0
    # a thin wall crossed between two dynamics steps is still caught (dense check)
    wall = [[[-4.25, 0.0, 0.02, 3.0], [3.0, -3.0, 0.8, 0.8]]]
    xs, _ = dynamics.segment(np.array([-5.0, 0, 0, 0.5]), np.array([0.0, 0.5]))
    assert not np.any(np.abs(xs[:, 0] + 4.25) <= 0.02)  # no state lands inside it
    _, _, _, _, out = run(one([-5, 0, 0, 0.5], wall), [0.0, 0.5])
    assert out[0] == E.COLLISION


def test_episode_truncates_after_max_segments(dynamics, scenario):
    env = E.TaskEnv(dynamics=dynamics)
    env.reset(seed=0)
    # stand still: never reaches anything, so the episode is truncated after 20 segments
    for k in range(1, 21):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.0], np.float32))
        assert not term
        assert trunc == (k == 20)
    assert info["outcome"] == "timeout" and info["segments"] == 20


# -- observations and the planner ------------------------------------------------------------------------------
def test_observation_layout_and_obstacle_order(planner, task, scenario):
    from dataclasses import replace

    a, b = Box([1.5, -0.9], [0.8, 0.7]), Box([-1.5, 0.5], [0.75, 0.85])
    o1 = task.observe(replace(scenario.world, obstacles=(a, b)), np.array([-6.0, 0.2, 2 * np.pi + 0.1, 0.3]))
    o2 = task.observe(replace(scenario.world, obstacles=(b, a)), np.array([-6.0, 0.2, 0.1, 0.3]))
    np.testing.assert_allclose(o1, o2)
    np.testing.assert_allclose(o1, [-6.0, 0.2, 0.1, 0.3, -1.5, 0.5, 0.75, 0.85, 1.5, -0.9, 0.8, 0.7])
    assert o1.shape == (task.observation_dim,) and planner.n_obs == task.observation_dim
    with pytest.raises(InputError, match="expected 2 obstacles"):
        task.observe(replace(scenario.world, obstacles=(a,)), np.zeros(4))
    with pytest.raises(InputError, match="shape"):
        planner.propose(np.zeros(11))


def test_shipped_weights_load_and_inference_shapes(planner, task):
    assert set(planner.params) == set(planner_mod.expected_shapes())
    rng = np.random.default_rng(0)
    worlds = task.sample(rng, 7)
    obs = T.make_observation(*arrays(worlds))
    np.testing.assert_array_equal(obs, task.observe_batch(worlds, np.stack([w.start for w in worlds])))
    np.testing.assert_array_equal(obs[3], task.observe(worlds[3], worlds[3].start))
    d = planner.propose(obs[0])
    assert d.mode().shape == (2,) and d.sample(rng, 5).shape == (5, 2)
    db = planner.propose_batch(obs)
    assert db.mode().shape == (7, 2) and db.sample(rng, 3).shape == (7, 3, 2)
    np.testing.assert_allclose(db.mode()[0], d.mode())
    np.testing.assert_allclose(db[2].mode(), planner.propose(obs[2]).mode())
    # the numpy forward pass equals torch's on the same state dict
    import torch

    sd = torch.load(planner_mod.builtin_weights_path(), weights_only=True)
    layers = []
    for i in range(4):
        lin = torch.nn.Linear(*sd[f"pi.{2 * i}.weight"].T.shape)
        lin.load_state_dict({"weight": sd[f"pi.{2 * i}.weight"], "bias": sd[f"pi.{2 * i}.bias"]})
        layers += [lin, torch.nn.LeakyReLU()]
    head = torch.nn.Linear(32, 2)
    head.load_state_dict({"weight": sd["mean.weight"], "bias": sd["mean.bias"]})
    with torch.no_grad():
        ref = torch.nn.Sequential(*layers, head)(torch.as_tensor(obs, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(planner.mean(obs), ref, atol=1e-4)
    # the planner comes through the registry like any plugin, with its parameters
    stack = load_scenario().build(Session(), kinds=("planner", "task", "dynamics"))  # built in dependency order
    assert stack.planner.task is stack.task and stack.planner.dynamics is stack.dynamics
    assert isinstance(stack.planner, PPOPlanner) and stack.planner.sampling == "fixed" and stack.planner.std == 0.5


def test_references_have_fail_safe_tails(planner, dynamics, task, scenario):
    x0 = np.array([-5.0, 0.0, 0.0, 0.0])
    d = planner.propose(task.observe(scenario.world, x0))
    params, ref = planner.distribution_references(x0, d, np.random.default_rng(1), n=4)
    assert params.shape == (5, 2)
    np.testing.assert_allclose(params[0], d.mode())
    assert ref.x.shape == (5, dynamics.segment_steps + dynamics.fail_safe_steps + 1, 4)
    assert ref.segment_end == dynamics.segment_steps
    np.testing.assert_allclose(ref.x[:, -1, 3], 0.0, atol=1e-12)  # stopped at the end of the tail
    with pytest.raises(InputError, match="within"):
        planner.references(x0, np.array([0.9, 0.0]))


obs_strategy = st.tuples(
    st.floats(-8, 8),
    st.floats(-5, 5),
    st.floats(-10, 10),
    st.floats(-0.5, 0.5),
    st.floats(-3.5, 3.5),
    st.floats(-0.25, 3),
    st.floats(0.75, 0.85),
    st.floats(0.75, 0.85),
    st.floats(-3.5, 3.5),
    st.floats(-3, 0.25),
    st.floats(0.75, 0.85),
    st.floats(0.75, 0.85),
)


@given(
    obs=obs_strategy,
    std=st.floats(0.01, 5.0),
    sampling=st.sampled_from(["fixed", "policy"]),
    seed=st.integers(0, 2**32 - 1),
)
def test_samples_and_mode_respect_the_limits(planner, obs, std, sampling, seed):
    p = PPOPlanner(planner.params, sampling=sampling, std=std, dynamics=planner.dynamics)
    d = p.propose(np.array(obs))
    s = d.sample(np.random.default_rng(seed), 64)
    assert s.shape == (64, 2)
    assert np.all(s >= p.low) and np.all(s <= p.high)
    m = d.mode()
    assert np.all(m >= p.low) and np.all(m <= p.high)
    expected_std = np.exp(p.params["log_std"]) if sampling == "policy" else np.full(2, std)
    np.testing.assert_allclose(d.std, expected_std)


@given(mean=st.lists(st.floats(-20, 20), min_size=2, max_size=2), std=st.floats(0.01, 3.0), seed=st.integers(0, 1000))
def test_redraw_into_limits_even_for_means_far_outside(mean, std, seed):
    lo, hi = np.full(2, -0.5), np.full(2, 0.5)
    s = planner_mod.redraw_into_limits(np.random.default_rng(seed), np.array(mean), np.full(2, std), lo, hi, 200)
    assert s.shape == (200, 2) and np.all(s >= lo) and np.all(s <= hi)


def test_redraw_keeps_the_truncated_normal():
    """Resampling draws from N(μ, σ²) restricted to the limits: compare with the exact truncated mean."""
    from scipy.stats import truncnorm

    mu, sd = np.array([0.3, -0.2]), np.array([0.5, 0.5])
    s = planner_mod.redraw_into_limits(np.random.default_rng(5), mu, sd, np.full(2, -0.5), np.full(2, 0.5), 40000)
    exact = truncnorm.mean((-0.5 - mu) / sd, (0.5 - mu) / sd, loc=mu, scale=sd)
    # standard error ≈ 0.28/√40000 ≈ 0.0014; 0.006 is > 4 standard errors
    np.testing.assert_allclose(s.mean(0), exact, atol=0.006)


def test_planner_parameters_are_validated(planner):
    with pytest.raises(InputError, match="sampling"):
        PPOPlanner(planner.params, sampling="greedy")
    with pytest.raises(InputError, match="std"):
        PPOPlanner(planner.params, std=-1.0)


# -- weights files -----------------------------------------------------------------------------------------------
def test_bad_weights_files_give_one_line_weights_errors(tmp_path, planner):
    import torch

    good = planner_mod.builtin_weights_path().read_bytes()
    cases = {}
    cases["missing"] = (tmp_path / "nope.pt", "no such file")
    (tmp_path / "trunc.pt").write_bytes(good[: len(good) // 2])
    cases["truncated"] = (tmp_path / "trunc.pt", "truncated or corrupt")
    (tmp_path / "empty.pt").write_bytes(b"")
    cases["empty"] = (tmp_path / "empty.pt", "empty file")
    (tmp_path / "text.pt").write_text("hello, not weights\n")
    cases["text"] = (tmp_path / "text.pt", "expected a torch state dict file")
    torch.save(torch.nn.Linear(2, 2), tmp_path / "module.pt")
    cases["module"] = (tmp_path / "module.pt", "plain state dict of tensors")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    cases["list"] = (tmp_path / "list.pt", "expected a state dict .* got list")
    sd = {k: torch.as_tensor(v) for k, v in planner.params.items()}
    torch.save({**sd, "pi.0.weight": torch.zeros(64, 10)}, tmp_path / "shape.pt")
    cases["shape"] = (tmp_path / "shape.pt", r"pi\.0\.weight: expected shape \(64, 12\), got \(64, 10\)")
    torch.save({k: v for k, v in sd.items() if k != "log_std"}, tmp_path / "keys.pt")
    cases["keys"] = (tmp_path / "keys.pt", "missing log_std")
    torch.save({**sd, "log_std": torch.tensor([float("nan"), 0.0])}, tmp_path / "nan.pt")
    cases["nan"] = (tmp_path / "nan.pt", "finite")
    for name, (path, pattern) in cases.items():
        with pytest.raises(WeightsError, match=pattern) as info:
            PPOPlanner(str(path))
        msg = str(info.value)
        assert "\n" not in msg and str(path) in msg, name
    # through a scenario the message names the component
    sc = load_scenario().with_params("planner", weights=str(tmp_path / "trunc.pt"))
    with pytest.raises(WeightsError, match=r"^\[planner\] ppo: .*truncated"):
        sc.build(Session(), kinds=("dynamics", "planner"))


# -- quality -------------------------------------------------------------------------------------------------------
def test_shipped_weights_reach_the_goal(planner, scenario):
    res = E.evaluate_planner(planner, 50, seed=0, scenario=scenario)
    assert res["envs"] == 50
    assert res["goal_rate"] >= SHIPPED_GOAL_RATE_MIN, res
    assert res["collision_rate"] <= SHIPPED_COLLISION_RATE_MAX, res


def test_short_training_beats_a_random_policy(dynamics, scenario):
    """30k PPO steps (seed 0, deterministic on CPU) against uniform random parameters on the same 200
    evaluation environments. Random driving collides or times out (mean return about −6); the briefly
    trained mode already makes progress toward the goal. Also checks that the exported state dict is the
    sb3 policy: the planner's mode equals sb3's deterministic action."""
    pytest.importorskip("stable_baselines3")
    from safeguard_core.experiments.train import train

    res = train(30_000, seed=0, n_envs=16, progress=False, scenario=scenario, dynamics=dynamics)
    trained = PPOPlanner(res.state_dict, dynamics=dynamics)
    envs = E.build_task(scenario)[1].sample(E.evaluation_rng(123), 200)
    rng = np.random.default_rng(0)
    random_ret = E.run_episodes(
        lambda o: rng.uniform(-0.5, 0.5, (len(o), 2)), envs, dynamics=dynamics, scenario=scenario
    )["returns"]
    trained_ret = E.run_episodes(lambda o: trained.propose_batch(o).mode(), envs, dynamics=dynamics, scenario=scenario)[
        "returns"
    ]
    # difference of means with its standard error: a real, failable comparison
    diff = trained_ret.mean() - random_ret.mean()
    se = np.sqrt(trained_ret.var() / len(envs) + random_ret.var() / len(envs))
    assert diff > 4 * se and diff > 2.0, (trained_ret.mean(), random_ret.mean(), se)
    obs = T.make_observation(*arrays(envs[:20])).astype(np.float32)
    sb3_action, _ = res.model.predict(obs, deterministic=True)
    np.testing.assert_allclose(trained.propose_batch(obs).mode(), sb3_action, atol=1e-5)


# -- CLI -------------------------------------------------------------------------------------------------------------
def test_cli_evaluate_planner_json(capsys):
    from safeguard_core.cli import run

    assert run(["evaluate-planner", "--envs", "4", "--seed", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("goal_rate", "collision_rate", "envs", "mean_segments"):
        assert key in out
    assert out["envs"] == 4 and 0.0 <= out["goal_rate"] <= 1.0


def test_cli_errors_are_one_line(tmp_path, capsys):
    from safeguard_core.cli import run

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x80\x02garbage")
    assert run(["evaluate-planner", "--envs", "2", "--weights", str(bad)]) != 0
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "bad.pt" in err


def test_cli_train_writes_a_loadable_state_dict(tmp_path, capsys, dynamics):
    pytest.importorskip("stable_baselines3")
    from safeguard_core.cli import run

    out = tmp_path / "w.pt"
    assert (
        run(["train", "--steps", "512", "--envs", "8", "--seed", "2", "--out", str(out), "--no-progress", "--json"])
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] >= 512 and summary["seed"] == 2
    p = PPOPlanner(str(out), dynamics=dynamics)
    assert p.propose(np.zeros(12)).mode().shape == (2,)
    assert issubclass(WeightsError, SafeguardError)
