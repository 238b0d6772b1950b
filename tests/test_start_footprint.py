"""A start whose robot footprint overlaps an obstacle is a start in collision, even with its centre outside.

``[world] footprint`` is the robot's disk radius: the collision checker inflates every obstacle by it, so a start
must be clear of the inflated obstacles too (before the first verified segment the fail-safe is to stay at the
start). Checked where a start is accepted: ``scenario.check_world`` (``safeguard scenario show``), the
``Safeguard`` constructor and ``Safeguard.plan(rng, x0=...)``. Every case is paired with a start just clear of the
inflated obstacle (accepted), so a check that refuses too much fails as well. About 2 s.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from safeguard_core import InputError, ScenarioError, Session, load_scenario
from safeguard_core.cli import run
from safeguard_core.contract.references import check_world
from safeguard_core.contract.world import Box, Disk, Polygon, World
from safeguard_core.planning.safeguard import Safeguard
from safeguard_core.scenarios.scenario import Stack

GOAL = "{ center = [5.0, 0.0], half_sizes = [1.0, 2.0] }"
FAR = '{ type = "box", center = [6.0, -4.0], half_sizes = [0.5, 0.5] }'  # obstacles[0]: far from every start

# (obstacle TOML, obstacle, start position, footprint that reaches it, footprint that does not): the centre is
# outside the obstacle every time; the gap from centre to obstacle lies strictly between the two footprints
CASES = {
    # 0.2 from the box's left face
    "box-face": (
        '{ type = "box", center = [-1.5, 0.5], half_sizes = [0.8, 0.8] }',
        Box([-1.5, 0.5], [0.8, 0.8]),
        (-2.5, 0.5),
        0.3,
        0.1,
    ),
    # 0.2 from both faces' planes at the corner (-2.3, 1.3), but 0.283 from the corner itself: a footprint of
    # 0.25 reaches neither the box nor its corner (a box inflated as a box, not as a rounded box, would refuse it)
    "box-corner": (
        '{ type = "box", center = [-1.5, 0.5], half_sizes = [0.8, 0.8] }',
        Box([-1.5, 0.5], [0.8, 0.8]),
        (-2.5, 1.5),
        0.3,
        0.25,
    ),
    # 0.2 from the disk's rim
    "disk": ('{ type = "disk", center = [0.0, 0.0], radius = 1.0 }', Disk([0.0, 0.0], 1.0), (1.2, 0.0), 0.3, 0.1),
    # 0.2 above the square's top edge y = 1
    "polygon": (
        '{ type = "polygon", vertices = [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]] }',
        Polygon([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]),
        (0.0, 1.2),
        0.3,
        0.1,
    ),
}


def _scenario_file(tmp_path, obstacle: str, start: tuple[float, float], footprint: float) -> str:
    """A rover scenario (every section but ``[world]`` from the built-in one) whose second obstacle is
    ``obstacle``."""
    p = tmp_path / "s.toml"
    p.write_text(
        "[world]\n"
        "bounds = [[-8.0, 8.0], [-5.0, 5.0]]\n"
        f"start = [{start[0]!r}, {start[1]!r}, 0.0, 0.0]\n"
        f"goal = {GOAL}\n"
        f"footprint = {footprint!r}\n"
        f"obstacles = [{FAR}, {obstacle}]\n"
    )
    return str(p)


@pytest.fixture(scope="module")
def stack():
    """The built-in rover's dynamics, sensor and estimator: what the start checks read (no planner needed)."""
    return load_scenario().build(Session(), kinds=("dynamics", "sensor", "estimator"))


def _world(case: str, footprint: float, start: tuple[float, float] | None = None) -> World:
    _, obs, xy, _, _ = CASES[case]
    xy = xy if start is None else start
    return World(
        np.array([[-8.0, 8.0], [-5.0, 5.0]]),
        np.array([xy[0], xy[1], 0.0, 0.0]),
        Box([5.0, 0.0], [1.0, 2.0]),
        (Box([6.0, -4.0], [0.5, 0.5]), obs),
        footprint,
    )


@pytest.mark.parametrize("case", sorted(CASES))
def test_scenario_show_refuses_a_start_whose_footprint_overlaps_an_obstacle(capsys, tmp_path, case):
    """``safeguard scenario show FILE``: exit code 2 and one ``error:`` line naming the start (its position) and
    the obstacle (``obstacles[1]``) when the footprint reaches it; exit code 0 with a footprint just short of it.
    The centre is outside the obstacle both times: only the footprint decides."""
    toml, obs, xy, reaches, clear = CASES[case]
    assert not bool(obs.contains(np.array(xy)))  # the premise: the centre itself is clear
    code = run(["scenario", "show", _scenario_file(tmp_path, toml, xy, reaches)])
    err = capsys.readouterr().err
    assert code == 2, f"start {list(xy)} ({case}) with footprint {reaches} was accepted"
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "[world] start" in err and "obstacles[1]" in err and str(list(xy)) in err, err
    assert run(["scenario", "show", _scenario_file(tmp_path, toml, xy, clear)]) == 0, capsys.readouterr().err


@pytest.mark.parametrize("case", sorted(CASES))
def test_check_world_inflates_obstacles_by_the_footprint(stack, case):
    """``check_world`` directly: the footprint that reaches the obstacle is refused (one line, naming
    ``obstacles[1]``), the one that does not is accepted, and so is footprint 0 (the centre is clear)."""
    _, _, _, reaches, clear = CASES[case]
    with pytest.raises(
        ScenarioError, match=r"world start: the robot's footprint .* overlaps world obstacles\[1\]"
    ) as info:
        check_world(_world(case, reaches), stack.dynamics, "world", "the rover", ScenarioError)
    assert "\n" not in str(info.value)
    check_world(_world(case, clear), stack.dynamics, "world", "the rover", ScenarioError)
    check_world(_world(case, 0.0), stack.dynamics, "world", "the rover", ScenarioError)


@pytest.mark.parametrize("case", sorted(CASES))
def test_safeguard_refuses_a_start_whose_footprint_overlaps_an_obstacle(stack, case):
    """``Safeguard(stack)`` (the scenario's world, or ``world=``) and ``Safeguard.plan(rng, x0=...)`` refuse a
    start the footprint puts in collision with ``InputError``; the constructor accepts the same world with the
    start moved clear of the inflated obstacle (the check reads the footprint, not just the centre)."""
    _, _, xy, reaches, _ = CASES[case]
    bad = _world(case, reaches)
    match = r"start: the robot's footprint \(radius .*\) at the start position .* overlaps world obstacles\[1\]"
    with pytest.raises(InputError, match=match):
        Safeguard(Stack(replace(stack.scenario, world=bad), stack.parts))
    with pytest.raises(InputError, match=match):
        Safeguard(stack, world=bad)
    # the same footprint and obstacles, the start far from them: constructed; x0 at the overlapping start: refused
    ok = _world(case, reaches, start=(-6.0, 0.0))
    sg = Safeguard(Stack(replace(stack.scenario, world=ok), stack.parts))
    with pytest.raises(InputError, match=match):
        sg.plan(np.random.default_rng(0), x0=np.array([xy[0], xy[1], 0.0, 0.0]))
