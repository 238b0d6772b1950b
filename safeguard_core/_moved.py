"""Deprecated aliases: the module paths of the flat layout (``safeguard_core.interfaces``, ``…reach``, …) still
import, with a ``DeprecationWarning`` naming the new path, so that a third party's plugin keeps working for a
release. A moved module is aliased to the very module object (``safeguard_core.interfaces is
safeguard_core.contract.kinds``: classes, ``isinstance`` and monkeypatching behave as before); a module that was
split in two is a read-only view over its parts.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings
from typing import Any, Sequence

#: Old path (under ``safeguard_core``) -> the new module, or the modules its names now live in (split modules).
MOVED: dict[str, tuple[str, ...]] = {
    "errors": ("contract.errors",),
    "checks": ("contract.checks",),
    "plain": ("contract.plain",),
    "resources": ("contract.resources",),
    "interfaces": ("contract.kinds",),
    "hookspecs": ("contract.hooks",),
    "registry": ("contract.registry",),
    "obstacles": ("contract.world",),
    "references": ("contract.references",),
    "kernels": ("analysis.kernels",),
    "threads": ("analysis.threads",),
    "reach": ("analysis.reach",),
    "reach_nonrecursive": ("analysis.baseline",),
    "safety": ("analysis.safety",),
    "risk": ("analysis.risk",),
    "stats": ("analysis.stats",),
    "certificate": ("analysis.certificate",),
    "safeguard": ("planning.safeguard",),
    "sampling": ("planning.sampling",),
    "runtime": ("planning.runtime",),
    "verify": ("planning.verify",),
    "simulate": ("simulation.simulate",),
    "validate": ("simulation.validate", "analysis.coverage"),
    "scenario": (
        "scenarios.scenario",
        "scenarios.files",
        "contract.world",
        "contract.references",
        "contract.kinds",
        "analysis.reach",
        "planning.safeguard",
    ),
    "timing": ("experiments.timing",),
    "train": ("experiments.train",),
    "plotting": ("output.plotting",),
    "atomic": ("output.atomic",),
}
PACKAGE = __name__.rpartition(".")[0]


def _importer_level() -> int:
    """The ``stacklevel`` of the first frame outside the import machinery and this module: the importing line
    (``warnings`` itself skips the ``importlib._bootstrap`` frames when it counts)."""
    frame: types.FrameType | None = sys._getframe(1)
    level = 1
    while frame is not None and (frame.f_code.co_filename == __file__ or "importlib" in frame.f_code.co_filename):
        internal = "importlib" in frame.f_code.co_filename and "_bootstrap" in frame.f_code.co_filename
        frame, level = frame.f_back, level + (0 if internal else 1)
    return level


def _warn(old: str, new: Sequence[str]) -> None:
    where = (
        f"it moved to {PACKAGE}.{new[0]}"
        if len(new) == 1
        else f"it was split; its names now live in {', '.join(PACKAGE + '.' + n for n in new)}"
    )
    warnings.warn(
        f"{PACKAGE}.{old} is deprecated: {where} (docs/architecture.md); import from there",
        DeprecationWarning,
        stacklevel=_importer_level(),
    )


class _SplitView(types.ModuleType):
    """The old module of names now spread over several modules: each attribute from the first that has it."""

    def __init__(self, name: str, parts: Sequence[types.ModuleType]) -> None:
        super().__init__(name, f"Deprecated: see {', '.join(p.__name__ for p in parts)}.")
        self._parts = tuple(parts)

    def __getattr__(self, attr: str) -> Any:
        for part in self.__dict__.get("_parts", ()):
            if hasattr(part, attr):
                return getattr(part, attr)
        raise AttributeError(f"module {self.__name__!r} has no attribute {attr!r}")

    def __dir__(self) -> list[str]:
        return sorted({a for p in self._parts for a in dir(p)})


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, old: str) -> None:
        self.old = old

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        new = MOVED[self.old]
        _warn(self.old, new)
        parts = [importlib.import_module(f"{PACKAGE}.{n}") for n in new]
        if len(parts) > 1:
            return _SplitView(spec.name, parts)
        module = parts[0]
        # the import machinery stamps the alias's spec on the module it returns: keep the real one to put back
        self._real_spec = module.__spec__
        return module

    def exec_module(self, module: types.ModuleType) -> None:
        if getattr(self, "_real_spec", None) is not None:
            module.__spec__ = self._real_spec


class _AliasFinder(importlib.abc.MetaPathFinder):
    """Finds ``safeguard_core.<old>`` for every old path in ``MOVED`` (nothing else)."""

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> importlib.machinery.ModuleSpec | None:
        head, _, old = fullname.rpartition(".")
        if head != PACKAGE or old not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(old))


def install() -> None:
    """Put the alias finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.append(_AliasFinder())
