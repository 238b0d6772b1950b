"""Scenario files, names and ``--set`` overrides: what ``--scenario NAME|FILE --set SECTION.KEY=VALUE`` means.

A name is looked up among the registered scenarios (``safeguard_register_scenarios``), an existing path is a file;
each override is a TOML value applied to the raw data before validation, so every check of
:func:`~safeguard_core.scenarios.scenario.scenario_from_dict` applies to the result.
"""

from __future__ import annotations

import copy
import os
import re
import sys
from pathlib import Path
from typing import Any, Mapping

from ..contract.errors import InputError, ScenarioError, one_line
from ..contract.plain import parse_toml
from .scenario import (
    INHERITED_KEY,
    KINDS,
    MAX_SCENARIO_BYTES,
    SAFEGUARD_DEFAULTS,
    SECTIONS,
    Scenario,
    _default_text,
    scenario_from_dict,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

#: The scenario every command uses without ``--scenario``: resolved by name through the plugins; when no
#: plugin registers it (e.g. ``SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD=1``), the framework's packaged copy.
DEFAULT_SCENARIO = "rover"
SET_SYNTAX = (
    "expected SECTION.KEY=VALUE with a TOML value (a number, true/false, a [list], an {inline table}, "
    'a "quoted string", or a bare word such as zonotope, taken as a string)'
)
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
#: A value TOML cannot read that is taken as a string: a word starting with a letter (zonotope, python-fcl,
#: builtin, walk, v1.2) or a path starting with / or ~; anything else must be quoted.
_BARE_STRING = re.compile(r"(?:[A-Za-z_]|[/~])[A-Za-z0-9_.+/~:@%-]*")


def parse_override(text: str) -> tuple[tuple[str, ...], Any]:
    """``"SECTION.KEY=VALUE"`` -> ``((SECTION, KEY, ...), value)``; VALUE is TOML (``tomllib``), or a bare word
    taken as a string. A one-line ``InputError`` names the override and the expected syntax."""
    shown = one_line(text)  # the message stays one line
    if not isinstance(text, str) or "=" not in text:
        raise InputError(f"--set {shown}: {SET_SYNTAX}")
    lhs, raw = text.split("=", 1)
    parts = tuple(lhs.strip().split("."))
    if len(parts) < 2 or not all(_BARE_KEY.fullmatch(p) for p in parts):
        raise InputError(
            f"--set {shown}: expected SECTION.KEY before '=' (dotted bare keys, e.g. sensor.R or "
            f"world.goal.center), got {lhs.strip()!r}"
        )
    if parts[0] not in SECTIONS:
        raise InputError(f"--set {shown}: unknown section {parts[0]!r}; expected one of {', '.join(SECTIONS)}")
    raw = raw.strip()
    where = f"--set {shown}"
    try:
        table = tomllib.loads(f"v = {raw}")
    except tomllib.TOMLDecodeError as exc:
        if _BARE_STRING.fullmatch(raw):
            return parts, raw
        reason = str(exc).replace("(at line 1, ", "(at ")
        raise InputError(f"{where}: {SET_SYNTAX}; got {raw!r}, which is not one ({' '.join(reason.split())})") from None
    except RecursionError:
        raise InputError(f"{where}: {SET_SYNTAX}; got arrays or tables nested too deeply") from None
    if set(table) != {"v"}:  # "1\nw = 2" would sneak in a second key
        raise InputError(f"{where}: {SET_SYNTAX}; got more than one value")
    return parts, table["v"]


def apply_overrides(data: Mapping[str, Any], overrides: "Any") -> dict[str, Any]:
    """A copy of raw scenario ``data`` with ``overrides`` (``"SECTION.KEY=VALUE"`` strings or parsed pairs)
    applied, before validation (so every check applies to the result).

    Sections the data leaves out start from the built-in default (as ``scenario_from_dict`` would fill them; a
    component section so started is still the rover's, ``Scenario.inherited``), except that ``KIND.plugin=NAME``
    for a section the data leaves out starts it as that plugin with its defaults. ``KIND.plugin=NAME`` naming
    another plugin than the data's *replaces* that component's section: its other keys no longer apply (they
    belong to the old plugin), only the other ``--set KIND.KEY`` of the same call, whatever their order; the same
    plugin name keeps the section. ``safeguard.sampler=NAME`` naming another sampler drops ``sampler_options``
    likewise."""
    parsed = [parse_override(o) if isinstance(o, str) else (tuple(o[0]), o[1]) for o in overrides]
    out = copy.deepcopy(dict(data))
    default = parse_toml(_default_text(), "<built-in rover.toml>")
    # plugin changes first: they decide which section the other keys go to. The last --set KIND.plugin of a
    # kind is the one that counts (setting it away and back keeps the file's section).
    final_plugin = {
        parts[0]: value for parts, value in parsed if len(parts) == 2 and parts[0] in KINDS and parts[1] == "plugin"
    }
    for parts, value in parsed:
        section = parts[0]
        if section not in out:
            out[section] = copy.deepcopy(default.get(section, {}))
            if section in final_plugin:  # the user names the plugin: its section starts from that alone
                out[section] = {"plugin": final_plugin[section]}
            elif section in KINDS and section != "dynamics":  # still the rover's section (Scenario.inherited)
                out[INHERITED_KEY] = sorted(set(out.get(INHERITED_KEY, ())) | {section})
        if not isinstance(out[section], Mapping):
            raise ScenarioError(
                f"--set {'.'.join(parts)}: [{section}] must be a table, got {type(out[section]).__name__}"
            )
        out[section] = dict(out[section])
    for kind, value in final_plugin.items():
        if out[kind].get("plugin") != value:
            out[kind] = {"plugin": value}
    # likewise the sampler: another sampler's options do not apply to the new one (unless given in the same call)
    sampler = [v for parts, v in parsed if parts == ("safeguard", "sampler")]
    before = dict(data.get("safeguard") or default.get("safeguard") or {}).get("sampler", SAFEGUARD_DEFAULTS["sampler"])
    if sampler and sampler[-1] != before and isinstance(out.get("safeguard"), Mapping):
        out["safeguard"] = {k: v for k, v in out["safeguard"].items() if k != "sampler_options"}
    for parts, value in parsed:
        table, path = out, []
        for key in parts[:-1]:
            path.append(key)
            if key not in table:
                inherited = _lookup(default, path) if parts[0] not in KINDS else None
                table[key] = copy.deepcopy(inherited) if isinstance(inherited, Mapping) else {}
            elif not isinstance(table[key], Mapping):
                raise ScenarioError(
                    f"--set {'.'.join(parts)}: [{path[0]}] {'.'.join(path[1:])} is a "
                    f"{type(table[key]).__name__}, not a table"
                )
            else:
                table[key] = dict(table[key])
            table = table[key]
        table[parts[-1]] = value
    return out


def _lookup(data: Mapping[str, Any], path: list[str]) -> Any:
    for key in path:
        if not isinstance(data, Mapping) or key not in data:
            return None
        data = data[key]
    return data


def resolve_scenario(
    spec: "str | Path | Scenario | None" = None, overrides: "Any" = (), session: Any = None, option: str = "--scenario"
) -> Scenario:
    """The scenario ``--scenario SPEC --set ...`` means: an existing file is a file, anything else a registered
    scenario name (``safeguard_register_scenarios``), ``None`` the default (``DEFAULT_SCENARIO`` by name, else
    the packaged copy); then the ``--set`` overrides, then validation. Unknown: one line listing the names."""
    if isinstance(spec, Scenario):
        if not overrides:
            return spec
        data, source = copy.deepcopy(spec.raw), spec.source
    else:
        data, source = scenario_data(spec, session, option)
    if overrides:
        data = apply_overrides(data, overrides)
    return scenario_from_dict(data, source)


def scenario_data(
    spec: "str | Path | None", session: Any = None, option: str = "--scenario"
) -> tuple[dict[str, Any], str]:
    """The raw data and source name of a scenario file or registered name (see ``resolve_scenario``)."""
    if spec is not None and str(spec) == "":
        raise InputError(f"{option}: expected a scenario file or a registered scenario name, got ''")
    if session is None and spec is not None and Path(spec).is_dir():  # a directory may be named like a scenario
        from ..contract.registry import Session

        session = Session()
    if spec is not None and (Path(spec).exists() or Path(spec).is_symlink()):
        if not (Path(spec).is_dir() and str(spec) in session.scenarios):
            return _read_file(spec)
        # a directory named like a registered scenario does not hide it (a file of that name would be the file)
    if session is None:
        from ..contract.registry import Session

        session = Session()
    name = DEFAULT_SCENARIO if spec is None else str(spec)
    entry = session.scenarios.get(name)
    if entry is None:
        if spec is None:  # no plugin registers the default: the framework's packaged copy
            return parse_toml(_default_text(), "<built-in rover.toml>"), "<built-in rover.toml>"
        names = ", ".join(sorted(session.scenarios)) or "none"
        raise ScenarioError(
            f"{spec}: expected a scenario file or a registered scenario name, but no such file "
            f"exists and no scenario has that name; registered: {names}{session.why_few}"
        )
    source = f"scenario '{entry.name}'"
    text = entry.text()
    if len(text.encode("utf-8", "surrogatepass")) > MAX_SCENARIO_BYTES:
        raise ScenarioError(f"{source}: expected a scenario of at most {MAX_SCENARIO_BYTES // 2**20} MiB")
    return parse_toml(text, source), source


def load_scenario(path: "str | os.PathLike[str] | Scenario | None" = None) -> Scenario:
    """Read a scenario file or a registered scenario name, as ``--scenario`` takes them (``None``: the built-in
    reference rover scenario), and validate its data. A ``Scenario`` is returned as it is (the CLI resolves
    ``--scenario NAME|FILE`` and ``--set`` first)."""
    if isinstance(path, Scenario):
        return path
    if path is None:
        return scenario_from_dict(parse_toml(_default_text(), "<built-in rover.toml>"), "<built-in rover.toml>")
    return resolve_scenario(Path(path) if not isinstance(path, str) else path)


def _read_file(path: str | os.PathLike[str]) -> tuple[dict[str, Any], str]:
    """The parsed data of a scenario file and its name (one-line ``ScenarioError`` if it cannot be used)."""
    p = Path(path)
    if p.is_dir():
        raise ScenarioError(f"{p}: expected a scenario file, got a directory")
    if not p.exists():
        raise ScenarioError(f"{p}: expected a scenario file, but no such file exists")
    if not p.is_file():
        raise ScenarioError(f"{p}: expected a scenario file, got a device, pipe or socket")
    if p.stat().st_size > MAX_SCENARIO_BYTES:
        raise ScenarioError(
            f"{p}: expected a scenario file of at most {MAX_SCENARIO_BYTES // 2**20} MiB, "
            f"got {p.stat().st_size / 2**20:.0f} MiB"
        )
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ScenarioError(f"{p}: not a valid TOML file (not UTF-8 text)") from None
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read the scenario file ({exc.strerror or exc})") from None
    return parse_toml(text, str(p)), str(p)
