"""Bad input gets one line and exit 2: every row of ``docs/errors.md`` runs through the CLI.

The table in ``docs/errors.md`` is the source of truth (the test parses it, so the doc cannot drift). Each
row holds a command, an optional scenario file ``S``, an optional setup (environment switches, files,
plugin distributions) and the exact message. Every row is run in-process through
``safeguard_core.cli.run`` (a few also through the ``safeguard`` console script) in a fresh directory,
and must give exit code 2, exactly one line on stderr that is the table's message, nothing on stdout, no
traceback, and leave every file under that directory as it was (nothing half-written in ``--out``).

After changing a message, rewrite the Message column from what the CLI prints and review the diff::

    python -m tests.test_errors --update
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from safeguard_core import InputError, ScenarioError, Session, load_scenario
from safeguard_core.cli import emit_json, run
from safeguard_core.scenarios.scenario import scenario_from_dict
from tests.plugin_dists import install_dist

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "errors.md"
TOY = Path(__file__).parent / "toy_plugin"

# Rows that also run through a real subprocess of the console script (covers cli.entry and sys.exit).
SUBPROCESS = {
    "option-unknown",
    "env-threads-zero",
    "sensor-R-string",
    "plugin-broken",
    "out-is-a-file",
    "validate-rollouts-memory",
}

# Plugin modules the setup can install as their own distributions (besides tests/toy_plugin/*.py).
PLUGIN_SOURCES = {
    "safeguard_exit_plugin": '''
        """A plugin that calls sys.exit at import (it made `safeguard plugins` exit 0 with no output)."""
        import sys

        sys.exit(0)
    ''',
    "safeguard_badhook_plugin": '''
        """A plugin whose registration hook raises."""
        from safeguard_core import hookimpl


        @hookimpl
        def safeguard_register_sensors(register):
            raise ValueError("no sensors today")
    ''',
    "safeguard_invalid_plugin": '''
        """A plugin whose hook implementation takes an argument the hook does not have."""
        from safeguard_core import hookimpl


        @hookimpl
        def safeguard_register_sensors(register, colour):
            pass
    ''',
    "safeguard_crash_plugin": '''
        """A sensor whose constructor crashes (not with an InputError)."""
        from safeguard_core import hookimpl
        from safeguard_reference.sensor import PoseSensor


        class CrashSensor(PoseSensor):
            def __init__(self, gain=1.0):
                super().__init__()
                self.scale = 1.0 / (gain - 1.0)


        @hookimpl
        def safeguard_register_sensors(register):
            register("crash", CrashSensor)
    ''',
    "safeguard_quiet_plugin": '''
        """Components that declare no uncertainty: the (Q, R, b) sweep has nothing of theirs to scale.

        ``quiet`` dynamics and ``quietpose`` sensor declare nothing; ``loud`` declares a quantity the sweep
        does not know."""
        from safeguard_core import hookimpl
        from safeguard_reference.dynamics import Dubins
        from safeguard_reference.sensor import PoseSensor


        class Quiet(Dubins):
            uncertainty = {}

            def __init__(self, dt=0.2):
                super().__init__(dt=dt)


        class QuietPose(PoseSensor):
            uncertainty = None


        class Loud(Dubins):
            uncertainty = {"process_noise": "Q"}


        @hookimpl
        def safeguard_register_dynamics(register):
            register("quiet", Quiet)
            register("loud", Loud)


        @hookimpl
        def safeguard_register_sensors(register):
            register("quietpose", QuietPose)
    ''',
    "safeguard_flat_plugin": '''
        """A rover whose heading is not declared an angle: the ``beacons`` sensor needs (x, y, θ) with θ an angle."""
        from safeguard_core import hookimpl
        from safeguard_reference.dynamics import Dubins


        class Flat(Dubins):
            angle_dims = ()


        @hookimpl
        def safeguard_register_dynamics(register):
            register("flat", Flat)
    ''',
    "safeguard_scenarios_plugin": '''
        """Named scenarios: one clashing with the reference ``rover``."""
        from safeguard_core import hookimpl


        @hookimpl
        def safeguard_register_scenarios(register):
            register("rover", __file__)
    ''',
    "safeguard_badscen_plugin": '''
        """Named scenarios that cannot be used: a missing file, a loader returning junk, one that crashes."""
        from safeguard_core import hookimpl


        def crash():
            raise RuntimeError("no scenario today")


        @hookimpl
        def safeguard_register_scenarios(register):
            register("nofile", "/nonexistent/scenario.toml")
            register("junk", lambda: "this is = = not toml")
            register("crash", crash)
    ''',
}
PLUGIN_DISTS = {  # module -> (distribution, entry-point name)
    "safeguard_exit_plugin": ("safeguard-exit-plugin", "exits"),
    "safeguard_quiet_plugin": ("safeguard-quiet-plugin", "quiet"),
    "safeguard_flat_plugin": ("safeguard-flat-plugin", "flat"),
    "safeguard_scenarios_plugin": ("safeguard-scenarios-plugin", "scenarios"),
    "safeguard_badscen_plugin": ("safeguard-badscen-plugin", "badscen"),
    "safeguard_toy_plugin": ("safeguard-toy-plugin", "toy"),
    "safeguard_broken_plugin": ("safeguard-broken-plugin", "broken"),
    "safeguard_clash_plugin": ("safeguard-clash-plugin", "clash"),
    "safeguard_badhook_plugin": ("safeguard-badhook-plugin", "badhook"),
    "safeguard_invalid_plugin": ("safeguard-invalid-plugin", "invalid"),
    "safeguard_crash_plugin": ("safeguard-crash-plugin", "crash"),
}


# -- the table ------------------------------------------------------------------------------------------------
@dataclass
class Row:
    id: str
    section: str
    argv: list[str]
    scenario: str | None
    setup: list[str] = field(default_factory=list)
    message: str = ""
    line: int = 0


def _cells(line: str) -> list[str]:
    parts = re.split(r"(?<!\\)\|", line.strip())
    return [p.strip().replace("\\|", "|") for p in parts[1:-1]]


def _code(cell: str) -> list[str]:
    """The `code` items of a cell, one per `<br>`-separated line (empty cell or an em dash: none)."""
    out = []
    for part in cell.split("<br>"):
        part = part.strip()
        if part in ("", "—", "-"):
            continue
        if not (part.startswith("`") and part.endswith("`")):
            raise ValueError(f"expected `code` in a table cell, got {part!r}")
        out.append(part[1:-1].strip())
    return out


def _expand(toml: str) -> str:
    """``[x] * N`` (not TOML) stands for a list of N copies of x: long lists stay readable in the doc."""
    return re.sub(r"\[([^\[\]]+)\] \* (\d+)", lambda m: "[" + ", ".join([m.group(1)] * int(m.group(2))) + "]", toml)


def parse_rows(text: str) -> list[Row]:
    rows: list[Row] = []
    section, header = "", None
    for i, line in enumerate(text.splitlines(), 1):
        if line.startswith("## "):
            section, header = line[3:].strip(), None
            continue
        if not line.startswith("|"):
            header = None
            continue
        cells = _cells(line)
        if header is None:
            header = [c.lower() for c in cells]
            continue
        if set("".join(cells)) <= set("-: "):
            continue
        if header[:5] != ["id", "command", "scenario file s", "setup", "message"]:
            continue
        rid, cmd, scen, setup, msg = cells[:5]
        (command,) = _code(cmd)
        argv = shlex.split(command)
        assert argv[0] == "safeguard", (i, command)
        (message,) = _code(msg)
        toml = _code(scen)
        rows.append(
            Row(rid.strip("` "), section, argv[1:], "\n".join(toml) + "\n" if toml else None, _code(setup), message, i)
        )
    return rows


ROWS = parse_rows(DOC.read_text(encoding="utf-8"))


# -- setting up a row -----------------------------------------------------------------------------------------
def _install_plugin(site: Path, module: str) -> None:
    dist, entry = PLUGIN_DISTS[module]
    source = textwrap.dedent(PLUGIN_SOURCES[module]).lstrip() if module in PLUGIN_SOURCES else None
    install_dist(site, dist, entry, module, source=source)


def prepare(row: Row, work: Path) -> tuple[dict[str, str], Path | None]:
    """Create the row's files under ``work``; return its environment switches and plugin site (if any)."""
    work.mkdir(parents=True, exist_ok=True)
    env: dict[str, str] = {}
    site = None
    if row.scenario is not None:
        (work / "S").write_text(_expand(row.scenario), encoding="utf-8")
    for item in row.setup:
        m = re.fullmatch(r"([A-Z_]+)=(.*)", item)
        if m:
            env[m.group(1)] = m.group(2)
            continue
        m = re.fullmatch(r"plugin (\w+)", item)
        if m:
            site = work / "site"
            _install_plugin(site, m.group(1))
            continue
        m = re.fullmatch(r"(\S+) is (a file|a directory|binary|empty|text)", item)
        if not m:
            raise ValueError(f"row {row.id}: unknown setup {item!r}")
        path, what = work / m.group(1), m.group(2)
        path.parent.mkdir(parents=True, exist_ok=True)
        if what == "a directory":
            path.mkdir()
        elif what == "binary":
            path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
        elif what == "empty":
            path.write_bytes(b"")
        else:
            path.write_text("not what was asked for\n")
    return env, site


def snapshot(root: Path) -> dict[str, str]:
    """Every path under ``root`` with a hash of its contents (directories as ``dir``)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if "__pycache__" in p.parts:
            continue
        out[str(p.relative_to(root))] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@contextlib.contextmanager
def _memory_cap(extra: int = 4 * 2**30):
    """Cap this process's address space at its current size + ``extra`` while a row runs: a row whose check is
    missing fails with a MemoryError instead of letting a (possibly overcommitted) allocation eat the machine."""
    try:
        import resource

        with open("/proc/self/statm") as fh:
            current = int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        cap = current + extra if hard == resource.RLIM_INFINITY else min(hard, current + extra)
        resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    except (ImportError, OSError, ValueError):  # not Linux: run without the cap
        yield
        return
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def run_in_process(row: Row, work: Path, monkeypatch, capsys) -> tuple[int, str, str, dict, dict]:
    """Set the row up under ``work``, run it through ``cli.run``; ``(code, stdout, stderr, files before, after)``."""
    env, site = prepare(row, work)
    before = snapshot(work)
    for k in ("SAFEGUARD_THREADS", "SAFEGUARD_PLUGINS", "SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    if site is not None:
        monkeypatch.syspath_prepend(str(site))
    monkeypatch.chdir(work)
    capsys.readouterr()
    with _memory_cap():
        code = run(list(row.argv))
    out = capsys.readouterr()
    return code, out.out, out.err, before, snapshot(work)


def _check(row: Row, code: int, out: str, err: str) -> None:
    assert "Traceback" not in err and "Traceback" not in out, err
    lines = err.splitlines()
    assert len(lines) == 1, f"row {row.id}: expected one line on stderr, got {len(lines)}:\n{err}"
    assert lines[0].startswith("error: "), lines[0]
    assert lines[0] == row.message, (
        f"row {row.id} (docs/errors.md line {row.line}):\n got: {lines[0]}\nwant: {row.message}"
    )
    assert code == 2, f"row {row.id}: exit code {code}"
    assert out == "", f"row {row.id}: printed on stdout before failing:\n{out}"


def _param(row: Row):
    return pytest.param(row, id=row.id)


# -- the table's own checks -----------------------------------------------------------------------------------
def test_table_has_at_least_40_rows_in_every_category():
    assert len(ROWS) >= 40
    ids = [r.id for r in ROWS]
    assert len(set(ids)) == len(ids), "row ids must be unique"
    sections = {r.section for r in ROWS}
    for want in ("Scenario keys", "CLI options", "Files", "Environment switches", "Plugins"):
        assert want in sections, f"docs/errors.md has no rows under '## {want}'"
    assert SUBPROCESS <= set(ids)


@pytest.mark.parametrize("row", [_param(r) for r in ROWS])
def test_row_gives_its_one_line_and_exit_2(row, tmp_path, monkeypatch, capsys):
    code, out, err, before, after = run_in_process(row, tmp_path / "w", monkeypatch, capsys)
    _check(row, code, out, err)
    assert after == before, f"row {row.id}: files changed under its directory (half-written output?)"


def _console_script() -> str:
    exe = shutil.which("safeguard", path=str(Path(sys.executable).parent))
    assert exe is not None, "console script 'safeguard' not installed next to the interpreter"
    return exe


@pytest.mark.parametrize("row", [_param(r) for r in ROWS if r.id in SUBPROCESS])
def test_row_through_the_console_script(row, tmp_path):
    work = tmp_path / "w"
    env, site = prepare(row, work)
    before = snapshot(work)
    full = {
        k: v
        for k, v in os.environ.items()
        if k not in ("SAFEGUARD_THREADS", "SAFEGUARD_PLUGINS", "SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD")
    }
    full.update(env)
    if site is not None:
        full["PYTHONPATH"] = os.pathsep.join([str(site)] + ([full["PYTHONPATH"]] if full.get("PYTHONPATH") else []))
    proc = subprocess.run(
        [_console_script(), *row.argv], cwd=work, env=full, capture_output=True, text=True, timeout=300
    )
    _check(row, proc.returncode, proc.stdout, proc.stderr)
    assert snapshot(work) == before


# -- the classes behind the rows ------------------------------------------------------------------------------
def test_a_2m_entry_list_is_rejected_by_its_shape_before_any_allocation():
    """``np.diag`` of a 2,000,000-entry list would allocate 29 TiB; the length is checked first."""
    from safeguard_reference.sensor import PoseSensor

    long = [0.01] * 2_000_000
    with pytest.raises(InputError, match=r"R: expected shape \(3, 3\) or its diagonal \(3,\), got shape \(2000000,\)"):
        PoseSensor(R=long)
    with pytest.raises(InputError, match=r"\[sensor\] pose: R: expected shape \(3, 3\)"):
        scenario_from_dict({"sensor": {"plugin": "pose", "R": long}}).build(Session())
    from safeguard_core.contract.checks import as_covariance

    with pytest.raises(InputError, match="expected at most 10000 diagonal entries, got 2000000"):
        as_covariance("S", long)  # no prescribed size: still no 2M x 2M matrix


def test_a_scenario_nested_too_deeply_is_one_line(tmp_path):
    s = tmp_path / "deep.toml"
    s.write_text("[sensor]\nplugin = 'pose'\nR = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ScenarioError, match="nested too deeply"):
        load_scenario(s)


@pytest.mark.parametrize(
    "value, fragment",
    [
        ("3", "expected numbers, got '3'"),
        (True, "expected numbers, got True"),
        ([1.0, "x"], "expected numbers, got 'x' in [1.0, 'x']"),
        ([[1.0, 2.0], [3.0]], "expected rows of equal length"),
        ([[1.0, 2.0], 3.0], "got a number where a list belongs"),
        ([1.0, [2.0]], "got a list where a number belongs"),
        ([None, 1.0], "expected numbers, got None"),
        ({"a": 1.0}, "expected numbers, got {'a': 1.0}"),
        ([1e300], "expected numbers of magnitude at most 1e+150, got 1e+300"),
        (10**400, "an integer too large for a float"),
        ([float("nan")], "expected finite numbers"),
        (np.array([True, False]), "expected numbers, got an array of bool values"),
        (np.array(["1.0"]), "expected numbers, got an array of <U3 values"),
    ],
)
def test_as_array_rejects_junk_without_coercing(value, fragment):
    from safeguard_core.contract.checks import as_array

    with pytest.raises(InputError) as info:
        as_array("v", value)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_as_array_still_takes_numbers_of_every_kind():
    from safeguard_core.contract.checks import as_array, as_covariance, as_positive_scalar, as_vector

    assert as_array("v", [[1, 2.5], (3, np.float32(4))]).tolist() == [[1, 2.5], [3, 4]]
    assert as_positive_scalar("m", np.int64(3)) == 3.0
    assert as_vector("b", 0.5, 3).tolist() == [0.5, 0.5, 0.5]
    assert as_covariance("R", [1, 2, 3], 3).tolist() == np.diag([1.0, 2.0, 3.0]).tolist()


def test_a_goal_that_only_overlaps_an_obstacle_is_legal():
    world = {"goal": {"center": [-1.5, 1.5], "half_sizes": [0.5, 0.5]}}  # half of it inside obstacle 0
    sc = scenario_from_dict({"world": world})
    np.testing.assert_allclose(sc.world.goal.center, [-1.5, 1.5])


def test_sweep_scales_the_plugin_defaults_when_the_file_does_not_write_them():
    sc = scenario_from_dict({"dynamics": {"plugin": "dubins"}, "sensor": {"plugin": "pose"}})
    assert "Q" not in sc.params("dynamics") and "R" not in sc.params("sensor")
    session = Session()
    seen = set()
    for q in (1, 2, 3):
        for r in (1, 2, 3):
            for b in (1, 2, 3):
                stack = sc.scaled_uncertainty(q, r, b, session).build(session, ("dynamics", "sensor"))
                np.testing.assert_allclose(np.diag(stack.dynamics.Q), q * np.array([1e-4, 1e-4, 5e-4, 1e-4]))
                np.testing.assert_allclose(np.diag(stack.sensor.R), r * np.array([0.01, 0.01, 0.001]))
                np.testing.assert_allclose(stack.sensor.bias_bound_default, b * np.array([0.1, 0.1, 0.0]))
                seen.add(
                    (
                        tuple(np.diag(stack.dynamics.Q)),
                        tuple(np.diag(stack.sensor.R)),
                        tuple(stack.sensor.bias_bound_default),
                    )
                )
    assert len(seen) == 27


def test_sweep_refuses_a_component_without_the_parameter(tmp_path, monkeypatch):
    _install_plugin(tmp_path / "site", "safeguard_quiet_plugin")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    session = Session()
    sc = scenario_from_dict({"dynamics": {"plugin": "quiet"}})
    assert sc.scaled_uncertainty(1, 2, 3, session).params("sensor")["R"] == [0.02, 0.02, 0.002]
    with pytest.raises(
        ScenarioError,
        match=r"cannot scale motion_noise by 2 .*declare only sensor_noise "
        r"\(sensor 'pose' R\), bias_bound \(sensor 'pose' bias_bound\)",
    ):
        sc.scaled_uncertainty(2, 1, 1, session)
    mute = scenario_from_dict({"dynamics": {"plugin": "quiet"}, "sensor": {"plugin": "quietpose"}})
    assert mute.scaled_uncertainty(1, 1, 1, session).components == mute.components  # nothing asked, nothing scaled
    with pytest.raises(
        ScenarioError, match="nothing to scale in scenario .*none of its components declares its uncertainty"
    ):
        mute.scaled_uncertainty(1, 1, 3, session)


def test_json_output_is_strict(capsys):
    emit_json({"a": float("nan"), "b": [np.float64("inf"), 1.5], "c": np.array([-np.inf])})
    out = capsys.readouterr().out
    assert json.loads(out) == {"a": None, "b": [None, 1.5], "c": [None]}
    assert "NaN" not in out and "Infinity" not in out


def test_m_is_accepted_up_to_the_documented_bound(tmp_path):
    s = tmp_path / "m.toml"
    s.write_text("[scenario]\nm = 8.0\n")
    assert load_scenario(s).m == 8.0
    s.write_text("[scenario]\nm = 8.01\n")
    with pytest.raises(ScenarioError, match=r"expected a number in \(0, 8\]"):
        load_scenario(s)


# -- validate's exit codes through the real CLI ---------------------------------------------------------------
# Under worst-case ("corners") bias the gaussian set type is unsound (it ignores the bias bound); with the bias
# bound tripled its coverage is ~0.80 against the claimed 0.9973, so 200 rollouts fail it with certainty.
UNSOUND = '[sensor]\nplugin = "pose"\nbias_bound = [0.3, 0.3, 0.0]\n'
FAILING = ["validate", "--scenario", "S", "--set-type", "gaussian", "--bias", "corners", "--rollouts", "200"]


def test_validate_exit_codes_in_process(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "S").write_text(UNSOUND)
    assert run(FAILING) == 1
    out = capsys.readouterr()
    assert "FAILED: 0/1 validations" in out.out and out.err == ""
    assert run(["validate", "--scenario", "S", "--bias", "corners", "--rollouts", "200"]) == 0  # probzonotope: sound
    assert "passed: 1/1 validations" in capsys.readouterr().out
    assert run(["validate", "--rollouts", "5"]) == 2
    assert capsys.readouterr().err.startswith("error: Invalid value for '--rollouts'")


def test_validate_failure_exits_1_through_the_console_script(tmp_path):
    (tmp_path / "S").write_text(UNSOUND)
    proc = subprocess.run(
        [_console_script(), *FAILING, "--json"], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 1, proc.stderr
    assert json.loads(proc.stdout)["passed"] is False
    assert proc.stderr == ""


# -- keeping the doc in sync ----------------------------------------------------------------------------------
def _update() -> None:  # pragma: no cover - a maintenance tool
    """Rewrite the Message column of docs/errors.md with what the CLI prints now (review the diff!)."""
    import contextlib
    import io
    import tempfile

    from _pytest.monkeypatch import MonkeyPatch

    class _Capsys:
        def __init__(self):
            self.err, self.out = io.StringIO(), io.StringIO()

        def readouterr(self):
            from types import SimpleNamespace

            res = SimpleNamespace(out=self.out.getvalue(), err=self.err.getvalue())
            self.err.seek(0), self.err.truncate(), self.out.seek(0), self.out.truncate()
            return res

    lines = DOC.read_text(encoding="utf-8").splitlines()
    for row in ROWS:
        cap = _Capsys()
        with (
            tempfile.TemporaryDirectory() as tmp,
            MonkeyPatch.context() as mp,
            contextlib.redirect_stderr(cap.err),
            contextlib.redirect_stdout(cap.out),
        ):
            code, out, err, before, after = run_in_process(row, Path(tmp) / "w", mp, cap)
        got = err.strip().splitlines()
        msg = got[0] if len(got) == 1 else "?? " + " / ".join(got)
        flag = "" if code == 2 and not out and before == after else f"   <-- exit {code}, stdout {out[:40]!r}"
        print(f"{row.id:32s} {msg}{flag}")
        parts = re.split(r"(?<!\\)\|", lines[row.line - 1])
        parts[-2] = " `" + msg.replace("|", "\\|") + "` "
        lines[row.line - 1] = "|".join(parts)
    DOC.write_text("\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__" and "--update" in sys.argv:  # pragma: no cover
    _update()
