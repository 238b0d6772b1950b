"""Scenario files: the built-in default, defaults filled in, and every rejected input as one clear line."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from safeguard_core import ScenarioError, Session, load_scenario
from safeguard_core.cli import run
from safeguard_core.scenarios.scenario import scenario_from_dict


def show(capsys, *args: str) -> tuple[int, str, str]:
    code = run(["scenario", "show", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def write(tmp_path: Path, text: str, name: str = "s.toml") -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_builtin_scenario_matches_design_numbers():
    s = load_scenario()
    assert s.m == 3.0 and s.max_segments == 20
    assert s.plugin("dynamics") == "dubins" and s.plugin("planner") == "ppo"
    assert s.params("sensor")["bias_bound"] == [0.1, 0.1, 0.0]
    np.testing.assert_allclose(s.world.goal.center, [5, 0])
    np.testing.assert_allclose(s.world.goal.half_sizes, [1, 2])
    assert len(s.world.obstacles) == 2


def test_builtin_scenario_builds_every_kind():
    stack = load_scenario().build(Session())
    assert set(stack.parts) == {
        "dynamics",
        "sensor",
        "estimator",
        "controller",
        "set_type",
        "collision_checker",
        "task",
        "planner",
        "sampler",
    }
    assert type(stack.sampler).__name__ == "RandomSampler"  # [safeguard] sampler = "random", the default


def test_show_fills_in_plugin_defaults(capsys, tmp_path):
    f = write(tmp_path, '[set_type]\nplugin = "probzonotope"\n')
    code, out, err = show(capsys, f, "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["set_type"]["plugin"] == "probzonotope"
    defaults = Session().get("set_type", "probzonotope").defaults()
    assert defaults, "probzonotope should declare defaulted parameters"
    for key, value in defaults.items():
        assert key in data["set_type"]
    # sections left out come from the built-in scenario
    assert data["sensor"]["bias_bound"] == [0.1, 0.1, 0.0]


def test_show_prints_toml_by_default(capsys):
    code, out, _ = show(capsys)
    assert code == 0
    assert "[dynamics]" in out and 'plugin = "dubins"' in out


# Every rejection: (file text, a fragment the one-line message must contain).
BAD = {
    "not toml": ("this is = = not toml", "not a valid TOML file"),
    "unknown section": ("[dynamicz]\nplugin = 'dubins'\n", "unknown section(s) 'dynamicz'; expected: scenario"),
    "unknown plugin": ("[dynamics]\nplugin = 'dubbins'\n", "unknown dynamics 'dubbins'; installed: dubins"),
    "missing plugin key": ("[sensor]\nR = [0.01, 0.01, 0.001]\n", "[sensor]: expected key 'plugin'"),
    "typo in component": ("[sensor]\nplugin = 'pose'\nbias_bund = [0.1, 0.1, 0]\n", "unknown key(s) 'bias_bund'"),
    "typo in world": ("[world]\nobstacle = []\n", "[world]: unknown key(s) 'obstacle'"),
    "typo in meta": ("[scenario]\nseeed = 3\n", "[scenario]: unknown key(s) 'seeed'"),
    "wrong shape R": ("[sensor]\nplugin = 'pose'\nR = [[0.01, 0], [0, 0.01]]\n", "expected shape (3, 3)"),
    "wrong shape Q": ("[dynamics]\nplugin = 'dubins'\nQ = [1e-4, 1e-4]\n", "expected shape (4, 4)"),
    "non-symmetric": ("[controller]\nplugin = 'lqr'\nQ = [[1,0.5,0,0],[0,1,0,0],[0,0,5,0],[0,0,0,50]]\n", "symmetric"),
    "non-PSD": ("[dynamics]\nplugin = 'dubins'\nQ = [1e-4, -1e-4, 5e-4, 1e-4]\n", "positive semi-definite"),
    "negative bias": ("[sensor]\nplugin = 'pose'\nbias_bound = [0.1, -0.1, 0.0]\n", "non-negative"),
    "nan": ("[sensor]\nplugin = 'pose'\nR = [0.01, nan, 0.001]\n", "finite"),
    "inf in world": ("[world]\nstart = [-6.0, inf, 0.0, 0.0]\n", "finite"),
    "bad obstacle type": ("[world]\nobstacles = [{type = 'blob', center = [0, 0]}]\n", "expected type one of box"),
    "negative m": ("[scenario]\nm = -1.0\n", "[scenario] m: expected a number in (0, 8], got -1.0"),
    "bad bias model": ("[simulation]\nbias_model = 'worst'\n", "bias_model: expected one of constant"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_rejected_scenarios_give_one_line_and_exit_2(case, capsys, tmp_path):
    text, fragment = BAD[case]
    code, out, err = show(capsys, write(tmp_path, text))
    assert code == 2, (code, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ")
    assert fragment in lines[0], lines[0]
    assert "Traceback" not in err


def test_missing_file_is_a_clear_error(capsys, tmp_path):
    code, _, err = show(capsys, str(tmp_path / "nope.toml"))
    assert code == 2 and "no such file" in err


def test_binary_file_is_rejected(capsys, tmp_path):
    p = tmp_path / "b.toml"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    code, _, err = show(capsys, str(p))
    assert code == 2 and "not a valid TOML file" in err


def test_console_script_prints_no_traceback(tmp_path):
    exe = shutil.which("safeguard", path=str(Path(sys.executable).parent))
    assert exe is not None, "console script 'safeguard' not installed next to the interpreter"
    f = write(tmp_path, "[sensor]\nplugin = 'pose'\nbias_bound = [0.1, -0.1, 0.0]\n")
    proc = subprocess.run([exe, "scenario", "show", f], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1
    assert "non-negative" in proc.stderr


def test_version_flag(capsys):
    from safeguard_core import __version__

    code = run(["--version"])
    assert code == 0 and __version__ in capsys.readouterr().out


def test_scenario_from_dict_rejects_non_table_section():
    with pytest.raises(ScenarioError, match=r"\[world\] must be a table"):
        scenario_from_dict({"world": 3})


def test_with_params_leaves_original_untouched():
    s = load_scenario()
    t = s.with_params("sensor", bias_bound=[0.3, 0.3, 0.0])
    assert s.params("sensor")["bias_bound"] == [0.1, 0.1, 0.0]
    assert t.params("sensor")["bias_bound"] == [0.3, 0.3, 0.0]


def test_a_checker_that_cannot_check_the_robots_dimension_is_refused_at_build():
    """The exact checker takes 2-D and 3-D position sets; a robot with 1 or 4 position dimensions would only
    ever fault at every segment (every plan fails safe): one line when the stack is built instead."""
    from safeguard_core import ScenarioError, Session, load_scenario
    from safeguard_core.contract.kinds import CollisionChecker

    class FlatChecker(CollisionChecker):
        position_dimensions = (3,)

        def disjoint(self, *a, **kw):
            raise AssertionError("never called")

    class OnlyThis:
        from safeguard_core import hookimpl

        @hookimpl
        def safeguard_register_collision_checkers(self, register):
            register("flat", FlatChecker)

    sc = load_scenario().with_component("collision_checker", "flat")
    with pytest.raises(ScenarioError, match="checks 3-D position sets, but dynamics 'dubins' has 2"):
        sc.build(Session(plugins=[OnlyThis()]))
    load_scenario().build(Session())  # the exact checker declares (2, 3): the rover builds
