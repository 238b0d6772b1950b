"""safeguard-core: safeguard learning-based planners with recursive reachability analysis.

Components are pluggy plugins (``safeguard_core.hookspecs``); a ``Session`` discovers them.
"""

from .errors import InputError, PluginError, SafeguardError, ScenarioError, WeightsError
from .hookspecs import hookimpl
from .interfaces import Reference
from .registry import Session
from .scenario import Scenario, load_scenario

__version__ = "0.1.0"

__all__ = [
    "hookimpl",
    "Session",
    "Scenario",
    "load_scenario",
    "Reference",
    "SafeguardError",
    "InputError",
    "ScenarioError",
    "PluginError",
    "WeightsError",
    "__version__",
]
