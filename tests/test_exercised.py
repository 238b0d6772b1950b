"""The checker ``tests/exercised.py`` (CHECKS step "exercised"): on a synthetic package and synthetic coverage data
(coverage's ``CoverageData`` API) it lists exactly the public functions none of whose body lines ran."""

from __future__ import annotations

import textwrap
from pathlib import Path

import coverage
import pytest

from tests import exercised

MODULE = textwrap.dedent(
    '''
    """A synthetic module."""
    from typing import TYPE_CHECKING, overload

    import pluggy

    hookspec = pluggy.HookspecMarker("x")


    def ran(a,
            b=1):
        """Docstring."""
        return a + b


    def never(a):
        x = a
        return x


    def _private():
        return 1


    @hookspec
    def register_things(register):
        x = register
        return x


    @overload
    def f(a: int) -> int: ...


    def stub():
        """Only a docstring: a declaration."""


    if TYPE_CHECKING:

        def typing_only():
            return 1

    else:

        def fallback():
            return 2


    class Public:
        def __init__(self):
            self.x = 1

        @property
        def value(self):
            return self.x

        def _helper(self):
            return 2

        def outer(self):
            def inner():
                return 3

            return inner


    class _Hidden:
        def method(self):
            return 4
    '''
)


def _line(text: str, needle: str, after: int = 0) -> int:
    """1-based number of the first line at or after ``after`` that contains ``needle``."""
    for i, line in enumerate(text.splitlines(), 1):
        if i >= after and needle in line:
            return i
    raise AssertionError(needle)


@pytest.fixture
def package(tmp_path):
    pkg = tmp_path / "synth"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "mod.py").write_text(MODULE)
    (pkg / "_private_mod.py").write_text("def hidden():\n    return 1\n")
    return pkg


def _write_data(path: Path, lines: dict[str, list[int]]) -> Path:
    data = coverage.CoverageData(basename=str(path))
    data.add_lines(lines)
    data.write()
    return path


def _import_time_lines(text: str) -> list[int]:
    """What importing the module executes: the first line of every module- and class-level statement (with its
    decorators), not the statements inside function bodies."""
    import ast

    out = []

    def visit(body):
        for node in body:
            out.append(node.lineno)
            out.extend(d.lineno for d in getattr(node, "decorator_list", []))
            if isinstance(node, ast.ClassDef):
                visit(node.body)
            elif isinstance(node, ast.If):
                visit(node.body)
                visit(node.orelse)

    visit(ast.parse(text).body)
    return sorted(set(out))


def test_public_functions_follow_the_documented_rule(package):
    names = [f.qualname for f in exercised.public_functions(package / "sub" / "mod.py", "synth.sub.mod")]
    assert names == ["ran", "never", "fallback", "Public.__init__", "Public.value", "Public.outer"]
    assert [m for m, _ in exercised.package_modules(package)] == ["synth", "synth.sub", "synth.sub.mod"]


def test_the_one_unexercised_public_function_is_listed(package, tmp_path, capsys):
    mod = package / "sub" / "mod.py"
    body = [
        _line(MODULE, "return a + b"),
        _line(MODULE, "return 2", _line(MODULE, "def fallback")),
        _line(MODULE, "self.x = 1"),
        _line(MODULE, "return self.x"),
        _line(MODULE, "return inner"),
    ]
    data = _write_data(tmp_path / "cov", {str(mod.resolve()): _import_time_lines(MODULE) + body})
    rc = exercised.main(["--root", str(tmp_path), "--package", "synth", "--data", str(data)])
    out = capsys.readouterr().out
    assert rc == 1
    listed = [line.strip() for line in out.splitlines()[1:]]
    assert listed == [f"synth.sub.mod:never ({Path('synth/sub/mod.py')}:{_line(MODULE, 'def never')})"]
    assert out.splitlines()[0] == "1 of 6 public functions of synth are not exercised by the tests:"


def test_all_exercised_passes_and_import_time_lines_alone_do_not_count(package, tmp_path, capsys):
    mod = str((package / "sub" / "mod.py").resolve())
    everything = list(range(1, len(MODULE.splitlines()) + 1))
    assert exercised.main(["--root", str(tmp_path), "--package", "synth", "--data", str(tmp_path / "all")]) == 2
    _write_data(tmp_path / "all", {mod: everything})
    assert exercised.main(["--root", str(tmp_path), "--package", "synth", "--data", str(tmp_path / "all")]) == 0
    assert capsys.readouterr().out.strip() == "all 6 public functions of synth are exercised by the tests"
    # only the def lines, decorators and signatures ran (an import): nothing is exercised
    signature = _line(MODULE, "b=1):")
    _write_data(tmp_path / "import", {mod: _import_time_lines(MODULE) + [signature]})
    missed, total = exercised.unexercised(package, tmp_path / "import")
    assert total == 6 and [f.qualname for f in missed] == [
        "ran",
        "never",
        "fallback",
        "Public.__init__",
        "Public.value",
        "Public.outer",
    ]


def test_data_recorded_in_another_checkout_is_matched_by_package_path(package, tmp_path):
    other = "/elsewhere/checkout/synth/sub/mod.py"
    _write_data(tmp_path / "cov", {other: list(range(1, len(MODULE.splitlines()) + 1))})
    missed, total = exercised.unexercised(package, tmp_path / "cov")
    assert (missed, total) == ([], 6)


def test_a_module_that_never_ran_has_every_function_unexercised(package, tmp_path):
    _write_data(tmp_path / "cov", {str(tmp_path / "unrelated.py"): [1]})
    missed, _ = exercised.unexercised(package, tmp_path / "cov")
    assert len(missed) == 6


def test_missing_or_unreadable_data_is_a_one_line_error(package, tmp_path, capsys):
    missing = tmp_path / "nothing" / ".coverage"
    assert exercised.main(["--root", str(tmp_path), "--package", "synth", "--data", str(missing)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(missing) in err and "expected the file" in err
    garbage = tmp_path / "garbage"
    garbage.write_bytes(b"not a coverage database at all" * 50)
    assert exercised.main(["--root", str(tmp_path), "--package", "synth", "--data", str(garbage)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(garbage) in err
    empty = _write_data(tmp_path / "empty", {})
    assert exercised.main(["--root", str(tmp_path), "--package", "synth", "--data", str(empty)]) == 2
    assert "got none" in capsys.readouterr().err


def test_default_data_file_is_the_root_coverage_file_or_COVERAGE_FILE(package, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("COVERAGE_FILE", raising=False)
    assert exercised.main(["--root", str(tmp_path), "--package", "synth"]) == 2
    assert str(tmp_path / ".coverage") in capsys.readouterr().err
    monkeypatch.setenv("COVERAGE_FILE", str(tmp_path / "elsewhere.cov"))
    assert exercised.main(["--root", str(tmp_path), "--package", "synth"]) == 2
    assert "elsewhere.cov" in capsys.readouterr().err
