"""ISREACHSAFE, Eqn (14): a reference is safe when every step's m-level position set misses every obstacle."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .interfaces import CollisionChecker, Obstacle
from .reach import ReachResult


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
    step, so time-indexed obstacles are evaluated at the right time. A non-finite set is never safe."""
    pos = result.position
    T = pos.center.shape[-2]
    finite = np.all(np.isfinite(pos.center), axis=(-1, -2))
    if not obstacles:
        return finite
    steps = np.arange(time_offset, time_offset + T)
    free = checker.disjoint(pos, obstacles, m, time_indices=steps, footprint=footprint)
    free = np.asarray(free, dtype=bool)
    if free.shape[-1:] != (T,):
        raise ValueError(f"collision checker returned shape {free.shape}, expected (..., {T})")
    return np.all(free, axis=-1) & finite
