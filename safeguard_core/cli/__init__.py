"""The ``safeguard`` command line. Errors print one line (``error: ...``) and exit non-zero, never a traceback.

Exit codes: 0 success; 1 a failed result (``validate`` below the claimed probability) or a failure of the
machine (disk full, out of memory, an internal error); 2 bad input (scenario, option, file, environment
switch, plugin); 130 interrupted. ``docs/errors.md`` lists the one-line messages.

Feature modules attach their own commands: each module in ``COMMAND_MODULES`` defines
``register(main: click.Group, bench: click.Group)``.
"""

from __future__ import annotations

import errno
import functools
import importlib
import json
import sys
import warnings
from typing import Any

import click

from ..contract.errors import SafeguardError, one_line

# Modules that add commands (each owns its commands and their tests).
COMMAND_MODULES: list[str] = [
    "safeguard_core.cli.cmd_simulate",
    "safeguard_core.cli.cmd_reach",
    "safeguard_core.cli.cmd_run",
    "safeguard_core.cli.cmd_planner",
    "safeguard_core.cli.cmd_campaign",
    "safeguard_core.cli.cmd_bench_sets",
    "safeguard_core.cli.cmd_compare",
    "safeguard_core.cli.cmd_bench_check",
    "safeguard_core.cli.cmd_verify",
]


def moved_names(module: str, moved: dict[str, str]) -> Any:
    """A module ``__getattr__`` for the names a command module held before the CLI became a thin face (issue #25):
    ``moved`` maps each to the module (under ``safeguard_core``) it lives in now; reading one there warns
    (``DeprecationWarning``) and returns it from its new home."""

    def __getattr__(name: str) -> Any:
        if name in moved:
            where = f"safeguard_core.{moved[name]}"
            warnings.warn(
                f"{module}.{name} is deprecated: it moved to {where}; import it from there", DeprecationWarning, 2
            )
            return getattr(importlib.import_module(where), name)
        raise AttributeError(f"module {module!r} has no attribute {name!r}")

    return __getattr__


def emit_json(data: Any) -> None:
    """Print strict JSON (numpy scalars/arrays converted; NaN and infinity as ``null``) to stdout."""
    from ..contract.plain import to_plain

    click.echo(json.dumps(to_plain(data), indent=2, allow_nan=False))


SET_HELP = (
    "Override one scenario key, SECTION.KEY=VALUE with a TOML value (repeatable), e.g. "
    "--set sensor.bias_bound=[0.3,0.3,0] --set set_type.plugin=zonotope."
)


def scenario_option(f):
    """``--scenario NAME|FILE`` and ``--set SECTION.KEY=VALUE`` (repeatable) for a command whose function
    takes ``scenario_path``: it receives the resolved, validated ``Scenario`` (``load_scenario`` passes a
    ``Scenario`` through), so every command gets both options the same way."""

    @functools.wraps(f)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from ..scenarios.files import resolve_scenario

        kwargs["scenario_path"] = resolve_scenario(kwargs["scenario_path"], kwargs.pop("scenario_sets"))
        return f(*args, **kwargs)

    wrapper = click.option("--set", "scenario_sets", multiple=True, metavar="SECTION.KEY=VALUE", help=SET_HELP)(wrapper)
    return click.option(
        "--scenario",
        "scenario_path",
        default=None,
        metavar="NAME|FILE",
        help="A registered scenario (safeguard scenario list) or a scenario TOML file (default: rover).",
    )(wrapper)


#: ``--candidates``, the same on every planning command (run, campaign, compare): overrides [safeguard] max_candidates.
candidates_option = click.option(
    "--candidates",
    type=click.IntRange(min=0),
    default=None,
    help="Sampled candidates per segment when the mode is unsafe (reproducible budget; default: "
    "[safeguard] max_candidates).",
)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="safeguard-core", prog_name="safeguard")
def main() -> None:
    """Safeguard learning-based planners with recursive reachability analysis."""
    check_environment()


def check_environment() -> None:
    """Validate the environment switches before any command runs (one line, exit 2, on a bad value)."""
    from ..analysis.threads import thread_count
    from ..contract.registry import check_environment as check_plugin_switches

    thread_count()  # SAFEGUARD_THREADS
    check_plugin_switches()  # SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD, SAFEGUARD_PLUGINS


@main.group()
def bench() -> None:
    """Benchmarks; each prints JSON figures (medians, ratios measured in the same run)."""


@main.command("plugins")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list of {kind, name, distribution, module}.")
def plugins_cmd(as_json: bool) -> None:
    """List the installed components."""
    from ..contract.registry import Session

    comps = Session().list_components()
    if as_json:
        emit_json([c.describe() for c in comps])
        return
    rows = [("KIND", "NAME", "DISTRIBUTION", "MODULE")] + [(c.kind, c.name, c.distribution, c.module) for c in comps]
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        click.echo("  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip())


@main.group("scenario")
def scenario_group() -> None:
    """List the registered scenarios; inspect one or a scenario file."""


@scenario_group.command("list")
@click.option(
    "--json", "as_json", is_flag=True, help="Print a JSON list of {name, distribution, module, path, description}."
)
def scenario_list(as_json: bool) -> None:
    """List the scenarios the installed plugins register (names for --scenario NAME)."""
    from ..contract.registry import Session

    session = Session()
    rows = [session.scenarios[n].describe() for n in sorted(session.scenarios)]
    if as_json:
        emit_json(rows)
        return
    table = [("NAME", "DISTRIBUTION", "PATH", "DESCRIPTION")] + [
        (r["name"], r["distribution"], r["path"], one_line(r["description"])) for r in rows
    ]
    widths = [max(len(r[i]) for r in table) for i in range(3)]
    for r in table:
        click.echo("  ".join([v.ljust(w) for v, w in zip(r[:3], widths)] + [r[3]]).rstrip())


@scenario_group.command("show")
@click.argument("scenario", required=False, metavar="[NAME|FILE]")
@click.option(
    "--scenario",
    "scenario_opt",
    default=None,
    metavar="NAME|FILE",
    help="The same as the NAME|FILE argument (as on every other command).",
)
@click.option("--set", "scenario_sets", multiple=True, metavar="SECTION.KEY=VALUE", help=SET_HELP)
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of TOML-like text.")
def scenario_show(
    scenario: str | None, scenario_opt: str | None, scenario_sets: tuple[str, ...], as_json: bool
) -> None:
    """Validate a registered scenario or a scenario file (default: rover), with any --set applied, and print
    it with every default filled in."""
    from ..contract.errors import InputError
    from ..contract.registry import Session
    from ..scenarios.files import resolve_scenario

    if scenario is not None and scenario_opt is not None and scenario != scenario_opt:
        raise InputError(
            f"--scenario: expected one scenario, got the argument {scenario!r} and --scenario {scenario_opt!r}"
        )
    scenario = scenario if scenario is not None else scenario_opt
    session = Session()
    sc = resolve_scenario(scenario, scenario_sets, session, option="SCENARIO")
    sc.build(session)  # validates every component's parameters
    resolved = sc.resolve(session)
    if as_json:
        emit_json(resolved)
    else:
        click.echo(_to_toml(resolved))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if v is None:
        return '"none"'
    return repr(v)


def _to_toml(data: dict[str, Any]) -> str:
    lines: list[str] = []
    for section, table in data.items():
        lines.append(f"[{section}]")
        for k, v in table.items():
            lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)


def _attach_command_modules() -> None:
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(main, bench)


_attach_command_modules()


#: ``OSError`` numbers that mean the user named a path that cannot be used (exit 2, like other bad input).
BAD_PATH_ERRNOS = {
    errno.EACCES,
    errno.EPERM,
    errno.EISDIR,
    errno.ENOTDIR,
    errno.ENOENT,
    errno.EROFS,
    errno.EEXIST,
    errno.ENAMETOOLONG,
    errno.ELOOP,
    errno.EINVAL,
}


def _fail(message: str, code: int) -> int:
    click.echo(f"error: {one_line(message)}", err=True)
    return code


def run(argv: list[str] | None = None) -> int:
    """Run the CLI, turning every error into one line on stderr and an exit code (see the module docstring).

    A command's own exit code (``click.exceptions.Exit`` or an integer return value) is returned."""
    try:
        with warnings.catch_warnings():
            # numeric RuntimeWarnings (overflow, invalid value) would add lines to the one-line promise; a
            # non-finite result is caught where it matters (reach, validate) and reported as one line
            warnings.simplefilter("ignore", RuntimeWarning)
            rv = main.main(args=argv, prog_name="safeguard", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.UsageError as exc:  # BadParameter, NoSuchOption, MissingParameter, NoSuchCommand, ...
        return _fail(exc.format_message(), 2)
    except click.ClickException as exc:  # FileError and kin
        return _fail(exc.format_message(), 2 if exc.exit_code in (1, 2) else exc.exit_code)
    except click.exceptions.Abort:
        return _fail("aborted", 130)
    except SafeguardError as exc:
        return _fail(str(exc), exc.exit_code)
    except KeyboardInterrupt:
        return _fail("interrupted", 130)
    except SystemExit as exc:  # click exits with click.exceptions.Exit; this is code calling sys.exit
        if type(sys.stdout).__name__ == "_PacifyFlushWrapper":  # click's own exit after a closed pipe (| head)
            return 1
        return _fail(f"a plugin or library called sys.exit({exc.code!r}) in the middle of the command", 1)
    except MemoryError:
        return _fail("out of memory: ask for fewer rollouts, candidates or environments", 1)
    except OSError as exc:
        where = f" {exc.filename}" if exc.filename else ""
        return _fail(f"cannot use{where}: {exc.strerror or exc}", 2 if exc.errno in BAD_PATH_ERRNOS else 1)
    except Exception as exc:  # noqa: BLE001 - the promise is one line, never a traceback
        import traceback

        frame = traceback.extract_tb(exc.__traceback__)[-1]
        return _fail(
            f"internal error: {type(exc).__name__}: {exc} (at {frame.filename}:{frame.lineno}; please report it)", 1
        )
    return rv if isinstance(rv, int) and not isinstance(rv, bool) else 0


#: Environment variables that set the thread count of a BLAS or OpenMP library; when the user sets any of them, the
#: command leaves the threads alone.
LIBRARY_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def limit_library_threads() -> bool:
    """One BLAS/OpenMP thread for this process and its children, unless the user set one of
    ``LIBRARY_THREAD_VARS``: the analysis multiplies many small matrices, where library threads only contend with
    the kernels' own candidate threads (a 4-state car's planning went from 2626 to 216 ms per segment). Returns
    whether it limited them."""
    import os

    if any(os.environ.get(v) for v in LIBRARY_THREAD_VARS):
        return False
    for v in LIBRARY_THREAD_VARS:
        os.environ[v] = "1"  # worker processes (campaign) start with it
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)  # libraries already loaded in this process
    return True


def entry() -> None:  # console-script target
    limit_library_threads()
    sys.exit(run())
