"""ISREACHSAFE, Eqn (14): a reference is safe when every step's m-level position set misses every obstacle.

The collision checker is a plugin, so its answer is untrusted input: anything but a boolean array of exactly
the sets' batch shape is a fault (:class:`~safeguard_core.contract.errors.PluginError`), never read as "safe". A set
that is not finite (centre, generators or ellipsoid) is never safe, whatever a checker says about it.
"""

from __future__ import annotations

from typing import Any, Protocol, Sequence, cast

import numpy as np

from ..contract.errors import PluginError
from ..contract.kinds import CollisionChecker, ProbabilisticSet
from ..contract.world import Obstacle
from .reach import ReachResult


class _Selectable(Protocol):
    """A set type's optional ``sets[index]``: the sets of the selected batch entries (docs/plugins.md)."""

    def __getitem__(self, index: Any) -> ProbabilisticSet: ...


def can_select(sets: ProbabilisticSet) -> bool:
    """Whether the set type has the optional ``__getitem__``."""
    return callable(getattr(sets, "__getitem__", None))


def select(sets: ProbabilisticSet, index: Any) -> ProbabilisticSet:
    """``sets[index]``, for a set type that :func:`can_select`."""
    return cast(_Selectable, sets)[index]


def finite_sets(sets: ProbabilisticSet, m: float) -> np.ndarray:
    """``bool (batch)``: whether each set's level-``m`` parts ``(c, G, E)`` are all finite.

    Uses the set's optional ``parts()`` (raw ``(c, G, Σ)``, no square root) when it has one. One sum per set
    instead of an elementwise test: NaN and ±inf survive summation (a sum that overflows reads as not finite,
    which is conservative), at a third of the cost."""
    raw = getattr(sets, "parts", None)
    c, G, E = raw() if callable(raw) else sets.confidence_parts(m)
    total = np.einsum("...i->...", c) + np.einsum("...ij->...", E)
    if G.size:
        total = total + np.einsum("...ij->...", G)
    return np.isfinite(total)


def checked_answer(free: object, shape: tuple[int, ...], who: str) -> np.ndarray:
    """``free`` if it is a boolean ``numpy.ndarray`` (not a subclass) of exactly ``shape``; otherwise a
    :class:`~safeguard_core.contract.errors.PluginError`.

    ``np.asarray(x, dtype=bool)`` would turn NaN, 0.5, -1 or a broadcastable row into True: never cast."""
    # exactly ndarray: a subclass (a masked array, one with its own ``all``) could answer for itself later
    if type(free) is not np.ndarray or free.dtype != np.bool_:
        kind = f"dtype {free.dtype}" if type(free) is np.ndarray else type(free).__name__
        raise PluginError(f"{who}: expected a boolean array of shape {shape}, got {kind}")
    if free.shape != shape:
        raise PluginError(f"{who}: expected a boolean array of shape {shape}, got shape {free.shape}")
    return free


def is_reach_safe(
    result: ReachResult,
    checker: CollisionChecker,
    obstacles: Sequence[Obstacle],
    m: float,
    footprint: float = 0.0,
    time_offset: int = 0,
) -> np.ndarray:
    """``bool (...)`` per candidate: True iff ``X_k^{mσ} ∩ X_k^unsafe = ∅`` for every step ``k`` of the
    reference (segment and fail-safe tail). ``time_offset`` is the global index of the reference's first
    step, so time-indexed obstacles are evaluated at the right time. A non-finite set is never safe; a
    checker answer that is not a boolean array of the sets' batch shape raises
    :class:`~safeguard_core.contract.errors.PluginError`."""
    pos = result.position
    batch = pos.center.shape[:-1]
    T = batch[-1]
    finite = np.all(finite_sets(pos, m), axis=-1)  # per candidate
    if not obstacles or not np.any(finite):
        return finite
    if not np.all(finite) and batch[:-1] and can_select(pos):
        # Only finite candidates go to the checker (it may rightly refuse NaN input, which would fault the
        # whole batch); the others are unsafe already.
        pos, batch = select(pos, finite), (int(np.count_nonzero(finite)), T)
    steps = np.arange(time_offset, time_offset + T)
    free = checker.disjoint(pos, obstacles, m, time_indices=steps, footprint=footprint)
    free = np.all(checked_answer(free, batch, f"collision checker {type(checker).__name__}.disjoint"), axis=-1)
    if free.shape == finite.shape:
        return free & finite
    out = np.zeros(finite.shape, dtype=bool)
    out[finite] = free
    return out
