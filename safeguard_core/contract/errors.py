"""One exception family: everything the library raises on purpose is a ``SafeguardError``.

The CLI prints ``str(error)`` (one line, what was expected and what arrived) and exits with ``exit_code``.
"""

from __future__ import annotations

from typing import Any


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


def one_line(text: Any) -> str:
    """``text`` on one line (messages may quote multi-line values): the CLI's promise is one line per error."""
    return " ".join(str(text).split())


def describe_exception(exc: BaseException) -> str:
    """``Type: message`` on one line (``Type`` alone when the message is empty): how a fault is reported. Never
    raises for an exception whose ``__str__`` fails (a plugin's): reporting a fault must not escape the handler."""
    try:
        text = one_line(exc)
    except Exception:  # noqa: BLE001 - an unprintable message is reported as such
        text = "(its message could not be printed)"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
