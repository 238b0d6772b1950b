"""Plugin discovery and lookup. Each ``Session`` owns a fresh ``pluggy.PluginManager``: no global state.

Entry points in the group ``safeguard`` are loaded unless ``SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD=1``;
``SAFEGUARD_PLUGINS=a,b`` restricts loading to the named entry points. The reference plugins ship as
entry points of the ``safeguard-core`` distribution and load exactly like a third party's.
"""

from __future__ import annotations

import inspect
import os
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Callable, Iterable, Mapping

import pluggy

from . import hooks as hookspecs
from .errors import InputError, PluginError, SafeguardError, ScenarioError, describe_exception, one_line
from .hooks import HOOK_OF_KIND, PROJECT
from .kinds import DEPENDENCY_ARGS

#: The uncertainty a component may declare for the sweep (``Scenario.scaled_uncertainty``): a class
#: attribute ``uncertainty = {"motion_noise": "Q"}`` on the factory maps each to one of its parameters.
UNCERTAINTY_QUANTITIES = ("motion_noise", "sensor_noise", "bias_bound")

ENTRY_POINT_GROUP = "safeguard"
AUTOLOAD_ENV = "SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD"
ALLOW_ENV = "SAFEGUARD_PLUGINS"
IN_PROCESS = "(in-process)"


@dataclass(frozen=True)
class Component:
    """One registered component: what ``safeguard plugins`` lists."""

    kind: str
    name: str
    factory: Callable[..., Any]
    distribution: str
    module: str
    plugin: str

    def describe(self) -> dict[str, str]:
        return {"kind": self.kind, "name": self.name, "distribution": self.distribution, "module": self.module}

    def parameters(self) -> dict[str, inspect.Parameter]:
        """The factory's scenario parameters (dependencies and ``**kwargs`` excluded)."""
        sig = inspect.signature(self.factory)
        return {
            n: p
            for n, p in sig.parameters.items()
            if n not in DEPENDENCY_ARGS and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
        }

    def defaults(self) -> dict[str, Any]:
        return {n: p.default for n, p in self.parameters().items() if p.default is not inspect.Parameter.empty}

    def uncertainty(self) -> dict[str, tuple[str, ...]]:
        """The factory's declared uncertainty ``{quantity: parameters}`` (its ``uncertainty`` attribute; none:
        ``{}``). Quantities are ``UNCERTAINTY_QUANTITIES``; each names one scenario parameter of the factory or
        several (a list), and ``"table[].key"`` names ``key`` in every table of a list parameter (the pose
        sensor's region bias bounds: ``"bias_regions[].bias_bound"``)."""
        decl = getattr(self.factory, "uncertainty", None)
        if decl is None:
            return {}
        who = f"{self.kind} '{self.name}' ({self.distribution}, {self.module})"
        example = "{'motion_noise': 'Q'}"
        if not isinstance(decl, Mapping):
            raise PluginError(
                f"{who}: uncertainty: expected a mapping such as {example} from "
                f"{', '.join(UNCERTAINTY_QUANTITIES)} to parameter names, got {decl!r}"
            )
        params = self.parameters()
        out: dict[str, tuple[str, ...]] = {}
        for quantity, keys in decl.items():
            if quantity not in UNCERTAINTY_QUANTITIES:
                raise PluginError(
                    f"{who}: uncertainty: unknown quantity {quantity!r}; expected one of "
                    f"{', '.join(UNCERTAINTY_QUANTITIES)}"
                )
            keys = (keys,) if isinstance(keys, str) else keys
            for key in keys if isinstance(keys, (list, tuple)) else (None,):
                if not isinstance(key, str) or key.split("[]")[0] not in params:
                    raise PluginError(
                        f"{who}: uncertainty: {quantity} names {key!r}, which is not a parameter of "
                        f"the factory; parameters: {', '.join(params) or 'none'}"
                    )
            out[quantity] = tuple(keys)
        return out


@dataclass(frozen=True)
class NamedScenario:
    """One registered scenario: what ``safeguard scenario list`` lists."""

    name: str
    source: Any  # a path (str, os.PathLike, importlib.resources Traversable) or a callable returning TOML text
    distribution: str
    module: str
    plugin: str
    description: str | None = None

    @property
    def path(self) -> str:
        return "(loader)" if callable(self.source) else str(self.source)

    def text(self) -> str:
        """The TOML text (a ``ScenarioError`` naming the scenario and its distribution if it cannot be read)."""
        where = f"scenario '{self.name}' ({self.distribution}, {self.path})"
        try:
            if callable(self.source):
                text = self.source()
            elif hasattr(self.source, "read_text") and not isinstance(self.source, (str, os.PathLike)):
                text = self.source.read_text(encoding="utf-8")
            else:
                with open(self.source, encoding="utf-8") as fh:
                    text = fh.read()
        except UnicodeDecodeError:
            raise ScenarioError(f"{where}: not a valid TOML file (not UTF-8 text)") from None
        except OSError as exc:
            raise ScenarioError(f"{where}: cannot read the scenario file ({exc.strerror or exc})") from None
        except (KeyboardInterrupt, MemoryError):
            raise
        except BaseException as exc:  # noqa: BLE001 - a plugin's loader crashed
            raise PluginError(f"{where}: the loader failed: {describe_exception(exc)}") from None
        if not isinstance(text, str):
            raise PluginError(f"{where}: the loader returned a {type(text).__name__}, expected the TOML text (str)")
        return text

    def describe(self) -> dict[str, str]:
        """``{name, distribution, module, path, description}``; the description is the registered one, else
        the file's ``[scenario] description`` (empty if the file cannot be read)."""
        desc = self.description
        if desc is None:
            try:
                from .plain import parse_toml as _parse

                meta = _parse(self.text(), self.name).get("scenario", {})
                desc = meta.get("description", "") if isinstance(meta, Mapping) else ""
            except SafeguardError:
                desc = ""
        return {
            "name": self.name,
            "distribution": self.distribution,
            "module": self.module,
            "path": self.path,
            "description": str(desc),
        }


TRUE_WORDS = ("1", "true", "yes", "on")
FALSE_WORDS = ("", "0", "false", "no", "off")


def _env_flag(name: str) -> bool:
    """A boolean environment switch; any other value than the listed words is an error, not "off"."""
    raw = os.environ.get(name, "")
    word = raw.strip().lower()
    if word in TRUE_WORDS:
        return True
    if word in FALSE_WORDS:
        return False
    raise InputError(
        f"{name}: expected one of {', '.join(TRUE_WORDS)} (or {', '.join(w for w in FALSE_WORDS if w)}, "
        f"or unset), got {raw!r}"
    )


def _allow_list() -> set[str] | None:
    raw = os.environ.get(ALLOW_ENV)
    if raw is None or not raw.strip():
        return None
    names = [part.strip() for part in raw.split(",")]
    if any(not n for n in names):
        raise InputError(f"{ALLOW_ENV}: expected comma-separated entry-point names such as dubins,pose, got {raw!r}")
    return set(names)


def check_environment() -> None:
    """Validate the plugin switches up front (the CLI calls this before any command runs)."""
    _env_flag(AUTOLOAD_ENV)
    _allow_list()


class Session:
    """A plugin universe: its own ``PluginManager`` and the components its plugins registered.

    ``autoload``: load entry points (default: unless ``SAFEGUARD_DISABLE_PLUGIN_AUTOLOAD=1``).
    ``allow``: entry-point names to load (default: ``SAFEGUARD_PLUGINS``, else all).
    ``plugins``: extra plugin objects (modules or instances with hookimpls) registered in-process.
    """

    def __init__(
        self,
        *,
        autoload: bool | None = None,
        allow: Iterable[str] | None = None,
        plugins: Iterable[object] = (),
    ) -> None:
        self.pm = pluggy.PluginManager(PROJECT)
        self.pm.add_hookspecs(hookspecs)
        self._distribution: dict[str, str] = {}
        autoload_from_env = autoload is None
        if autoload is None:
            autoload = not _env_flag(AUTOLOAD_ENV)
        from_env = allow is None
        allow_set = set(allow) if allow is not None else _allow_list()
        self._why_few = ""  # said when a lookup fails: the switch that restricted discovery
        if not autoload:
            self._why_few = (
                f" (entry points not loaded: {AUTOLOAD_ENV}={os.environ[AUTOLOAD_ENV]!r})"
                if autoload_from_env
                else " (entry points not loaded: autoload=False)"
            )
        elif allow_set is not None:
            self._why_few = (
                f" ({ALLOW_ENV}={os.environ[ALLOW_ENV]!r} restricts the entry points)"
                if from_env
                else " (allow= restricts the entry points)"
            )
        if autoload:
            self._load_entry_points(allow_set, ALLOW_ENV if from_env else "allow")
        for plugin in plugins:
            self.register_plugin(plugin)
        self._components: dict[str, dict[str, Component]] | None = None
        self._scenarios: dict[str, NamedScenario] | None = None

    # -- discovery -------------------------------------------------------------------------------
    def _load_entry_points(self, allow: set[str] | None, allow_name: str = ALLOW_ENV) -> None:
        seen: set[tuple[str, str]] = set()
        eps = list(metadata.entry_points(group=ENTRY_POINT_GROUP))
        if allow is not None:
            unknown = sorted(allow - {ep.name for ep in eps})
            if unknown:
                installed = ", ".join(sorted({ep.name for ep in eps})) or "none"
                raise PluginError(
                    f"{allow_name}: unknown entry point(s) {', '.join(map(repr, unknown))}; installed: {installed}"
                )
        for ep in eps:
            dist = ep.dist.name if ep.dist is not None else "(unknown distribution)"
            if allow is not None and ep.name not in allow:
                continue
            if (ep.name, ep.value) in seen:  # the same distribution visible twice on sys.path
                continue
            seen.add((ep.name, ep.value))
            if self.pm.get_plugin(ep.name) is not None:
                other = self._distribution.get(ep.name, "?")
                raise PluginError(f"duplicate plugin entry point '{ep.name}': provided by {other} and by {dist}")
            try:
                obj = ep.load()
            except BaseException as exc:  # a broken third-party plugin must be named, not crash obscurely
                if isinstance(exc, KeyboardInterrupt):  # (SystemExit too: a plugin calling sys.exit at import)
                    raise
                raise PluginError(
                    f"plugin '{ep.name}' from distribution {dist} failed to load ({ep.value}): "
                    f"{type(exc).__name__}: {exc}"
                ) from exc
            try:
                self.pm.register(obj, name=ep.name)
            except (pluggy.PluginValidationError, ValueError) as exc:
                raise PluginError(
                    f"plugin '{ep.name}' from distribution {dist} is not a valid plugin: "
                    f"{(one_line(exc) or type(exc).__name__)}"
                ) from None
            self._distribution[ep.name] = dist

    def register_plugin(self, plugin: object, name: str | None = None) -> None:
        """Register a plugin object in-process (tests, notebooks); its distribution shows as in-process."""
        try:
            registered = self.pm.register(plugin, name=name)
        except pluggy.PluginValidationError as exc:
            raise PluginError(
                f"plugin {name or plugin!r} is not a valid plugin: {(one_line(exc) or type(exc).__name__)}"
            ) from None
        if registered is None:
            raise PluginError(f"plugin {name or plugin!r} is already registered")
        self._distribution.setdefault(registered, IN_PROCESS)
        self._components = None
        self._scenarios = None

    @property
    def plugin_names(self) -> list[str]:
        return [n for n, _ in self.pm.list_name_plugin()]

    def _collect(self) -> dict[str, dict[str, Component]]:
        table: dict[str, dict[str, Component]] = {kind: {} for kind in HOOK_OF_KIND}
        for kind, hook_name in HOOK_OF_KIND.items():
            hook = getattr(self.pm.hook, hook_name)
            for impl in hook.get_hookimpls():
                dist = self._distribution.get(impl.plugin_name, IN_PROCESS)

                def register(
                    name: str,
                    factory: Callable[..., Any],
                    *,
                    _impl: pluggy.HookImpl = impl,
                    _dist: str = dist,
                    _kind: str = kind,
                ) -> None:
                    if not isinstance(name, str) or not name:
                        raise PluginError(
                            f"plugin '{_impl.plugin_name}' registered a {_kind} with an invalid name {name!r}"
                        )
                    if not callable(factory):
                        raise PluginError(
                            f"plugin '{_impl.plugin_name}' registered {_kind} '{name}' with a non-callable"
                        )
                    module = str(getattr(factory, "__module__", None) or getattr(_impl.plugin, "__name__", "?"))
                    new = Component(_kind, name, factory, _dist, module, _impl.plugin_name)
                    old = table[_kind].get(name)
                    if old is not None:
                        raise PluginError(
                            f"duplicate {_kind} '{name}': registered by {old.distribution} ({old.module}) "
                            f"and by {new.distribution} ({new.module})"
                        )
                    table[_kind][name] = new

                _call_register_hook(impl, dist, hook_name, register)
        return table

    @property
    def components(self) -> dict[str, dict[str, Component]]:
        if self._components is None:
            self._components = self._collect()
        return self._components

    @property
    def scenarios(self) -> dict[str, NamedScenario]:
        """Registered scenarios by name (``safeguard_register_scenarios``)."""
        if self._scenarios is None:
            self._scenarios = self._collect_scenarios()
        return self._scenarios

    @property
    def why_few(self) -> str:
        """What restricted plugin discovery (said in "unknown name" messages); empty if nothing did."""
        return self._why_few

    def _collect_scenarios(self) -> dict[str, NamedScenario]:
        table: dict[str, NamedScenario] = {}
        hook_name = "safeguard_register_scenarios"
        for impl in getattr(self.pm.hook, hook_name).get_hookimpls():
            dist = self._distribution.get(impl.plugin_name, IN_PROCESS)

            def register(
                name: str,
                source: Any,
                description: str | None = None,
                *,
                _impl: pluggy.HookImpl = impl,
                _dist: str = dist,
            ) -> None:
                if not isinstance(name, str) or not name:
                    raise PluginError(
                        f"plugin '{_impl.plugin_name}' registered a scenario with an invalid name {name!r}"
                    )
                if not (isinstance(source, (str, os.PathLike)) or hasattr(source, "read_text") or callable(source)):
                    raise PluginError(
                        f"plugin '{_impl.plugin_name}' registered scenario '{name}' with {source!r}; "
                        "expected a path or a callable returning the TOML text"
                    )
                if description is not None and not isinstance(description, str):
                    raise PluginError(
                        f"plugin '{_impl.plugin_name}' registered scenario '{name}' with a "
                        f"non-string description {description!r}"
                    )
                module = getattr(_impl.plugin, "__name__", "?")
                new = NamedScenario(name, source, _dist, module, _impl.plugin_name, description)
                old = table.get(name)
                if old is not None:
                    raise PluginError(
                        f"duplicate scenario '{name}': registered by {old.distribution} ({old.module}) "
                        f"and by {new.distribution} ({new.module})"
                    )
                table[name] = new

            _call_register_hook(impl, dist, hook_name, register)
        return table

    def get_scenario(self, name: str) -> NamedScenario:
        found = self.scenarios.get(name)
        if found is None:
            raise ScenarioError(
                f"unknown scenario '{name}'; registered: {', '.join(sorted(self.scenarios)) or 'none'}{self._why_few}"
            )
        return found

    def list_components(self) -> list[Component]:
        return [c for kind in HOOK_OF_KIND for c in sorted(self.components[kind].values(), key=lambda c: c.name)]

    # -- lookup and construction ------------------------------------------------------------------
    def get(self, kind: str, name: str) -> Component:
        if kind not in HOOK_OF_KIND:
            raise PluginError(f"unknown component kind '{kind}'; expected one of {', '.join(HOOK_OF_KIND)}")
        found = self.components[kind].get(name)
        if found is None:
            installed = ", ".join(sorted(self.components[kind])) or "none"
            raise PluginError(f"unknown {kind} '{name}'; installed: {installed}{self._why_few}")
        return found

    def build(self, kind: str, name: str, params: Mapping[str, Any] | None = None, **deps: Any) -> Any:
        """Construct component ``(kind, name)`` from scenario ``params``, injecting declared dependencies.

        Unknown parameter keys are rejected (typos), listing the accepted ones.
        """
        comp = self.get(kind, name)
        params = dict(params or {})
        sig = inspect.signature(comp.factory)
        accepts_any = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
        accepted = comp.parameters()
        unknown = sorted(set(params) - set(accepted))
        if unknown and not accepts_any:
            raise ScenarioError(
                f"[{kind}] {name}: unknown key(s) {', '.join(map(repr, unknown))}; "
                f"accepted: {', '.join(accepted) or 'none'}"
            )
        wanted = {d: deps[d] for d in DEPENDENCY_ARGS if d in sig.parameters and d in deps}
        try:
            return comp.factory(**params, **wanted)
        except InputError as exc:
            msg = str(exc)
            raise type(exc)(msg if msg.startswith("[") else f"[{kind}] {name}: {msg}") from None
        except SafeguardError:
            raise
        except TypeError as exc:
            raise ScenarioError(f"[{kind}] {name}: {(one_line(exc) or type(exc).__name__)}") from None
        except (MemoryError, KeyboardInterrupt):
            raise
        except BaseException as exc:  # noqa: BLE001 - a plugin's constructor crashed (SystemExit too)
            raise PluginError(
                f"[{kind}] {name}: the plugin ({comp.distribution}, {comp.module}) failed to build "
                f"from these parameters: {describe_exception(exc)}"
            ) from None


def _call_register_hook(impl: pluggy.HookImpl, dist: str, hook_name: str, register: Callable[..., None]) -> None:
    """Call one plugin's register hook; anything it raises (SystemExit too) is one PluginError naming it."""
    try:
        impl.function(register=register)
    except SafeguardError:
        raise
    except BaseException as exc:  # noqa: BLE001 - a third party's hook must not crash obscurely
        if isinstance(exc, KeyboardInterrupt):
            raise
        raise PluginError(
            f"plugin '{impl.plugin_name}' ({dist}) failed in {hook_name}: {describe_exception(exc)}"
        ) from None


def distribution_version(dist: str) -> str:
    """The installed version of distribution ``dist``; ``"unknown"`` when it is not installed (in-process plugins)."""
    try:
        return metadata.version(dist)
    except (metadata.PackageNotFoundError, ValueError):
        return "unknown"
