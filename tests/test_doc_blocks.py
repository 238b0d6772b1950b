"""Every fenced code block of the README and the guides is executed or checked (issue #17), so a renamed argument
breaks the build, not the reader.

The blocks are found by parsing the Markdown of ``README.md``, ``docs/**/*.md``, ``contrib/*/README.md`` and
``contrib/*/docs/**/*.md`` (``docs/_build`` excluded): a new block is covered without touching this file, and a
block whose kind (the fence's info string) is not one of these fails ``test_every_block_has_a_known_kind``.

``python``
    Executed, per Markdown file in order, in one namespace (like a notebook), in a temporary working directory.
    A block whose first line is ``# some/module.py`` is that file: it is written under the temporary directory
    (which is on ``sys.path``, so a later block can import it) and imported at its place. Hook implementations a
    block defines are registered with a ``PluginManager`` of the project's hook specifications (a renamed hook or
    argument fails).
``python abridged``
    An excerpt of real files, named in its first comment line: compiled; its imports are executed; every class
    and function it shows must exist in those files with the parameters (and literal defaults) it shows, and
    every literal class attribute it shows must equal the real one.
``python sketch``
    Code that cannot run here (its first comment line says why): compiled, its imports executed, every
    attribute it reads from an imported ``safeguard*`` module must exist.
``toml``
    Parsed with ``tomllib``. A scenario fragment (only scenario sections) is merged over the built-in scenario
    and must pass ``safeguard scenario show FILE``. A ``pyproject.toml`` fragment must declare its plugins in
    the entry-point group the registry loads, each naming a module whose hooks are valid; a fragment whose first
    comment line names a real ``pyproject.toml`` must agree with that file on every key it shows.
``bash``
    One command per line (``\\`` continuations joined, comments stripped). ``safeguard`` commands run in-process
    (``safeguard_core.cli.run``) in the temporary directory, ``DIR``/``FILE`` placeholders replaced by fresh
    paths, and must exit 0 — except those in ``CHECK_ONLY`` (minutes of work), which must parse (click's
    ``make_context`` on the exact arguments) and pass the command's own input checks (scenario, ``--set``,
    variants, sweep, factors) without the work. Synopsis lines (``[--seed S]``, ``K=V``, ``a|b``, ``...``):
    the subcommand must exist and every option they name must be one of its options (with a valid value where
    one is shown). ``python3 dev.py X``: X must be a subcommand of ``dev.py``. Any other command fails: add a
    rule here first.
``console``
    ``$ command`` lines run like ``bash`` commands (always for real, so keep them cheap); the lines that follow
    are their expected output (stdout and stderr), compared exactly.
``text``
    Output, formulas, diagrams: nothing to run.
MyST directives (``{toctree}``, ``{include}``, ``{eval-rst}``, ``{math}``)
    Not code: skipped.

The files named in commands (``my.toml``, ``bad.toml``, ...) are ``FIXTURES``.

Examples in docstrings (the API reference shows them): every ``::`` literal block of a module, class or function
docstring of ``safeguard_core``, the reference plugins and the contrib distributions that is Python with an import
is checked like a ``python sketch``, and its ``@hookimpl`` functions against the hook specifications.
"""

from __future__ import annotations

import ast
import contextlib
import importlib
import importlib.util
import inspect
import io
import re
import shlex
import shutil
import sys
import textwrap
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np
import pluggy
import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
KINDS = {"python", "bash", "console", "toml", "text"}
PYTHON_MARKERS = {"abridged", "sketch"}
MYST_DIRECTIVES = {"{toctree}", "{include}", "{eval-rst}", "{math}"}

#: Subcommands whose work takes minutes (measured: validate 3 s on the rover but 200 s with zonotopes; a bench
#: repeats its work; campaign, compare and train are the long jobs): parsed and input-checked, not run.
CHECK_ONLY = {"campaign", "compare", "train", "validate", "bench"}
#: Scenarios whose run/reach/simulate take 15-45 s on the 2-core CI machine: those commands are checked only.
SLOW_SCENARIOS = {"quadrotor", "rover-beacons"}
#: Files the documented commands and blocks name, created in the working directory before they run.
FIXTURES: dict[str, Any] = {
    "bad.toml": '[sensor]\nplugin = "pose"\nbias_bound = [0.1, -0.1, 0.0]\n',
    "my.toml": '[scenario]\nname = "my"\n\n[simulation]\nrollouts = 20\n',
    "my_robot.toml": '[scenario]\nname = "my robot"\n',
    "my weights.pt": ROOT / "plugins" / "safeguard_reference" / "weights" / "ppo_rover.pt",
}


# -- the Markdown --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Block:
    doc: str  # path relative to ROOT
    line: int  # line of the opening fence (1-based)
    info: str  # the fence's info string
    text: str

    @property
    def kind(self) -> str:
        return self.info.split()[0] if self.info else ""

    @property
    def markers(self) -> set[str]:
        return set(self.info.split()[1:])

    @property
    def where(self) -> str:
        return f"{self.doc}:{self.line}"


_FENCE = re.compile(r"^(?P<indent> *)(?P<fence>`{3,}|~{3,})(?P<info>.*)$")


def parse_blocks(text: str, doc: str = "<doc>") -> list[Block]:
    """The fenced code blocks of Markdown ``text`` (CommonMark fences, at any indentation: in list items too)."""
    blocks: list[Block] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m or (m["fence"][0] == "`" and "`" in m["info"]):
            i += 1
            continue
        indent, fence, start = len(m["indent"]), m["fence"], i
        body: list[str] = []
        i += 1
        while i < len(lines):
            close = re.match(rf"^ *{re.escape(fence[0])}{{{len(fence)},}} *$", lines[i])
            if close:
                break
            body.append(lines[i][indent:] if lines[i][:indent].strip() == "" else lines[i].lstrip())
            i += 1
        else:
            raise AssertionError(f"{doc}:{start + 1}: the code fence {fence} is never closed")
        blocks.append(Block(doc, start + 1, m["info"].strip(), "\n".join(body) + "\n"))
        i += 1
    return blocks


def doc_files() -> list[Path]:
    files = [ROOT / "README.md", *ROOT.glob("docs/**/*.md"), *ROOT.glob("contrib/*/README.md")]
    files += ROOT.glob("contrib/*/docs/**/*.md")
    return sorted({p for p in files if "_build" not in p.relative_to(ROOT).parts})


BLOCKS = [b for p in doc_files() for b in parse_blocks(p.read_text(encoding="utf-8"), str(p.relative_to(ROOT)))]


def _blocks(kind: str) -> list[Block]:
    return [b for b in BLOCKS if b.kind == kind]


# -- shell commands ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    where: str
    text: str  # the command as written (continuations joined, comment stripped)


def commands(block: Block) -> list[Command]:
    """The commands of a ``bash`` block: one per line, ``\\`` continuations joined, comments stripped."""
    out, pending, first = [], "", 0
    for k, line in enumerate(block.text.splitlines()):
        if not pending:
            first = k
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        full, pending = pending + line, ""
        lex = shlex.shlex(full, posix=True, punctuation_chars=False)
        lex.whitespace_split, lex.commenters = True, "#"
        try:
            tokens = list(lex)
        except ValueError as exc:
            raise AssertionError(f"{block.doc}:{block.line + 1 + first}: cannot split {full!r}: {exc}") from None
        if not tokens:
            continue
        out.append(Command(f"{block.doc}:{block.line + 1 + first}", shlex.join(tokens)))
    assert not pending, f"{block.where}: the last line ends with a continuation"
    return out


_PLACEHOLDER = re.compile(r"[A-Z][A-Z0-9_]*(?:[=,][A-Z0-9_]+)*")


def is_synopsis(tokens: list[str]) -> bool:
    """A synopsis names placeholders: ``[--seed S]``, ``K=V``, ``MODEL|all``, ``...`` (``DIR``/``FILE`` alone are
    substituted, not placeholders)."""
    for t in tokens:
        if t in ("DIR", "FILE"):
            continue
        if t.startswith("[") or "|" in t or "..." in t or _PLACEHOLDER.fullmatch(t):
            return True
    return False


def _command_at(path: list[str]) -> click.Command:
    """The click command (or group) at ``path`` of subcommand names below ``safeguard``."""
    from safeguard_core.cli import main

    cmd: click.Command = main
    ctx = click.Context(main, info_name="safeguard")
    for name in path:
        assert isinstance(cmd, click.Group), f"safeguard {' '.join(path)}: {cmd.name} has no subcommands"
        sub = cmd.get_command(ctx, name)
        assert sub is not None, (
            f"safeguard: no subcommand {name!r} of {cmd.name!r}; it has: {', '.join(sorted(cmd.list_commands(ctx)))}"
        )
        cmd, ctx = sub, click.Context(sub, info_name=name, parent=ctx)
    return cmd


def check_synopsis(tokens: list[str]) -> None:
    """The subcommand (each of ``a|b`` alternatives) exists; every ``--option`` is one of its options; a value shown
    after an option is valid for it (each lowercase alternative of a ``Choice``)."""
    from safeguard_core.cli import main

    args = [t.strip("[]") for t in tokens[1:]]
    path: list[str] = []
    leaf: click.Command = main
    while isinstance(leaf, click.Group):
        assert args and not args[0].startswith("-"), f"safeguard {' '.join(path)}: expected a subcommand"
        path.append(args.pop(0))
        if "|" in path[-1]:
            for alt in path[-1].split("|"):
                check_synopsis(["safeguard", *path[:-1], alt, *args])
            return
        leaf = _command_at(path)
    options = {o: p for p in leaf.params if isinstance(p, click.Option) for o in p.opts + p.secondary_opts}
    name = "safeguard " + " ".join(path)
    for k, tok in enumerate(args):
        if not tok.startswith("--"):
            continue
        opt, _, inline = tok.partition("=")
        assert opt in options, f"{name}: no option {opt}; it has: {', '.join(sorted(options))}"
        param = options[opt]
        if param.is_flag:
            continue
        value = inline or (args[k + 1] if k + 1 < len(args) else "")
        if not value or value.startswith("-"):
            continue
        shown = [v for v in value.split("|") if not _PLACEHOLDER.fullmatch(v) and v != "..."] if "|" in value else []
        if "|" not in value and not _PLACEHOLDER.fullmatch(value) and value != "...":
            shown = [value]
        for v in shown:
            try:
                param.type.convert(v, param, None)
            except click.BadParameter as exc:
                raise AssertionError(f"{name} {opt} {v}: {exc.format_message()}") from None


def parse_command(argv: list[str]) -> tuple[click.Command, click.Context]:
    """Parse ``safeguard ARGV`` with the real click command (options, types, required ones), without running it."""
    from safeguard_core.cli import main

    names: list[str] = []
    cmd: click.Command = main
    rest = list(argv)
    while isinstance(cmd, click.Group):
        assert rest, f"safeguard {' '.join(names)}: expected a subcommand"
        names.append(rest.pop(0))
        cmd = _command_at(names)
    parent = click.Context(main, info_name="safeguard")
    return cmd, cmd.make_context(names[-1], rest, parent=parent)


def check_without_running(argv: list[str]) -> None:
    """What the command checks before its work starts: the exact arguments parse, the scenario with its ``--set``
    overrides builds, and the command's own inputs (variants, sweep, factors, budget, rollouts) are valid."""
    from safeguard_core.scenarios.scenario import ANALYSIS_KINDS
    from safeguard_core.contract.references import check_candidate
    from safeguard_core.contract.checks import check_rollouts
    from safeguard_core.contract.registry import Session
    from safeguard_core.experiments.campaign import budget_candidates, parse_factors
    from safeguard_core.experiments.compare import parse_variant
    from safeguard_core.scenarios.files import resolve_scenario

    cmd, ctx = parse_command(argv)
    params = ctx.params
    if "scenario_path" not in params:
        return
    session = Session()
    variants = [parse_variant(v) for v in params.get("variants", ())] or [()]
    for variant in variants:
        sc = resolve_scenario(params["scenario_path"], tuple(params["scenario_sets"]) + tuple(variant), session)
        if params.get("set_type"):
            sc = sc.with_component("set_type", params["set_type"])
        sc.build(session)
        if "candidates" in params:
            budget_candidates(sc, params["candidates"])
        if "factors" in params:
            factors = parse_factors(params["factors"])
            sc.scaled_uncertainty(*(next((f for f in factors if f != 1), 1.0) for _ in range(3)), session)
        scaled = [sc.scaled_uncertainty(3, 3, 3, session)] if params.get("sweep") else []
        for s in [sc, *scaled]:
            stack = s.build(session, ANALYSIS_KINDS)
            check_candidate(stack, s.simulation["reference_params"], "[simulation] reference_params")
            if cmd.name in ("validate", "compare") and "rollouts" in params:
                dyn = stack.dynamics
                steps = int(dyn.segment_steps) + int(dyn.fail_safe_steps)
                check_rollouts("--rollouts", params["rollouts"], steps, dyn, stack.sensor)


def _run_cli(argv: list[str]) -> tuple[int, str]:
    """``safeguard ARGV`` in-process: its exit code and its output (stdout, then stderr)."""
    from safeguard_core.cli import run

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = run(argv)
    return rc, out.getvalue() + err.getvalue()


def _dev_commands() -> set[str]:
    """The subcommands ``dev.py``'s ``main`` accepts (``dev.COMMANDS``, loaded from the file, not run)."""
    spec = importlib.util.spec_from_file_location("_safeguard_dev", ROOT / "dev.py")
    assert spec is not None and spec.loader is not None
    dev = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(dev)
    return set(dev.COMMANDS)


def _scenario_of(tokens: list[str]) -> str | None:
    for k, t in enumerate(tokens):
        if t == "--scenario" and k + 1 < len(tokens):
            return tokens[k + 1]
        if t.startswith("--scenario="):
            return t.split("=", 1)[1]
    return None


def check_command(cmd: Command, workdir: Path) -> str:
    """Run or check one documented shell command (see the module docstring); returns what was done. Any failure
    is an ``AssertionError`` naming the doc line and the command."""
    from safeguard_core.contract.errors import SafeguardError

    try:
        return _check_command(cmd, workdir)
    except (AssertionError, SafeguardError, click.ClickException) as exc:
        message = exc.format_message() if isinstance(exc, click.ClickException) else str(exc)
        raise AssertionError(f"{cmd.where}: {cmd.text}: {message}") from None


def _check_command(cmd: Command, workdir: Path) -> str:
    tokens = shlex.split(cmd.text)
    if tokens[:2] == ["python3", "dev.py"]:
        assert len(tokens) >= 3 and tokens[2] in _dev_commands(), (
            f"expected a dev.py subcommand ({', '.join(sorted(_dev_commands()))})"
        )
        return "dev.py subcommand"
    assert tokens[0] == "safeguard", "no rule for this command in tests/test_doc_blocks.py"
    if is_synopsis(tokens):
        check_synopsis(tokens)
        return "synopsis"
    argv = [str(workdir / f"{t.lower()}-{k}") if t in ("DIR", "FILE") else t for k, t in enumerate(tokens[1:])]
    sub = argv[0]
    if sub in CHECK_ONLY or (_scenario_of(argv) in SLOW_SCENARIOS and sub not in ("scenario", "plugins")):
        check_without_running(argv)
        return "checked"
    rc, output = _run_cli(argv)
    assert rc == 0, f"exited {rc}:\n{output[-2000:]}"
    return "ran"


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """A fresh working directory on ``sys.path`` with ``FIXTURES``; modules written into it are forgotten after."""
    for name, content in FIXTURES.items():
        if isinstance(content, Path):
            shutil.copyfile(content, tmp_path / name)
        else:
            (tmp_path / name).write_text(content, encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    before = set(sys.modules)
    yield tmp_path
    for name in set(sys.modules) - before:
        spec = getattr(sys.modules.get(name), "__spec__", None)
        places = [getattr(spec, "origin", None) or "", *(getattr(spec, "submodule_search_locations", None) or [])]
        if any(str(p).startswith(str(tmp_path)) for p in places):
            del sys.modules[name]


# -- Python --------------------------------------------------------------------------------------------------------
_PATH_COMMENT = re.compile(r"^#\s*(?P<path>[\w./-]+\.py)\b")


def _hook_check(where: str, objects: dict[str, Any]) -> int:
    """Register the hook implementations among ``objects`` with the project's hook specifications; returns how
    many there were. An unknown hook or argument fails."""
    from safeguard_core.contract import hooks as hookspecs

    impls = {k: v for k, v in objects.items() if callable(v) and hasattr(v, f"{hookspecs.PROJECT}_impl")}
    if not impls:
        return 0
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    try:
        pm.register(types.SimpleNamespace(**impls), name=where)
        pm.check_pending()
    except pluggy.PluginValidationError as exc:
        raise AssertionError(f"{where}: {exc}") from None
    return len(impls)


def _imports_only(tree: ast.Module) -> ast.Module:
    return ast.Module(body=[n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))], type_ignores=[])


def _check_attributes(block: Block, tree: ast.Module, ns: dict[str, Any]) -> None:
    """Every ``name.attr...`` read from an imported ``safeguard*`` module exists."""
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute):
            continue
        chain, base = [], node
        while isinstance(base, ast.Attribute):
            chain.insert(0, base.attr)
            base = base.value
        if not isinstance(base, ast.Name) or not isinstance(ns.get(base.id), types.ModuleType):
            continue
        obj = ns[base.id]
        if not obj.__name__.startswith("safeguard"):
            continue
        for attr in chain:
            if isinstance(obj, types.ModuleType) and not hasattr(obj, attr):
                with contextlib.suppress(ImportError):
                    importlib.import_module(f"{obj.__name__}.{attr}")
            assert hasattr(obj, attr), f"{block.where}: {base.id}.{'.'.join(chain)}: {obj!r} has no {attr!r}"
            obj = getattr(obj, attr)


def _sources(block: Block) -> list[tuple[Path, types.ModuleType | None]]:
    """The files an abridged block is taken from (``.py`` paths in its first comment line) and their modules."""
    first = block.text.splitlines()[0]
    assert first.startswith("#"), f"{block.where}: an abridged block names the files it is taken from in a comment"
    found = []
    for rel in re.findall(r"[\w./-]+\.py\b", first):
        path, module = ROOT / rel, None
        if not path.exists():
            spec = importlib.util.find_spec(rel[:-3].replace("/", "."))
            assert spec is not None and spec.origin, f"{block.where}: no file {rel} (in the repository or importable)"
            path, module = Path(spec.origin), importlib.import_module(rel[:-3].replace("/", "."))
        found.append((path, module))
    assert found, f"{block.where}: an abridged block names the .py files it is taken from in its first line"
    return found


def _literal(node: ast.AST) -> Any:
    try:
        return ast.literal_eval(node)
    except ValueError:
        return ...


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict) or isinstance(b, dict):
        return (
            isinstance(a, dict) and isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
        )
    if isinstance(a, (list, tuple, np.ndarray)) or isinstance(b, (list, tuple, np.ndarray)):
        try:
            return np.array_equal(np.asarray(a), np.asarray(b))
        except (TypeError, ValueError):
            return False
    return a == b


def _check_params(where: str, shown: ast.FunctionDef, real: Any) -> None:
    """The parameters a block shows are, in order, parameters of the real function, with the same literal defaults."""
    if isinstance(real, ast.FunctionDef):
        real_names = [a.arg for a in real.args.posonlyargs + real.args.args + real.args.kwonlyargs]
        defaults: dict[str, Any] = {}
    else:
        sig = inspect.signature(real)
        real_names = list(sig.parameters)
        defaults = {k: p.default for k, p in sig.parameters.items() if p.default is not inspect.Parameter.empty}
    args = shown.args
    names = [a.arg for a in args.posonlyargs + args.args + args.kwonlyargs]
    it = iter(real_names)
    assert all(n in it for n in names), f"{where}{tuple(names)}: the real parameters are {real_names}"
    positional = args.posonlyargs + args.args
    pairs = list(zip(positional[len(positional) - len(args.defaults) :], args.defaults))
    pairs += [(a, d) for a, d in zip(args.kwonlyargs, args.kw_defaults) if d is not None]
    for a, d in pairs:
        value = _literal(d)
        if value is not ... and a.arg in defaults:
            assert _same(value, defaults[a.arg]), f"{where}({a.arg}={value!r}): the real default is {defaults[a.arg]!r}"


def check_abridged(block: Block) -> None:
    tree = ast.parse(block.text, block.where)
    ns: dict[str, Any] = {}
    exec(compile(_imports_only(tree), block.where, "exec"), ns)
    _check_attributes(block, tree, ns)
    sources = _sources(block)
    defs = {}
    for path, module in sources:
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                defs[node.name] = (node, getattr(module, node.name, None) if module else None)
    names = ", ".join(str(p.relative_to(ROOT)) for p, _ in sources)
    for node in tree.body:
        if not isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            continue
        where = f"{block.where}: {node.name}"
        assert node.name in defs, f"{where}: not defined in {names}"
        real_node, real = defs[node.name]
        if isinstance(node, ast.FunctionDef):
            _check_params(where, node, real if real is not None else real_node)
            continue
        for item in node.body:
            if isinstance(item, ast.FunctionDef):
                assert real is None or hasattr(real, item.name), f"{where}.{item.name}: no such attribute in {names}"
                if (
                    real is not None
                    and callable(getattr(real, item.name))
                    and not isinstance(inspect.getattr_static(real, item.name), property)
                ):
                    _check_params(f"{where}.{item.name}", item, getattr(real, item.name))
            elif isinstance(item, ast.Assign) and real is not None:
                for target in item.targets:
                    targets = target.elts if isinstance(target, ast.Tuple) else [target]
                    values = _literal(item.value)
                    values = values if isinstance(target, ast.Tuple) else [values]
                    for t, v in zip(targets, values if values is not ... else [...] * len(targets)):
                        assert hasattr(real, t.id), f"{where}.{t.id}: no such attribute in {names}"
                        if v is not ...:
                            assert _same(getattr(real, t.id), v), (
                                f"{where}.{t.id} = {v!r}: the real value is {getattr(real, t.id)!r}"
                            )


def check_sketch(block: Block) -> None:
    tree = ast.parse(block.text, block.where)
    assert block.text.lstrip().startswith("#"), f"{block.where}: a sketch says in its first comment why it cannot run"
    ns: dict[str, Any] = {}
    exec(compile(_imports_only(tree), block.where, "exec"), ns)
    _check_attributes(block, tree, ns)


def run_python_blocks(blocks: list[Block], workdir: Path) -> list[str]:
    """Execute one file's python blocks in order in one namespace; returns what was done with each."""
    ns: dict[str, Any] = {"__name__": "__doc_blocks__"}
    done = []
    for block in blocks:
        if "abridged" in block.markers:
            check_abridged(block)
            done.append("abridged")
            continue
        if "sketch" in block.markers:
            check_sketch(block)
            done.append("sketch")
            continue
        m = _PATH_COMMENT.match(block.text)
        if m:  # a file: written where a later block can import it, then imported
            path = workdir / m["path"]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(block.text, encoding="utf-8")
            importlib.invalidate_caches()
            module = importlib.import_module(m["path"][:-3].replace("/", "."))
            _hook_check(block.where, vars(module))
            done.append(f"file {m['path']}")
            continue
        code = compile(block.text, block.where, "exec")
        try:
            exec(code, ns)
        except Exception as exc:
            raise AssertionError(f"{block.where}: the block raised {type(exc).__name__}: {exc}") from exc
        _hook_check(block.where, ns)
        done.append("ran")
    return done


# -- TOML ----------------------------------------------------------------------------------------------------------
def _pyproject_modules(block: Block, data: dict[str, Any]) -> None:
    from safeguard_core.contract.registry import ENTRY_POINT_GROUP

    groups = data.get("project", {}).get("entry-points", {})
    if not groups:
        return
    assert ENTRY_POINT_GROUP in groups, f"{block.where}: expected entry points in the group {ENTRY_POINT_GROUP!r}"
    for name, target in groups[ENTRY_POINT_GROUP].items():
        module = importlib.import_module(target.split(":")[0])
        assert _hook_check(f"{block.where}: {name} = {target!r}", vars(module)), (
            f"{block.where}: entry point {name} = {target!r}: the module implements no safeguard hook"
        )


def _subset(shown: Any, real: Any, where: str, path: str = "") -> None:
    if isinstance(shown, dict):
        assert isinstance(real, dict), f"{where}: {path} is not a table in the real file"
        for k, v in shown.items():
            assert k in real, f"{where}: {path + '.' if path else ''}{k} is not in the real file"
            _subset(v, real[k], where, f"{path + '.' if path else ''}{k}")
    else:
        assert shown == real, f"{where}: {path} = {shown!r}, but the real file says {real!r}"


def check_toml(block: Block, workdir: Path, files_of_doc: list[Block]) -> str:
    from safeguard_core.scenarios.scenario import SECTIONS

    try:
        data = tomllib.loads(block.text)
    except tomllib.TOMLDecodeError as exc:
        raise AssertionError(f"{block.where}: not valid TOML: {exc}") from None
    if set(data) <= set(SECTIONS):
        path = workdir / f"block-{block.line}.toml"
        path.write_text(block.text, encoding="utf-8")
        rc, output = _run_cli(["scenario", "show", str(path)])
        assert rc == 0, f"{block.where}: safeguard scenario show rejects the fragment: {output.strip()}"
        return "scenario"
    assert set(data) & {"project", "tool", "build-system"}, (
        f"{block.where}: neither a scenario fragment (sections {', '.join(SECTIONS)}) nor a pyproject.toml one: "
        f"{', '.join(data)}"
    )
    first = block.text.splitlines()[0]
    real = re.search(r"[\w.-]+(?:/[\w.-]+)*/pyproject\.toml", first) if first.startswith("#") else None
    if real and (ROOT / real[0]).is_file():
        _subset(data, tomllib.loads((ROOT / real[0]).read_text(encoding="utf-8")), block.where)
    for other in files_of_doc:  # the doc's own plugin modules, importable from the working directory
        m = _PATH_COMMENT.match(other.text)
        if m and not other.markers & PYTHON_MARKERS:
            (workdir / m["path"]).parent.mkdir(parents=True, exist_ok=True)
            (workdir / m["path"]).write_text(other.text, encoding="utf-8")
    importlib.invalidate_caches()
    _pyproject_modules(block, data)
    return "pyproject"


# -- console -------------------------------------------------------------------------------------------------------
def console_sessions(block: Block) -> list[tuple[str, list[str]]]:
    sessions: list[tuple[str, list[str]]] = []
    for line in block.text.splitlines():
        if line.startswith("$ "):
            sessions.append((line[2:], []))
        else:
            assert sessions, f"{block.where}: a console block starts with a '$ command' line"
            sessions[-1][1].append(line)
    return sessions


# -- the tests -----------------------------------------------------------------------------------------------------
def known_kind(block: Block) -> bool:
    if block.kind in MYST_DIRECTIVES:  # the directive, whatever its argument (`{include} ../README.md`)
        return True
    if block.kind == "python":
        return block.markers <= PYTHON_MARKERS and len(block.markers) <= 1
    return block.kind in KINDS and not block.markers


def test_every_block_has_a_known_kind():
    unknown = [f"{b.where}: {b.info!r}" for b in BLOCKS if not known_kind(b)]
    assert not unknown, (
        f"code blocks of no known kind (expected {', '.join(sorted(KINDS))}, python with one of "
        f"{', '.join(sorted(PYTHON_MARKERS))}, or a MyST directive): " + "; ".join(unknown)
    )
    # the inventory finds what the README holds (a parser that finds nothing would pass everything)
    readme = {b.kind for b in BLOCKS if b.doc == "README.md"}
    assert {"python", "bash", "toml", "console"} <= readme, readme


PYTHON_DOCS = sorted({b.doc for b in _blocks("python")})


@pytest.mark.parametrize("doc", PYTHON_DOCS)
def test_python_blocks(doc, workdir):
    import matplotlib

    matplotlib.use("Agg")
    blocks = [b for b in BLOCKS if b.doc == doc and b.kind == "python"]
    assert len(run_python_blocks(blocks, workdir)) == len(blocks)


@pytest.mark.parametrize("block", _blocks("toml"), ids=lambda b: b.where)
def test_toml_block(block, workdir):
    assert check_toml(block, workdir, [b for b in BLOCKS if b.doc == block.doc and b.kind == "python"])


SHELL = [c for b in _blocks("bash") for c in commands(b)]


@pytest.mark.parametrize("cmd", SHELL, ids=lambda c: f"{c.where} {c.text[:60]}")
def test_shell_command(cmd, workdir):
    assert check_command(cmd, workdir) in ("dev.py subcommand", "synopsis", "checked", "ran")


@pytest.mark.parametrize("block", _blocks("console"), ids=lambda b: b.where)
def test_console_block(block, workdir):
    for command, expected in console_sessions(block):
        tokens = shlex.split(command)
        assert tokens[0] == "safeguard", f"{block.where}: no rule for {command!r}"
        rc, output = _run_cli(tokens[1:])
        assert output.rstrip("\n").splitlines() == expected, f"{block.where}: $ {command}\n{output}"
        assert (rc != 0) == any(line.startswith("error:") for line in expected), f"{block.where}: exit code {rc}"


# -- examples in docstrings (the API reference shows them) ---------------------------------------------------------
def docstring_examples(package_dirs: list[Path]) -> list[Block]:
    """The ``::`` literal blocks of every module, class and function docstring under ``package_dirs`` that are
    Python with an import (formulas and shapes in literal blocks are not code)."""
    found = []
    for folder in package_dirs:
        for path in sorted(folder.rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            nodes = [tree] + [n for n in ast.walk(tree) if isinstance(n, (ast.ClassDef, ast.FunctionDef))]
            for node in nodes:
                doc = ast.get_docstring(node, clean=True)
                for m in re.finditer(r"::\n\n((?:(?: {4}.*)?\n)+)", (doc or "") + "\n"):
                    text = textwrap.dedent(m.group(1))
                    try:
                        code = ast.parse(text)
                    except SyntaxError:
                        continue
                    if any(isinstance(n, (ast.Import, ast.ImportFrom)) for n in code.body):
                        line = getattr(node, "lineno", 1)
                        found.append(Block(str(path.relative_to(ROOT)), line, "python sketch", text))
    return found


DOCSTRING_EXAMPLES = docstring_examples([ROOT / "safeguard_core", ROOT / "plugins", *(ROOT / "contrib").glob("*/src")])


def check_docstring_example(block: Block) -> int:
    """Its imports run, every ``safeguard*`` attribute it reads exists, and the hook implementations it defines
    (``@hookimpl`` functions, bodies not run) match the project's hook specifications; returns how many."""
    tree = ast.parse(block.text, block.where)
    ns: dict[str, Any] = {}
    exec(compile(_imports_only(tree), block.where, "exec"), ns)
    _check_attributes(block, tree, ns)
    hooks = [
        n
        for n in tree.body
        if isinstance(n, ast.FunctionDef) and any(ast.unparse(d) == "hookimpl" for d in n.decorator_list)
    ]
    exec(compile(ast.Module(body=hooks, type_ignores=[]), block.where, "exec"), ns)
    return _hook_check(block.where, ns)


def test_docstring_examples_are_found():
    found = {b.doc for b in DOCSTRING_EXAMPLES}
    assert {"safeguard_core/contract/hooks.py", "safeguard_core/testing/sets.py"} <= found, found


@pytest.mark.parametrize("block", DOCSTRING_EXAMPLES, ids=lambda b: b.where)
def test_docstring_example(block):
    hooks = check_docstring_example(block)
    assert hooks == ("@hookimpl" in block.text), f"{block.where}: {hooks} hook implementations checked"


def test_a_stale_docstring_example_fails():
    renamed = Block(
        "x.py",
        1,
        "python sketch",
        "from safeguard_core import hookimpl\n\n@hookimpl\n"
        "def safeguard_register_dynamic(register):\n    register('q', Q)\n",
    )
    with pytest.raises(AssertionError, match="safeguard_register_dynamic"):
        check_docstring_example(renamed)
    gone = Block("x.py", 1, "python sketch", "from safeguard_core.testing import check_set_typo\n")
    with pytest.raises(ImportError, match="check_set_typo"):
        check_docstring_example(gone)


# -- the checks themselves can fail --------------------------------------------------------------------------------
STALE = """
Unlabeled:

```
safeguard plugins
```

- in a list item:

  ```pyhton
  print("typo in the language")
  ```

~~~toml
[sensor]
plugin = "pose"
bias_bounds = [0.1, 0.1, 0.0]
~~~

```bash
safeguard run --out DIR [--seed S] [--rollout N]
safeguard bench sets|simulate|reach|chek --json
safeguard campaign [--backend local|spark] --out DIR
safeguard validate --scenario quadrotor --set sensor.R=-1 --sweep
safeguard compare --variant estimator.plugin=ukz --out DIR
safeguard reach --params 0.1,0.2,0.3
safeguard scenario list --jsn
python3 dev.py docz
pip install safeguard-core
```

```console
$ safeguard validate --rollout 3
error: No such option '--rollout'.
```

```python abridged
# safeguard_quadrotor/sensor.py (abridged)
class GnssImuSensor(Sensor):
    n_z = 7

    def h(self, x, y): ...
```

```python abridged
# safeguard_quadrotor/dynamics.py
class Quadrotor:
    def __init__(self, dt: float = 0.2): ...
```

```python sketch
# a sketch
from safeguard_core import Sesion
```

```python
from safeguard_core import load_scenario

load_scenario().build()
```

```python
from safeguard_core import hookimpl


@hookimpl
def safeguard_register_dynamic(register):
    pass
```
"""
STALE_BLOCKS = parse_blocks(STALE, "stale.md")


def test_the_parser_finds_every_fence_and_flags_unknown_kinds():
    assert [b.info for b in STALE_BLOCKS] == [
        "",
        "pyhton",
        "toml",
        "bash",
        "console",
        "python abridged",
        "python abridged",
        "python sketch",
        "python",
        "python",
    ]
    assert STALE_BLOCKS[1].text == 'print("typo in the language")\n'  # a list item's indentation removed
    assert [known_kind(b) for b in STALE_BLOCKS[:3]] == [False, False, True]
    with pytest.raises(AssertionError, match="never closed"):
        parse_blocks("```python\nprint(1)\n", "open.md")


@pytest.mark.parametrize(
    "k, match",
    [
        (0, r"stale.md:\d+: .*safeguard run: no option --rollout; it has: .*--rollouts"),
        (1, "no subcommand 'chek' of 'bench'"),
        (2, r"--backend spark: .*'spark' is not one of 'local', 'ray'"),
        (3, r"\[sensor\] gnss-imu: R: expected shape"),
        (4, "unknown estimator 'ukz'"),
        (5, r"exited 2:\n\s*error: --params: expected 2 numbers"),
        (6, "No such option '--jsn'"),
        (7, "expected a dev.py subcommand"),
        (8, "no rule for this command"),
    ],
)
def test_a_stale_command_fails(k, match, workdir):
    cmd = commands(STALE_BLOCKS[3])[k]
    with pytest.raises(AssertionError, match=match):
        check_command(cmd, workdir)


def test_a_stale_console_output_fails(workdir):
    with pytest.raises(AssertionError, match="validate --rollout 3"):
        test_console_block(STALE_BLOCKS[4], workdir)


def test_a_stale_scenario_fragment_fails(workdir):
    with pytest.raises(AssertionError, match="unknown key.*'bias_bounds'"):
        check_toml(STALE_BLOCKS[2], workdir, [])


@pytest.mark.parametrize(
    "k, match",
    [
        (5, r"GnssImuSensor.n_z = 7: the real value is 6"),
        (6, r"Quadrotor.__init__\(dt=0.2\): the real default is 0.1"),
        (7, "cannot import name 'Sesion'"),
        (8, r"the block raised ScenarioError|missing 1 required positional argument"),
        (9, "unknown hook 'safeguard_register_dynamic'"),
    ],
)
def test_a_stale_python_block_fails(k, match, workdir):
    with pytest.raises((AssertionError, ImportError, TypeError), match=match):
        run_python_blocks([STALE_BLOCKS[k]], workdir)
