"""Files shipped inside installed packages, named in scenarios as ``"package:NAME/PATH"``.

A plugin distribution ships data next to its code (trained weights, maps); a scenario names such a file by
package, so it works wherever the package is installed: ``weights = "package:safeguard_quadrotor/weights/ppo.pt"``.
"""

from __future__ import annotations

import importlib.util
from importlib import resources
from pathlib import Path
from typing import Any

from .errors import InputError

PREFIX = "package:"
__all__ = ["PREFIX", "is_package_file", "package_file"]


def is_package_file(value: Any) -> bool:
    """Whether ``value`` is a ``"package:NAME/PATH"`` string."""
    return isinstance(value, str) and value.startswith(PREFIX)


def package_file(spec: str) -> Path:
    """The path of ``"package:NAME/PATH"`` (``NAME`` an importable package). Raises a one-line ``InputError``
    for a malformed spec or a package that is not installed; the file itself need not exist (callers say what
    they expected of it)."""
    body = spec[len(PREFIX) :] if is_package_file(spec) else None
    name, _, rel = (body or "").partition("/")
    if not name or not rel or rel.startswith("/") or ".." in Path(rel).parts:
        raise InputError(f'expected "package:NAME/PATH" (a file inside an installed package), got {spec!r}')
    try:
        found = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        found = None
    if found is None:
        raise InputError(f"{spec}: expected an installed package named {name!r}, but none is importable")
    if found.submodule_search_locations is None:
        raise InputError(
            f"{spec}: expected an installed package named {name!r}, but {name!r} is a module, "
            f"not a package (a directory of files)"
        )
    return Path(str(resources.files(name).joinpath(rel)))
