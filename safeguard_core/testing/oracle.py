"""The set-type oracle: every operation judged by the true image of its inputs' own random vectors.

A set stands for the random vector ``x = b + w``: ``b`` any point of its bounded (worst-case) part, ``w`` its
zero-mean Gaussian part; the set says which through ``sample_bounded`` and ``sample_gaussian``
(:class:`~safeguard_core.contract.kinds.ProbabilisticSet`; generic defaults for zonotope data). An operation's
result is sound at level ``m`` when

* it holds the image of every bounded point (checked on the pushed extreme and random points: a hard check, up to a
  relative 1e-7 shrink towards the centre for floating point), and
* for each fixed bounded point ``b`` it holds the image of ``b + w`` with probability at least ``erf(m/√2)``
  (Monte Carlo: the misses of every example of one check are pooled, and the check fails when they exceed the
  binomial quantile at ``1 − ALPHA`` of the nominal miss rate; see :func:`coverage_limit` for the power).

Nothing is read back from the result's own data. The kit before this module rebuilt an "exact" result from
``confidence_parts`` and read a bounded ellipsoid back as a Gaussian: it judged every set type as if it were a
probabilistic zonotope (false alarms on a sound ellipsoid type, and an inner Minkowski sum that matched the
kit's own inner "exact" sum passed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.stats import binom

from ..contract.kinds import ProbabilisticSet

#: Relative shrink of sampled points towards the centre before ``contains`` (boundary points are a knife edge).
SHRINK = 1e-7
#: False-alarm rate of one pooled Monte Carlo coverage test.
ALPHA = 1e-6


def nominal(m: float) -> float:
    """The claimed probability ``erf(m/√2)`` of a level-``m`` set."""
    return math.erf(m / math.sqrt(2.0))


def coverage_limit(trials: int, m: float, alpha: float = ALPHA) -> int:
    """The most misses ``trials`` draws of a sound level-``m`` set may have: the ``1 − alpha`` quantile of
    ``Binomial(trials, 1 − erf(m/√2))``. A sound set misses at most at the nominal rate, so the false-alarm rate is
    at most ``alpha``."""
    return int(binom.ppf(1.0 - alpha, trials, 1.0 - nominal(m)))


def power(trials: int, m: float, miss_rate: float, alpha: float = ALPHA) -> float:
    """The chance that a set missing at ``miss_rate`` (instead of the nominal ``1 − erf(m/√2)``) fails the test."""
    return float(binom.sf(coverage_limit(trials, m, alpha), trials, miss_rate))


@dataclass
class Image:
    """Samples of a random vector ``b + w``: bounded points ``(nb, ..., d)`` (the first half extreme) and Gaussian
    draws ``(ng, ..., d)``."""

    bounded: np.ndarray
    gaussian: np.ndarray

    def map(self, f: Callable[[np.ndarray], np.ndarray], g: Callable[[np.ndarray], np.ndarray] | None = None) -> Image:
        """Both parts through a linear map ``f`` (the Gaussian part through ``g`` when given, e.g. no translation)."""
        return Image(f(self.bounded), (g or f)(self.gaussian))


def image_of(s: ProbabilisticSet, rng: np.random.Generator, nb: int = 32, ng: int = 400) -> Image:
    """The random vector set ``s`` declares, sampled."""
    return Image(np.asarray(s.sample_bounded(rng, nb), float), np.asarray(s.sample_gaussian(rng, ng), float))


def image_of_parts(c: np.ndarray, G: np.ndarray, S: np.ndarray, rng: np.random.Generator, nb: int = 32, ng: int = 400):
    """The random vector ``c + Gβ + N(0, Σ)`` of probabilistic-zonotope data, sampled independently of any set type
    (``β`` at box vertices for the first half, then uniform)."""
    c, G, S = (np.asarray(a, float) for a in (c, G, S))
    batch = np.broadcast_shapes(c.shape[:-1], G.shape[:-2], S.shape[:-2])
    beta = rng.uniform(-1, 1, size=(nb,) + batch + (G.shape[-1],))
    beta[: (nb + 1) // 2] = np.where(beta[: (nb + 1) // 2] < 0, -1.0, 1.0)
    w, V = np.linalg.eigh(np.broadcast_to(S, batch + S.shape[-2:]))
    root = V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]
    z = rng.normal(size=(ng,) + batch + (c.shape[-1],))
    return Image(c + np.einsum("...dg,n...g->n...d", G, beta), np.einsum("...de,n...e->n...d", root, z))


def _inner(s: ProbabilisticSet, pts: np.ndarray) -> np.ndarray:
    c = np.asarray(s.center)
    return c + (pts - c) * (1.0 - SHRINK)


def bounded_misses(s: ProbabilisticSet, img: Image, m: float) -> int:
    """How many of the image's bounded points the level-``m`` set leaves out (a sound set: none)."""
    return int(np.sum(~np.asarray(s.contains(_inner(s, img.bounded), m))))


def gaussian_misses(s: ProbabilisticSet, img: Image, m: float, anchors: int = 2) -> tuple[int, int]:
    """``(misses, trials)``: for the first ``anchors`` bounded points ``b`` (an extreme point first), how many of
    ``b + w`` over the Gaussian draws the level-``m`` set leaves out."""
    misses = trials = 0
    for b in img.bounded[:anchors]:
        pts = b[None] + img.gaussian
        ok = np.asarray(s.contains(pts, m))
        misses += int(np.sum(~ok))
        trials += int(ok.size)
    return misses, trials


@dataclass
class Tally:
    """Pooled Monte Carlo counts of one check over its examples, tested once at the end."""

    what: str
    m: float
    misses: int = 0
    trials: int = 0
    bounded: list[str] = field(default_factory=list)

    def add(self, s: ProbabilisticSet, img: Image, label: str) -> None:
        """Check one result against one image: bounded points now (recorded), Gaussian draws into the pool."""
        out = bounded_misses(s, img, self.m)
        if out:
            self.bounded.append(f"{label}: {out} of {img.bounded[..., 0].size} bounded image points outside")
        mi, tr = gaussian_misses(s, img, self.m)
        self.misses += mi
        self.trials += tr

    def verdict(self) -> None:
        """Raise ``AssertionError`` naming the failure: any bounded point outside, or too many Gaussian misses."""
        if self.bounded:
            raise AssertionError(f"{self.what}: " + "; ".join(self.bounded[:3]))
        if self.trials:
            limit = coverage_limit(self.trials, self.m)
            if self.misses > limit:
                raise AssertionError(
                    f"{self.what}: {self.misses} of {self.trials} Gaussian image draws outside the level-{self.m:g} "
                    f"sets (a sound type misses at most {limit} but for a chance of {ALPHA:g})"
                )
