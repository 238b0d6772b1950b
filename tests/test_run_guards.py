"""What a new user hit on the way (issue #24, item 5): each case refused with one line, before work, or handled so
that no earlier run's file contradicts the new results; and the planner alone's diverged analysis drawn as a
marked fault, never as a filled region."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np
import pytest

from safeguard_core import Session
from safeguard_core.cli import run
from safeguard_core.scenarios.files import load_scenario, resolve_scenario


def test_run_refuses_a_lock_file_that_is_a_symlink(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    target = tmp_path / "elsewhere"
    target.write_text("precious")
    (out / "journal.lock").symlink_to(target)
    assert run(["run", "--out", str(out), "--rollouts", "2"]) == 2
    err = capsys.readouterr().err
    assert "is a symbolic link; refusing to follow it" in err and err.count("\n") == 1
    assert target.read_text() == "precious"
    assert sorted(p.name for p in out.iterdir()) == ["journal.lock"]


def test_run_holds_the_campaign_lock(tmp_path, capsys):
    """While a campaign (or another run) holds --out's lock, run refuses at once; a finished run leaves no lock."""
    import fcntl

    out = tmp_path / "out"
    out.mkdir()
    fd = os.open(out / "journal.lock", os.O_RDWR | os.O_CREAT)
    os.write(fd, b"4242\n")
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        assert run(["run", "--out", str(out), "--rollouts", "2", "--set", "scenario.max_segments=1"]) == 2
        assert "in use by another run or campaign (pid 4242)" in capsys.readouterr().err
    finally:
        os.close(fd)
    (out / "journal.lock").unlink()
    assert run(["run", "--out", str(out), "--rollouts", "2", "--set", "scenario.max_segments=1"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["plan.json", "run.png", "summary.json"]


def test_an_interrupted_picture_leaves_no_stale_run_png(tmp_path, monkeypatch):
    """Ctrl-C while run.png is drawn: the new summary.json and plan.json are complete, and no earlier run's run.png
    sits beside them (it was removed with the commit of the new results)."""
    from safeguard_core.experiments import run as demo

    out = tmp_path / "out"
    out.mkdir()
    (out / "run.png").write_bytes(b"an earlier run's picture")

    def interrupted(result, stack):
        raise KeyboardInterrupt

    monkeypatch.setattr(demo, "run_png", interrupted)
    assert run(["run", "--out", str(out), "--rollouts", "2", "--set", "scenario.max_segments=1"]) == 130
    assert sorted(p.name for p in out.iterdir()) == ["plan.json", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["rollouts"] == 2


def test_load_scenario_takes_registered_names():
    assert load_scenario("quadrotor").name == load_scenario("quadrotor").name == "quadrotor-forest"
    from safeguard_core.contract.errors import ScenarioError

    with pytest.raises(ScenarioError, match="no scenario has that name; registered: .*quadrotor"):
        load_scenario("quadrotr")


def test_a_directory_named_like_a_scenario_does_not_hide_it(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "quadrotor").mkdir()
    assert run(["scenario", "show", "--scenario", "quadrotor"]) == 0
    assert 'name = "quadrotor-forest"' in capsys.readouterr().out
    (tmp_path / "mine").mkdir()  # not a registered name: the directory is what was meant
    assert run(["scenario", "show", "--scenario", "mine"]) == 2
    assert "expected a scenario file, got a directory" in capsys.readouterr().err


def test_switching_the_sampler_drops_the_old_samplers_options():
    sc = resolve_scenario(None, ["safeguard.sampler=cem", "safeguard.sampler_options={elite_fraction=0.3}"], Session())
    assert sc.safeguard["sampler_options"] == {"elite_fraction": 0.3}
    back = resolve_scenario(sc, ["safeguard.sampler=random"])
    assert back.safeguard["sampler"] == "random" and back.safeguard["sampler_options"] == {}
    same = resolve_scenario(sc, ["safeguard.sampler=cem"])  # the same sampler keeps its options
    assert same.safeguard["sampler_options"] == {"elite_fraction": 0.3}


def test_check_chunks_shrink_for_long_candidates():
    """A check of long candidates (segment_steps = 5000) works in chunks whose estimated memory fits CHECK_MEMORY,
    instead of 2048 candidates of ~40 MB each (killed by the machine before)."""
    from safeguard_core.planning.safeguard import CHECK_CHUNK, CHECK_MEMORY, Safeguard, reach_bytes

    stack = load_scenario().build(Session())
    guard = Safeguard(stack)
    assert guard.check_chunk(25) == CHECK_CHUNK
    # by hand, per step of one rover candidate: its position set (2 x 128 generators + centre + 2 x 2 covariance),
    # two 8 x 8 loop matrices, 4 x (3·4 + 2·2 + 2·3) for the gains, Jacobians and covariances, 8 x 3 for L: 502
    # doubles, 16 bytes each with the factor 2 for temporaries, over 5011 states: 40.2 MB; 1 GiB holds 26 of them
    each = 16 * 5011 * (2 * (128 + 1 + 2) + 2 * 64 + 4 * (12 + 4 + 6) + 8 * 3)
    assert reach_bytes(5010, 4, 2, 3, 2, 128) == each == 40_248_352
    assert guard.check_chunk(5010) == CHECK_MEMORY // each == 26


def test_reach_bytes_bounds_the_measured_peak():
    """The estimate must not be below what one check really allocates (tracemalloc of a 200-candidate check)."""
    import tracemalloc

    from safeguard_core.analysis.reach import initial_start
    from safeguard_core.contract.references import make_references
    from safeguard_core.planning.safeguard import Safeguard, reach_bytes

    stack = load_scenario().build(Session())
    guard = Safeguard(stack)
    guard.warm_up()
    dyn = stack.dynamics
    params = np.random.default_rng(0).uniform(dyn.param_low, dyn.param_high, (200, 2))
    x0 = np.asarray(stack.scenario.world.start, float)
    refs = make_references(dyn, np.broadcast_to(x0, (200, 4)), params)
    start = initial_start(stack.set_type, guard.P0, stack.scenario.m, 4)
    tracemalloc.start()
    guard.check(refs, start, 0)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    estimate = 200 * reach_bytes(refs.n_steps, 4, 2, 3, 2, int(stack.set_type.order * 8))
    assert peak <= estimate, (peak, estimate)


def test_diverged_baseline_sets_are_a_marked_fault(monkeypatch):
    """The planner alone's analysis, blown up to 1e48 m (as on a third party's car): no filled region larger than the
    world is drawn; a red cross and the note 'analysis diverged' mark it."""
    from matplotlib.collections import PolyCollection

    from safeguard_core.experiments.episode import run_episode
    from safeguard_core.experiments.run import run_figure
    from safeguard_core.planning.safeguard import SafeguardConfig

    stack = load_scenario().build(Session())
    stack = replace(stack, scenario=replace(stack.scenario, max_segments=2))
    result = run_episode(
        stack, stack.scenario.world, np.random.default_rng(0), 3, config=SafeguardConfig(max_candidates=5)
    )
    import safeguard_core.analysis.reach as reach_module

    original = reach_module.reach

    def blown_up(*a, **kw):
        res = original(*a, **kw)
        c, G, S = res.position.parts()
        grow = np.ones(c.shape[:-1])
        grow[..., 10:] = 1e48  # diverged from step 10 on
        return replace(res, position=res.position.like(c, G * grow[..., None, None], S * grow[..., None, None] ** 2))

    monkeypatch.setattr(reach_module, "reach", blown_up)
    fig = run_figure(result, stack)
    direct_ax = fig.axes[0]
    texts = [t.get_text() for t in direct_ax.texts]
    assert any("analysis diverged from step 10" in t for t in texts), texts
    bounds = np.asarray(stack.scenario.world.bounds)
    for coll in direct_ax.collections:
        if isinstance(coll, PolyCollection):
            for path in coll.get_paths():
                extent = np.ptp(path.vertices, axis=0)
                assert np.all(extent < 10 * (bounds[:, 1] - bounds[:, 0]))


def test_bench_reach_reports_divergence_in_one_line(capsys):
    """A heading noise that makes the chained Table I run diverge: reach's divergence message, exit 1 (a result
    failed), not a set type's complaint about NaN input."""
    code = run(["bench", "reach", "--set", "dynamics.Q=[1e-4,1e-4,0.5,1e-4]", "--repeats", "1", "--batch", "10"])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1
    assert "the reach sets diverged to NaN or infinity at segment" in err


def test_a_beacon_on_the_path_is_named_when_nothing_is_verified(tmp_path, capsys):
    """A range-bearing beacon 1 m ahead of the start: the safeguard fails safe at its second segment with no fault;
    the sensor's note names the beacon (the real cause), in summary.json and on the console. Without it, the
    default rover-beacons world gets no note."""
    out = tmp_path / "o"
    args = ["run", "--scenario", "rover-beacons", "--rollouts", "2", "--set", "scenario.max_segments=3"]
    near = ["--set", "sensor.beacons=[[-5.0,0.0],[0.0,3.0],[3.0,-3.0]]"]
    assert run([*args, *near, "--out", str(out)]) == 0
    console = capsys.readouterr().out
    sg = json.loads((out / "summary.json").read_text())["safeguarded"]
    assert sg["outcome"] == "fail-safe" and sg["faults"] == []
    assert len(sg["notes"]) == 1 and "beacon 0 at [-5.0, 0.0]" in sg["notes"][0]
    assert "note: beacons: the reference passes" in console


def test_beacon_notes_only_near_a_beacon():
    stack = resolve_scenario("rover-beacons", ["sensor.beacons=[[0.0,0.0],[5.0,5.0]]"], Session()).build(Session())
    xs = np.zeros((3, 4))
    xs[:, 0] = [-3.0, -0.9, 2.0]
    notes = stack.sensor.reference_notes(xs)
    assert len(notes) == 1 and "0.9 m from beacon 0" in notes[0] and "(step 1)" in notes[0]
    xs[1, 0] = -1.1
    assert stack.sensor.reference_notes(xs) == []
