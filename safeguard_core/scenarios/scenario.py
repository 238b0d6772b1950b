"""Scenario files (TOML): one component of each kind by plugin name with its parameters, plus the world.

``load_scenario(path)`` parses and validates the plain data (sections, keys, world geometry);
``Scenario.build(session)`` constructs the components, which validate their own parameters (shapes, PSD
covariances, non-negative bias bounds, finite numbers). ``resolve`` fills in every default.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from importlib import resources
from typing import Any, Mapping

import numpy as np

from ..contract.checks import as_array, as_positive_scalar, as_vector, check_rollouts, is_number
from ..contract.errors import InputError, PluginError, ScenarioError
from ..contract.hooks import HOOK_OF_KIND
from ..contract.kinds import M_MAX
from ..contract.plain import parse_toml, to_plain
from ..contract.references import check_world
from ..contract.world import MovingObstacle, World, bound_obstacles, check_keys, world_from_table

#: Component kinds with a scenario section of their own (``[dynamics]`` ... ``[planner]``); the ``sampler`` is
#: named in ``[safeguard]`` with Algorithm 1's budget.
KINDS = tuple(k for k in HOOK_OF_KIND if k != "sampler")
#: The kinds one reach analysis needs (``safeguard reach``/``validate``, ``compare``'s set sizes and coverage).
ANALYSIS_KINDS = ("dynamics", "sensor", "estimator", "controller", "set_type")
META_KEYS = {"name": str, "description": str, "m": float, "seed": int, "max_segments": int, "linearization": str}
#: Segments a plan may have (``[scenario] max_segments``): a bound on the run time of one episode.
MAX_SEGMENTS = 10_000
SIM_KEYS = ("rollouts", "bias_model", "reference_params", "substeps")
#: Rollout sub-steps per time step by default: collisions are counted at ``substeps − 1`` intra-step points too.
DEFAULT_SUBSTEPS = 5
BIAS_MODELS = ("constant", "corners", "white", "walk")
SAFEGUARD_KEYS = (
    "sampler",
    "sampler_options",
    "max_candidates",
    "max_seconds",
    "batch_size",
    "distance",
    "max_risk",
    "continuous",
)
SECTIONS = ("scenario", "world", "simulation", "safeguard") + KINDS
#: Top-level key of raw scenario data listing component sections ``apply_overrides`` started from the built-in
#: rover scenario (``Scenario.inherited``); not a section.
INHERITED_KEY = "__inherited__"
#: Largest scenario file read (a scenario is a few hundred bytes; this bounds parse time and memory).
MAX_SCENARIO_BYTES = 64 * 2**20


def _default_text() -> str:
    return resources.files("safeguard_core").joinpath("scenarios/rover.toml").read_text(encoding="utf-8")


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: meta data, world, simulation settings, and one spec per component kind (the
    ``task`` among them: the distribution of random worlds, the planner's observation, the training reward)."""

    name: str
    description: str
    m: float
    seed: int
    max_segments: int
    linearization: str
    world: World
    simulation: dict[str, Any]
    components: dict[str, dict[str, Any]]  # kind -> {"plugin": name, **params}
    # Algorithm 1's sampler and budget ([safeguard]): sampler, sampler_options, max_candidates, max_seconds (None:
    # no wall-clock budget), batch_size, distance
    safeguard: dict[str, Any] = field(default_factory=lambda: copy.deepcopy(SAFEGUARD_DEFAULTS))
    source: str = "<built-in>"
    raw: dict[str, Any] = field(default_factory=dict, repr=False)
    #: Component sections taken from the built-in rover scenario (left out of the file, or started from it by a
    #: ``--set``): they apply only to dynamics that declare ``rover_defaults`` (the rover's; ``build`` checks).
    inherited: tuple[str, ...] = ()

    def plugin(self, kind: str) -> str:
        return self.components[kind]["plugin"]

    def params(self, kind: str) -> dict[str, Any]:
        return {k: v for k, v in self.components[kind].items() if k != "plugin"}

    def with_params(self, kind: str, **changes: Any) -> "Scenario":
        """A copy with some parameters of one component changed (used by the 27-scenario sweep)."""
        comps = copy.deepcopy(self.components)
        comps[kind].update(changes)
        return replace(self, components=comps)

    def with_component(self, kind: str, plugin: str, **params: Any) -> "Scenario":
        """A copy that uses another plugin for ``kind`` (with its defaults unless ``params`` are given)."""
        comps = copy.deepcopy(self.components)
        comps[kind] = {"plugin": plugin, **params}
        return replace(self, components=comps)

    def scaled_uncertainty(self, q: float = 1.0, r: float = 1.0, b: float = 1.0, session: Any = None) -> "Scenario":
        """A copy with the motion noise, sensor noise and bias bound multiplied by ``q``, ``r``, ``b`` (the
        paper's 27-scenario sweep); the scenario name records the factors.

        What is scaled is what the components *declare* (``uncertainty = {"motion_noise": "Q"}`` on the plugin
        factory, read through ``session``, a new ``Session`` when not given; quantities in
        ``registry.UNCERTAINTY_QUANTITIES``): the value the scenario writes, else the plugin's default. A factor
        other than 1 for a quantity no component declares is a ``ScenarioError`` (the sweep would otherwise
        repeat one scenario silently)."""
        from ..contract.registry import UNCERTAINTY_QUANTITIES

        factors = dict(zip(UNCERTAINTY_QUANTITIES, (q, r, b)))
        for quantity, factor in factors.items():
            if not is_number(factor) or not np.isfinite(factor) or factor <= 0:
                raise ScenarioError(f"{quantity}: expected a positive finite scale factor, got {factor!r}")
        name = f"{self.name} (Q x{q:g}, R x{r:g}, b x{b:g})"
        if all(f == 1 for f in factors.values()):
            return replace(self, components=copy.deepcopy(self.components), name=name)
        if session is None:
            from ..contract.registry import Session

            session = Session()
        declared: dict[str, list[tuple[str, str, Any]]] = {quantity: [] for quantity in factors}
        for kind in self.components:
            try:
                comp = session.get(kind, self.plugin(kind))
            except PluginError:  # not installed: building the kind (if a command needs it) says so
                continue
            for quantity, keys in comp.uncertainty().items():
                declared[quantity] += [(kind, key, comp) for key in keys]
        comps = copy.deepcopy(self.components)
        for quantity, factor in factors.items():
            if factor == 1:
                continue
            if not declared[quantity]:
                have = [
                    f"{quantity_} ({kind} '{comps[kind]['plugin']}' {key})"
                    for quantity_, entries in declared.items()
                    for kind, key, _ in entries
                ]
                if not have:
                    raise ScenarioError(
                        f"uncertainty sweep: nothing to scale in scenario '{self.name}': none of its "
                        "components declares its uncertainty (a plugin factory attribute such as "
                        f"uncertainty = {{'motion_noise': 'Q'}}), so {quantity} cannot be scaled by "
                        f"{factor:g}"
                    )
                raise ScenarioError(
                    f"uncertainty sweep: cannot scale {quantity} by {factor:g} in scenario "
                    f"'{self.name}': its components declare only {', '.join(have)}; the sweep "
                    "would repeat one scenario"
                )
            for kind, key, comp in declared[quantity]:
                where = f"[{kind}] {key}"
                if "[]." in key:  # a key of every table in a list parameter (none written: nothing to scale)
                    param, sub = key.split("[].", 1)
                    tables = comps[kind].get(param, to_plain(comp.defaults().get(param)) or [])
                    if isinstance(tables, list) and tables:
                        comps[kind][param] = [
                            {**t, sub: (as_array(f"[{kind}] {param}[{i}].{sub}", t[sub]) * factor).tolist()}
                            if isinstance(t, Mapping) and sub in t
                            else t
                            for i, t in enumerate(tables)
                        ]
                    continue
                if key in comps[kind]:
                    value = comps[kind][key]
                else:
                    defaults = comp.defaults()
                    if key not in defaults:
                        raise ScenarioError(
                            f"{where}: cannot scale {quantity} by {factor:g}: the scenario does not "
                            f"set it and {kind} '{comps[kind]['plugin']}' has no default for it"
                        )
                    value = to_plain(defaults[key])
                arr = as_array(where, value)
                comps[kind][key] = (arr * factor).tolist()
        return replace(self, components=comps, name=name)

    def build(self, session: "Any", kinds: tuple[str, ...] = KINDS + ("sampler",)) -> "Stack":
        """Construct the named components (validating their parameters) in dependency order (``KINDS``:
        the task before the planner), whatever the order of ``kinds``.

        Factories receive the dependencies they declare (``dynamics``, ``sensor``, ``task``, ``world``, ``m``).
        Each component must implement its kind's interface; once the dynamics are built, the world and
        the simulation settings are checked against them (start length, position dimensions, start inside
        the bounds and clear of the obstacles, reference parameters, rollouts that fit in memory)."""
        built: dict[str, Any] = {}
        provenance: dict[str, dict[str, Any]] = {}
        deps: dict[str, Any] = {"m": self.m, "world": self.world}
        sc = self  # with the world's moving obstacles bound to the dynamics' time step, once it is built
        order = sorted(kinds, key=lambda k: KINDS.index(k) if k in KINDS else len(KINDS))
        for kind in order:
            if kind == "sampler":
                name = self.safeguard["sampler"]
                if _core_default_sampler(session, self.safeguard):
                    continue  # Safeguard draws with the core's RandomSampler when the stack has no sampler
                try:
                    obj = session.build(kind, name, self.safeguard["sampler_options"], **deps)
                except (InputError, PluginError) as exc:  # its options live in [safeguard] sampler_options
                    raise type(exc)(
                        str(exc).replace(f"[sampler] {name}:", f"[safeguard] sampler '{name}':", 1)
                    ) from None
                _check_interface(kind, name, obj)
                built[kind] = obj
                provenance[kind] = _provenance(session, kind, name, self.safeguard["sampler_options"])
                continue
            obj = session.build(kind, self.plugin(kind), self.params(kind), **deps)
            _check_interface(kind, self.plugin(kind), obj)
            built[kind] = obj
            provenance[kind] = _provenance(session, kind, self.plugin(kind), self.params(kind))
            if kind in ("dynamics", "sensor", "task"):
                deps[kind] = obj
            if kind == "dynamics":
                self._check_inherited(obj, kinds)
                if any(isinstance(o, MovingObstacle) for o in self.world.obstacles):
                    world = replace(self.world, obstacles=bound_obstacles(self.world.obstacles, float(obj.dt)))
                    sc = replace(self, world=world)
                    deps["world"] = world
                sc._check_against_dynamics(obj)
        if "dynamics" in built and "sensor" in built:
            self._check_rollouts(built["dynamics"], built["sensor"])
        if "dynamics" in built and "collision_checker" in built:
            d = len(built["dynamics"].position_dims)
            dims = getattr(built["collision_checker"], "position_dimensions", None)  # optional declaration
            if dims is not None and d not in tuple(dims):
                raise ScenarioError(
                    f"[collision_checker] {self.plugin('collision_checker')}: checks "
                    f"{' or '.join(f'{k}-D' for k in dims)} position sets, but dynamics "
                    f"'{self.plugin('dynamics')}' has {d} position dimensions"
                )
        return Stack(sc, built, provenance)

    def _check_inherited(self, dyn: Any, kinds: tuple[str, ...]) -> None:
        """The built-in sections are the rover's: for any other dynamics (one that does not declare
        ``rover_defaults``) a component section the scenario leaves out is an error naming it, not the rover's
        numbers taken silently (among the ``kinds`` being built: training builds the dynamics and the task only)."""
        missing = [k for k in self.inherited if k in kinds]
        if not missing or getattr(dyn, "rover_defaults", False) is True:
            return
        names = ", ".join(f"[{k}]" for k in missing)
        one = len(missing) == 1
        raise ScenarioError(
            f"{self.source}: {names} {'is' if one else 'are'} missing; the built-in sections are the rover's and "
            f"fill in only for its dynamics, but this scenario's dynamics is '{self.plugin('dynamics')}': add "
            f"{'a table' if one else 'tables'} naming {'its' if one else 'their'} plugin (plugin = ...)"
        )

    def _check_against_dynamics(self, dyn: Any) -> None:
        check_world(self.world, dyn, "[world]", f"dynamics '{self.plugin('dynamics')}'", ScenarioError)
        name = self.plugin("dynamics")
        params = np.asarray(self.simulation["reference_params"])
        if params.shape != (int(dyn.n_params),):
            raise ScenarioError(
                f"[simulation] reference_params: expected {int(dyn.n_params)} numbers (the "
                f"trajectory parameters of dynamics '{name}'), got {params.tolist()}"
            )

    def _check_rollouts(self, dyn: Any, sensor: Any) -> None:
        steps = self.max_segments * int(dyn.segment_steps) + int(dyn.fail_safe_steps)  # a whole episode
        check_rollouts("[simulation] rollouts", self.simulation["rollouts"], steps, dyn, sensor)

    def resolve(self, session: "Any") -> dict[str, Any]:
        """The scenario as plain data with every plugin default filled in (``safeguard scenario show``)."""
        out = copy.deepcopy(self.raw)
        out.pop(INHERITED_KEY, None)
        for kind in KINDS:
            comp = session.get(kind, self.plugin(kind))
            out[kind] = {"plugin": comp.name, **_with_defaults(comp, self.components[kind])}
        if _core_default_sampler(session, self.safeguard):
            options = dict(self.safeguard["sampler_options"])
        else:
            options = _with_defaults(
                session.get("sampler", self.safeguard["sampler"]), self.safeguard["sampler_options"]
            )
        out["safeguard"] = {**{k: v for k, v in self.safeguard.items() if v is not None}, "sampler_options": options}
        return out


@dataclass
class Stack:
    """The built components of a scenario, by kind."""

    scenario: Scenario
    parts: dict[str, Any]
    #: Per kind: the plugin, its parameters with defaults filled in, its distribution and version (what a plan's
    #: fingerprint binds: :func:`safeguard_core.analysis.certificate.fingerprint`).
    provenance: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __getattr__(self, kind: str) -> Any:
        try:
            return self.parts[kind]
        except KeyError:
            raise AttributeError(kind) from None


def _with_defaults(comp: Any, params: Mapping[str, Any]) -> dict[str, Any]:
    """A component's parameters with its factory's defaults filled in, as plain data."""
    return {**{key: to_plain(value) for key, value in comp.defaults().items()}, **to_plain(dict(params))}


def _provenance(session: Any, kind: str, name: str, params: Mapping[str, Any]) -> dict[str, Any]:
    """What built a component: plugin name, parameters (defaults filled in, plain data), distribution, version."""
    from ..contract.registry import distribution_version

    comp = session.get(kind, name)
    return {
        "plugin": name,
        "params": _with_defaults(comp, params),
        "distribution": comp.distribution,
        "version": distribution_version(comp.distribution),
    }


def _core_default_sampler(session: Any, safeguard: Mapping[str, Any]) -> bool:
    """``[safeguard] sampler = "random"`` without options and no plugin registering ``random`` (entry points
    restricted, or not loaded): the core's own ``RandomSampler``, which needs no plugin."""
    return (
        safeguard["sampler"] == SAFEGUARD_DEFAULTS["sampler"]
        and not safeguard["sampler_options"]
        and SAFEGUARD_DEFAULTS["sampler"] not in session.components["sampler"]
    )


def _check_interface(kind: str, plugin: str, obj: Any) -> None:
    from ..contract import kinds as interfaces

    want = getattr(interfaces, INTERFACE_OF_KIND[kind])
    if not isinstance(obj, want):
        raise ScenarioError(
            f"[{kind}] {plugin}: the plugin built a {type(obj).__name__}, expected a "
            f"safeguard_core.contract.kinds.{want.__name__} (subclass it)"
        )


INTERFACE_OF_KIND = {
    "dynamics": "Dynamics",
    "sensor": "Sensor",
    "estimator": "Estimator",
    "controller": "Controller",
    "set_type": "SetType",
    "collision_checker": "CollisionChecker",
    "task": "Task",
    "planner": "Planner",
    "sampler": "Sampler",
}


def _meta(table: Mapping[str, Any]) -> dict[str, Any]:
    from ..analysis.reach import LINEARIZATION_MODES  # the analysis' vocabulary (imported here: keeps import cheap)

    check_keys("scenario", table, tuple(META_KEYS))
    out = {}
    for key, typ in META_KEYS.items():
        value = table[key]
        if typ is str and not isinstance(value, str):
            raise ScenarioError(f"[scenario] {key}: expected a string, got {value!r}")
        if typ is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise ScenarioError(f"[scenario] {key}: expected an integer, got {value!r}")
        out[key] = value
    m = table["m"]
    if not is_number(m) or not 0 < m <= M_MAX and not m > M_MAX:  # strings, bools, <= 0, NaN
        raise ScenarioError(f"[scenario] m: expected a number in (0, {M_MAX:g}], got {m!r}")
    out["m"] = as_positive_scalar("[scenario] m", m)
    if out["m"] > M_MAX:
        raise ScenarioError(
            f"[scenario] m: expected a number in (0, {M_MAX:g}] (beyond it the claimed probability "
            f"erf(m/sqrt 2) rounds to 1 in double precision), got {out['m']:g}"
        )
    if not 1 <= out["max_segments"] <= MAX_SEGMENTS:
        raise ScenarioError(
            f"[scenario] max_segments: expected an integer in [1, {MAX_SEGMENTS}], got {out['max_segments']}"
        )
    if out["linearization"] not in LINEARIZATION_MODES:
        raise ScenarioError(
            f"[scenario] linearization: expected one of {', '.join(LINEARIZATION_MODES)}, got {out['linearization']!r}"
        )
    if out["seed"] < 0:
        raise ScenarioError(f"[scenario] seed: expected an integer >= 0, got {out['seed']}")
    return out


def _simulation(table: Mapping[str, Any]) -> dict[str, Any]:
    check_keys("simulation", table, SIM_KEYS)
    rollouts = table["rollouts"]
    if isinstance(rollouts, bool) or not isinstance(rollouts, int) or rollouts < 1:
        raise ScenarioError(f"[simulation] rollouts: expected an integer >= 1, got {rollouts!r}")
    bias = table["bias_model"]
    if bias not in BIAS_MODELS:
        raise ScenarioError(f"[simulation] bias_model: expected one of {', '.join(BIAS_MODELS)}, got {bias!r}")
    params = as_vector("[simulation] reference_params", table["reference_params"]).tolist()
    substeps = table.get("substeps", DEFAULT_SUBSTEPS)
    if isinstance(substeps, bool) or not isinstance(substeps, int) or not 1 <= substeps <= 1000:
        raise ScenarioError(f"[simulation] substeps: expected an integer in [1, 1000], got {substeps!r}")
    return {"rollouts": rollouts, "bias_model": bias, "reference_params": params, "substeps": substeps}


SAFEGUARD_DEFAULTS: dict[str, Any] = {
    "sampler": "random",
    "sampler_options": {},
    "max_candidates": 200,
    "max_seconds": None,
    "batch_size": 100,
    "distance": "parameter",
    "max_risk": None,
    "continuous": True,
}


def _safeguard(table: Mapping[str, Any]) -> dict[str, Any]:
    from ..planning.safeguard import DISTANCES  # Algorithm 1's vocabulary (imported here: keeps import cheap)

    """``[safeguard]``: the sampler (a registered name and its options) and Algorithm 1's budget."""
    check_keys("safeguard", table, SAFEGUARD_KEYS)
    out = {**SAFEGUARD_DEFAULTS, **table}
    if not isinstance(out["sampler"], str) or not out["sampler"]:
        raise ScenarioError(f"[safeguard] sampler: expected the name of an installed sampler, got {out['sampler']!r}")
    if not isinstance(out["sampler_options"], Mapping):
        raise ScenarioError(
            f"[safeguard] sampler_options: expected a table of the sampler's parameters, got {out['sampler_options']!r}"
        )
    out["sampler_options"] = dict(out["sampler_options"])
    for key, low in (("max_candidates", 0), ("batch_size", 1)):
        v = out[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ScenarioError(f"[safeguard] {key}: expected an integer >= {low}, got {v!r}")
    for key, high, what in (
        ("max_seconds", 1e6, "a number of seconds in (0, 1e6] (leave it out for no wall-clock budget)"),
        ("max_risk", 1.0, "a collision-probability bound in (0, 1] (leave it out for none)"),
    ):
        v = out[key]  # optional numbers in (0, high]
        if v is not None and (not is_number(v) or not 0 < v <= high):
            raise ScenarioError(f"[safeguard] {key}: expected {what}, got {v!r}")
        out[key] = None if v is None else float(v)
    if not isinstance(out["continuous"], bool):
        raise ScenarioError(f"[safeguard] continuous: expected true or false, got {out['continuous']!r}")
    if out["distance"] not in DISTANCES:
        raise ScenarioError(f"[safeguard] distance: expected one of {', '.join(DISTANCES)}, got {out['distance']!r}")
    return out


def scenario_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Scenario:
    """Validate plain scenario data; missing sections (and missing meta keys) come from the built-in default."""
    default = parse_toml(_default_text(), "<built-in rover.toml>")
    unknown = sorted(set(data) - set(SECTIONS) - {INHERITED_KEY})
    if unknown:
        raise ScenarioError(
            f"{source}: unknown section(s) {', '.join(map(repr, unknown))}; expected: {', '.join(SECTIONS)}"
        )
    merged: dict[str, Any] = {}
    inherited = {str(k) for k in data.get(INHERITED_KEY, ()) if k in KINDS}
    for section in SECTIONS:
        given = data.get(section)
        if given is not None and not isinstance(given, Mapping):
            raise ScenarioError(f"{source}: [{section}] must be a table, got {type(given).__name__}")
        if section in ("scenario", "world", "simulation", "safeguard"):
            merged[section] = {**default.get(section, {}), **(given or {})}
        elif given is not None:
            merged[section] = dict(given)
        else:
            merged[section] = dict(default[section])
            inherited.add(section)
    inherited.discard("dynamics")
    if inherited:
        merged[INHERITED_KEY] = sorted(inherited)  # kept in raw: a re-resolved Scenario (overrides) still knows
    components: dict[str, dict[str, Any]] = {}
    for kind in KINDS:
        spec = merged[kind]
        plugin = spec.get("plugin")
        if not isinstance(plugin, str) or not plugin:
            raise ScenarioError(f"[{kind}]: expected key 'plugin' naming an installed {kind}, got {plugin!r}")
        components[kind] = spec
    meta = _meta(merged["scenario"])
    return Scenario(
        name=meta["name"],
        description=meta["description"],
        m=meta["m"],
        seed=meta["seed"],
        max_segments=meta["max_segments"],
        linearization=meta["linearization"],
        world=world_from_table(merged["world"]),
        simulation=_simulation(merged["simulation"]),
        components=components,
        source=source,
        raw=merged,
        safeguard=_safeguard(merged["safeguard"]),
        inherited=tuple(k for k in KINDS if k in inherited),
    )
