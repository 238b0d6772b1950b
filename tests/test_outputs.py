"""Issue 12, items 7-10 and strict JSON: outputs are complete or untouched, journals are ours and valid,
one campaign per --out, resume sees changed files, `safeguard run` keeps its summary whatever the picture
does, and no NaN token reaches a JSON file.

Every test here goes through the real CLI (``safeguard_core.cli.run``) or the public library API.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from safeguard_core.cli import run as cli_run
from safeguard_core.contract.errors import InputError, SafeguardError
from safeguard_core.experiments import campaign as C

SMALL_ARGS = [
    "--factors",
    "1",
    "--envs",
    "2",
    "--rollouts",
    "5",
    "--candidates",
    "10",
    "--seed",
    "0",
    "--workers",
    "1",
    "--no-progress",
]
SMALL = dict(factors="1", envs=2, rollouts=5, candidates=10, seed=0, workers=1, progress=False)
RUN_ARGS = ["--rollouts", "5", "--candidates", "10"]
OUTPUTS = ("campaign.json", "campaign.csv", "fig4a.png")
LOCK = "journal.lock"  # the documented name (docs/campaign.md)

# A start between two walls 0.3 m in front of and 0.2 m behind the rover (at rest): every segment the
# planner proposes, and every sampled candidate, is unsafe, so the safeguarded plan fails safe at segment 0
# and its reference is the start alone (one state, no input).
BOXED = """
[world]
bounds = [[-8.0, 8.0], [-5.0, 5.0]]
start = [-6.0, 0.0, 0.0, 0.0]
goal = { center = [5.0, 0.0], half_sizes = [1.0, 2.0] }
obstacles = [
    { type = "box", center = [-5.3, 0.0], half_sizes = [0.6, 4.0] },
    { type = "box", center = [-6.6, 0.0], half_sizes = [0.4, 4.0] },
]
[simulation]
rollouts = 5
"""


def strict_loads(text: str):
    """json.loads that refuses NaN/Infinity tokens (Python's default accepts them)."""

    def bad(token):
        raise AssertionError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=bad)


def one_error_line(err: str) -> str:
    err = err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("error: ") and "Traceback" not in err, err
    return err


def campaign(out: Path, *extra: str) -> int:
    return cli_run(["campaign", *SMALL_ARGS, "--out", str(out), *extra])


def no_temp_files(directory: Path) -> bool:
    return not [p for p in directory.iterdir() if p.name.endswith(".tmp")]


@pytest.fixture(scope="module")
def done_campaign(tmp_path_factory):
    """A finished small campaign (1 scenario x 2 environments)."""
    out = tmp_path_factory.mktemp("campaign") / "c"
    assert campaign(out) == 0
    return out


@pytest.fixture
def finished(done_campaign, tmp_path):
    """A private copy of the finished campaign (rerunning it computes nothing)."""
    out = tmp_path / "c"
    shutil.copytree(done_campaign, out)
    return out


# -- item 7: never write a file that is not ours ---------------------------------------------------------------
@pytest.mark.parametrize(
    "content",
    [
        b'{"a": 1}\n{"b": 2',  # someone's JSON lines, last one without a newline
        b"my notes\nline two\nno newline at the end",
        b"a single line without a newline",
        b"",  # empty: still not ours
    ],
)
def test_foreign_journal_is_refused_and_left_byte_for_byte(tmp_path, capsys, content):
    out = tmp_path / "c"
    out.mkdir()
    (out / C.JOURNAL).write_bytes(content)
    assert campaign(out) == 2
    err = one_error_line(capsys.readouterr().err)
    assert "not a campaign journal" in err and C.JOURNAL in err
    assert (out / C.JOURNAL).read_bytes() == content
    assert not (out / "campaign.json").exists()


def test_other_campaigns_journal_with_torn_tail_is_left_alone(finished, capsys):
    """A journal of a campaign with other parameters: refused, and its torn last line is NOT cut off."""
    journal = finished / C.JOURNAL
    with open(journal, "ab") as fh:
        fh.write(b'{"scenario": 0, "env": 1, "dir')
    before = journal.read_bytes()
    assert cli_run(["campaign", *SMALL_ARGS, "--rollouts", "6", "--out", str(finished)]) == 2
    err = one_error_line(capsys.readouterr().err)
    assert "different parameters" in err and "rollouts: 5 there, 6 now" in err
    assert journal.read_bytes() == before


def test_journal_of_another_format_version_is_refused_untouched(finished, capsys):
    journal = finished / C.JOURNAL
    lines = journal.read_text().splitlines(keepends=True)
    head = json.loads(lines[0])
    head["header"]["version"] = 1
    journal.write_text(json.dumps(head) + "\n" + "".join(lines[1:]) + '{"torn')
    before = journal.read_bytes()
    assert campaign(finished) == 2
    assert "format version 1" in one_error_line(capsys.readouterr().err)
    assert journal.read_bytes() == before


def test_outputs_without_a_journal_are_not_overwritten(finished, capsys, monkeypatch):
    (finished / C.JOURNAL).unlink()
    before = {p.name: p.read_bytes() for p in finished.iterdir() if p.name != LOCK}
    monkeypatch.setattr(C, "_work_unit", lambda *a: pytest.fail("computed into a foreign directory"))
    assert campaign(finished) == 2
    err = one_error_line(capsys.readouterr().err)
    assert "holds campaign.json, campaign.csv, fig4a.png but no journal.jsonl" in err
    assert {p.name: p.read_bytes() for p in finished.iterdir() if p.name != LOCK} == before


def test_torn_tail_of_our_journal_is_cut_and_recomputed(finished, monkeypatch):
    journal = finished / C.JOURNAL
    lines = journal.read_bytes().splitlines(keepends=True)
    journal.write_bytes(b"".join(lines[:2]) + lines[2][:25])  # header, unit 1, half of unit 2
    data = C.run_campaign(None, out=finished, **SMALL)
    assert (data["resumed_units"], data["computed_units"]) == (1, 1)
    assert len(journal.read_bytes().splitlines()) == 3


# -- item 8: resume sees changed files and software --------------------------------------------------------------
def _weights_scenario(tmp_path: Path) -> tuple[Path, Path]:
    from safeguard_reference.planner import builtin_weights_path

    weights = tmp_path / "w.pt"
    shutil.copyfile(builtin_weights_path(), weights)
    toml = tmp_path / "s.toml"
    toml.write_text(f'[planner]\nplugin = "ppo"\nweights = "{weights}"\n')
    return toml, weights


def test_changing_a_weights_file_in_place_is_not_resumed(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    toml, weights = _weights_scenario(tmp_path)
    out = tmp_path / "c"
    assert campaign(out, "--scenario", str(toml)) == 0
    journal = (out / C.JOURNAL).read_bytes()
    state = torch.load(weights, weights_only=True)
    key = next(iter(state))
    state[key] = state[key] + 0.01  # other weights, same path
    torch.save(state, weights)
    capsys.readouterr()
    assert campaign(out, "--scenario", str(toml)) == 2
    err = one_error_line(capsys.readouterr().err)
    assert "different parameters" in err and "planner.weights" in err
    assert (out / C.JOURNAL).read_bytes() == journal


def test_fingerprint_hashes_the_contents_of_any_file_a_parameter_names(tmp_path, monkeypatch):
    from safeguard_core import load_scenario

    sc = load_scenario()
    table = tmp_path / "table.bin"
    table.write_bytes(b"one")
    with_file = sc.with_params("controller", table=str(table))  # not "weights": any parameter, any kind
    first = C.scenario_fingerprint(with_file)
    assert C.scenario_fingerprint(with_file) == first
    table.write_bytes(b"two")  # same path, other bytes
    assert C.scenario_fingerprint(with_file) != first
    assert "controller.table" in C.file_digests(with_file)
    nested = sc.with_params("planner", extra={"maps": [str(table)]})
    assert list(C.file_digests(nested)) == ["planner.extra.maps[0]"]


def test_fingerprint_and_header_record_the_software_versions(monkeypatch):
    from importlib import metadata

    from safeguard_core import Session, load_scenario

    sc = load_scenario()
    session = Session()
    versions = C.software_versions(sc, session)
    assert versions["safeguard-core"] == metadata.version("safeguard-core")
    before = C.scenario_fingerprint(sc, session)
    real = metadata.version
    monkeypatch.setattr(metadata, "version", lambda d: "99.0" if d == "safeguard-core" else real(d))
    assert C.scenario_fingerprint(sc, session) != before


# -- item 9: outputs are complete or untouched; OSError is one line ---------------------------------------------
def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


class _DiskFull:
    """A file whose write stores half of the data, then fails like a full disk."""

    def __init__(self, fh) -> None:
        self._fh = fh

    def write(self, data):
        self._fh.write(data[: len(data) // 2])
        self._fh.flush()
        _enospc()

    def __getattr__(self, name):
        return getattr(self._fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._fh.close()


def fill_disk(monkeypatch, where: str, directory: Path) -> None:
    """Make writing in ``directory`` fail with ENOSPC: ``write`` — every file opened for writing there (by
    path, or by descriptor) stores half its data and then fails, as on a full disk, whichever way the code
    opens it; ``replace`` — the rename fails; ``fsync`` — the flush to disk fails."""
    import builtins
    import io

    if where != "write":
        monkeypatch.setattr(os, where, _enospc)
        return
    real_open = io.open

    def full_open(file, mode="r", *args, **kwargs):
        fh = real_open(file, mode, *args, **kwargs)
        writing = any(c in mode for c in "wax+")
        if writing and (isinstance(file, int) or str(file).startswith(str(directory))):
            return _DiskFull(fh)
        return fh

    monkeypatch.setattr(io, "open", full_open)
    monkeypatch.setattr(builtins, "open", full_open)


@pytest.mark.parametrize("where", ["write", "fsync", "replace"])
def test_full_disk_keeps_the_previous_campaign_outputs(finished, capsys, monkeypatch, where):
    before = {n: (finished / n).read_bytes() for n in OUTPUTS}
    fill_disk(monkeypatch, where, finished)
    assert campaign(finished) == 2
    err = one_error_line(capsys.readouterr().err)
    assert "No space left on device" in err and str(finished / "campaign.") in err
    monkeypatch.undo()
    assert {n: (finished / n).read_bytes() for n in OUTPUTS} == before
    strict_loads((finished / "campaign.json").read_text())
    assert no_temp_files(finished)


def test_full_disk_while_appending_to_the_journal_is_one_line(tmp_path, capsys, monkeypatch):
    out = tmp_path / "c"
    real_append = C._append
    calls = []

    def append(fh, record):
        calls.append(record)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_append(fh, record)

    monkeypatch.setattr(C, "_append", append)
    assert campaign(out) == 2
    err = one_error_line(capsys.readouterr().err)
    assert "No space left on device" in err and C.JOURNAL in err


def test_output_name_that_is_a_directory_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    out = tmp_path / "c"
    (out / "campaign.json").mkdir(parents=True)
    monkeypatch.setattr(C, "_work_unit", lambda *a: pytest.fail("computed a unit for a bad --out"))
    assert campaign(out) == 2
    err = one_error_line(capsys.readouterr().err)
    assert "campaign.json" in err and "not a regular file" in err
    assert sorted(p.name for p in out.iterdir()) == ["campaign.json"]


def test_out_that_is_a_file_creates_nothing(tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("mine")
    for out in (f, f / "sub"):  # (--out FILE itself is refused by click's Path(file_okay=False))
        assert campaign(out) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err
        if out != f:
            one_error_line(err)
        assert cli_run(["run", *RUN_ARGS, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err
        if out != f:
            one_error_line(err)
    assert f.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_campaign_with_a_missing_weights_file_creates_nothing(tmp_path, capsys):
    toml = tmp_path / "s.toml"
    toml.write_text(f'[planner]\nplugin = "ppo"\nweights = "{tmp_path / "missing.pt"}"\n')
    out = tmp_path / "c"
    assert campaign(out, "--scenario", str(toml)) == 2
    assert "missing.pt" in one_error_line(capsys.readouterr().err)
    assert not out.exists()


def test_campaign_failing_before_its_first_unit_leaves_nothing(tmp_path, capsys, monkeypatch):
    def broken(*a):
        raise RuntimeError("planner exploded")

    monkeypatch.setattr(C, "_work_unit", broken)
    out = tmp_path / "new" / "c"
    assert campaign(out) == 1
    assert "planner exploded" in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "new").exists()
    existing = tmp_path / "mine"
    existing.mkdir()
    (existing / "notes.txt").write_text("keep")
    assert campaign(existing) == 1
    capsys.readouterr()
    assert sorted(p.name for p in existing.iterdir()) == ["notes.txt"]


def test_campaign_failing_after_a_unit_keeps_the_journal_to_resume(tmp_path, capsys, monkeypatch):
    real, calls = C._work_unit, []

    def second_fails(spec, si, ei):
        calls.append(ei)
        if len(calls) == 2:
            raise RuntimeError("later failure")
        return real(spec, si, ei)

    monkeypatch.setattr(C, "_work_unit", second_fails)
    out = tmp_path / "c"
    assert campaign(out) == 1
    one_error_line(capsys.readouterr().err)
    assert len((out / C.JOURNAL).read_text().splitlines()) == 2  # header + the finished unit
    monkeypatch.undo()
    data = C.run_campaign(None, out=out, **SMALL)
    assert (data["resumed_units"], data["computed_units"]) == (1, 1)


def test_a_figure_that_cannot_be_drawn_is_recorded_not_fatal(finished, capsys, monkeypatch):
    def broken(*a):
        raise RuntimeError("no fonts")

    monkeypatch.setattr(C, "fig4a_png", broken)
    assert campaign(finished, "--json") == 0
    captured = capsys.readouterr()
    data = strict_loads((finished / "campaign.json").read_text())
    assert strict_loads(captured.out) == data
    assert "no fonts" in data["plot_error"] and "fig4a.png" not in data["files"]
    assert not (finished / "fig4a.png").exists()  # the old picture would contradict campaign.json
    assert "warning: fig4a.png not drawn" in captured.err


# -- item 10: records validated; one campaign per --out ---------------------------------------------------------
def _edit_line(journal: Path, k: int, edit) -> None:
    lines = journal.read_text().splitlines()
    rec = json.loads(lines[k - 1])
    edit(rec)
    lines[k - 1] = json.dumps(rec)
    journal.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "edit, expected",
    [
        (lambda r: r.pop("direct"), "'direct'"),
        (lambda r: r.update(scenario=999), "'scenario': expected an index in [0, 0], got 999"),
        (lambda r: r.update(env=-1), "'env'"),
        (lambda r: r.update(env="1"), "'env'"),
        (lambda r: r["safeguarded"].pop("collisions"), "safeguarded.collisions: missing"),
        (lambda r: r["direct"].update(safe_fraction="1"), "direct.safe_fraction"),
        (lambda r: r["direct"].update(safe_fraction=2.0), "direct.safe_fraction"),
        (lambda r: r["direct"].update(failsafe=0), "direct.failsafe"),
        (lambda r: r["safeguarded"].update(faults="none"), "safeguarded.faults"),
        (lambda r: r["direct"].update(collisions=6), "direct.collisions"),
        (lambda r: r.clear() or r.update(x=[1]), "'scenario'"),
    ],
)
def test_invalid_journal_record_is_one_line_naming_file_and_line(finished, capsys, edit, expected):
    journal = finished / C.JOURNAL
    _edit_line(journal, 3, edit)
    before = journal.read_bytes()
    assert campaign(finished) == 2
    err = one_error_line(capsys.readouterr().err)
    assert f"{journal} line 3 is not a valid unit record" in err and expected in err, err
    assert journal.read_bytes() == before


def test_record_that_is_not_an_object_or_not_json(finished, capsys):
    journal = finished / C.JOURNAL
    text = journal.read_text()
    journal.write_text(text + "[1, 2]\n")
    assert campaign(finished) == 2
    assert "line 4 is not a valid unit record (expected a JSON object" in one_error_line(capsys.readouterr().err)
    journal.write_text(text + "{oops\n")
    assert campaign(finished) == 2
    assert "line 4 is corrupt" in one_error_line(capsys.readouterr().err)


def test_invalid_fresh_unit_result_is_refused_before_the_journal(tmp_path, monkeypatch):
    real = C._work_unit

    def nan_unit(spec, si, ei):
        rec = real(spec, si, ei)
        rec["direct"]["path_length"] = float("nan")
        return rec

    monkeypatch.setattr(C, "_work_unit", nan_unit)
    out = tmp_path / "c"
    with pytest.raises(SafeguardError, match=r"invalid record \(direct.path_length"):
        C.run_campaign(None, out=out, **SMALL)
    assert not out.exists()  # the record was not journaled (and the header-only journal was cleaned up)


def _hold_lock(out: Path):
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    fh = open(out / LOCK, "a+")
    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    fh.truncate(0)
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh


def test_second_campaign_into_the_same_out_fails_at_once(finished, capsys, monkeypatch):
    pytest.importorskip("fcntl")
    before = {p.name: p.read_bytes() for p in finished.iterdir() if p.name != LOCK}
    holder = _hold_lock(finished)  # another campaign (open file description) holds the lock
    try:
        monkeypatch.setattr(C, "_work_unit", lambda *a: pytest.fail("ran while another campaign holds --out"))
        assert campaign(finished) == 2
        err = one_error_line(capsys.readouterr().err)
        assert f"is in use by another campaign (pid {os.getpid()})" in err
        assert {p.name: p.read_bytes() for p in finished.iterdir() if p.name != LOCK} == before
    finally:
        holder.close()
    monkeypatch.undo()
    assert campaign(finished) == 0  # released: runs


def test_lock_held_by_another_process_blocks_until_that_process_dies(finished, capsys):
    """A real second process holds the lock; once it is killed (SIGKILL: no clean-up, its pid stays in the
    file) the kernel has released the flock and the campaign runs."""
    import signal
    import subprocess
    import sys

    pytest.importorskip("fcntl")
    code = (
        "import fcntl, os, sys, time\n"
        f"fh = open({str(finished / LOCK)!r}, 'a+')\n"
        "fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)\n"
        "fh.truncate(0); fh.write(f'{os.getpid()}\\n'); fh.flush()\n"
        "print('locked', flush=True)\n"
        "time.sleep(120)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        assert campaign(finished) == 2
        assert f"in use by another campaign (pid {proc.pid})" in one_error_line(capsys.readouterr().err)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert (finished / LOCK).read_text().strip() == str(proc.pid)  # stale pid file of a dead process
    assert campaign(finished) == 0


def test_lock_is_taken_while_running_and_released_after(tmp_path, monkeypatch):
    import fcntl

    out = tmp_path / "c"
    seen = []
    real = C._work_unit

    def unit(spec, si, ei):
        with open(out / LOCK) as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                seen.append("free")
            except BlockingIOError:
                seen.append("held")
            assert fh.read().strip() == str(os.getpid())
        return real(spec, si, ei)

    monkeypatch.setattr(C, "_work_unit", unit)
    C.run_campaign(None, out=out, **SMALL)
    assert seen == ["held", "held"]
    with open(out / LOCK) as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released on return


def test_stale_lock_file_of_a_dead_process_does_not_block(finished):
    (finished / LOCK).write_text("999999999\n")  # no process holds it
    data = C.run_campaign(None, out=finished, **SMALL)
    assert data["resumed_units"] == 2
    assert (finished / LOCK).read_text().strip() == str(os.getpid())


def test_foreign_lock_file_is_not_overwritten(finished, capsys):
    (finished / LOCK).write_text("my precious notes\n")
    assert campaign(finished) == 2
    assert "not a campaign lock file" in one_error_line(capsys.readouterr().err)
    assert (finished / LOCK).read_text() == "my precious notes\n"


# -- item 5 (part): strict JSON and bounded options ------------------------------------------------------------
def test_to_plain_maps_non_finite_numbers_to_none():
    from safeguard_core.contract.plain import to_plain

    data = {
        "a": float("nan"),
        "b": np.float32("inf"),
        "c": np.array([1.0, -np.inf, np.nan]),
        "d": (np.float64("nan"), 2),
        "e": np.int64(3),
        "f": True,
        "g": 1.5,
    }
    plain = to_plain(data)
    assert plain == {"a": None, "b": None, "c": [1.0, None, None], "d": [None, 2], "e": 3, "f": True, "g": 1.5}
    json.dumps(plain, allow_nan=False)


def test_campaign_json_is_strict_even_with_non_finite_figures(finished, capsys, monkeypatch):
    real = C.aggregate

    def aggregate(*a, **k):
        scenarios = real(*a, **k)
        scenarios[0]["direct"]["path_length"] = float("nan")
        scenarios[0]["safeguarded"]["planning_time_per_segment_s"] = float("inf")
        return scenarios

    monkeypatch.setattr(C, "aggregate", aggregate)
    assert campaign(finished, "--json") == 0
    printed = strict_loads(capsys.readouterr().out)
    data = strict_loads((finished / "campaign.json").read_text())
    assert data["scenarios"][0]["direct"]["path_length"] is None and printed == data
    for line in (finished / C.JOURNAL).read_text().splitlines():
        strict_loads(line)


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--factors", "1e300"], "expected factors in (0, 1000]"),
        (["--factors", "1,1001"], "expected factors in (0, 1000]"),
        (["--factors", ",".join(str(i) for i in range(1, 102))], "at most 100 factors"),
        (["--factors", "1e400"], "positive finite"),
        (["--rollouts", "1000000000"], "--rollouts: expected an integer in [1, 100000]"),
        (["--envs", "1000000000"], "--envs: expected an integer in [1, 100000]"),
        (["--factors", "1,2,3,4,5,6,7,8,9,10", "--envs", "1001"], "at most 1000000 units"),
        (["--candidates", "1000000000"], "--candidates: expected an integer in [0, 100000]"),
        (["--workers", "100000"], "--workers: expected an integer in [1, 256]"),
    ],
)
def test_absurd_campaign_options_are_one_line_and_create_nothing(tmp_path, capsys, args, expected):
    out = tmp_path / "c"
    code = cli_run(["campaign", *SMALL_ARGS, *args, "--out", str(out)])
    err = one_error_line(capsys.readouterr().err)
    assert code == 2 and expected in err, err
    assert not out.exists()


def test_library_api_bounds(tmp_path):
    with pytest.raises(InputError, match=r"--seed"):
        C.run_campaign(None, out=tmp_path / "c", **{**SMALL, "seed": -1})
    with pytest.raises(InputError, match=r"--envs"):
        C.run_campaign(None, out=tmp_path / "c", **{**SMALL, "envs": 2.0})
    assert not (tmp_path / "c").exists()


# -- item 9: safeguard run ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def boxed(tmp_path_factory):
    p = tmp_path_factory.mktemp("boxed") / "boxed.toml"
    p.write_text(BOXED)
    return p


def test_run_whose_plan_fails_safe_at_segment_0_writes_everything(boxed, tmp_path, capsys):
    out = tmp_path / "o"
    assert cli_run(["run", "--scenario", str(boxed), *RUN_ARGS, "--out", str(out), "--json"]) == 0
    captured = capsys.readouterr()
    summary = strict_loads((out / "summary.json").read_text())
    assert strict_loads(captured.out) == summary
    g = summary["safeguarded"]
    assert (g["outcome"], g["segments"], g["failsafe"]) == ("fail-safe", 0, True)
    assert summary["files"] == ["summary.json", "plan.json", "run.png"] and "plot_error" not in summary
    plan = strict_loads((out / "plan.json").read_text())
    ref = plan["plans"]["safeguarded"]
    assert len(ref["x_ref"]) == 1 and ref["u_ref"] == []
    assert (out / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert captured.err == ""


def test_run_plot_failure_keeps_summary_and_plan(tmp_path, capsys, monkeypatch):
    from safeguard_core.experiments import run as demo

    out = tmp_path / "o"
    out.mkdir()
    (out / "run.png").write_bytes(b"old picture")

    def broken(*a):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(demo, "run_png", broken)
    assert cli_run(["run", *RUN_ARGS, "--out", str(out)]) == 0
    err = capsys.readouterr().err.strip()
    assert err == "warning: run.png not drawn: LinAlgError: Singular matrix"
    summary = strict_loads((out / "summary.json").read_text())
    assert summary["files"] == ["summary.json", "plan.json"]
    assert summary["plot_error"] == "run.png not drawn: LinAlgError: Singular matrix"
    assert "direct" in summary and "safeguarded" in summary
    strict_loads((out / "plan.json").read_text())
    assert not (out / "run.png").exists()


def test_run_summary_is_written_before_the_picture_is_drawn(tmp_path, monkeypatch):
    from safeguard_core.experiments import run as demo

    out = tmp_path / "o"
    real = demo.run_png
    seen = {}

    def spy(*a):
        seen["files"] = sorted(p.name for p in out.iterdir() if p.name != LOCK)  # the run holds --out's lock meanwhile
        seen["summary"] = json.loads((out / "summary.json").read_text())
        return real(*a)

    monkeypatch.setattr(demo, "run_png", spy)
    assert cli_run(["run", *RUN_ARGS, "--out", str(out)]) == 0
    assert seen["files"] == ["plan.json", "summary.json"]
    assert seen["summary"]["files"] == ["summary.json", "plan.json"]
    assert json.loads((out / "summary.json").read_text())["files"] == ["summary.json", "plan.json", "run.png"]


@pytest.mark.parametrize("where", ["write", "fsync", "replace"])
def test_run_full_disk_keeps_previous_outputs(tmp_path, capsys, monkeypatch, where):
    out = tmp_path / "o"
    assert cli_run(["run", *RUN_ARGS, "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    fill_disk(monkeypatch, where, out)
    assert cli_run(["run", *RUN_ARGS, "--seed", "1", "--out", str(out)]) == 2
    err = one_error_line(capsys.readouterr().err)
    assert "No space left on device" in err and str(out) in err
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # complete, consistent, no temp files


def test_run_full_disk_in_a_new_out_leaves_no_directory(tmp_path, capsys, monkeypatch):
    out = tmp_path / "new" / "o"
    monkeypatch.setattr(os, "fsync", _enospc)
    assert cli_run(["run", *RUN_ARGS, "--out", str(out)]) == 2
    one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "new").exists()


def test_run_bad_input_creates_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor]\nplugin = 'pose'\nR = [0.01, 0.01]\n")
    out = tmp_path / "o"
    assert cli_run(["run", "--scenario", str(bad), "--out", str(out)]) == 2
    one_error_line(capsys.readouterr().err)
    assert not out.exists()
    assert cli_run(["run", "--rollouts", "1000000000", "--out", str(out)]) == 2
    assert "--rollouts" in one_error_line(capsys.readouterr().err)
    assert not out.exists()
    (out / "summary.json").mkdir(parents=True)  # an output name taken by a directory: refused up front
    assert cli_run(["run", *RUN_ARGS, "--out", str(out)]) == 2
    assert "summary.json" in one_error_line(capsys.readouterr().err)
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]


def test_run_json_outputs_are_strict_with_non_finite_metrics(tmp_path, capsys, monkeypatch):
    from safeguard_core.experiments import episode

    real = episode.run_episode

    def nan_metrics(*a, **k):
        res = real(*a, **k)
        res.metrics["direct"]["planning_time_per_segment_s"] = float("nan")
        res.metrics["safeguarded"]["path_length"] = np.float64("inf")
        return res

    monkeypatch.setattr(episode, "run_episode", nan_metrics)
    out = tmp_path / "o"
    assert cli_run(["run", *RUN_ARGS, "--out", str(out), "--json"]) == 0
    printed = strict_loads(capsys.readouterr().out)
    summary = strict_loads((out / "summary.json").read_text())
    assert summary["direct"]["planning_time_per_segment_s"] is None
    assert summary["safeguarded"]["path_length"] is None and printed == summary
    strict_loads((out / "plan.json").read_text())


# -- the helper itself ------------------------------------------------------------------------------------------
def test_write_atomic_replaces_whole_or_not_at_all(tmp_path, monkeypatch):
    from safeguard_core.output.atomic import Outputs, write_atomic

    p = tmp_path / "a.json"
    write_atomic(p, '{"v": 1}')
    assert p.read_text() == '{"v": 1}'
    write_atomic(p, b'{"v": 2}')
    assert p.read_text() == '{"v": 2}'
    write_atomic(p, lambda fh: fh.write(b'{"v": 3}'))
    assert p.read_text() == '{"v": 3}'
    mode = p.stat().st_mode & 0o777
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask  # like an ordinary new file, not mkstemp's 0600

    def half(fh):
        fh.write(b'{"v": ')
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(InputError, match=rf"^cannot write {p}: No space left on device$"):
        write_atomic(p, half)
    with pytest.raises(ZeroDivisionError):  # a bug in the writer is not an OSError: unchanged
        write_atomic(p, lambda fh: 1 / 0)
    assert p.read_text() == '{"v": 3}' and sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]

    with Outputs(tmp_path) as outs:  # a failure while staging the second file leaves the first untouched
        outs.add("a.json", "new")
        with pytest.raises(InputError, match="b.json"):
            outs.add("b.json", half)
    assert p.read_text() == '{"v": 3}' and sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]


def test_outputs_never_replace_a_fifo_or_device_and_write_through_symlinks(tmp_path):
    """A rename over a FIFO or device node would replace the node itself (``train --out /dev/full`` replaced
    the device): such targets are refused with one line; a symlink is followed and its target rewritten."""
    import os

    from safeguard_core import InputError
    from safeguard_core.cli import run
    from safeguard_core.output.atomic import Outputs, write_atomic

    fifo = tmp_path / "fifo.pt"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="not a regular file"):
        write_atomic(fifo, b"x")
    with pytest.raises(InputError, match="not a regular file"):
        Outputs(tmp_path).add("fifo.pt", b"x")
    assert fifo.is_fifo()
    assert run(["train", "--out", str(fifo), "--steps", "1", "--envs", "1", "--no-progress"]) == 2
    assert fifo.is_fifo()
    real = tmp_path / "real.json"
    real.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    write_atomic(link, "new")
    assert link.is_symlink() and real.read_text() == "new"
