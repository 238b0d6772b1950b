"""Layering. Inside ``safeguard_core``: the architecture map (``safeguard_core.layers``, docs/architecture.md) — a
module imports only its own layer and the layers below it, and no modules import each other in a circle
(imports in functions and under ``TYPE_CHECKING`` included). Around it (DESIGN.md §8): the framework imports no
plugin; plugins import only ``safeguard_core`` (and third-party libraries); ``contrib/*`` never imports the
reference plugins' internals.

Every ``.py`` file is parsed with ``ast``: ``import a.b``, ``from a.b import c`` (at any depth, lazy imports in
functions included) and ``importlib.import_module("a.b")`` / ``__import__("a.b")`` calls with a string literal.
"""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

from safeguard_core._moved import MOVED
from safeguard_core.layers import LAYERS, TOP_LEVEL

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


IMPORT_CALLS = {"import_module", "__import__", "resolve_name"}


def _call_imports(tree: ast.AST, package: list[str] | None) -> list[tuple[int, str]]:
    """``(line, module)`` for the modules named by literal strings in ``importlib.import_module(name, package)``
    (relative names anchored at the call's ``package`` or else the file's ``package``; keyword arguments too),
    ``__import__(name, globals, locals, fromlist, level)`` and ``pkgutil.resolve_name("a.b:c")``, including under
    another name (``from importlib import import_module as load``). With ``package`` None a relative name that the
    call does not anchor itself is left out."""
    aliases = set(IMPORT_CALLS)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module in ("importlib", "pkgutil"):
            aliases |= {a.asname or a.name for a in node.names if a.name in IMPORT_CALLS}
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        fname = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
        if fname not in aliases:
            continue
        args = dict(enumerate(node.args))
        keywords = {k.arg: k.value for k in node.keywords}
        name = args.get(0, keywords.get("name"))
        if not (isinstance(name, ast.Constant) and isinstance(name.value, str)):
            continue
        text = name.value.split(":")[0]
        dots = len(text) - len(text.lstrip("."))
        names: list[str] = []
        anchor = package
        if fname == "__import__":
            lv = args.get(4, keywords.get("level"))
            dots = lv.value if isinstance(lv, ast.Constant) and isinstance(lv.value, int) else dots
            fromlist = args.get(3, keywords.get("fromlist"))
            names = [e.value for e in getattr(fromlist, "elts", []) if isinstance(e, ast.Constant)]
        else:
            given = args.get(1, keywords.get("package"))
            if isinstance(given, ast.Constant) and isinstance(given.value, str):
                anchor = given.value.split(".")
        if dots and anchor is None:
            continue
        rest = text.lstrip(".")
        base = (anchor[: len(anchor) - (dots - 1)] if dots and anchor else []) + ([rest] if rest else [])
        module = ".".join(base)
        found += [(node.lineno, module)] + [(node.lineno, f"{module}.{n}") for n in names]
    return found


def imported_modules(
    source: str, filename: str = "<string>", package: list[str] | None = None
) -> list[tuple[int, str]]:
    """``(line, module)`` for every absolute import in ``source`` (``import a.b``, ``from a.b import c``) and every
    module named in an import call (:func:`_call_imports`; relative names only when ``package``, the file's own
    package, is given — the ``from .x import`` statements are :func:`import_graph`'s)."""
    tree = ast.parse(source, filename)
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:
                found.append((node.lineno, node.module))
    return found + _call_imports(tree, package)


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
        "import numpy as np\nfrom safeguard_core.contract.kinds import Dynamics\n",
        "import importlib\nm = importlib.import_module('.sets', __name__)\n",
        "s = 'import safeguard_reference'\n",  # a string, not an import
    ],
)
def test_checker_allows_framework_imports(source):
    assert all(m.split(".")[0] != "safeguard_reference" for _, m in imported_modules(source))


# --- the architecture map: layers inside safeguard_core --------------------------------------------------------

RANK = {layer.name: i for i, layer in enumerate(LAYERS)}


def core_sources(core: Path = CORE) -> dict[str, str]:
    """``{module name: source}`` for every module of the package (``safeguard_core.analysis.reach``; a package's
    ``__init__`` is the package's name)."""
    out = {}
    for path in py_files(core):
        parts = list(path.relative_to(core.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path.read_text(encoding="utf-8")
    return out


def import_graph(sources: dict[str, str]) -> dict[str, set[str]]:
    """Module -> the package modules it imports: absolute and relative imports anywhere in the file (functions,
    ``TYPE_CHECKING``, ``try`` blocks), literal names given to ``import_module``/``__import__``/``resolve_name``;
    ``from PKG import NAME`` is ``PKG.NAME`` when that is a module. An import of a flat-layout path
    (``safeguard_core.reach``) stays that name (no module of the package has it)."""
    graph: dict[str, set[str]] = {}
    for name, source in sources.items():
        is_package = any(m.startswith(name + ".") for m in sources)
        package = name.split(".") if is_package else name.split(".")[:-1]
        tree = ast.parse(source, name)
        targets: set[str] = {m for _, m in imported_modules(source, name, package)}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package[: len(package) - (node.level - 1)]
                    module = ".".join(base + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                subs = [f"{module}.{a.name}" for a in node.names if f"{module}.{a.name}" in sources]
                targets.update(subs)
                if len(subs) < len(node.names):  # a name from the module itself (``from . import x``: only x)
                    targets.add(module)
                    targets.update(f"{module}.{a.name}" for a in node.names)
        found = set()
        for t in targets:
            if not t.startswith("safeguard_core"):
                continue
            if t.split(".")[1:2] and t.split(".")[1] in MOVED and t not in sources:
                found.add(".".join(t.split(".")[:2]))  # a deprecated flat-layout path
                continue
            while t and t not in sources:  # a name inside a module: the module
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
        graph[name] = found
    return graph


def layer_of(module: str) -> str | None:
    """The layer a module belongs to (its folder under ``safeguard_core``), ``None`` at the top level."""
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in RANK:
        return parts[1]
    return None


def layering_problems(sources: dict[str, str]) -> list[str]:
    """Every way ``sources`` break the map: an upward import, a layer importing the package's top level, a
    top-level module importing beyond what ``TOP_LEVEL`` allows it, a module in no layer beyond ``TOP_LEVEL``, a
    folder that is no layer, an import of a deprecated flat-layout path, and every import cycle."""
    graph = import_graph(sources)
    problems = []
    for module in sorted(graph):
        parts = module.split(".")
        own = layer_of(module)
        top = parts[1] if len(parts) == 2 and own is None else "__init__" if len(parts) == 1 else None
        if top is not None and top not in TOP_LEVEL:
            problems.append(f"{module}: a module at the top level outside the map's TOP_LEVEL {sorted(TOP_LEVEL)}")
        if len(parts) >= 3 and own is None:
            problems.append(f"{module}: in a folder that is no layer of the map")
        for target in sorted(graph[module]):
            other = layer_of(target)
            tparts = target.split(".")
            if len(tparts) == 2 and tparts[1] in MOVED and target not in sources:
                new = " / ".join(f"safeguard_core.{n}" for n in MOVED[tparts[1]])
                problems.append(f"{module} imports {target}: a deprecated flat-layout path (use {new})")
            elif top is not None:
                key = other or (tparts[1] if len(tparts) == 2 else "__init__")
                if key not in TOP_LEVEL.get(top, ()):
                    allowed = ", ".join(TOP_LEVEL.get(top, ())) or "nothing of the package"
                    problems.append(f"{module} imports {target}: the top-level {top} may import {allowed}")
            elif own is None:
                continue
            elif other is None and target.startswith("safeguard_core"):
                problems.append(f"{module} imports {target}: a layer must not import the package's top level")
            elif other is not None and RANK[other] > RANK[own]:
                problems.append(f"{module} imports {target}: {own} may not import {other} (a layer above it)")
    try:
        graphlib.TopologicalSorter({m: graph[m] for m in graph}).prepare()
    except graphlib.CycleError as exc:
        problems.append("import cycle: " + " -> ".join(exc.args[1]))
    return problems


def test_the_package_follows_the_architecture_map():
    assert layering_problems(core_sources()) == []


def test_every_layer_is_a_folder_and_the_top_level_is_small():
    folders = sorted(p.parent.name for p in CORE.glob("*/__init__.py"))
    assert folders == sorted(RANK), "every package folder is a layer of the map, every layer a folder"
    top = sorted(p.stem for p in CORE.glob("*.py"))
    assert top == sorted(TOP_LEVEL) and len(top) <= 8


def test_the_map_orders_what_the_issue_asks_for():
    """The contract at the bottom, the command line on top, the kit below everything that reads scenario files."""
    names = [layer.name for layer in LAYERS]
    assert names[0] == "contract" and names[-1] == "cli"
    assert names.index("analysis") < names.index("planning") < names.index("simulation") < names.index("experiments")
    assert names.index("testing") < names.index("scenarios")


# the checker fails on each kind of violation, injected into a copy of the real sources
INJECTED = [
    # an upward import, at module level
    ("safeguard_core.contract.kinds", "from ..planning.safeguard import Plan\n", "contract may not import planning"),
    # ... lazily inside a function
    (
        "safeguard_core.analysis.reach",
        "def _f():\n    from ..simulation.simulate import simulate\n",
        "analysis may not",
    ),
    # ... under TYPE_CHECKING
    (
        "safeguard_core.planning.safeguard",
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..scenarios.scenario import Scenario\n",
        "planning may not import scenarios",
    ),
    # ... absolute, and through importlib
    ("safeguard_core.simulation.simulate", "import safeguard_core.experiments.campaign\n", "simulation may not"),
    (
        "safeguard_core.experiments.compare",
        "import importlib\nm = importlib.import_module('safeguard_core.cli')\n",
        "experiments may not import cli",
    ),
    # the kit reading scenario files
    (
        "safeguard_core.testing.sets",
        "from ..scenarios.files import load_scenario\n",
        "testing may not import scenarios",
    ),
    # a layer importing the package face
    ("safeguard_core.analysis.risk", "from safeguard_core import Session\n", "must not import the package's top level"),
    ("safeguard_core.analysis.risk", "from .. import Session\n", "must not import the package's top level"),
    # the forms a module can be named in a call: anchored relative, keyword, aliased, __import__ with a level
    (
        "safeguard_core.contract.kinds",
        "import importlib\nimportlib.import_module('.cli', 'safeguard_core')\n",
        "contract may not import cli",
    ),
    (
        "safeguard_core.contract.kinds",
        "import importlib\nimportlib.import_module(name='safeguard_core.cli')\n",
        "contract may not import cli",
    ),
    (
        "safeguard_core.contract.kinds",
        "from importlib import import_module as load\nload('safeguard_core.experiments.campaign')\n",
        "contract may not import experiments",
    ),
    (
        "safeguard_core.contract.kinds",
        "__import__('experiments', globals(), None, ['campaign'], 2)\n",
        "contract may not import experiments",
    ),
    (
        "safeguard_core.contract.kinds",
        "import pkgutil\npkgutil.resolve_name('safeguard_core.cli:entry')\n",
        "contract may not import cli",
    ),
    # the top level: the map imports nothing, the aliases nothing by name, the face no experiment
    ("safeguard_core.layers", "from .cli import entry\n", "the top-level layers may import nothing"),
    (
        "safeguard_core._moved",
        "from .experiments.campaign import run_campaign\n",
        "the top-level _moved may import nothing",
    ),
    ("safeguard_core", "from .experiments.campaign import run_campaign\n", "the top-level __init__ may import"),
    # a deprecated flat-layout path, inside the package
    (
        "safeguard_core.analysis.risk",
        "from ..reach import reach\n",
        "a deprecated flat-layout path (use safeguard_core.analysis.reach)",
    ),
    # a cycle inside one layer (no upward arrow), under TYPE_CHECKING
    (
        "safeguard_core.analysis.safety",
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .risk import PlanRisk\n",
        "import cycle",
    ),
]


@pytest.mark.parametrize("module, line, message", INJECTED)
def test_the_layering_check_fails_on_an_injected_violation(module, line, message):
    sources = core_sources()
    assert module in sources
    sources[module] = sources[module] + "\n" + line
    problems = layering_problems(sources)
    assert any(message in p for p in problems), problems


def test_the_layering_check_fails_on_a_module_outside_the_map():
    sources = core_sources()
    sources["safeguard_core.helpers"] = "x = 1\n"
    sources["safeguard_core.misc.__init__"] = ""  # keeps misc a package name
    sources["safeguard_core.misc.tools"] = "y = 2\n"
    problems = layering_problems(sources)
    assert any("safeguard_core.helpers: a module at the top level" in p for p in problems), problems
    assert any("safeguard_core.misc.tools: in a folder that is no layer" in p for p in problems), problems


def test_the_gallery_and_the_benchmarks_import_nothing_from_the_command_line():
    """The examples are what users copy: they call the layers, never the CLI's internals (its face is the
    ``safeguard`` command)."""
    files = py_files(ROOT / "examples") + py_files(ROOT / "benchmarks")
    assert files
    bad = [
        f"{p.relative_to(ROOT)}:{line}: {m}"
        for p in files
        for line, m in imported_modules(p.read_text(encoding="utf-8"))
        if m == "safeguard_core.cli" or m.startswith("safeguard_core.cli.")
    ]
    assert bad == []


# --- the flat layout's module paths: deprecated aliases, and nothing of ours uses them ---------------------------


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_module_path_warns_and_gives_the_same_objects(old):
    import importlib
    import sys

    sys.modules.pop(f"safeguard_core.{old}", None)
    with pytest.warns(DeprecationWarning, match=rf"safeguard_core\.{old} is deprecated") as caught:
        alias = importlib.import_module(f"safeguard_core.{old}")
    assert caught[0].filename == __file__  # the warning points at the importing line
    news = [importlib.import_module(f"safeguard_core.{n}") for n in MOVED[old]]
    if len(news) == 1:
        assert alias is news[0] and alias.__spec__.name == news[0].__name__  # the real module, its own spec
    else:
        for new in news:
            public = [a for a in dir(new) if not a.startswith("_")]
            assert public and all(
                getattr(alias, a) is getattr(news[[hasattr(n, a) for n in news].index(True)], a) for a in public
            )
        with pytest.raises(AttributeError):
            alias.no_such_name
    sys.modules.pop(f"safeguard_core.{old}", None)


def test_old_paths_cover_the_flat_layout_and_nothing_of_ours_uses_them():
    import subprocess

    flat = subprocess.run(
        ["git", "-C", str(ROOT), "show", "d041162:safeguard_core"], capture_output=True, text=True
    ).stdout.split()
    flat_modules = {f[:-3] for f in flat if f.endswith(".py") and not f.startswith("__")}
    if flat:  # a clone without that commit (shallow) has nothing to compare with
        assert flat_modules == set(MOVED)
    ours = py_files(ROOT / "plugins") + py_files(ROOT / "contrib") + py_files(ROOT / "examples") + py_files(CORE)
    ours += [p for p in py_files(ROOT / "tests") if p.name != "test_layering.py"]
    used = [
        f"{p.relative_to(ROOT)}:{line}: {m}"
        for p in ours
        for line, m in imported_modules(p.read_text(encoding="utf-8"))
        if m.split(".")[:2][-1] in MOVED and m.startswith("safeguard_core.")
    ]
    assert used == []


def test_importing_every_module_of_the_package_warns_about_nothing():
    """In a fresh interpreter (the package not yet imported), with deprecation warnings as errors: nothing of ours
    reaches an old path, through any import the package makes itself."""
    import subprocess
    import sys

    modules = sorted(m for m in core_sources() if not m.endswith("__main__"))
    code = "import importlib\nfor m in %r:\n    importlib.import_module(m)\nprint(len(%r))" % (modules, modules)
    out = subprocess.run(
        [sys.executable, "-W", "error::DeprecationWarning", "-c", code], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == str(len(modules)) and len(modules) > 60


def test_patching_a_name_through_a_split_old_path_patches_its_new_module_and_undoes_exactly():
    from unittest import mock

    import safeguard_core.scenarios.files as files
    import safeguard_core.simulation.validate as validate

    real_validate, real_load = validate.validate_scenario, files.load_scenario
    with pytest.warns(DeprecationWarning):
        import safeguard_core.validate as old_validate  # noqa: F401 (the alias is what mock resolves)
    with mock.patch("safeguard_core.validate.validate_scenario", lambda *a: "patched"):
        assert validate.validate_scenario() == "patched"
    assert validate.validate_scenario is real_validate
    mp = pytest.MonkeyPatch()
    with pytest.warns(DeprecationWarning):
        import safeguard_core.scenario as old_scenario
    mp.setattr(old_scenario, "load_scenario", lambda *a: "patched")
    assert files.load_scenario() == "patched"
    mp.undo()
    assert files.load_scenario is real_load
    namespace: dict = {}
    exec("from safeguard_core.scenario import *", namespace)
    assert {"Scenario", "load_scenario", "World", "scenario_from_dict", "M_MAX"} <= set(namespace)


@pytest.mark.parametrize(
    "cli_module, name, new_module",
    [
        ("cmd_run", "run_figure", "run"),
        ("cmd_run", "plan_json", "run"),
        ("cmd_run", "write_run_outputs", "run"),
        ("cmd_reach", "Table1Row", "table1"),
        ("cmd_reach", "FACTORS", "validation"),
    ],
)
def test_names_that_left_the_cli_still_import_from_it_with_a_warning(cli_module, name, new_module):
    import importlib

    old = importlib.import_module(f"safeguard_core.cli.{cli_module}")
    new = importlib.import_module(f"safeguard_core.experiments.{new_module}")
    with pytest.warns(DeprecationWarning, match=rf"cli\.{cli_module}\.{name} is deprecated: it moved to"):
        got = getattr(old, name)
    assert got is getattr(new, name)
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        old.no_such_name
