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
from ..contract.world import Moving, MovingObstacle, Obstacle
from .intervals import interval_sets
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


def rest_obstacles(obstacles: Sequence[Obstacle], k: int) -> list[Obstacle]:
    """Static obstacles holding every place the moving ones may occupy at any time index ``>= k`` (their declared
    ``Moving.forever``), which a plan's rest state (its last set) must miss."""
    out: list[Obstacle] = []
    for o in obstacles:
        forever = getattr(o, "forever", None)
        if isinstance(o, Moving) and callable(forever):
            out += list(forever(int(k)))
    return out


def interval_view(obstacles: Sequence[Obstacle]) -> list[Obstacle]:
    """The obstacles as the time-interval checks see them: a
    :class:`~safeguard_core.contract.world.MovingObstacle` by its occupancy over each interval ``[k, k+1]``
    (``during``); the others as they are."""
    return [Moving(o.during, o.dim) if isinstance(o, MovingObstacle) else o for o in obstacles]


def interval_disjoint(
    checker: CollisionChecker,
    sets: ProbabilisticSet,
    obstacles: Sequence[Obstacle],
    m: float,
    time_indices: np.ndarray,
    footprint: float,
    who: str,
    shape: tuple[int, ...],
) -> np.ndarray:
    """The checker's (checked) answer for time-interval sets ``[k, k+1]`` (``time_indices`` = the ``k``): a
    :class:`~safeguard_core.contract.world.MovingObstacle` by its occupancy over the interval; any other
    time-indexed ``Moving`` at ``k`` and at ``k + 1`` (its shapes are defined at the steps only)."""
    view = interval_view(obstacles)
    free = checked_answer(checker.disjoint(sets, view, m, time_indices=time_indices, footprint=footprint), shape, who)
    if any(isinstance(o, Moving) and not isinstance(o, MovingObstacle) for o in obstacles):
        later = checker.disjoint(sets, view, m, time_indices=time_indices + 1, footprint=footprint)
        free = free & checked_answer(later, shape, who)
    return free


def last_step(sets: ProbabilisticSet) -> ProbabilisticSet:
    """The sets of the last time step as a batch ``(..., 1)`` (a type that :func:`can_select`)."""
    batch = np.shape(sets.center)[:-1]
    return select(sets, (slice(None),) * (len(batch) - 1) + (slice(batch[-1] - 1, batch[-1]),))


def rest_clear(
    positions: ProbabilisticSet,
    checker: CollisionChecker,
    obstacles: Sequence[Obstacle],
    m: float,
    footprint: float,
    time_offset: int,
) -> np.ndarray | None:
    """``bool (...)`` per candidate: whether the last step's set (the rest state the fail-safe ends in, taken to hold
    while the robot stays there) misses every place the moving obstacles may occupy from then on
    (:func:`rest_obstacles`); None when no obstacle moves with a declared end."""
    T = int(np.shape(positions.center)[-2])
    rest = rest_obstacles(obstacles, time_offset + T - 1)
    if not rest:
        return None
    who = f"collision checker {type(checker).__name__}.disjoint (rest state)"
    batch = np.shape(positions.center)[:-1]
    last = last_step(positions) if can_select(positions) else positions
    width = 1 if can_select(positions) else T  # without selection every step is checked (stronger, still sound)
    ti = np.full(width, time_offset + T - 1)
    ans = checker.disjoint(last, rest, m, time_indices=ti, footprint=footprint)
    return np.all(checked_answer(ans, batch[:-1] + (width,), who), axis=-1)


def checked_sets(result: ReachResult) -> tuple[ProbabilisticSet, bool]:
    """The sets Eqn (14) checks for a reach result and whether they are time-interval sets: the intervals
    ``(..., N)`` when reach bounded the chord deviations (continuous mode) and there is an interval, else the step
    sets ``(..., N+1)``."""
    chord = result.chord
    if chord is not None and np.shape(result.position.center)[-2] >= 2:
        return interval_sets(result.position, chord), True
    return result.position, False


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
    step, so time-indexed obstacles are evaluated at the right time. With chord deviations in ``result``
    (continuous mode) every time-interval set is checked instead (they hold the step sets). The last step's set (the
    rest state) must also miss every place a moving obstacle may occupy from then on (:func:`rest_clear`). A
    non-finite set is never safe; a checker answer that is not a boolean array of the sets' batch shape raises
    :class:`~safeguard_core.contract.errors.PluginError`."""
    pos, intervals = checked_sets(result)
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
    who = f"collision checker {type(checker).__name__}.disjoint"
    if intervals:
        free = np.all(interval_disjoint(checker, pos, obstacles, m, steps, footprint, who, batch), axis=-1)
    else:
        free = checker.disjoint(pos, obstacles, m, time_indices=steps, footprint=footprint)
        free = np.all(checked_answer(free, batch, who), axis=-1)
    steps_pos = result.position if free.shape == finite.shape else select(result.position, finite)
    rest = rest_clear(steps_pos, checker, obstacles, m, footprint, time_offset)
    if rest is not None:
        free = free & rest
    if free.shape == finite.shape:
        return free & finite
    out = np.zeros(finite.shape, dtype=bool)
    out[finite] = free
    return out
