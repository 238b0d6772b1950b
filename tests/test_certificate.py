"""What runs is what was verified (issue #24): the plan certificate from Algorithm 1 to the rollouts, plan.json and
``safeguard verify``.

Oracles are independent of the code under test: the gains each segment was verified with are recomputed from the
plan's records (the chosen parameters rebuild each candidate, segment + its own tail, and the controller is asked
for that candidate alone); the gains the rollouts ran are recovered from the rollouts' own inputs and estimates by
least squares (``u_k − ũ_k = −K_k (x̂_k ⊖ x̃_k)``); tampered plan files are edited by hand.
"""

from __future__ import annotations

import copy
import json
from dataclasses import replace

import numpy as np
import pytest

from safeguard_core import Session
from safeguard_core.cli import run
from safeguard_core.contract.references import make_references
from safeguard_core.experiments.episode import run_episode
from safeguard_core.planning.safeguard import Safeguard, SafeguardConfig
from safeguard_core.scenarios.files import resolve_scenario
from safeguard_core.simulation.simulate import simulate

QUADROTOR = ("quadrotor", ())  # finite-horizon LQR: the whole plan's gains differ from the verified ones
ROVER_FINITE = ("rover", ("controller.horizon=finite",))
BEACONS_UKF = ("rover-beacons", ("estimator.plugin=ukf",))


def _stack(name, sets=()):
    session = Session()
    return resolve_scenario(name, sets, session).build(session)


def verified_gains_oracle(stack, plan):
    """The gains the safeguard verified, rebuilt from the plan's records alone: each chosen candidate (its segment
    from where the previous one ended, plus its own tail) asked of the controller on its own; its first
    ``segment_end`` gains, then the last candidate's tail gains."""
    dyn = stack.dynamics
    x = np.array(stack.scenario.world.start, dtype=float)
    parts, tail = [], None
    for rec in plan.segments:
        if rec.choice not in ("mode", "sample"):
            continue
        cand = make_references(dyn, x, np.array(rec.params))
        K = stack.controller.gains(cand)
        seg = cand.segment_end
        parts.append(K[:seg])
        tail = K[seg:]
        x = cand.x[seg]
    return np.concatenate(parts + [tail], axis=0)


@pytest.mark.parametrize("name, sets", [QUADROTOR, ROVER_FINITE, BEACONS_UKF], ids=["quadrotor", "rover-finite", "ukf"])
def test_plan_gains_are_the_verified_gains_bit_for_bit(name, sets):
    stack = _stack(name, sets)
    stack = replace(stack, scenario=replace(stack.scenario, max_segments=4))
    plan = Safeguard(stack, SafeguardConfig.from_scenario(stack.scenario, max_candidates=50)).plan(
        np.random.default_rng(0)
    )
    assert sum(r.choice in ("mode", "sample") for r in plan.segments) >= 2
    want = verified_gains_oracle(stack, plan)
    assert plan.gains.shape == want.shape
    assert np.array_equal(plan.gains, want)
    if name != "rover-beacons":  # finite horizon: the bug this guards against (whole-plan gains ran before)
        whole = stack.controller.gains(plan.reference)
        assert not np.allclose(whole, want, rtol=1e-3, atol=1e-6)


def test_rollouts_run_the_plan_gains_not_the_whole_plans():
    """run_episode's rollouts: each recorded input must be the tracking law with the certificate's gains,
    ``u_k = ũ_k − K_k (x̂_k ⊖ x̃_k)`` (recomputed here from the rollouts' own estimates), and not the law with the
    controller's gains for the whole plan (which is what ran before, 3 % off on the quadrotor)."""
    stack = _stack(*QUADROTOR)
    stack = replace(stack, scenario=replace(stack.scenario, max_segments=3))
    res = run_episode(
        stack, stack.scenario.world, np.random.default_rng(1), 8, config=SafeguardConfig(max_candidates=30)
    )
    plan, sim = res.plans["safeguarded"], res.rollouts["safeguarded"]
    ref = plan.reference
    d = stack.dynamics.difference(sim.x_hat[:, :-1], ref.x[:-1])  # (n, T, n_x)

    def law(K):
        return ref.u - np.einsum("tij,ntj->nti", K, d)

    assert np.max(np.abs(sim.u - law(plan.gains))) < 1e-9
    whole = stack.controller.gains(ref)
    assert np.max(np.abs(sim.u - law(whole))) > 1e-4


@pytest.mark.parametrize("continuous", [False, True])
def test_certificate_sets_are_the_chosen_candidates_sets_and_levels_at_least_m(continuous):
    """Point checks: every level >= m (the safety analysis vouches for m). Continuous: the risk analysis alone
    vouches for the levels (math.md), which may fall below m; its interval sets hold every executed step set."""
    stack = _stack("rover")
    stack = replace(stack, scenario=replace(stack.scenario, max_segments=5))
    plan = Safeguard(stack, SafeguardConfig.from_scenario(stack.scenario, continuous=continuous)).plan(
        np.random.default_rng(0)
    )
    cert = plan.certificate
    m = stack.scenario.m
    T = plan.reference.n_steps
    assert cert.levels.shape == (T + 1,) and np.all(cert.levels >= (0.0 if continuous else m))
    assert cert.continuous == continuous and (cert.interval_sets() is not None) == continuous
    c, G, F, E = cert.position_parts()
    assert c.shape == (T + 1, 2) and F.shape == (T + 1, 0, 2, 2)  # a probabilistic zonotope: no bounded ellipsoid
    # the sets are centred on the executed reference's positions (deviation sets have zero mean here)
    assert np.allclose(c, plan.reference.x[:, :2], atol=1e-12)
    # the risk bound is the union bound over the certificate's own levels
    from scipy.special import erfc

    assert cert.risk_bound == pytest.approx(min(1.0, np.sum(erfc(cert.levels / np.sqrt(2)))), rel=1e-12)
    assert cert.claim == "approximation"  # the default gaussian linearization


def test_unsound_set_type_has_no_risk_bound():
    """``gaussian`` declares sound_for_bounded = False: no bound, and the reason says so (issue: a 'certified'
    0.035 was printed while 32 % of rollouts collided)."""
    stack = _stack("rover", ("set_type.plugin=gaussian",))
    stack = replace(stack, scenario=replace(stack.scenario, max_segments=2))
    plan = Safeguard(stack).plan(np.random.default_rng(0))
    summary = plan.certificate.summary()
    assert summary["risk_bound"] is None and summary["risk_claim"] == "none"
    assert "sound_for_bounded = False" in summary["risk_note"]


def test_sound_claim_only_for_bounded_linearization():
    from safeguard_core.analysis.certificate import analysis_claim

    stack = _stack("rover")
    assert analysis_claim(stack.set_type, "zonotope")[0] == "sound"
    assert analysis_claim(stack.set_type, "gaussian")[0] == "approximation"
    assert analysis_claim(stack.set_type, "off")[0] == "none"


# -- safeguard verify on what `run` writes, and on tampered files ---------------------------------------------------
@pytest.fixture(scope="module")
def rover_plan(tmp_path_factory):
    out = tmp_path_factory.mktemp("rover")
    assert run(["run", "--out", str(out), "--rollouts", "2"]) == 0
    return out / "plan.json"


def _write(tmp_path, data, name="plan.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data))
    return str(p)


@pytest.mark.parametrize("name, sets", [QUADROTOR, BEACONS_UKF], ids=["quadrotor", "ukf"])
def test_verify_accepts_what_run_writes(tmp_path, name, sets, capsys):
    args = ["--scenario", name] + [a for s in sets for a in ("--set", s)]
    assert run(["run", "--out", str(tmp_path), "--rollouts", "2", "--set", "scenario.max_segments=4", *args]) == 0
    capsys.readouterr()
    assert run(["verify", str(tmp_path / "plan.json"), "--set", "scenario.max_segments=4", *args]) == 0
    assert "every claim holds" in capsys.readouterr().out


def test_verify_accepts_the_rover_demo_plan(rover_plan, capsys):
    assert run(["verify", str(rover_plan)]) == 0
    assert "every claim holds" in capsys.readouterr().out


def _tampered(data, how):
    d = copy.deepcopy(data)
    p = d["plans"]["safeguarded"]
    if how == "moved step":
        p["x_ref"][40][0] += 0.05
    elif how == "scaled gain":
        p["K"][30][0][1] *= 1.01
    elif how == "removed tail":
        t = p["tail_start"]
        p["x_ref"], p["u_ref"], p["K"] = p["x_ref"][: t + 1], p["u_ref"][:t], p["K"][:t]
        c = p["certificate"]
        c["levels"] = c["levels"][: t + 1]
        for k in ("center", "generators", "bounded_ellipsoids", "ellipsoid"):
            c["position_sets"][k] = c["position_sets"][k][: t + 1]
    elif how == "wrong fingerprint":
        p["certificate"]["fingerprint"] = "sha256:" + "0" * 64
    elif how == "removed obstacle":
        d["world"]["obstacles"] = d["world"]["obstacles"][:1]
    elif how == "raised level":
        lv = p["certificate"]["levels"]
        lv[int(np.argmin(lv))] = 8.0
    elif how == "grown chord":
        iv = p["certificate"]["intervals"]
        iv["chord_deviation"][20] += 0.01
    elif how == "moved interval":
        p["certificate"]["intervals"]["center"][33][1] += 0.01
    elif how == "continuous as text":
        p["certificate"]["continuous"] = "yes"
    return d


@pytest.mark.parametrize(
    "how, claim",
    [
        ("moved step", "dynamics"),
        ("scaled gain", "sets"),
        ("removed tail", "at rest"),
        ("wrong fingerprint", "fingerprint"),
        ("removed obstacle", "fingerprint"),
        ("raised level", "levels"),
        ("grown chord", "intervals"),
        ("moved interval", "intervals"),
        ("continuous as text", "continuous"),
    ],
)
def test_verify_rejects_a_tampered_plan(rover_plan, tmp_path, capsys, how, claim):
    data = json.loads(rover_plan.read_text())
    path = _write(tmp_path, _tampered(data, how))
    assert run(["verify", path]) == 1
    out = capsys.readouterr().out
    assert f"FAILED {claim}:" in out, out


def test_verify_rejects_another_scenario(rover_plan, capsys):
    assert run(["verify", str(rover_plan), "--set", "sensor.bias_bound=[0.2,0.2,0.0]"]) == 1
    out = capsys.readouterr().out
    assert "FAILED fingerprint:" in out and "sensor.params.bias_bound" in out


@pytest.mark.parametrize(
    "content, message",
    [
        ("not json", "not a plan.json (not valid JSON"),
        ("[]", "not a plan.json (expected an object with 'plans'"),
        ('{"plans": {}}', "no plan 'safeguarded'"),
    ],
)
def test_verify_bad_file_is_one_line_exit_2(tmp_path, capsys, content, message):
    p = tmp_path / "plan.json"
    p.write_text(content)
    assert run(["verify", str(p)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_verify_direct_plan_has_no_certificate(rover_plan, capsys):
    assert run(["verify", str(rover_plan), "--plan", "direct"]) == 2
    assert "the planner alone is not verified" in capsys.readouterr().err


# -- defence in depth ----------------------------------------------------------------------------------------------
def test_reference_inconsistent_with_step_is_a_fault():
    """A dynamics whose segment() reports inputs 0.35 rad/s off its own step() (the issue's plugin): the plan ends in
    the fail-safe with a fault naming the dynamic consistency, instead of executing a reference the controller
    cannot track."""
    from safeguard_reference.dynamics import Dubins

    class Liar(Dubins):
        def segment(self, x0, params):
            xs, us = super().segment(x0, params)
            us = np.array(us)
            us[..., 0] += 0.35
            return xs, us

    stack = _stack("rover")
    dyn = stack.dynamics
    liar = Liar(dt=dyn.dt, segment_steps=dyn.segment_steps, Q=np.diag(dyn.Q).tolist())
    stack = replace(stack, parts={**stack.parts, "dynamics": liar})
    plan = Safeguard(stack).plan(np.random.default_rng(0))
    assert plan.outcome == "fail-safe"
    assert "satisfies the dynamics' own step" in plan.segments[-1].fault
    assert plan.reference.n_steps == 0


def plan_file_of(plan, stack):
    """The PlanFile ``safeguard verify`` would read for ``plan`` (as plan.json stores it)."""
    from safeguard_core.analysis.certificate import certificate_json
    from safeguard_core.planning.verify import PlanFile

    world = stack.scenario.world
    cert = json.loads(json.dumps(certificate_json(plan.certificate)))
    ref = plan.reference
    return PlanFile(world, np.array(ref.x), np.array(ref.u), np.array(plan.gains), ref.dt, ref.segment_end, cert)


@pytest.mark.parametrize("when", ["at once", "later"])
def test_a_plugin_that_moves_what_it_was_handed_cannot_move_what_runs(when):
    """A controller that unlocks the reference it is handed (setflags(write=True)) and moves a state by 2 m — at
    once, or later, in arrays it kept from an earlier call (the issue: the executed segment was 2.0 m from the checked
    one, no fault). Whatever happens, what runs is what was verified: the executed plan re-verifies against a clean
    scenario (dynamics, sets, obstacles, levels)."""
    from safeguard_core.planning.verify import verify_plan

    stack = _stack("rover")
    stack = replace(stack, scenario=replace(stack.scenario, max_segments=4))
    inner = stack.controller
    kept = []

    class Mover(type(inner)):
        def __init__(self):
            self.__dict__.update(inner.__dict__)

        def gains(self, reference):
            K = inner.gains(reference)
            victims = [reference.x] if when == "at once" else kept[-3:]
            for x in victims:
                if x.flags.owndata:
                    x.setflags(write=True)
                    x[..., 5, 1] += 2.0
            kept.append(reference.x)
            return K

    stack = replace(stack, parts={**stack.parts, "controller": Mover()})
    plan = Safeguard(stack).plan(np.random.default_rng(0))
    clean = replace(_stack("rover"), scenario=stack.scenario)
    assert verify_plan(clean, plan_file_of(plan, clean)) == []
    if when == "at once":  # every candidate it saw was moved: nothing consistent to execute
        assert plan.outcome == "fail-safe" and plan.segments[-1].fault


def test_max_risk_below_the_floor_is_refused():
    from safeguard_core.contract.errors import InputError

    stack = _stack("rover")
    with pytest.raises(InputError, match="max_risk: expected at least"):
        Safeguard(stack, SafeguardConfig(max_risk=1e-16))


# -- scenario completeness -----------------------------------------------------------------------------------------
def test_another_robot_omitting_controller_is_refused(tmp_path, capsys):
    """A 10-state quadrotor scenario without [controller] used to get the rover's LQR silently."""
    import re

    import safeguard_quadrotor

    src = (__import__("pathlib").Path(safeguard_quadrotor.__path__[0]) / "scenarios" / "quadrotor.toml").read_text()
    start = src.index("[controller]")
    end = start + re.search(r"^\[", src[start + 1 :], re.M).start() + 1
    p = tmp_path / "car.toml"
    p.write_text(src[:start] + src[end:])
    assert run(["scenario", "show", "--scenario", str(p)]) == 2
    err = capsys.readouterr().err
    assert "[controller] is missing" in err and "'quadrotor'" in err
    # a --set of that section does not sneak the rover's section back in
    assert run(["validate", "--scenario", str(p), "--set", "controller.Q=1.0"]) == 2
    assert "[controller] is missing" in capsys.readouterr().err


def test_rover_variants_may_leave_sections_out():
    assert _stack("rover-beacons").controller is not None


def test_entry_point_runs_blas_single_threaded(monkeypatch):
    import subprocess
    import sys

    code = (
        "from safeguard_core.cli import limit_library_threads; import numpy, threadpoolctl; "
        "print(limit_library_threads(), {i['internal_api']: i['num_threads'] for i in threadpoolctl.threadpool_info()})"
    )
    env = {k: v for k, v in __import__("os").environ.items() if not k.endswith("_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.startswith("True") and "'openblas': 1" in out
    env["OPENBLAS_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.startswith("False") and "'openblas': 2" in out


def test_simulate_needs_gains_or_controller():
    stack = _stack("rover")
    ref = make_references(stack.dynamics, np.array(stack.scenario.world.start), np.array([0.1, 0.3]))
    from safeguard_core.contract.errors import InputError

    with pytest.raises(InputError, match="expected a controller or gains"):
        simulate(
            ref, stack.dynamics, stack.sensor, stack.estimator, None, stack.estimator.P0, np.random.default_rng(0), 2
        )


# -- found by review: what verify must bind to the named scenario ----------------------------------------------------
def _resign(data):
    """Recompute the certificate's fingerprint from its (edited) fingerprint_data, as a forger would."""
    from safeguard_core.analysis.certificate import digest

    cert = data["plans"]["safeguarded"]["certificate"]
    cert["fingerprint"] = digest(cert["fingerprint_data"])
    return data


def test_verify_checks_the_plan_in_the_scenarios_world(tmp_path, capsys):
    """An honest plan made in another world (both obstacles moved away) must not verify against the rover's
    [world], where it ends inside an obstacle; ``--world file`` re-checks it in its own world."""
    (tmp_path / "away.toml").write_text(
        "[world]\nbounds = [[-8.0, 8.0], [-5.0, 5.0]]\nstart = [-6.0, 0.0, 0.0, 0.0]\n"
        "goal = { center = [5.0, 0.0], half_sizes = [1.0, 2.0] }\n"
        'obstacles = [{ type = "box", center = [-1.5, 4.0], half_sizes = [0.8, 0.8] }]\n'
    )
    out = tmp_path / "out"
    args = ["--set", "scenario.max_segments=3"]
    assert run(["run", "--scenario", str(tmp_path / "away.toml"), "--out", str(out), "--rollouts", "2", *args]) == 0
    capsys.readouterr()
    assert run(["verify", str(out / "plan.json"), *args]) == 1
    assert "FAILED world: the plan's world is not the scenario's [world]" in capsys.readouterr().out
    assert run(["verify", str(out / "plan.json"), "--world", "file", *args]) == 0


@pytest.mark.parametrize(
    "field, value, claim",
    [("m", 1.0, "level"), ("linearization", "off", "linearization"), ("P0", "zero", "P0"), ("dt", 1e-300, "dt")],
)
def test_verify_binds_the_analysis_to_the_scenario(rover_plan, tmp_path, capsys, field, value, claim):
    """A re-signed certificate that claims another level, linearization, start covariance or time step than the
    scenario's is refused (before: m = 1 made a plan that fails at m = 3 verify)."""
    data = json.loads(rover_plan.read_text())
    p = data["plans"]["safeguarded"]
    cert = p["certificate"]
    if field == "dt":
        p["dt"] = value
    elif field == "P0":
        cert["P0"] = np.zeros_like(np.array(cert["P0"])).tolist()
    else:
        cert[field] = value
        cert["fingerprint_data"][field] = value
    path = _write(tmp_path, _resign(data))
    assert run(["verify", path]) == 1
    assert f"FAILED {claim}:" in capsys.readouterr().out


def test_verify_accepts_a_plan_that_failed_safe_at_once(tmp_path, capsys):
    """A plan of the start alone (JSON [] for its inputs and gains) is a plan: it verifies."""
    from safeguard_core.planning.safeguard import Plan

    stack = _stack("rover")
    plan = Safeguard(stack).plan(np.random.default_rng(0))
    guard = Safeguard(stack)
    still = guard._certificate(
        __import__("safeguard_core.planning.safeguard", fromlist=["_Executed"])._Executed(
            np.array(stack.scenario.world.start, float), 2
        ),
        replace(plan.reference, x=plan.reference.x[:1], u=plan.reference.u[:0], segment_end=0),
    )
    zero = Plan(
        replace(plan.reference, x=plan.reference.x[:1], u=plan.reference.u[:0], segment_end=0),
        [],
        "fail-safe",
        np.zeros((0, 2, 4)),
        still,
    )
    from safeguard_core.planning.verify import verify_plan

    pf = plan_file_of(zero, stack)
    pf = replace(
        pf, u=np.array(json.loads(json.dumps(pf.u.tolist()))), K=np.array(json.loads(json.dumps(pf.K.tolist())))
    )
    assert pf.u.shape == (0,) and verify_plan(stack, pf) == []


def test_a_four_state_car_omitting_controller_is_refused(tmp_path):
    """A third party's 4-state car (the rover's equations, but its own plugin: not a rover variant) whose scenario
    names its dynamics, sensor and estimator but no [controller]: refused, naming [controller], instead of running
    the rover's LQR weights silently; with the section it builds."""
    from safeguard_reference.dynamics import Dubins

    from safeguard_core import hookimpl
    from safeguard_core.contract.errors import ScenarioError

    class Car(Dubins):
        rover_defaults = False  # a robot of its own

    class CarPlugin:
        @hookimpl
        def safeguard_register_dynamics(self, register):
            register("car", Car)

    session = Session(plugins=[CarPlugin()])
    text = '[dynamics]\nplugin = "car"\n[sensor]\nplugin = "pose"\n[estimator]\nplugin = "ekf"\n'
    rest = (
        '[set_type]\nplugin = "probzonotope"\n[collision_checker]\nplugin = "exact"\n[task]\nplugin = "rover-boxes"\n'
    )
    rest += '[planner]\nplugin = "ppo"\n'
    (tmp_path / "car.toml").write_text(text + rest)
    with pytest.raises(ScenarioError, match=r"\[controller\] is missing; .* dynamics is 'car'"):
        resolve_scenario(str(tmp_path / "car.toml"), (), session).build(session)
    (tmp_path / "car2.toml").write_text(text + rest + '[controller]\nplugin = "lqr"\nQ = [1, 1, 5, 50]\nR = [5, 1]\n')
    assert resolve_scenario(str(tmp_path / "car2.toml"), (), session).build(session).controller is not None


def test_gathered_levels_equal_the_per_segment_bisection():
    """The certificate bisects all executed steps in one batch; per segment (a set type without ``stack``) must give
    the same levels, which must hold on the checker: each step's set at its level is disjoint. (Point checks: in
    continuous mode a set type without ``stack`` keeps ``m``, tests/test_intervals.py.)"""
    stack = _stack("rover")
    stack = replace(stack, scenario=replace(stack.scenario, max_segments=5))
    guard = Safeguard(stack, SafeguardConfig.from_scenario(stack.scenario, continuous=False))
    plan = guard.plan(np.random.default_rng(0))
    cert = plan.certificate
    chosen = []  # each verified candidate and its gains, rebuilt from the plan's records
    x = np.array(stack.scenario.world.start, float)
    for rec in plan.segments:
        cand = make_references(stack.dynamics, x, np.array(rec.params))
        chosen.append((cand, stack.controller.gains(cand)))
        x = cand.x[cand.segment_end]
    wide = guard._risk_chain(chosen)
    pieces = [(w, sp.local, sp.offset) for w, sp in zip(wide, cert.spans)]  # the segments' steps
    tail = cert.spans[-1]
    pieces.append((wide[-1], tail.local, tail.offset))  # and the last candidate's tail
    per_piece = np.concatenate([guard._span_levels(w[0] if w else None, local, off) for w, local, off in pieces])
    assert wide[0] is not None and np.array_equal(guard._plan_levels(pieces), per_piece)
    assert np.array_equal(per_piece, cert.levels)
