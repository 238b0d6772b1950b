"""Reusable conformance checks and hypothesis strategies for plugin authors.

Kept lightweight: submodules are imported on first use of a name (``from safeguard_core.testing import
check_set_type`` imports ``safeguard_core.testing.sets``, which needs hypothesis).
"""

from __future__ import annotations

import importlib
from typing import Any

_SETS_NAMES = (
    "check_set_type",
    "set_type_checks",
    "check_collision_checker",
    "collision_checker_checks",
    "sample_level_set",
    "exact_parts",
    "brute_force_2d",
    "brute_force_3d",
    "level_radius",
    "check_checker_brute_force",
    "checker_oracle_counts",
    "random_sets_near",
    "OracleCounts",
    "gauge_bounds_3d",
    "checker_gauge_counts",
    "check_checker_gauge_3d",
)

_SOUNDNESS_NAMES = (
    "check_reach_soundness",
    "reach_coverage",
    "linear_stack",
    "check_plan_soundness",
    "plan_coverage",
    "plan_references",
    "chained_reach",
    "contains_many",
    "sized_rollouts",
    "PlanCoverage",
    "check_interval_soundness",
)
_SYSTEM_NAMES = ("LinearDynamics", "LinearSensor", "ConstantGain", "TestSystemsPlugin", "random_closed_loop")
_DYNAMICS_NAMES = ("check_dynamics", "check_intra_step")
_ESTIMATOR_NAMES = ("check_estimator",)
_SENSOR_NAMES = ("check_sensor",)

__all__ = list(_SETS_NAMES + _SOUNDNESS_NAMES + _SYSTEM_NAMES + _DYNAMICS_NAMES + _ESTIMATOR_NAMES + _SENSOR_NAMES)


def __getattr__(name: str) -> Any:
    if name in _SETS_NAMES:
        return getattr(importlib.import_module(".sets", __name__), name)
    if name in _SOUNDNESS_NAMES:
        return getattr(importlib.import_module(".soundness", __name__), name)
    if name in _SYSTEM_NAMES:
        return getattr(importlib.import_module(".systems", __name__), name)
    if name in _DYNAMICS_NAMES:
        return getattr(importlib.import_module(".dynamics", __name__), name)
    if name in _ESTIMATOR_NAMES:
        return getattr(importlib.import_module(".estimator", __name__), name)
    if name in _SENSOR_NAMES:
        return getattr(importlib.import_module(".sensor", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
