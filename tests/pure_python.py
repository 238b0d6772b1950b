"""Run numba kernels as the Python code they are compiled from, so that coverage traces them.

Compiled code is invisible to coverage; every ``@njit`` dispatcher keeps its undecorated function as ``.py_func``.
:func:`pure_python` replaces each dispatcher in a module's namespace by it (for one test, through ``monkeypatch``),
so a kernel and the kernels it calls by their global names all run in Python. Tests then compare those results
with the compiled kernel's and with a numpy oracle: the Python body is the same code the compiler reads.
"""

from __future__ import annotations

from types import ModuleType

from numba.core.dispatcher import Dispatcher


def pure_python(monkeypatch, module: ModuleType) -> list[str]:
    """Replace every numba dispatcher of ``module`` by its ``py_func`` (undone after the test); their names."""
    names = sorted(name for name, obj in vars(module).items() if isinstance(obj, Dispatcher))
    for name in names:
        monkeypatch.setattr(module, name, getattr(module, name).py_func)
    return names
