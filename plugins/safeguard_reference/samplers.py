"""Candidate samplers for Algorithm 1: ``random`` (the paper's: samples of the planner's distribution) and ``cem``.

``cem`` is the cross-entropy method aimed at what Algorithm 1 keeps: the safe candidate closest to the planner's
mode. The first batch comes from the planner's distribution (as ``random``'s does); after each checked batch the
proposal — a Gaussian with diagonal covariance in the dynamics' parameter box, clipped to it — is refit to the
elite: the ``elite_fraction`` of the batch's safe candidates closest to the mode, with ``smoothing`` toward the
previous proposal. A batch with no safe candidate widens the proposal by ``widen`` (and moves nothing). Every
candidate is still checked by the same reach and collision check: the sampler decides what is tried, never what
is accepted.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safeguard_core.contract.checks import as_positive_scalar
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.hooks import hookimpl
from safeguard_core.contract.kinds import CandidateStream, Dynamics, Sampler, TrajectoryDistribution
from safeguard_core.planning.sampling import RandomSampler

__all__ = ["CEMSampler"]


def _fraction(name: str, value: Any) -> float:
    v = as_positive_scalar(name, value)
    if v > 1:
        raise InputError(f"{name}: expected a number in (0, 1], got {value!r}")
    return v


class _CEMStream(CandidateStream):
    def __init__(
        self, cem: "CEMSampler", distribution: TrajectoryDistribution, mode: np.ndarray, rng: np.random.Generator
    ) -> None:
        self.cem, self.distribution, self.rng = cem, distribution, rng
        self.low, self.high = cem.low, cem.high
        span = self.high - self.low
        self.mean = np.clip(np.asarray(mode, dtype=float), self.low, self.high)
        self.std = cem.init_std * span
        self.min_std = cem.min_std * span
        self.max_std = span
        self.batches = 0

    def propose(self, n: int) -> np.ndarray:
        if self.batches == 0 and self.cem.first_from_planner:
            return self.distribution.sample(self.rng, n)
        draws = self.mean + self.std * self.rng.standard_normal((n, self.mean.size))
        return np.clip(draws, self.low, self.high)

    def update(self, params: np.ndarray, safe: np.ndarray, distance: np.ndarray) -> None:
        self.batches += 1
        a = self.cem.smoothing
        if not np.any(safe):
            self.std = np.minimum(self.std * self.cem.widen, self.max_std)
            return
        order = np.argsort(distance)  # unsafe candidates have distance inf: last
        k = max(1, int(round(self.cem.elite_fraction * int(np.count_nonzero(safe)))))
        elite = params[order[:k]]
        mean = elite.mean(axis=0)
        std = elite.std(axis=0) if k > 1 else self.std
        self.mean = (1 - a) * self.mean + a * mean
        self.std = np.clip((1 - a) * self.std + a * std, self.min_std, self.max_std)


class CEMSampler(Sampler):
    """Cross-entropy refits of the proposal toward the safe candidates closest to the mode (see the module)."""

    def __init__(
        self,
        elite_fraction: float = 0.2,
        smoothing: float = 0.7,
        init_std: float = 0.25,
        min_std: float = 0.02,
        widen: float = 1.5,
        first_from_planner: bool = True,
        *,
        dynamics: Dynamics,
    ) -> None:
        if dynamics is None:
            raise InputError("cem: needs the dynamics (dependency dynamics=): it samples in their parameter limits")
        self.elite_fraction = _fraction("elite_fraction", elite_fraction)
        self.smoothing = _fraction("smoothing", smoothing)
        self.init_std = _fraction("init_std", init_std)
        self.min_std = _fraction("min_std", min_std)
        self.widen = as_positive_scalar("widen", widen)
        if self.widen < 1:
            raise InputError(f"widen: expected a number >= 1, got {widen!r}")
        if not isinstance(first_from_planner, bool):
            raise InputError(f"first_from_planner: expected true or false, got {first_from_planner!r}")
        self.first_from_planner = first_from_planner
        self.low = np.asarray(dynamics.param_low, dtype=float)
        self.high = np.asarray(dynamics.param_high, dtype=float)

    def begin(
        self, distribution: TrajectoryDistribution, mode: np.ndarray, rng: np.random.Generator
    ) -> CandidateStream:
        return _CEMStream(self, distribution, mode, rng)


@hookimpl
def safeguard_register_samplers(register) -> None:
    """Register ``random`` (the paper's Algorithm 1, the default) and ``cem``."""
    register("random", RandomSampler)
    register("cem", CEMSampler)
