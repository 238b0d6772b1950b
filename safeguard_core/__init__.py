"""safeguard-core: safeguard learning-based planners with recursive reachability analysis.

Components are pluggy plugins (``safeguard_core.contract.hooks``); a ``Session`` discovers them. The package is
layered (``safeguard_core.layers``, docs/architecture.md): contract, analysis, planning, simulation, the kit
(``testing``), scenarios, output, experiments, cli. The names below are the public face.
"""

from .contract.errors import InputError, PluginError, SafeguardError, ScenarioError, WeightsError
from .contract.hooks import hookimpl
from .contract.kinds import Reference
from .contract.world import World
from .contract.registry import Session
from .scenarios.files import load_scenario
from .scenarios.scenario import Scenario
from ._moved import install as _install_moved_paths

_install_moved_paths()  # the flat layout's module paths, deprecated


def __getattr__(name: str) -> object:
    """``safeguard_core.interfaces`` and the other flat-layout modules as attributes (the flat package imported
    several of them with itself): the deprecated alias, imported on first use."""
    from ._moved import MOVED

    if name in MOVED:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__version__ = "0.1.0"

__all__ = [
    "hookimpl",
    "Session",
    "Scenario",
    "load_scenario",
    "Reference",
    "World",
    "SafeguardError",
    "InputError",
    "ScenarioError",
    "PluginError",
    "WeightsError",
    "__version__",
]
