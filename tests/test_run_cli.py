"""`safeguard run`, the README's main command: files, keys, replayable plans, clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safeguard_core import Session, load_scenario
from safeguard_core.cli import run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert run(["run", "--out", str(out), "--rollouts", "30", "--candidates", "60"]) == 0
    return out


def test_run_writes_summary_plan_and_picture(run_dir):
    summary = json.loads((run_dir / "summary.json").read_text())
    for planner in ("direct", "safeguarded"):
        m = summary[planner]
        for key in (
            "safe_fraction",
            "goal_fraction",
            "segments",
            "failsafe",
            "planning_time_per_segment_s",
            "candidates_per_segment",
            "path_length",
            "outcome",
        ):
            assert key in m, (planner, key)
        assert 0.0 <= m["safe_fraction"] <= 1.0
    # the safeguarded plan's rollouts are safe on the default scenario (100 % of 30 here)
    assert summary["safeguarded"]["safe_fraction"] == 1.0
    # what planned it: the [safeguard] section (the scenario's sampler; --candidates overrides only the summary's
    # candidates_budget, the section as written is kept)
    assert summary["sampler"] == "random" and summary["candidates_budget"] == 60
    assert summary["safeguard"]["batch_size"] == 100 and summary["safeguard"]["distance"] == "parameter"
    assert (run_dir / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plan_json_replays_on_the_dynamics(run_dir):
    plan = json.loads((run_dir / "plan.json").read_text())
    dyn = load_scenario().build(Session(), ("dynamics",)).dynamics
    assert set(plan["plans"]) == {"direct", "safeguarded"}
    for p in plan["plans"].values():
        x, u = np.array(p["x_ref"]), np.array(p["u_ref"])
        assert x.shape[0] == u.shape[0] + 1 and p["dt"] == dyn.dt
        np.testing.assert_allclose(x[0], plan["start"])
        np.testing.assert_allclose(dyn.step(x[:-1], u), x[1:], atol=1e-8)
        assert abs(x[-1, 3]) < 1e-9  # every plan ends at rest (goal + braking, or the fail-safe)
    assert len(plan["obstacles"]) == 2 and plan["goal"]["half_sizes"] == [1.0, 2.0]


def test_run_bad_input_is_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor]\nplugin = 'pose'\nR = [0.01, 0.01]\n")
    assert run(["run", "--scenario", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "expected shape (3, 3)" in err


def test_a_closed_pipe_is_not_an_error_line():
    """``safeguard reach | head -1``: click ends the command on EPIPE with sys.exit(1); that is not a plugin
    calling sys.exit and prints nothing (as click's own standalone mode does)."""
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).parent / "safeguard"
    proc = subprocess.Popen([str(exe), "reach"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # before the command writes anything: its first write meets a closed pipe
    err = proc.stderr.read().decode()
    proc.wait(timeout=60)
    assert err == "" and proc.returncode in (0, 1)


def test_entry_exits_with_the_commands_exit_code(monkeypatch, capsys):
    import sys

    from safeguard_core.cli import entry

    monkeypatch.setattr(sys, "argv", ["safeguard", "plugins", "--json"])
    with pytest.raises(SystemExit) as exc:
        entry()
    assert exc.value.code == 0
    assert any(row["name"] == "dubins" for row in json.loads(capsys.readouterr().out))
    monkeypatch.setattr(sys, "argv", ["safeguard", "--no-such-option"])
    with pytest.raises(SystemExit) as exc:
        entry()
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no-such-option" in err


def test_bench_sets_refuses_a_repeat_count_below_one():
    from safeguard_core.contract.errors import InputError
    from safeguard_core.experiments.bench import bench_sets

    with pytest.raises(InputError, match="repeats"):
        bench_sets(repeats=0)
