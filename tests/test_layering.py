"""Layering (DESIGN.md §8): the framework imports no plugin; plugins import only ``safeguard_core`` (and
third-party libraries); ``contrib/*`` never imports the reference plugins' internals.

Every ``.py`` file is parsed with ``ast``: ``import a.b``, ``from a.b import c`` (at any depth, lazy imports in
functions included) and ``importlib.import_module("a.b")`` / ``__import__("a.b")`` calls with a string literal.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "safeguard_core"
PLUGINS = ROOT / "plugins"
CONTRIB = ROOT / "contrib"

#: Top-level packages that are plugins shipped in this repository (what the framework must not import): the
#: reference plugins and every contrib distribution's packages (``contrib/*/src/*`` or ``contrib/*/*``).
CONTRIB_PACKAGES = (
    sorted(
        {p.parent.name for p in CONTRIB.glob("*/src/*/__init__.py")}
        | {p.parent.name for p in CONTRIB.glob("*/*/__init__.py")}
    )
    if CONTRIB.is_dir()
    else []
)
REFERENCE_PACKAGES = sorted(p.name for p in PLUGINS.iterdir() if (p / "__init__.py").is_file())
PLUGIN_PACKAGES = REFERENCE_PACKAGES + CONTRIB_PACKAGES


def imported_modules(source: str, filename: str = "<string>") -> list[tuple[int, str]]:
    """``(line, module)`` for every absolute import in ``source`` (relative imports are the file's own
    package and are left out), including ``importlib.import_module("...")`` and ``__import__("...")``."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:
                found.append((node.lineno, node.module))
        elif isinstance(node, ast.Call) and node.args:
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
            arg = node.args[0]
            if (
                name in ("import_module", "__import__")
                and isinstance(arg, ast.Constant)
                and isinstance(arg.value, str)
                and not arg.value.startswith(".")
            ):
                found.append((node.lineno, arg.value))
    return found


def violations(files: list[Path], allowed, root: Path = ROOT) -> list[str]:
    """``file:line: module`` for every import of a module for which ``allowed(top_level_name)`` is false."""
    bad = []
    for path in files:
        for line, module in imported_modules(path.read_text(encoding="utf-8"), str(path)):
            if not allowed(module.split(".")[0]):
                bad.append(f"{path.relative_to(root)}:{line}: imports {module}")
    return bad


def py_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*.py") if ".venv" not in p.parts)


def core_allows(top: str) -> bool:
    return top not in PLUGIN_PACKAGES


def plugin_allows(own: str):
    """A plugin package may import itself, ``safeguard_core``, the standard library and third-party libraries,
    but no other plugin of this repository."""
    return lambda top: top == own or top not in PLUGIN_PACKAGES


def test_there_are_files_and_plugins_to_check():
    assert len(py_files(CORE)) > 20
    assert "safeguard_reference" in PLUGIN_PACKAGES and "safeguard_quadrotor" in PLUGIN_PACKAGES


def test_framework_imports_no_plugin():
    assert violations(py_files(CORE), core_allows) == []


def package_dir(package: str) -> Path:
    """Where a plugin package's source lives: ``plugins/NAME`` or a contrib distribution's ``src/NAME``
    (or ``NAME``)."""
    if (PLUGINS / package).is_dir():
        return PLUGINS / package
    found = sorted(CONTRIB.glob(f"*/src/{package}")) + sorted(CONTRIB.glob(f"*/{package}"))
    assert found, f"no source folder for plugin package {package}"
    return found[0]


@pytest.mark.parametrize("package", PLUGIN_PACKAGES)
def test_plugins_import_only_safeguard_core(package):
    files = py_files(package_dir(package))
    assert files, f"{package}: no Python files found (the scan would check nothing)"
    assert violations(files, plugin_allows(package)) == []
    # and what they do import of the framework is safeguard_core (not e.g. the tests)
    tops = {m.split(".")[0] for p in files for _, m in imported_modules(p.read_text(encoding="utf-8"))}
    assert "tests" not in tops


def test_contrib_imports_no_reference_internals(tmp_path):
    """A contrib distribution is shaped like a third party's: it may find the reference components by their
    registered names (a ``Session``), never by importing ``plugins/*``. (Before ``contrib/`` exists the scan
    has nothing to read; the same scan must still catch a contrib-shaped file that does import them.)"""

    def contrib_allows(top: str) -> bool:
        return top not in REFERENCE_PACKAGES

    assert violations(py_files(CONTRIB) if CONTRIB.is_dir() else [], contrib_allows) == []
    fake = tmp_path / "contrib" / "safeguard-x" / "safeguard_x" / "plugin.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("from safeguard_reference.sets import ProbZonotope\n")
    assert violations(py_files(tmp_path / "contrib"), contrib_allows, tmp_path) == [
        "contrib/safeguard-x/safeguard_x/plugin.py:1: imports safeguard_reference.sets"
    ]


# --- the checker itself can fail ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "source",
    [
        "import safeguard_reference\n",
        "import safeguard_reference.dynamics as d\n",
        "from safeguard_reference.sets import ProbZonotope\n",
        "def f():\n    from safeguard_reference import ekf\n    return ekf\n",
        "import importlib\nm = importlib.import_module('safeguard_reference.lqr')\n",
        "from importlib import import_module\nm = import_module('safeguard_reference')\n",
        "m = __import__('safeguard_reference.checkers')\n",
        "try:\n    import numpy\nexcept ImportError:\n    import safeguard_reference\n",
    ],
)
def test_checker_catches_plugin_imports(tmp_path, source):
    bad = tmp_path / "bad.py"
    bad.write_text(source)
    assert all(
        m.split(".")[0] == "safeguard_reference" or m in ("numpy", "importlib") for _, m in imported_modules(source)
    )
    assert any(m.split(".")[0] == "safeguard_reference" for _, m in imported_modules(source))


@pytest.mark.parametrize(
    "source",
    [
        "from . import sets\n",
        "from .sets import x\n",
        "import numpy as np\nfrom safeguard_core.interfaces import Dynamics\n",
        "import importlib\nm = importlib.import_module('.sets', __name__)\n",
        "s = 'import safeguard_reference'\n",  # a string, not an import
    ],
)
def test_checker_allows_framework_imports(source):
    assert all(m.split(".")[0] != "safeguard_reference" for _, m in imported_modules(source))


if __name__ == "__main__":  # pragma: no cover - a quick report from the command line
    problems = violations(py_files(CORE), core_allows)
    print("\n".join(problems) or "ok")
    sys.exit(1 if problems else 0)


def absolute_imports(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """``(line, module)`` for every import in ``path``, relative ones resolved against the file's package."""
    package = list(path.relative_to(root).with_suffix("").parts[:-1])
    found = list(imported_modules(path.read_text(encoding="utf-8"), str(path)))
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level > 0:
            base = package[: len(package) - (node.level - 1)]
            found.append((node.lineno, ".".join(base + ([node.module] if node.module else []))))
    return found


def cli_importers(files: list[Path], root: Path = ROOT) -> list[str]:
    """``file:line: module`` for every import of ``safeguard_core.cli`` outside the command line itself (``cli/``
    and ``__main__.py``): the layers below the face of the program must not reach up into it."""
    bad = []
    for path in files:
        rel = path.relative_to(root)
        if rel.parts[:2] == ("safeguard_core", "cli") or rel.name == "__main__.py":
            continue
        for line, module in absolute_imports(path, root):
            if module == "safeguard_core.cli" or module.startswith("safeguard_core.cli."):
                bad.append(f"{rel}:{line}: imports {module}")
    return bad


def test_only_the_command_line_imports_the_command_line():
    assert cli_importers(py_files(CORE)) == []


def test_the_cli_check_sees_relative_imports(tmp_path):
    pkg = tmp_path / "safeguard_core" / "experiments"
    pkg.mkdir(parents=True)
    (pkg / "x.py").write_text("def f():\n    from ..cli.cmd_reach import check_candidate\n")
    (pkg / "y.py").write_text("from ..validate import validate_scenario\n")
    assert cli_importers(sorted(pkg.glob("*.py")), tmp_path) == [
        "safeguard_core/experiments/x.py:2: imports safeguard_core.cli.cmd_reach"
    ]
