"""Algorithm 1's default draw: candidates straight from the planner's distribution (the paper's algorithm).

``RandomSampler`` is what the ``Safeguard`` uses when a stack has no sampler; the reference plugins register it
as ``random``, the default of ``[safeguard] sampler``. Generic (no robot): it only calls
``TrajectoryDistribution.sample``.
"""

from __future__ import annotations

import numpy as np

from ..contract.kinds import CandidateStream, Sampler, TrajectoryDistribution

__all__ = ["RandomSampler"]


class _Draws(CandidateStream):
    def __init__(self, distribution: TrajectoryDistribution, rng: np.random.Generator) -> None:
        self.distribution, self.rng = distribution, rng

    def propose(self, n: int) -> np.ndarray:
        return self.distribution.sample(self.rng, n)


class RandomSampler(Sampler):
    """Independent samples from the planner's distribution, batch after batch (no feedback)."""

    def begin(
        self, distribution: TrajectoryDistribution, mode: np.ndarray, rng: np.random.Generator
    ) -> CandidateStream:
        return _Draws(distribution, rng)
