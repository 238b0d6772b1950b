"""The example gallery's scripts (examples/plot_*.py) are run by the docs build (sphinx-gallery), so they are not
run here. What the build does not check: that they stay on the public API (a gallery teaches what users may
import) and that they run standalone without a screen (the Agg backend chosen before pyplot is imported)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCRIPTS = sorted(EXAMPLES.glob("plot_*.py"))
OURS = ("safeguard_core", "safeguard_reference", "safeguard_ukf", "safeguard_quadrotor")


def private_imports(source: str) -> list[str]:
    """Names imported from the project's packages that are private: a module path or an imported name with a
    leading underscore (``from safeguard_core.analysis.reach import _reach_compiled``, ``import safeguard_core._x``)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in OURS:
            parts = node.module.split(".")
            found += [f"{node.module}.{a.name}" for a in node.names if any(p.startswith("_") for p in parts + [a.name])]
        elif isinstance(node, ast.Import):
            found += [
                a.name
                for a in node.names
                if a.name.split(".")[0] in OURS and any(p.startswith("_") for p in a.name.split("."))
            ]
        elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            root = node.value
            while isinstance(root, ast.Attribute):
                root = root.value
            if isinstance(root, ast.Name) and root.id in OURS:
                found.append(ast.unparse(node))
    return found


def backend_problems(source: str) -> list[str]:
    """``matplotlib.use("Agg")`` must come before ``import matplotlib.pyplot``; ``plt.show()`` is not called."""
    tree = ast.parse(source)
    use_line = pyplot_line = None
    problems = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            target = ast.unparse(node.func)
            if target == "matplotlib.use" and node.args and ast.literal_eval(node.args[0]) == "Agg":
                use_line = node.lineno if use_line is None else min(use_line, node.lineno)
            if target.endswith(".show") and target.split(".")[0] in ("plt", "pyplot", "matplotlib"):
                problems.append(f"line {node.lineno}: {target}() (blocks or warns when run standalone)")
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        if any(n == "matplotlib.pyplot" for n in names):
            pyplot_line = node.lineno if pyplot_line is None else min(pyplot_line, node.lineno)
    if pyplot_line is not None and (use_line is None or use_line > pyplot_line):
        problems.append(f"line {pyplot_line}: matplotlib.pyplot imported before matplotlib.use('Agg')")
    return problems


def test_the_gallery_has_its_header_page_and_six_examples():
    assert (EXAMPLES / "README.rst").is_file()
    assert [p.name for p in SCRIPTS] == [
        "plot_coverage.py",
        "plot_demo.py",
        "plot_fig4a.py",
        "plot_reach_sets.py",
        "plot_table1.py",
        "plot_writing_a_plugin.py",
    ]


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_examples_use_only_the_public_api(script):
    assert private_imports(script.read_text(encoding="utf-8")) == []


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_examples_run_standalone_without_a_screen(script):
    assert backend_problems(script.read_text(encoding="utf-8")) == []


def test_the_checks_catch_what_they_are_for():
    assert private_imports("from safeguard_core.analysis.reach import _reach_compiled, reach") == [
        "safeguard_core.analysis.reach._reach_compiled"
    ]
    assert private_imports("from safeguard_core._hidden import x\nimport safeguard_reference._y") == [
        "safeguard_core._hidden.x",
        "safeguard_reference._y",
    ]
    assert private_imports("import safeguard_core\nsafeguard_core.scenarios.scenario._default_text()") == [
        "safeguard_core.scenarios.scenario._default_text"
    ]
    assert private_imports("from safeguard_core.analysis.reach import reach\nfrom numpy import _core") == []
    assert backend_problems("import matplotlib.pyplot as plt\nimport matplotlib\nmatplotlib.use('Agg')") == [
        "line 1: matplotlib.pyplot imported before matplotlib.use('Agg')"
    ]
    assert backend_problems("import matplotlib.pyplot as plt") == [
        "line 1: matplotlib.pyplot imported before matplotlib.use('Agg')"
    ]
    assert backend_problems(
        "import matplotlib\nmatplotlib.use('Agg')\nimport matplotlib.pyplot as plt\nplt.show()"
    ) == ["line 4: plt.show() (blocks or warns when run standalone)"]
    assert backend_problems("import matplotlib\nmatplotlib.use('Agg')\nfrom matplotlib import pyplot") == []
