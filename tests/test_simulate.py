"""The batched closed-loop Monte Carlo simulator and the ``simulate`` CLI commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from safeguard_reference.ekf import RuntimeEKF
from safeguard_reference.sensor import PoseSensor

from safeguard_core import InputError, Session, load_scenario
from safeguard_core.cli import run
from safeguard_core.contract.references import make_references
from safeguard_core.contract.world import Box, Moving
from safeguard_core.simulation.simulate import BIAS_MODELS, simulate
from safeguard_core.testing.systems import TestSystemsPlugin

KINDS = ("dynamics", "sensor", "estimator", "controller")


@pytest.fixture(scope="module")
def rover():
    scenario = load_scenario()
    stack = scenario.build(Session(), kinds=KINDS)
    ref = make_references(stack.dynamics, np.array([-5.0, 0.0, 0.0, 0.0]), np.array([0.2, 0.5]))
    return scenario, stack, ref


def _run(rover, n=64, bias_model="constant", seed=0, **kw):
    _, s, ref = rover
    return simulate(
        ref,
        s.dynamics,
        s.sensor,
        s.estimator,
        s.controller,
        s.estimator.P0,
        np.random.default_rng(seed),
        n,
        bias_model,
        **kw,
    )


# -- basic semantics ------------------------------------------------------------------------------


def test_without_noise_and_bias_a_rollout_is_the_reference(rover):
    _, s, ref = rover
    r = _run(rover, n=5, bias_model="none", motion_noise=False, sensor_noise=False, initial_noise=False)
    assert r.x.shape == (5, 26, 4) and r.x_hat.shape == (5, 26, 4) and r.u.shape == (5, 25, 2)
    np.testing.assert_allclose(r.x, np.broadcast_to(ref.x, r.x.shape), rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.x_hat, np.broadcast_to(ref.x, r.x.shape), rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.u, np.broadcast_to(ref.u, r.u.shape), rtol=0, atol=1e-12)
    assert not r.collided.any()


def test_rollouts_are_consistent_with_the_runtime_filter_and_control_law(rover):
    """Replay rollout 3: the stored z and u reproduce the stored estimates, and u follows the LQR law."""
    _, s, ref = rover
    r = _run(rover, n=8, bias_model="walk", seed=4)
    K = s.controller.gains(ref)
    f = RuntimeEKF(s.estimator, r.x_hat[3, 0], s.estimator.P0)
    for k in range(ref.n_steps):
        u = ref.u[k] - K[k] @ s.dynamics.difference(r.x_hat[3, k], ref.x[k])
        np.testing.assert_allclose(r.u[3, k], u, atol=1e-12)
        np.testing.assert_allclose(f.update(r.u[3, k], r.z[3, k]), r.x_hat[3, k + 1], atol=1e-12)
    assert np.all(r.x_hat[:, 0] == ref.x[0])


def _zscores(samples: np.ndarray, S: np.ndarray) -> np.ndarray:
    """|z| of the sample covariance entries against ``S`` (Gaussian sampling variance), where defined."""
    n = samples.shape[0]
    emp = samples.T @ samples / n  # zero mean by construction
    se = np.sqrt((np.outer(np.diag(S), np.diag(S)) + S * S) / n)
    return np.abs(emp - S)[se > 0] / se[se > 0], emp[se == 0]


def test_injected_noise_has_the_stated_covariances(rover):
    """w = x_{k+1} − f(x_k, u_k) ~ N(0, Q), ε = z − h(x) − b ~ N(0, R), x_0 − x̃_0 ~ N(0, P0).

    z-score threshold 4.5 per covariance entry: false-alarm rate < 7e-6 each, < 2e-4 for all. Fixed seed.
    """
    _, s, ref = rover
    r = _run(rover, n=4000, bias_model="corners", seed=12)
    w = (r.x[:, 1:] - s.dynamics.step(r.x[:, :-1], r.u)).reshape(-1, 4)
    eps = (r.z - r.bias - s.sensor.h(r.x[:, 1:])).reshape(-1, 3)
    for samples, S in ((w, s.dynamics.Q), (eps, s.sensor.R), (r.x[:, 0] - ref.x[0], s.estimator.P0)):
        z, degenerate = _zscores(samples, S)
        assert np.max(z) < 4.5
        np.testing.assert_array_equal(degenerate, 0.0)  # zero-variance components get no noise


def test_same_seed_same_rollouts_and_explicit_generator_required(rover):
    a, b = _run(rover, seed=9), _run(rover, seed=9)
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.array_equal(a.x, _run(rover, seed=10).x)
    _, s, ref = rover
    with pytest.raises(InputError, match="Generator"):
        simulate(ref, s.dynamics, s.sensor, s.estimator, s.controller, s.estimator.P0, 0, 4)


def test_no_controller_and_no_gains_is_an_input_error(rover):
    # Found by mypy: controller=None without gains= crashed with an AttributeError on None.
    _, s, ref = rover
    with pytest.raises(InputError, match="simulate: expected a controller or gains=, got neither"):
        simulate(ref, s.dynamics, s.sensor, s.estimator, None, s.estimator.P0, np.random.default_rng(0), 4)
    K = s.controller.gains(ref)
    a = simulate(ref, s.dynamics, s.sensor, s.estimator, None, s.estimator.P0, np.random.default_rng(0), 4, gains=K)
    b = simulate(ref, s.dynamics, s.sensor, s.estimator, s.controller, s.estimator.P0, np.random.default_rng(0), 4)
    np.testing.assert_array_equal(a.x, b.x)


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"bias_model": "pink"}, "bias_model"),
        ({"n_rollouts": 0}, "n_rollouts"),
        ({"footprint": -1.0}, "footprint"),
    ],
)
def test_bad_arguments_are_rejected(rover, bad, match):
    _, s, ref = rover
    args = {"n_rollouts": 4, "bias_model": "constant", "footprint": 0.0, **bad}
    with pytest.raises(InputError, match=match):
        simulate(ref, s.dynamics, s.sensor, s.estimator, s.controller, s.estimator.P0, np.random.default_rng(0), **args)


def test_batched_reference_is_rejected(rover):
    _, s, _ = rover
    refs = make_references(s.dynamics, np.array([-5.0, 0, 0, 0]), np.zeros((2, 2)))
    with pytest.raises(InputError, match="one reference"):
        simulate(refs, s.dynamics, s.sensor, s.estimator, s.controller, s.estimator.P0, np.random.default_rng(0), 4)


# -- bias models ----------------------------------------------------------------------------------


@pytest.mark.parametrize("model", BIAS_MODELS)
def test_bias_respects_the_bound_for_every_model(rover, model):
    _, s, ref = rover
    sensor = PoseSensor(
        R=s.sensor.R,
        bias_bound=[0.1, 0.1, 0.0],
        bias_regions=[{"center": [-4.5, 0.2], "half_sizes": [0.3, 2.0], "bias_bound": [0.3, 0.05, 0.02]}],
    )
    r = simulate(
        ref, s.dynamics, sensor, s.estimator, s.controller, s.estimator.P0, np.random.default_rng(1), 300, model
    )
    bound = sensor.bias_bound(r.x[:, 1:])
    assert np.all(np.abs(r.bias) <= bound + 1e-15)
    beta = np.divide(r.bias, bound, out=np.zeros_like(r.bias), where=bound > 0)
    if model == "none":
        assert np.all(r.bias == 0)
    elif model == "corners":
        np.testing.assert_allclose(np.abs(beta[bound > 0]), 1.0)
        assert np.all(beta[..., :2] == beta[:, :1, :2])  # fixed per rollout (x, y bounds are never 0)
        inside = bound[..., 2] > 0
        assert inside.any() and (~inside).any()
        assert np.all(np.abs(beta[..., 2][inside]) == 1)
    elif model == "constant":
        assert np.allclose(beta[..., :2], beta[:, :1, :2])  # fixed per rollout
        assert np.std(beta[:, 0, 0]) > 0.5  # uniform on [-1, 1]: std 0.577
    elif model == "white":
        assert np.std(np.diff(beta[..., 0], axis=1)) > 0.6  # independent draws: std of a difference 0.816
    elif model == "walk":
        steps = np.abs(np.diff(beta[..., 0], axis=1))
        assert 0 < np.mean(steps) < 0.2 and np.max(steps) <= 1.0


# -- collisions -----------------------------------------------------------------------------------


def test_collision_flags_point_robot_footprint_and_moving_obstacles(rover):
    _, s, ref = rover
    quiet = {"bias_model": "none", "motion_noise": False, "sensor_noise": False, "initial_noise": False}
    p20 = ref.x[20, :2]
    on_path = Box(p20, [0.02, 0.02])
    r = _run(rover, n=3, obstacles=(on_path,), **quiet)
    assert r.collided.all() and np.all(r.first_collision == 20)
    side = Box(p20 + [0.0, 0.4], [0.05, 0.05])  # 0.35 m beside the path
    assert not _run(rover, n=3, obstacles=(side,), **quiet).collided.any()
    assert _run(rover, n=3, obstacles=(side,), footprint=0.4, **quiet).collided.all()
    assert not _run(rover, n=3, obstacles=(Box([5.0, 4.0], [0.5, 0.5]),), **quiet).collided.any()
    # an obstacle that only exists from time index 22 on, placed where the robot is at index 20 and after
    late = Moving(lambda k: Box(ref.x[min(k, 25), :2], [0.01, 0.01]) if k >= 22 else Box([50.0, 50.0], [0.1, 0.1]))
    r = _run(rover, n=2, obstacles=(late,), **quiet)
    assert r.collided.all() and np.all(r.first_collision == 22)
    # with noise only some rollouts clip a box at the edge of the spread
    edge = Box(ref.x[24, :2] + [0.0, 0.14], [0.5, 0.05])
    r = _run(rover, n=400, obstacles=(edge,))
    assert 0 < r.collided.sum() < 400
    hit = np.zeros(400, dtype=bool)
    for k in range(26):
        hit |= edge.contains(r.x[:, k, :2])
    np.testing.assert_array_equal(r.collided, hit)


# -- linear-Gaussian statistics ---------------------------------------------------------------------


def double_integrator(dt: float = 0.1, q: float = 1e-3) -> dict:
    """1-D double integrator ``p, v`` with acceleration input, position measured (no bias)."""
    return {
        "A": [[1.0, dt], [0.0, 1.0]],
        "B": [[0.5 * dt * dt], [dt]],
        "dt": dt,
        "position_dims": (0,),
        "Q": (np.array([[q * dt**3 / 3, q * dt**2 / 2], [q * dt**2 / 2, q * dt]]) + 1e-5 * np.eye(2)).tolist(),
        "segment_steps": 12,
        "fail_safe_steps": 8,
    }


def test_linear_gaussian_error_covariance_matches_the_analytic_prediction():
    """Empirical covariance of ξ = [x − x̃; x̂ − x̃] over 20 000 rollouts vs Σ_{k+1} = Φ Σ Φᵀ + M_w Q M_wᵀ + M_v R M_vᵀ.

    Each of the 10 distinct entries at 4 time indices, and each mean, is compared by its z-score under
    the sampling distribution of a Gaussian sample covariance (var ≈ (Σ_ii Σ_jj + Σ_ij²)/n); |z| <= 4.5
    gives a false-alarm rate below 7e-6 per entry, below 5e-4 for all 56 together. Fixed seed.
    """
    session = Session(plugins=[TestSystemsPlugin()])
    dyn = session.build("dynamics", "linear", double_integrator())
    sen = session.build("sensor", "linear", {"C": [[1.0, 0.0]], "R": [[4e-3]], "bias_bound": [0.0]})
    P0 = np.diag([4e-3, 1e-3])
    ekf = session.build("estimator", "ekf", {"P0": P0.tolist()}, dynamics=dyn, sensor=sen, m=3.0)
    ctrl = session.build("controller", "lqr", {"Q": [1.0, 0.5], "R": [2.0]}, dynamics=dyn)
    ref = make_references(dyn, np.array([0.0, 0.0]), np.array([0.8]))
    n = 20000
    r = simulate(ref, dyn, sen, ekf, ctrl, P0, np.random.default_rng(2024), n, "constant")
    K = ctrl.gains(ref)
    L, _ = ekf.gains(ref, P0)
    A, B, C, Q, R = dyn.A, dyn.B, np.array([[1.0, 0.0]]), dyn.Q, sen.R
    Sigma = np.zeros((4, 4))
    Sigma[:2, :2] = P0
    predicted = [Sigma]
    for k in range(ref.n_steps):
        LC = L[k] @ C
        Phi = np.block([[A, -B @ K[k]], [LC @ A, A - B @ K[k] - LC @ A]])
        Mw, Mv = np.vstack([np.eye(2), LC]), np.vstack([np.zeros((2, 1)), L[k]])
        Sigma = Phi @ Sigma @ Phi.T + Mw @ Q @ Mw.T + Mv @ R @ Mv.T
        predicted.append(Sigma)
    xi = np.concatenate([r.x - ref.x, r.x_hat - ref.x], axis=-1)
    for k in (1, 6, 12, ref.n_steps):
        S = predicted[k]
        emp = np.cov(xi[:, k].T)
        d = np.sqrt(np.maximum(np.diag(S), 1e-300))
        se = np.sqrt((np.outer(np.diag(S), np.diag(S)) + S * S) / n)
        iu = np.triu_indices(4)
        mask = np.diag(S)[iu[0]] * np.diag(S)[iu[1]] > 0
        z = ((emp - S) / np.where(se > 0, se, 1.0))[iu][mask]
        assert np.max(np.abs(z)) < 4.5, (k, emp, S)
        zm = xi[:, k].mean(axis=0) / np.where(d > 1e-150, d / np.sqrt(n), 1.0)
        assert np.max(np.abs(zm)) < 4.5, (k, zm)
    # the filter's covariance is the true estimation-error covariance (linear-Gaussian, no bias)
    err = r.x_hat[:, -1] - r.x[:, -1]
    _, P = ekf.gains(ref, P0)
    emp = np.cov(err.T)
    se = np.sqrt((np.outer(np.diag(P[-1]), np.diag(P[-1])) + P[-1] ** 2) / n)
    assert np.max(np.abs(emp - P[-1]) / se) < 4.5


def test_statistics_test_detects_a_wrong_prediction():
    """The z-score test above has power: a 10 % covariance error in the prediction is rejected."""
    rng = np.random.default_rng(5)
    S = np.array([[2.0, 0.3], [0.3, 1.0]])
    x = rng.multivariate_normal([0, 0], S, 20000)
    se = np.sqrt((np.outer(np.diag(S), np.diag(S)) + S * S) / 20000)
    assert np.max(np.abs(np.cov(x.T) - S) / se) < 4.5
    assert np.max(np.abs(np.cov(x.T) - 1.1 * S) / se) > 4.5


# -- CLI ----------------------------------------------------------------------------------------------


def test_cli_simulate_writes_json_and_png(tmp_path: Path, capsys):
    out = tmp_path / "sim"
    assert run(["simulate", "--out", str(out), "--rollouts", "40", "--bias", "corners", "--seed", "3"]) == 0
    data = json.loads((out / "simulate.json").read_text())
    assert data["rollouts"] == 40 and data["bias_model"] == "corners" and data["seed"] == 3
    assert 0 <= data["collisions"] <= 40 and data["collision_fraction"] == data["collisions"] / 40
    assert data["reference"]["params"] == [0.2, 0.5] and data["reference"]["n_steps"] == 25
    assert data["max_deviation"] > 0
    assert (out / "simulate.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "40 rollouts" in capsys.readouterr().out


def test_cli_bad_bias_is_a_one_line_error(tmp_path: Path, capsys):
    assert run(["simulate", "--out", str(tmp_path), "--bias", "pink"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "--bias" in err and "pink" in err and "\n" not in err


def test_cli_bad_scenario_value_is_a_one_line_error(tmp_path: Path, capsys):
    text = load_scenario().source  # built-in marker; write a real file with a negative bias bound
    assert text
    from importlib import resources

    toml = resources.files("safeguard_core").joinpath("scenarios/rover.toml").read_text()
    bad = toml.replace("bias_bound = [0.1, 0.1, 0.0]", "bias_bound = [0.1, -0.1, 0.0]")
    assert bad != toml
    path = tmp_path / "bad.toml"
    path.write_text(bad)
    assert run(["simulate", "--scenario", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "bias_bound" in err and "\n" not in err


def test_cli_bench_simulate_json(capsys):
    assert run(["bench", "simulate", "--json", "--rollouts", "500", "--repeats", "2"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["rollout_steps_per_s"] > 0 and data["rollouts"] == 500 and len(data["times_s"]) == 2
