"""One exception family: everything the library raises on purpose is a ``SafeguardError``.

The CLI prints ``str(error)`` (one line, what was expected and what arrived) and exits with ``exit_code``.
"""
from __future__ import annotations


class SafeguardError(Exception):
    """Base class of every error safeguard-core raises on purpose."""

    exit_code = 1


class InputError(SafeguardError, ValueError):
    """Data entering the library has the wrong shape, is not finite, not PSD, or out of range."""

    exit_code = 2


class ScenarioError(InputError):
    """A scenario file is not TOML, names an unknown component or key, or holds an invalid value."""


class PluginError(SafeguardError):
    """Plugin discovery or lookup failed (duplicate registration, unknown name, broken plugin)."""

    exit_code = 2


class WeightsError(InputError):
    """A planner weights file is missing, truncated or not a plain state dict."""
