"""Scenario files (TOML): one component of each kind by plugin name with its parameters, plus the world.

``load_scenario(path)`` parses and validates the plain data (sections, keys, world geometry);
``Scenario.build(session)`` constructs the components, which validate their own parameters (shapes, PSD
covariances, non-negative bias bounds, finite numbers). ``resolve`` fills in every default.
"""

from __future__ import annotations

import copy
import os
import re
import sys
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .checks import (
    as_array,
    as_nonnegative,
    as_positive_scalar,
    as_vector,
    check_rollouts,
    is_number,
)
from .errors import InputError, PluginError, SafeguardError, ScenarioError, one_line
from .hookspecs import HOOK_OF_KIND
from .interfaces import wrap_angle
from .obstacles import Box, Obstacle, obstacle_from_dict
from .plain import to_plain
from .references import check_at_rest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

#: Component kinds with a scenario section of their own (``[dynamics]`` ... ``[planner]``); the ``sampler`` is
#: named in ``[safeguard]`` with Algorithm 1's budget.
KINDS = tuple(k for k in HOOK_OF_KIND if k != "sampler")
#: The kinds one reach analysis needs (``safeguard reach``/``validate``, ``compare``'s set sizes and coverage).
ANALYSIS_KINDS = ("dynamics", "sensor", "estimator", "controller", "set_type")
META_KEYS = {"name": str, "description": str, "m": float, "seed": int, "max_segments": int, "linearization": str}
#: ``m`` is accepted in ``(0, M_MAX]``: beyond about 8.3 the claimed probability ``erf(m/sqrt 2)`` rounds to 1 in
#: float64 and every chi-square radius computed from it is infinite (``validate.nominal_probability``).
M_MAX = 8.0
#: Segments a plan may have (``[scenario] max_segments``): a bound on the run time of one episode.
MAX_SEGMENTS = 10_000
LINEARIZATION_MODES = ("gaussian", "zonotope", "off")
WORLD_KEYS = ("bounds", "start", "goal", "footprint", "obstacles")
SIM_KEYS = ("rollouts", "bias_model", "reference_params")
BIAS_MODELS = ("constant", "corners", "white", "walk")
SAFEGUARD_KEYS = ("sampler", "sampler_options", "max_candidates", "max_seconds", "batch_size", "distance", "max_risk")
DISTANCES = ("parameter", "trajectory")
SECTIONS = ("scenario", "world", "simulation", "safeguard") + KINDS
#: Top-level key of raw scenario data listing component sections ``apply_overrides`` started from the built-in
#: rover scenario (``Scenario.inherited``); not a section.
INHERITED_KEY = "__inherited__"
#: Largest scenario file read (a scenario is a few hundred bytes; this bounds parse time and memory).
MAX_SCENARIO_BYTES = 64 * 2**20


def _default_text() -> str:
    return resources.files("safeguard_core").joinpath("scenarios/rover.toml").read_text(encoding="utf-8")


def _parse(text: str, origin: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{origin}: not a valid TOML file ({exc})") from None
    except RecursionError:
        raise ScenarioError(f"{origin}: not a usable TOML file (arrays or tables nested too deeply)") from None


@dataclass(frozen=True)
class World:
    """The static map: bounds ``(d, 2)``, start state, goal box, obstacles, robot footprint radius."""

    bounds: np.ndarray
    start: np.ndarray
    goal: Box
    obstacles: tuple[Obstacle, ...]
    footprint: float = 0.0


def check_world(
    w: "World",
    dyn: Any,
    where: str = "world",
    whose: str = "the dynamics",
    error: type[SafeguardError] = InputError,
) -> None:
    """A world the dynamics can start in: a start state of the dynamics' shape, finite, at rest (until a segment
    is verified the fail-safe is to stay there), inside the bounds (one row per position dimension) and clear
    of every obstacle. For the scenario's ``[world]`` and for every world a task samples; one ``error`` line."""
    n_x, pos = int(dyn.n_x), list(dyn.position_dims)
    start = np.asarray(w.start, dtype=float)
    if start.shape != (n_x,) or not np.all(np.isfinite(start)):
        raise error(
            f"{where} start: expected {n_x} finite numbers (the state of {whose}), got "
            f"{start.tolist() if start.size <= 12 else 'shape ' + str(start.shape)}"
        )
    ang = [int(i) for i in getattr(dyn, "angle_dims", ())]
    if ang and np.any(np.abs(start[ang]) > np.pi):
        # an angle far from [−π, π] breaks the linearization in floating point (at 1e16 a perturbation rounds away)
        bad = [i for i in ang if abs(start[i]) > np.pi]

        def shown(a: float) -> str:
            w = float(wrap_angle(np.asarray(a, dtype=np.float64)))
            if abs(a) < 4.0:  # just beyond ±π (one ulp, say): %g would print ±3.14159, which looks inside
                return f"{float(a)!r} ({abs(float(a)) - np.pi:.3g} beyond π; wrapped: {w:.6g})"
            return f"{a:g}" + (f" (wrapped: {w:.6g})" if abs(w) <= np.pi else "")  # beyond ~1e15 nothing is exact

        raise error(
            f"{where} start: expected angles (state dims {ang}) within [−π, π], got "
            + ", ".join(f"{shown(start[i])} at dim {i}" for i in bad)
        )
    b = np.asarray(w.bounds, dtype=float)
    if b.shape != (len(pos), 2):
        raise error(
            f"{where} bounds: expected {len(pos)} rows (the position dimensions of {whose}), got shape {b.shape}"
        )
    p = start[pos]
    if np.any(p < b[:, 0]) or np.any(p > b[:, 1]):
        raise error(f"{where} start: expected a position inside {where} bounds {b.tolist()}, got {p.tolist()}")
    try:
        check_at_rest(dyn, start, f"{where} start")
    except PluginError as exc:
        raise error(str(exc)) from None
    for i, obs in enumerate(w.obstacles):
        if bool(obs.at(0).contains(p, w.footprint)):
            raise error(
                f"{where} start: the start position {p.tolist()} is inside {where} obstacles[{i}] (the "
                "robot would start in collision)"
                if bool(obs.at(0).contains(p, 0.0))
                else f"{where} start: the robot's footprint (radius {w.footprint:g}) at the start position "
                f"{p.tolist()} overlaps {where} obstacles[{i}] (the robot would start in collision)"
            )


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
        from .registry import UNCERTAINTY_QUANTITIES

        factors = dict(zip(UNCERTAINTY_QUANTITIES, (q, r, b)))
        for quantity, factor in factors.items():
            if not is_number(factor) or not np.isfinite(factor) or factor <= 0:
                raise ScenarioError(f"{quantity}: expected a positive finite scale factor, got {factor!r}")
        name = f"{self.name} (Q x{q:g}, R x{r:g}, b x{b:g})"
        if all(f == 1 for f in factors.values()):
            return replace(self, components=copy.deepcopy(self.components), name=name)
        if session is None:
            from .registry import Session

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
                self._check_against_dynamics(obj)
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
        return Stack(self, built, provenance)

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
    #: fingerprint binds: :func:`safeguard_core.certificate.fingerprint`).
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
    from .registry import distribution_version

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
    from . import interfaces

    want = getattr(interfaces, INTERFACE_OF_KIND[kind])
    if not isinstance(obj, want):
        raise ScenarioError(
            f"[{kind}] {plugin}: the plugin built a {type(obj).__name__}, expected a "
            f"safeguard_core.interfaces.{want.__name__} (subclass it)"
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


def _check_keys(section: str, table: Mapping[str, Any], allowed: tuple[str, ...] | set[str]) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ScenarioError(
            f"[{section}]: unknown key(s) {', '.join(map(repr, unknown))}; accepted: {', '.join(allowed)}"
        )


def _world(table: Mapping[str, Any]) -> World:
    _check_keys("world", table, WORLD_KEYS)
    missing = [k for k in ("bounds", "start", "goal") if k not in table]
    if missing:
        raise ScenarioError(f"[world]: missing key(s) {', '.join(missing)}")
    try:
        bounds = as_array("[world] bounds", table["bounds"], (None, 2))
        if np.any(bounds[:, 0] >= bounds[:, 1]):
            raise ScenarioError(f"[world] bounds: expected [low, high] rows with low < high, got {bounds.tolist()}")
        d = bounds.shape[0]
        start = as_vector("[world] start", table["start"])
        goal_spec = table["goal"]
        if not isinstance(goal_spec, Mapping):
            raise ScenarioError(f"[world] goal: expected a table {{center, half_sizes}}, got {goal_spec!r}")
        _check_keys("world.goal", goal_spec, ("center", "half_sizes"))
        missing = [k for k in ("center", "half_sizes") if k not in goal_spec]
        if missing:
            raise ScenarioError(f"[world] goal: missing key(s) {', '.join(missing)}")
        goal = Box(
            as_vector("[world] goal center", goal_spec["center"], d),
            as_nonnegative("[world] goal half_sizes", goal_spec["half_sizes"], d),
        )
        obs_specs = table.get("obstacles", [])
        if not isinstance(obs_specs, list):
            raise ScenarioError(f"[world] obstacles: expected a list of tables, got {type(obs_specs).__name__}")
        obstacles = []
        for i, spec in enumerate(obs_specs):
            if not isinstance(spec, Mapping):
                raise ScenarioError(f"[world] obstacles[{i}]: expected a table, got {spec!r}")
            obs = obstacle_from_dict(spec, f"[world] obstacles[{i}]")
            if obs.dim != d:
                raise ScenarioError(
                    f"[world] obstacles[{i}]: expected a {d}-D obstacle (bounds are {d}-D), got {obs.dim}-D"
                )
            obstacles.append(obs)
        footprint = _nonnegative_number("[world] footprint", table.get("footprint", 0.0))
    except ScenarioError:
        raise
    except InputError as exc:
        raise ScenarioError(str(exc)) from None
    corners = goal.vertices
    if np.any(goal.center - goal.half_sizes > bounds[:, 1]) or np.any(goal.center + goal.half_sizes < bounds[:, 0]):
        raise ScenarioError(
            f"[world] goal: expected a box that meets [world] bounds {bounds.tolist()}, got center "
            f"{goal.center.tolist()}, half_sizes {goal.half_sizes.tolist()}"
        )
    for i, obs in enumerate(obstacles):
        # obstacles (inflated by the footprint) are convex: the goal box is inside iff its corners are
        if bool(np.all(obs.at(0).contains(corners, footprint))):
            raise ScenarioError(
                f"[world] goal: the goal box (center {goal.center.tolist()}, half_sizes "
                f"{goal.half_sizes.tolist()}) lies entirely inside [world] obstacles[{i}]; "
                "no plan can reach it"
            )
    return World(bounds, start, goal, tuple(obstacles), footprint)


def _nonnegative_number(name: str, value: Any) -> float:
    if not is_number(value):
        raise ScenarioError(f"{name}: expected a non-negative number, got {value!r}")
    return float(as_nonnegative(name, [value], 1)[0])


def _meta(table: Mapping[str, Any]) -> dict[str, Any]:
    _check_keys("scenario", table, tuple(META_KEYS))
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
    _check_keys("simulation", table, SIM_KEYS)
    rollouts = table["rollouts"]
    if isinstance(rollouts, bool) or not isinstance(rollouts, int) or rollouts < 1:
        raise ScenarioError(f"[simulation] rollouts: expected an integer >= 1, got {rollouts!r}")
    bias = table["bias_model"]
    if bias not in BIAS_MODELS:
        raise ScenarioError(f"[simulation] bias_model: expected one of {', '.join(BIAS_MODELS)}, got {bias!r}")
    params = as_vector("[simulation] reference_params", table["reference_params"]).tolist()
    return {"rollouts": rollouts, "bias_model": bias, "reference_params": params}


SAFEGUARD_DEFAULTS: dict[str, Any] = {
    "sampler": "random",
    "sampler_options": {},
    "max_candidates": 200,
    "max_seconds": None,
    "batch_size": 100,
    "distance": "parameter",
    "max_risk": None,
}


def _safeguard(table: Mapping[str, Any]) -> dict[str, Any]:
    """``[safeguard]``: the sampler (a registered name and its options) and Algorithm 1's budget."""
    _check_keys("safeguard", table, SAFEGUARD_KEYS)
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
    if out["distance"] not in DISTANCES:
        raise ScenarioError(f"[safeguard] distance: expected one of {', '.join(DISTANCES)}, got {out['distance']!r}")
    return out


def scenario_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Scenario:
    """Validate plain scenario data; missing sections (and missing meta keys) come from the built-in default."""
    default = _parse(_default_text(), "<built-in rover.toml>")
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
        world=_world(merged["world"]),
        simulation=_simulation(merged["simulation"]),
        components=components,
        source=source,
        raw=merged,
        safeguard=_safeguard(merged["safeguard"]),
        inherited=tuple(k for k in KINDS if k in inherited),
    )


def load_scenario(path: "str | os.PathLike[str] | Scenario | None" = None) -> Scenario:
    """Read a scenario file or a registered scenario name, as ``--scenario`` takes them (``None``: the built-in
    reference rover scenario), and validate its data. A ``Scenario`` is returned as it is (the CLI resolves
    ``--scenario NAME|FILE`` and ``--set`` first)."""
    if isinstance(path, Scenario):
        return path
    if path is None:
        return scenario_from_dict(_parse(_default_text(), "<built-in rover.toml>"), "<built-in rover.toml>")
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
    return _parse(text, str(p)), str(p)


# -- named scenarios and --set overrides (the CLI's --scenario NAME|FILE --set SECTION.KEY=VALUE) ----------------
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
    default = _parse(_default_text(), "<built-in rover.toml>")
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
        from .registry import Session

        session = Session()
    if spec is not None and (Path(spec).exists() or Path(spec).is_symlink()):
        if not (Path(spec).is_dir() and str(spec) in session.scenarios):
            return _read_file(spec)
        # a directory named like a registered scenario does not hide it (a file of that name would be the file)
    if session is None:
        from .registry import Session

        session = Session()
    name = DEFAULT_SCENARIO if spec is None else str(spec)
    entry = session.scenarios.get(name)
    if entry is None:
        if spec is None:  # no plugin registers the default: the framework's packaged copy
            return _parse(_default_text(), "<built-in rover.toml>"), "<built-in rover.toml>"
        names = ", ".join(sorted(session.scenarios)) or "none"
        raise ScenarioError(
            f"{spec}: expected a scenario file or a registered scenario name, but no such file "
            f"exists and no scenario has that name; registered: {names}{session.why_few}"
        )
    source = f"scenario '{entry.name}'"
    text = entry.text()
    if len(text.encode("utf-8", "surrogatepass")) > MAX_SCENARIO_BYTES:
        raise ScenarioError(f"{source}: expected a scenario of at most {MAX_SCENARIO_BYTES // 2**20} MiB")
    return _parse(text, source), source


def load_and_build(path: str | Path | None, session: Any, kinds: tuple[str, ...] = KINDS) -> Stack:
    """Load a scenario and build its components: every validation error surfaces here."""
    return load_scenario(path).build(session, kinds)
