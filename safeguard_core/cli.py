"""The ``safeguard`` command line. Errors print one line (``error: ...``) and exit non-zero, never a traceback.

Feature modules attach their own commands: each module in ``COMMAND_MODULES`` defines
``register(main: click.Group, bench: click.Group)``.
"""
from __future__ import annotations

import importlib
import json
import sys
from typing import Any

import click

from .errors import SafeguardError

# Modules that add commands (each owns its commands and their tests).
COMMAND_MODULES: list[str] = [
    "safeguard_core.cmd_simulate",
    "safeguard_core.cmd_reach",
    "safeguard_core.cmd_run",
    "safeguard_core.cmd_planner",
    "safeguard_core.cmd_campaign",
    "safeguard_core.bench_sets",
]


def emit_json(data: Any) -> None:
    """Print JSON (numpy scalars/arrays converted) to stdout."""
    from .plain import to_plain

    click.echo(json.dumps(to_plain(data), indent=2))


def scenario_option(f):
    return click.option(
        "--scenario", "scenario_path", type=click.Path(dir_okay=False), default=None,
        help="Scenario TOML file (default: the built-in reference rover scenario).",
    )(f)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="safeguard-core", prog_name="safeguard")
def main() -> None:
    """Safeguard learning-based planners with recursive reachability analysis."""


@main.group()
def bench() -> None:
    """Benchmarks; each prints JSON figures (medians, ratios measured in the same run)."""


@main.command("plugins")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list of {kind, name, distribution, module}.")
def plugins_cmd(as_json: bool) -> None:
    """List the installed components."""
    from .registry import Session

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
    """Inspect scenario files."""


@scenario_group.command("show")
@click.argument("file", required=False, type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of TOML-like text.")
def scenario_show(file: str | None, as_json: bool) -> None:
    """Validate FILE (default: the built-in scenario) and print it with every default filled in."""
    from .registry import Session
    from .scenario import load_scenario

    session = Session()
    scenario = load_scenario(file)
    scenario.build(session)  # validates every component's parameters
    resolved = scenario.resolve(session)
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


def run(argv: list[str] | None = None) -> int:
    """Run the CLI, turning library errors into one line on stderr and an exit code."""
    try:
        main.main(args=argv, prog_name="safeguard", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Abort:
        click.echo("error: aborted", err=True)
        return 130
    except SafeguardError as exc:
        click.echo(f"error: {exc}", err=True)
        return exc.exit_code
    except KeyboardInterrupt:
        click.echo("error: interrupted", err=True)
        return 130
    return 0


def entry() -> None:  # console-script target
    sys.exit(run())
