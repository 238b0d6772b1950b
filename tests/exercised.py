"""Is every public function of ``safeguard_core`` exercised by the test suite? (issue #17 item 5)

    python -m tests.exercised [--data FILE] [--root DIR] [--package NAME]

Run from the repository root after the ``tests`` step of ``python3 dev.py test`` (``pytest --cov`` writes the
coverage data ``.coverage`` there; ``COVERAGE_FILE`` moves it, as it does for pytest-cov). Reads that data with
coverage's Python API and the syntax tree of every module of the package, and lists each public function whose
body never ran as ``module:qualname (file:line)``. Exit 0: all exercised; 1: some are not (listed); 2: bad input
(no data file, unreadable data, no package), one line naming what was expected and what arrived.

The rule
--------
*Public*: a function or method whose own name and every enclosing class name do not start with ``_``, in a module
whose dotted name has no component starting with ``_`` (``__init__`` modules are the package itself).

- Dunder methods (``__init__``, ``__call__``, ``__getitem__``, ``__post_init__``, ...) count as public: Python
  calls them for the class's public syntax (``Cls(...)``, ``obj(...)``, ``obj[i]``), so they are part of its API.
- Properties: the getter, setter and deleter are each a function and each counts (the getter of ``obj.x``, ...).
- ``@staticmethod``/``@classmethod`` methods count like any other method; so do numba kernels (``@njit``): the
  compiled code is not traced, the tests run their ``.py_func`` (the same body in Python) instead.
- Functions nested in a function, and classes defined in a function, are part of the enclosing function's body
  (they are not reachable from outside it); only module- and class-level definitions are checked.
- Declarations, not code to exercise, are not counted: bodies that are only a docstring, ``...`` or ``pass``
  (abstract methods and interface stubs of ``interfaces.py``), ``@overload`` signatures, pluggy hook
  specifications (``@hookspec``, ``hookspecs.py``: pluggy never calls their bodies) and everything under
  ``if TYPE_CHECKING:`` (never runs; its ``else`` branch is checked).
- Module-level and class-level definitions inside ``if``/``try``/``with``/``for``/``while`` blocks are checked
  (e.g. a fallback under ``except ImportError``).

*Exercised*: at least one line of the function's body (its statements after the docstring, up to its last line,
but not the ``def`` line, its decorators or its signature, which run at import) is in the coverage data as
executed. Files are matched by absolute path, else by their path from the package directory (data recorded in
another checkout). A module that never ran at all has none of its functions exercised.
"""

from __future__ import annotations

import argparse
import ast
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from safeguard_core.contract.errors import InputError

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "safeguard_core"
#: Decorators whose functions are declarations: typing's overload signatures, pluggy's hook specifications.
DECLARATION_DECORATORS = frozenset({"overload", "hookspec"})


@dataclass(frozen=True)
class Function:
    """One public function: its module, qualified name, file, ``def`` line and the lines of its body."""

    module: str
    qualname: str
    path: Path
    line: int
    body: range

    def describe(self, root: Path) -> str:
        try:
            shown = self.path.relative_to(root)
        except ValueError:
            shown = self.path
        return f"{self.module}:{self.qualname} ({shown}:{self.line})"


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _decorator_name(node: ast.expr) -> str:
    """``overload`` for ``@overload``, ``@typing.overload`` and ``@overload(...)``; the last attribute name."""
    if isinstance(node, ast.Call):
        node = node.func
    if isinstance(node, ast.Attribute):
        return node.attr
    if isinstance(node, ast.Name):
        return node.id
    return ""


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _statements(body: list[ast.stmt]) -> list[ast.stmt]:
    """``body`` without its docstring."""
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
        if isinstance(body[0].value.value, str):
            return body[1:]
    return body


def _is_declaration(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    if any(_decorator_name(d) in DECLARATION_DECORATORS for d in fn.decorator_list):
        return True
    rest = _statements(fn.body)
    return all(isinstance(s, ast.Pass) or (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant)) for s in rest)


def _body_lines(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> range:
    """The lines of ``fn``'s body after its docstring, excluding the lines of its signature (ruff format puts a
    body on the lines after the signature; a one-line ``def f(): x`` has no line of its own and counts as unrun)."""
    first = _statements(fn.body)[0].lineno
    signature_end = fn.body[0].lineno - 1 if fn.body[0].lineno > fn.lineno else fn.lineno
    return range(max(first, signature_end + 1), fn.end_lineno + 1)


def public_functions(path: Path, module: str) -> list[Function]:
    """The public functions of one module file, by the rule of this module's docstring."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[Function] = []

    def visit(body: list[ast.stmt], prefix: str) -> None:
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if not _is_private(node.name) and not _is_declaration(node):
                    found.append(Function(module, prefix + node.name, path, node.lineno, _body_lines(node)))
            elif isinstance(node, ast.ClassDef):
                if not _is_private(node.name):
                    visit(node.body, f"{prefix}{node.name}.")
            elif isinstance(node, ast.If):
                if not _is_type_checking(node.test):
                    visit(node.body, prefix)
                visit(node.orelse, prefix)
            elif isinstance(node, (ast.For, ast.AsyncFor, ast.While)):
                visit(node.body, prefix)
                visit(node.orelse, prefix)
            elif isinstance(node, (ast.With, ast.AsyncWith)):
                visit(node.body, prefix)
            elif isinstance(node, ast.Try) or type(node).__name__ == "TryStar":
                visit(node.body, prefix)
                for handler in node.handlers:
                    visit(handler.body, prefix)
                visit(node.orelse, prefix)
                visit(node.finalbody, prefix)

    visit(tree.body, "")
    return found


def package_modules(package_dir: Path) -> list[tuple[str, Path]]:
    """``(dotted name, file)`` of every public module under ``package_dir``, sorted by file."""
    out = []
    for path in sorted(package_dir.rglob("*.py")):
        parts = path.relative_to(package_dir.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if any(_is_private(p) or p == "__main__" for p in parts):
            continue
        out.append((".".join(parts), path))
    return out


def executed_lines(data_file: Path, package_dir: Path) -> dict[Path, set[int]]:
    """Executed lines per file of ``package_dir`` in the coverage data ``data_file`` (absolute paths; a file
    recorded under another checkout is matched by its path from the package's parent directory)."""
    import coverage

    if not data_file.is_file():
        raise InputError(
            f"coverage data: expected the file {data_file} (written by `pytest --cov`, the tests step of "
            "`python3 dev.py test`), found no such file"
        )
    data = coverage.CoverageData(basename=str(data_file))
    try:
        data.read()
        measured = data.measured_files()
    except Exception as exc:  # coverage raises its own DataError / sqlite errors for a file that is not its data
        raise InputError(
            f"coverage data: expected a coverage data file at {data_file}, got one coverage cannot read "
            f"({type(exc).__name__}: {' '.join(str(exc).split())})"
        ) from None
    if not measured:
        raise InputError(f"coverage data: expected measured files in {data_file}, got none (an empty data file)")
    base = package_dir.resolve().parent
    by_tail: dict[tuple[str, ...], list[str]] = {}
    for name in measured:
        parts = Path(name).parts
        if package_dir.name in parts:
            i = len(parts) - 1 - parts[::-1].index(package_dir.name)
            by_tail.setdefault(parts[i:], []).append(name)
    out: dict[Path, set[int]] = {}
    for path in package_dir.resolve().rglob("*.py"):
        name = str(path)
        if name not in measured:
            tail = by_tail.get(path.relative_to(base).parts, [])
            if len(tail) != 1:
                continue
            name = tail[0]
        out[path] = set(data.lines(name) or ())
    return out


def unexercised(package_dir: Path, data_file: Path) -> tuple[list[Function], int]:
    """``(public functions of the package none of whose body lines ran, number of public functions)``."""
    package_dir = package_dir.resolve()
    if not (package_dir / "__init__.py").is_file():
        raise InputError(f"package: expected a directory with an __init__.py, got {package_dir}")
    lines = executed_lines(data_file, package_dir)
    functions = [f for module, path in package_modules(package_dir) for f in public_functions(path, module)]
    missed = [f for f in functions if lines.get(f.path, set()).isdisjoint(f.body)]
    return missed, len(functions)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.exercised", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=ROOT, help="repository root (default: this checkout)")
    parser.add_argument("--package", default=PACKAGE, help=f"package directory under the root (default {PACKAGE})")
    parser.add_argument(
        "--data", type=Path, default=None, help="coverage data file (default: $COVERAGE_FILE, else ROOT/.coverage)"
    )
    args = parser.parse_args(argv)
    root = args.root.resolve()
    data_file = args.data or Path(os.environ.get("COVERAGE_FILE") or root / ".coverage")
    try:
        missed, total = unexercised(root / args.package, data_file)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    if missed:
        print(f"{len(missed)} of {total} public functions of {args.package} are not exercised by the tests:")
        for f in missed:
            print(f"  {f.describe(root)}")
        return 1
    print(f"all {total} public functions of {args.package} are exercised by the tests")
    return 0


if __name__ == "__main__":
    sys.exit(main())
