"""Every registered set type runs every command, through the real CLI (``safeguard_core.cli.run``).

The set types are discovered from a fresh ``Session()`` (a new or third-party set type is covered without
editing this file). For each one, a scenario file selecting it (``[set_type] plugin = "<name>"``) drives
``scenario show``, ``reach --json``, ``validate``, ``simulate``, ``run`` and a tiny ``campaign``, and the outputs
are checked for content, not only for the exit code (``bench`` and ``evaluate-planner`` take no set type):

- ``scenario show --json``: the type and its parameters with their defaults;
- ``reach --json``: one set per step, finite numbers, the same sets as the library's ``reach`` (support
  functions in 16 directions), each containing its reference position; a type that keeps no covariance
  (``keeps_covariance = False``, e.g. ``zonotope``) reports none, one that keeps no generators reports none;
- ``validate``: the verdict is the type's documented soundness claim (``sound_for_bounded``) under the
  worst-case ``corners`` bias at 3 x the rover's bias bound: sound types pass, the others are caught;
- ``simulate``: its JSON and picture;
- ``run``: summary.json / plan.json / run.png; the safeguarded plan's rollouts are all safe, no fault, it
  ends at rest, and its whole executed reference re-verifies safe from ``P0`` with the real checker;
- ``campaign``: one scenario, one environment: no safeguarded collision, no fault, its three files.

Also per set type: Monte Carlo soundness of reach on a random nonlinear closed loop (the claim
``validate`` checks on the rover, on a system where the bounded sets do not grow huge), and a candidate
whose sets diverge (overflow) leaves the other candidates of its batch untouched.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.reach import ReachStart, initial_start, reach
from safeguard_core.analysis.safety import is_reach_safe
from safeguard_core.cli import run
from safeguard_core.scenarios.scenario import ANALYSIS_KINDS
from safeguard_core.contract.kinds import Reference
from safeguard_core.contract.references import make_references
from safeguard_core.testing.soundness import check_reach_soundness, linear_stack, stacks_parts
from safeguard_core.testing.systems import random_closed_loop

SESSION = Session()
SET_TYPES = sorted(SESSION.components["set_type"])
PNG = b"\x89PNG\r\n\x1a\n"


def _claim(name: str, attr: str, default: bool = True) -> bool:
    """A documented class attribute of the set type's sets (``sound_for_bounded``, ``keeps_covariance``, ...)."""
    return bool(getattr(SESSION.build("set_type", name).set_class, attr, default))


def _toml(value) -> str:
    return json.dumps(value)  # numbers, strings and lists of them are the same in TOML


def scenario_file(tmp_path, name: str, bias_factor: float | None = None) -> str:
    """A scenario file selecting set type ``name`` (everything else the built-in rover scenario); with
    ``bias_factor`` the sensor's bias bound is scaled by it (the whole [sensor] section is written)."""
    text = ""
    if bias_factor is not None:
        base = load_scenario()
        params = dict(base.params("sensor"))
        params["bias_bound"] = [bias_factor * b for b in params["bias_bound"]]
        text += f"[sensor]\nplugin = {_toml(base.plugin('sensor'))}\n"
        text += "".join(f"{k} = {_toml(v)}\n" for k, v in params.items()) + "\n"
    text += f"[set_type]\nplugin = {_toml(name)}\n"
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return str(path)


def _strict_json(text: str):
    def no_constant(c):
        raise ValueError(f"non-finite JSON token {c}")

    return json.loads(text, parse_constant=no_constant)


def _support(c, G, S, r, l, F=()):
    """Support function of the level set ``c + Gβ ⊕ Ell(F_1) ⊕ … ⊕ {y : yᵀΣ⁻¹y <= r²}`` (independent of the set
    classes; ``Ell(F) = {F u : |u| <= 1}`` has support ``|Fᵀl|``)."""
    gen = np.abs(l @ G).sum(axis=-1) if G.size else 0.0
    ell = sum(np.linalg.norm(l @ np.asarray(f), axis=-1) for f in F)
    return l @ c + gen + ell + r * np.sqrt(np.maximum(np.einsum("...i,ij,...j->...", l, S, l), 0.0))


@pytest.mark.parametrize("name", SET_TYPES)
def test_scenario_show(name, tmp_path, capsys):
    assert run(["scenario", "show", scenario_file(tmp_path, name), "--json"]) == 0
    shown = _strict_json(capsys.readouterr().out)["set_type"]
    assert shown["plugin"] == name
    defaults = SESSION.get("set_type", name).defaults()
    assert {k: shown[k] for k in defaults} == defaults  # the type's parameters, defaults filled in


@pytest.mark.parametrize("name", SET_TYPES)
def test_reach_json(name, tmp_path, capsys):
    path = scenario_file(tmp_path, name)
    assert run(["reach", "--scenario", path, "--json"]) == 0
    data = _strict_json(capsys.readouterr().out)
    sc = load_scenario(path)
    stack = sc.build(Session(), ANALYSIS_KINDS)
    dyn = stack.dynamics
    ref = make_references(dyn, sc.world.start, np.asarray(sc.simulation["reference_params"], dtype=float))
    res = reach(
        ref,
        dyn,
        stack.sensor,
        stack.estimator,
        stack.controller,
        stack.set_type,
        sc.m,
        P0=stack.estimator.P0,
        linearization=sc.linearization,
    )
    steps = data["steps"]
    assert [s["k"] for s in steps] == list(range(ref.n_steps + 1))
    dirs = np.random.default_rng(0).normal(size=(16, 2))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    want = np.stack([res.position.support(d, sc.m) for d in dirs], axis=-1)  # (T, 16)
    pos = list(dyn.position_dims)
    for s in steps:
        c, G, S = np.array(s["center"]), np.array(s["generators"]), np.array(s["covariance"])
        assert c.shape == (2,) and G.shape[0] == 2 and S.shape == (2, 2)
        x_ref = np.array(s["reference"])[pos]
        F = np.array(s["ellipsoids"]).reshape(-1, 2, 2)  # bounded ellipsoids (covariance: the Gaussian part only)
        h = _support(c, G.reshape(2, -1), S, s["radius"], dirs, F)
        assert np.all(h >= dirs @ x_ref - 1e-12), f"step {s['k']}: the set misses its reference position"
        np.testing.assert_allclose(h, want[s["k"]], rtol=1e-9, atol=1e-12, err_msg=f"step {s['k']}")
        if not _claim(name, "keeps_covariance"):
            assert not np.any(S), f"step {s['k']}: a {name} set has no Gaussian part"
        if not _claim(name, "keeps_generators"):
            assert G.size == 0, f"step {s['k']}: a {name} set has no generators"
    assert max(len(s["generators"][0]) for s in steps) >= 1 or not _claim(name, "keeps_generators")


@pytest.mark.parametrize("name", SET_TYPES)
def test_validate_verdict_is_the_documented_claim(name, tmp_path, capsys):
    """``sound_for_bounded`` types pass, the others fail, under the worst-case ``corners`` bias at b x 3.

    Statistics (300 rollouts, 26 steps, state and position sets, alpha = 1e-3 Bonferroni over the 52 tests):
    a sound type fails with probability <= 1e-3 (seed fixed, so deterministically here); the test rejects a
    set whose coverage is <= 0.95 at some step with probability >= 0.99 (the critical count is 292 of 300),
    and the ``gaussian`` type covers ~0.82 there. A 1-point shortfall is beyond this test's power:
    test_reach_is_sound_on_a_random_nonlinear_system below has that power."""
    path = scenario_file(tmp_path, name, bias_factor=3.0)
    rc = run(["validate", "--scenario", path, "--rollouts", "300", "--bias", "corners", "--json"])
    data = _strict_json(capsys.readouterr().out)
    sound = _claim(name, "sound_for_bounded")
    assert data["set_type"] == name and data["bias_model"] == "corners" and data["rollouts"] == 300
    assert data["passed"] is sound, (
        f"{name} declares sound_for_bounded = {sound}, but validation "
        f"{'failed' if sound else 'passed'} (min coverage {data['min_coverage']:.4f}, nominal {data['nominal']:.4f})"
    )
    if not sound:
        assert data["min_coverage"] < 0.95
    assert rc == (0 if data["passed"] else 1)  # a failed validation exits 1


@pytest.mark.parametrize("name", SET_TYPES)
def test_simulate(name, tmp_path):
    out = tmp_path / "sim"
    assert run(["simulate", "--scenario", scenario_file(tmp_path, name), "--rollouts", "5", "--out", str(out)]) == 0
    data = _strict_json((out / "simulate.json").read_text())
    assert data["rollouts"] == 5 and 0 <= data["collisions"] <= 5
    assert (out / "simulate.png").read_bytes()[:8] == PNG


@pytest.mark.parametrize("name", SET_TYPES)
def test_run(name, tmp_path):
    out = tmp_path / "run"
    path = scenario_file(tmp_path, name)
    assert run(["run", "--scenario", path, "--rollouts", "5", "--candidates", "10", "--out", str(out)]) == 0
    summary = _strict_json((out / "summary.json").read_text())
    plan = _strict_json((out / "plan.json").read_text())
    assert (out / "run.png").read_bytes()[:8] == PNG
    safe = summary["safeguarded"]
    assert safe["safe_fraction"] == 1.0 and safe["faults"] == [], safe
    # the safeguarded plan re-verifies: its whole executed reference (segments + final fail-safe tail) from P0
    sc = load_scenario(path)
    stack = sc.build(Session())
    dyn = stack.dynamics
    p = plan["plans"]["safeguarded"]
    x = np.array(p["x_ref"], dtype=float).reshape(-1, dyn.n_x)
    u = np.array(p["u_ref"], dtype=float).reshape(-1, dyn.n_u)
    np.testing.assert_allclose(x[0], sc.world.start)
    assert abs(x[-1, 3]) < 1e-9  # at rest
    ref = Reference(x, u, p["dt"], p["tail_start"])
    res = reach(
        ref,
        dyn,
        stack.sensor,
        stack.estimator,
        stack.controller,
        stack.set_type,
        sc.m,
        P0=stack.estimator.P0,
        linearization=sc.linearization,
    )
    assert bool(is_reach_safe(res, stack.collision_checker, sc.world.obstacles, sc.m, footprint=sc.world.footprint))


@pytest.mark.parametrize("name", SET_TYPES)
def test_campaign(name, tmp_path):
    out = tmp_path / "campaign"
    args = [
        "campaign",
        "--scenario",
        scenario_file(tmp_path, name),
        "--factors",
        "1",
        "--envs",
        "1",
        "--rollouts",
        "3",
        "--candidates",
        "5",
        "--workers",
        "1",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert run(args) == 0
    data = _strict_json((out / "campaign.json").read_text())
    (row,) = data["scenarios"]
    assert row["safeguarded"]["collisions"] == 0 and row["safeguarded"]["faults"] == 0
    assert row["safeguarded"]["rollouts"] == 3 and row["direct"]["rollouts"] == 3
    assert (out / "campaign.csv").read_text().strip() and (out / "fig4a.png").read_bytes()[:8] == PNG


@pytest.mark.parametrize("name", SET_TYPES)
def test_reach_is_sound_on_a_random_nonlinear_system(name):
    """Monte Carlo coverage >= p of every step's state and position set, on a random mildly nonlinear closed
    loop (Gaussian linearization-error model; reach's generic loop, as validation keeps the state sets) under
    the worst-case ``corners`` bias for types that claim soundness for bounded bias (``sound_for_bounded``),
    and without bias for the others (what a Gaussian-only set type does claim).

    Statistics: 2000 rollouts, 16 steps x 2 sets, alpha = 1e-3 Bonferroni: false alarm <= 1e-3; power to detect
    a 1-point coverage shortfall (0.9873 instead of 0.9973) at one step: 0.95 (critical count 1982)."""
    bias = ("corners",) if _claim(name, "sound_for_bounded") else ("none",)
    rng = np.random.default_rng(7)
    stack = linear_stack(random_closed_loop(rng, nonlinearity=0.05, bias_scale=0.1), set_type=name)
    dyn = stack["dynamics"]
    ref = make_references(dyn, rng.normal(size=dyn.n_x), rng.uniform(-0.5, 0.5, size=dyn.n_u))
    check_reach_soundness(
        ref,
        *stacks_parts(stack),
        3.0,
        stack["estimator"].P0,
        bias_models=bias,
        n_rollouts=2000,
        seed=7,
        linearization="gaussian",
    )


@pytest.mark.parametrize("name", SET_TYPES)
@pytest.mark.parametrize("linearization", ["gaussian", "zonotope", "off"])
def test_a_diverging_candidate_leaves_its_batch_alone(name, linearization):
    """Sets that overflow (a bounded zonotope on a long nonlinear run: worst-case noise and the quadratic
    remainder bound feed each other) become non-finite in their own candidate only: no exception, no
    floating-point warning, and the other candidates' sets are exactly what they are alone."""
    stack = load_scenario().with_component("set_type", name).build(SESSION, ANALYSIS_KINDS)
    dyn, P0, m = stack.dynamics, stack.estimator.P0, 3.0
    parts = (dyn, stack.sensor, stack.estimator, stack.controller, stack.set_type)
    refs = make_references(dyn, np.broadcast_to(np.array([-6.0, 0.0, 0.0, 0.2]), (2, 4)), np.array([[0.2, 0.5]] * 2))
    s0 = initial_start(stack.set_type, P0, m, dyn.n_x).joint
    G = np.zeros((2, 2 * dyn.n_x, 1))
    G[1, 0, 0] = 1e120  # candidate 1 starts absurdly wide: its remainder bounds overflow
    start = ReachStart(
        stack.set_type.wrap(np.zeros((2, 2 * dyn.n_x)), G, np.broadcast_to(s0.covariance, (2, 8, 8)), m=m), P0
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        both = reach(refs, *parts, m, start=start, linearization=linearization)
    alone = reach(refs[0], *parts, m, start=ReachStart(start.joint[0], P0), linearization=linearization)
    for d in np.random.default_rng(0).normal(size=(4, 2)):
        np.testing.assert_array_equal(both.position.support(d, m)[0], alone.position.support(d, m))
    wide = both.position[1]
    assert np.all(np.isfinite(alone.position.support(np.array([1.0, 0.0]), m)))
    assert not np.all(np.isfinite(wide.support(np.array([1.0, 0.0]), m))) or linearization == "off"
    # the pictures (safeguard run) draw the finite sets and leave the others out, quietly
    from safeguard_core.output.plotting import boundary_points, draw_sets, new_figure

    _, (ax,) = new_figure(1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        drawable = int(np.isfinite(boundary_points(both.position, m)).all(axis=(-2, -1)).sum())
        draw_sets(ax, both.position, m)
    assert len(ax.collections[0].get_paths()) == drawable >= refs.n_steps + 1


def test_check_set_type_runs_every_check_in_order_and_stops_at_the_first_failure(monkeypatch):
    from safeguard_core.testing import sets as kit

    ran = []

    def fake(set_type, examples, seed=0):
        assert (set_type, examples, seed) == ("the type", 4, 0)

        def fail():
            ran.append("b")
            raise AssertionError("b failed")

        return iter([("a", lambda: ran.append("a")), ("b", fail), ("c", lambda: ran.append("c"))])

    monkeypatch.setattr(kit, "set_type_checks", fake)
    with pytest.raises(AssertionError, match="b failed"):
        kit.check_set_type("the type", 4)
    assert ran == ["a", "b"]
    monkeypatch.setattr(
        kit, "set_type_checks", lambda set_type, examples, seed: iter([("a", lambda: ran.append("ok"))])
    )
    kit.check_set_type("the type")
    assert ran == ["a", "b", "ok"]
