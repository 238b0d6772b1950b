"""Hook specifications: one register-hook per component kind (the tox 4 / simonw-llm pattern).

A plugin module implements any of these with ``@hookimpl`` and calls ``register(name, factory)`` once per
component. ``factory`` is usually the class; it is called with the scenario's parameters as keywords. For example::

    from safeguard_core import hookimpl

    @hookimpl
    def safeguard_register_dynamics(register):
        register("quadrotor", Quadrotor)
"""

from __future__ import annotations

from typing import Callable

import pluggy

PROJECT = "safeguard"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)

Register = Callable[[str, Callable[..., object]], None]


@hookspec
def safeguard_register_dynamics(register: Register) -> None:
    """Register motion models (``safeguard_core.contract.kinds.Dynamics``)."""


@hookspec
def safeguard_register_sensors(register: Register) -> None:
    """Register measurement models (``Sensor``)."""


@hookspec
def safeguard_register_estimators(register: Register) -> None:
    """Register state estimators (``Estimator``); factories may take ``dynamics=`` and ``sensor=``."""


@hookspec
def safeguard_register_controllers(register: Register) -> None:
    """Register tracking controllers (``Controller``); factories may take ``dynamics=``."""


@hookspec
def safeguard_register_set_types(register: Register) -> None:
    """Register set representations (``SetType``)."""


@hookspec
def safeguard_register_collision_checkers(register: Register) -> None:
    """Register collision checkers (``CollisionChecker``)."""


@hookspec
def safeguard_register_tasks(register: Register) -> None:
    """Register planning tasks (``Task``): environment distribution, observation, goal test, training reward;
    factories may take ``dynamics=`` and ``world=``."""


@hookspec
def safeguard_register_planners(register: Register) -> None:
    """Register planners (``Planner``); factories may take ``dynamics=`` and ``task=``."""


@hookspec
def safeguard_register_samplers(register: Register) -> None:
    """Register candidate samplers for Algorithm 1 (``Sampler``; chosen in ``[safeguard] sampler``); factories may
    take ``dynamics=``."""


# kind -> hook name; the single source of truth for which kinds exist.
HOOK_OF_KIND = {
    "dynamics": "safeguard_register_dynamics",
    "sensor": "safeguard_register_sensors",
    "estimator": "safeguard_register_estimators",
    "controller": "safeguard_register_controllers",
    "set_type": "safeguard_register_set_types",
    "collision_checker": "safeguard_register_collision_checkers",
    "task": "safeguard_register_tasks",  # before the planner: planners receive the task
    "planner": "safeguard_register_planners",
    "sampler": "safeguard_register_samplers",  # configured in [safeguard], not a section of its own
}


@hookspec
def safeguard_register_scenarios(register: Callable[..., None]) -> None:
    """Register named scenario files: ``register(name, source, description=None)``.

    ``source`` is a path (``str``, ``os.PathLike`` or an ``importlib.resources`` file) or a callable that
    returns the TOML text. ``--scenario NAME`` and ``safeguard scenario list`` use the registered names;
    two distributions registering one name is an error naming both. Not a component kind (not in
    ``HOOK_OF_KIND``)."""
