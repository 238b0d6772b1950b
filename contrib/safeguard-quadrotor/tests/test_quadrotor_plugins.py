"""The distribution's entry points (read from its pyproject.toml) register the sensor and the task under their
names, and the named ``quadrotor`` scenario builds with them: what a user gets after ``pip install``.

The entry points are installed into a temporary ``*.dist-info`` (the same ``importlib.metadata`` discovery a
``pip install`` gives), so the test does not depend on how this environment installed the distribution."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


@pytest.fixture
def installed(tmp_path, monkeypatch):
    meta = tomllib.loads(PYPROJECT.read_text())
    project = meta["project"]
    eps = project["entry-points"]["safeguard"]
    info = tmp_path / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n")
    (info / "entry_points.txt").write_text("[safeguard]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items()))
    (info / "RECORD").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))
    return eps


def test_entry_points_register_the_sensor_and_the_task(installed):
    from safeguard_core.contract.registry import Session

    from safeguard_quadrotor.sensor import GnssImuSensor
    from safeguard_quadrotor.task import QuadrotorForestTask

    assert installed["gnss-imu"] == "safeguard_quadrotor.sensor"
    assert installed["quadrotor-forest"] == "safeguard_quadrotor.task"
    session = Session()
    sensor, task = session.get("sensor", "gnss-imu"), session.get("task", "quadrotor-forest")
    assert sensor.factory is GnssImuSensor and task.factory is QuadrotorForestTask
    assert sensor.distribution == task.distribution == "safeguard-quadrotor"
    assert sensor.uncertainty() == {"sensor_noise": ("R",), "bias_bound": ("bias_bound", "bias_regions[].bias_bound")}
    assert set(task.defaults()) >= {"columns", "boxes", "min_gap", "nearest", "band_x", "column_half_width"}


def test_the_quadrotor_scenario_builds_with_them(installed):
    """The named scenario (its dynamics, the reference estimator/controller/sets/checker, this sensor and task):
    the sensor measures the dynamics' coordinates, the task's worlds pass the framework's checks."""
    from safeguard_core.contract.registry import Session
    from safeguard_core.experiments.env import sample_worlds
    from safeguard_core.scenarios.files import load_scenario

    session = Session()
    named = session.get_scenario("quadrotor")
    sc = load_scenario(named.source)
    kinds = ("dynamics", "sensor", "estimator", "controller", "set_type", "collision_checker", "task")
    stack = sc.build(session, kinds=kinds)
    dyn, sen, task = stack.dynamics, stack.sensor, stack.task
    assert sen.dims == tuple(dyn.position_dims) + tuple(dyn.angle_dims)
    x = dyn.hover(np.array([1.0, 2.0, 1.5]), yaw=0.3)
    np.testing.assert_array_equal(sen.h(x), [1.0, 2.0, 1.5, 0.0, 0.0, 0.3])
    worlds = sample_worlds(task, dyn, np.random.default_rng(0), 5)
    assert task.observe_batch(worlds, np.stack([w.start for w in worlds])).shape == (5, task.observation_dim)
    # the analysis gains run on a reference of this robot with this sensor (R̂ along the reference)
    from safeguard_core.contract.kinds import Reference

    xs, us = dyn.segment(worlds[0].start, np.array([0.8, 0.2, 0.0]))
    L, P = stack.estimator.gains(Reference(xs, us, dyn.dt, dyn.segment_steps), stack.estimator.P0)
    assert L.shape == (dyn.segment_steps, 10, 6) and np.all(np.isfinite(P))
