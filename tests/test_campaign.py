"""Issue 7 item 3: ``safeguard campaign`` (the paper's Fig. 4) — outputs, resume, parameter checks, Ray backend."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safeguard_core.cli import run as cli_run
from safeguard_core.contract.errors import InputError, SafeguardError
from safeguard_core.experiments import campaign as C

# A small campaign run in this process (workers=1): 1 scenario x 3 environments.
SMALL = dict(factors="2", envs=3, rollouts=10, seed=0, candidates=50)
REAL_WORK_UNIT = C._work_unit
PLANNER_KEYS = {
    "safe_fraction",
    "goal_fraction",
    "failsafe_fraction",
    "path_length",
    "planning_time_per_segment_s",
    "candidates_per_segment",
}


def comparable(data: dict) -> list:
    """campaign.json scenarios without wall-clock fields."""
    out = []
    for s in data["scenarios"]:
        s = json.loads(json.dumps(s))
        for name in C.PLANNERS:
            s[name].pop("planning_time_per_segment_s")
        out.append(s)
    return out


def journal_units(out: Path) -> list[dict]:
    lines = (out / C.JOURNAL).read_text().splitlines()
    assert "header" in json.loads(lines[0])
    return [json.loads(x) for x in lines[1:]]


class Killed(BaseException):
    """Stands in for the process dying mid-campaign (a BaseException, like KeyboardInterrupt: a unit's
    ordinary exception becomes one SafeguardError line, a kill does not)."""


class Counting:
    """Wraps the work function; counts calls and raises after ``fail_after`` calls (a simulated kill)."""

    def __init__(self, fail_after: int | None = None) -> None:
        self.calls: list[tuple[int, int]] = []
        self.fail_after = fail_after

    def __call__(self, spec, si, ei):
        if self.fail_after is not None and len(self.calls) >= self.fail_after:
            raise Killed
        self.calls.append((si, ei))
        return REAL_WORK_UNIT(spec, si, ei)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of SMALL."""
    out = tmp_path_factory.mktemp("reference")
    return out, C.run_campaign(None, workers=1, out=out, progress=False, **SMALL)


def test_small_campaign_end_to_end(tmp_path, capsys):
    """factors 1,3 -> 8 scenarios, 2 envs x 20 rollouts, 2 worker processes, through the CLI."""
    out = tmp_path / "c"
    code = cli_run(
        [
            "campaign",
            "--factors",
            "1,3",
            "--envs",
            "2",
            "--rollouts",
            "20",
            "--workers",
            "2",
            "--candidates",
            "50",
            "--seed",
            "0",
            "--out",
            str(out),
            "--json",
            "--no-progress",
        ]
    )
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    data = json.loads((out / "campaign.json").read_text())
    assert printed == data
    for key in (
        "scenarios",
        "elapsed_s",
        "envs",
        "rollouts",
        "seed",
        "safeguarded_collisions",
        "direct_collisions",
        "factors",
        "units",
    ):
        assert key in data
    assert (data["envs"], data["rollouts"], data["seed"], data["units"]) == (2, 20, 0, 16)
    assert len(data["scenarios"]) == 8
    assert {(s["q"], s["r"], s["b"]) for s in data["scenarios"]} == set(C.scenario_grid((1.0, 3.0)))
    for s in data["scenarios"]:
        for name in C.PLANNERS:
            assert PLANNER_KEYS <= set(s[name])
            assert 0.0 <= s[name]["safe_fraction"] <= 1.0
            assert s[name]["goal_fraction"] <= s[name]["safe_fraction"]
        assert s["direct"]["failsafe_fraction"] == 0.0
        # The paper's claim: every safeguarded rollout is collision-free.
        assert s["safeguarded"]["safe_fraction"] == 1.0, s
        assert s["safeguarded"]["collisions"] == 0
    assert data["safeguarded_collisions"] == 0
    with open(out / "campaign.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 16 and set(C.CSV_COLUMNS) == set(rows[0])
    assert {r["planner"] for r in rows} == set(C.PLANNERS)
    png = (out / "fig4a.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert len(journal_units(out)) == 16


def test_resume_skips_finished_units_and_matches_uninterrupted_run(tmp_path, monkeypatch, reference):
    ref_dir, ref = reference
    out = tmp_path / "c"
    first = Counting(fail_after=2)
    monkeypatch.setattr(C, "_work_unit", first)
    with pytest.raises(Killed):
        C.run_campaign(None, workers=1, out=out, progress=False, **SMALL)
    assert len(first.calls) == 2
    assert [(u["scenario"], u["env"]) for u in journal_units(out)] == first.calls
    assert not (out / "campaign.json").exists()

    second = Counting()
    monkeypatch.setattr(C, "_work_unit", second)
    data = C.run_campaign(None, workers=1, out=out, progress=False, **SMALL)
    assert len(second.calls) == 1 and not set(second.calls) & set(first.calls)
    assert (data["resumed_units"], data["computed_units"]) == (2, 1)
    assert comparable(data) == comparable(ref)

    third = Counting()  # everything finished: nothing is recomputed
    monkeypatch.setattr(C, "_work_unit", third)
    again = C.run_campaign(None, workers=1, out=out, progress=False, **SMALL)
    assert third.calls == [] and comparable(again) == comparable(ref)


def test_killed_process_loses_no_finished_unit(tmp_path, monkeypatch, reference):
    """SIGKILL a real campaign process mid-run, then resume: finished units are kept, a torn line dropped."""
    _, ref = reference
    out = tmp_path / "c"
    args = [
        sys.executable,
        "-m",
        "safeguard_core",
        "campaign",
        "--factors",
        SMALL["factors"],
        "--envs",
        str(SMALL["envs"]),
        "--rollouts",
        str(SMALL["rollouts"]),
        "--seed",
        str(SMALL["seed"]),
        "--candidates",
        str(SMALL["candidates"]),
        "--workers",
        "1",
        "--no-progress",
        "--out",
        str(out),
    ]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    journal = out / C.JOURNAL
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.exists() and len(journal.read_text().splitlines()) >= 2:  # header + one finished unit
            break
        time.sleep(0.05)
    assert proc.poll() is None, "campaign finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = journal_units(out)
    assert 0 < len(finished) < SMALL["envs"]
    with open(journal, "a") as fh:  # a unit torn mid-write
        fh.write('{"scenario": 0, "env": 2, "dir')

    counting = Counting()
    monkeypatch.setattr(C, "_work_unit", counting)
    data = C.run_campaign(None, workers=1, out=out, progress=False, **SMALL)
    assert len(counting.calls) == SMALL["envs"] - len(finished)
    assert not {(u["scenario"], u["env"]) for u in finished} & set(counting.calls)
    assert comparable(data) == comparable(ref)
    assert len(journal_units(out)) == SMALL["envs"]


def test_parameter_mismatch_on_resume_is_a_clear_error(tmp_path, capsys, reference):
    ref_dir, _ = reference
    out = tmp_path / "c"
    shutil.copytree(ref_dir, out)
    code = cli_run(
        [
            "campaign",
            "--factors",
            "2",
            "--envs",
            "3",
            "--rollouts",
            "11",
            "--seed",
            "0",
            "--candidates",
            "50",
            "--workers",
            "1",
            "--no-progress",
            "--out",
            str(out),
        ]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "different parameters" in err and "rollouts: 10 there, 11 now" in err and "new --out" in err
    with pytest.raises(InputError, match="factors"):
        C.run_campaign(None, workers=1, out=out, progress=False, **{**SMALL, "factors": "2,3"})
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / C.JOURNAL).write_text("not json\n")
    with pytest.raises(InputError, match="not a campaign journal"):
        C.run_campaign(None, workers=1, out=tmp_path / "junk", progress=False, **SMALL)


@pytest.mark.parametrize("factors", ["1,x", "0", "", "1,,2", "-1", "nan", "2,2", "inf"])
def test_bad_factors_are_one_line_exit_2(tmp_path, capsys, factors):
    code = cli_run(["campaign", "--factors", factors, "--out", str(tmp_path / "c"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith("error: --factors"), err
    assert not (tmp_path / "c").exists()


def test_parse_factors_and_grid():
    assert C.parse_factors("1, 2,3") == (1.0, 2.0, 3.0)
    assert C.parse_factors([1, 2.5]) == (1.0, 2.5)
    grid = C.scenario_grid((1.0, 2.0, 3.0))
    assert len(grid) == 27 and grid[0] == (1.0, 1.0, 1.0) and grid[-1] == (3.0, 3.0, 3.0)


def test_ray_backend_missing_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(SafeguardError, match=r"safeguard-core\[ray\]"):
        C.run_campaign(None, backend="ray", workers=1, out=tmp_path / "c", progress=False, **SMALL)


def test_ray_backend_matches_local(tmp_path, reference):
    ray = pytest.importorskip("ray")
    _, ref = reference
    started = not ray.is_initialized()
    if started:
        ray.init(
            num_cpus=2,
            include_dashboard=False,
            log_to_driver=False,
            runtime_env={"env_vars": {"OPENBLAS_NUM_THREADS": "1"}},
        )
    try:
        data = C.run_campaign(None, backend="ray", workers=2, out=tmp_path / "c", progress=False, **SMALL)
    finally:
        if started:
            ray.shutdown()
    assert data["backend"] == "ray"
    assert comparable(data) == comparable(ref)
