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
import os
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


_IMPORTLIB_DIR = os.path.dirname(importlib.__file__)


def _is_import_machinery(filename: str) -> bool:
    """The frozen bootstrap or a file of the ``importlib`` package (not a user's file with that word in its path)."""
    return filename.startswith("<frozen importlib") or os.path.dirname(filename) == _IMPORTLIB_DIR


def _importer_level() -> int:
    """The ``stacklevel`` of the first frame outside the import machinery and this module: the importing line
    (``warnings`` itself skips the ``importlib._bootstrap`` frames when it counts)."""
    frame: types.FrameType | None = sys._getframe(1)
    level = 1
    ours = (__file__, os.path.join(os.path.dirname(__file__), "__init__.py"))  # the package's __getattr__ too
    while frame is not None and (frame.f_code.co_filename in ours or _is_import_machinery(frame.f_code.co_filename)):
        internal = frame.f_code.co_filename.startswith("<frozen importlib._bootstrap")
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
    """The old module of names now spread over several modules: each attribute read from the first part that has
    it, and written there too (``mock.patch``/``monkeypatch`` through the old path patch the real module)."""

    def __init__(self, name: str, parts: Sequence[types.ModuleType]) -> None:
        super().__init__(name, f"Deprecated: see {', '.join(p.__name__ for p in parts)}.")
        object.__setattr__(self, "_parts", tuple(parts))
        object.__setattr__(self, "_patched", {})  # name -> (owner, value before the first patch through the view)
        public = {a for p in parts for a in getattr(p, "__all__", [n for n in vars(p) if not n.startswith("_")])}
        object.__setattr__(self, "__all__", sorted(public))  # ``from old import *``: every part's public names

    def _owner(self, attr: str) -> types.ModuleType | None:
        for part in self.__dict__.get("_parts", ()):
            if hasattr(part, attr):
                return part
        return None

    def __getattr__(self, attr: str) -> Any:
        owner = self._owner(attr)
        if owner is None:
            raise AttributeError(f"module {self.__name__!r} has no attribute {attr!r}")
        return getattr(owner, attr)

    def __setattr__(self, attr: str, value: Any) -> None:
        owner = None if attr.startswith("__") else self._owner(attr)
        if owner is not None:
            self.__dict__["_patched"].setdefault(attr, (owner, getattr(owner, attr)))
            setattr(owner, attr, value)
        else:
            super().__setattr__(attr, value)

    def __delattr__(self, attr: str) -> None:
        patched = self.__dict__["_patched"].pop(attr, None)
        if patched is not None:  # undoing a patch made through this view (mock.patch deletes, then restores)
            setattr(patched[0], attr, patched[1])
            return
        owner = None if attr.startswith("__") else self._owner(attr)
        if owner is not None:
            delattr(owner, attr)
        else:
            super().__delattr__(attr)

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
