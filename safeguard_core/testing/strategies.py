"""Hypothesis strategies for set types and collision checkers (plugin authors reuse them).

Arrays are generated from a drawn seed plus drawn structure (dimension, generator count, covariance rank,
batch shape, scale), so examples are cheap, reproducible and shrink towards small cases.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from hypothesis import strategies as st

from ..contract.world import Box, Disk, Polygon

BATCH_SHAPES: tuple[tuple[int, ...], ...] = ((), (3,), (2, 3))


@dataclass(frozen=True)
class Parts:
    """Probabilistic-zonotope data ``c (..., d)``, ``G (..., d, g)``, ``Σ (..., d, d)``."""

    c: np.ndarray
    G: np.ndarray
    S: np.ndarray

    @property
    def dim(self) -> int:
        return self.c.shape[-1]


def psd(rng: np.random.Generator, batch: tuple[int, ...], d: int, rank: int, scale: float) -> np.ndarray:
    """Random PSD matrices ``(..., d, d)`` of the given rank (0 = zero matrix)."""
    A = rng.normal(size=batch + (d, rank)) * scale
    return A @ np.swapaxes(A, -1, -2)


@st.composite
def prob_zonotope_parts(
    draw,
    dims: Sequence[int] = (1, 2, 3, 4),
    max_generators: int = 6,
    batch_shapes: Sequence[tuple[int, ...]] = BATCH_SHAPES,
    singular: bool = True,
) -> Parts:
    """Random ``Parts``: any dimension in ``dims``, 0..max_generators generators, covariance of full or
    (if ``singular``) deficient rank, generators and covariance on independent scales."""
    d = draw(st.sampled_from(list(dims)))
    g = draw(st.integers(0, max_generators))
    batch = draw(st.sampled_from(list(batch_shapes)))
    rank = draw(st.integers(0 if singular else d, d))
    seed = draw(st.integers(0, 2**32 - 1))
    gs = draw(st.sampled_from([0.01, 0.3, 1.0]))
    ss = draw(st.sampled_from([0.01, 0.3, 1.0]))
    rng = np.random.default_rng(seed)
    c = rng.normal(size=batch + (d,)) * 2.0
    G = rng.normal(size=batch + (d, g)) * gs
    S = psd(rng, batch, d, rank, ss)
    return Parts(c, G, S)


@st.composite
def linear_maps(draw, d_in: int, batch: tuple[int, ...] = (), d_out: int | None = None) -> np.ndarray:
    """Random maps ``(..., d_out, d_in)`` (square when ``d_out`` is None), occasionally rank deficient."""
    if d_out is None:
        d_out = draw(st.integers(1, d_in + 1))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    M = rng.normal(size=batch + (d_out, d_in))
    if draw(st.booleans()) and d_in > 1:
        M[..., :, 0] = 0.0
    return M


@st.composite
def obstacles_2d(draw, around: tuple[float, float] = (0.0, 0.0), size: float = 1.0):
    """A random 2-D ``Box``, ``Disk`` or convex ``Polygon`` near ``around``."""
    kind = draw(st.sampled_from(["box", "disk", "polygon"]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    centre = np.asarray(around) + rng.normal(size=2) * 0.3 * size
    if kind == "box":
        return Box(centre, rng.uniform(0.1, 1.0, size=2) * size)
    if kind == "disk":
        return Disk(centre, float(rng.uniform(0.1, 1.0) * size))
    n = int(rng.integers(3, 8))
    ang = np.sort(rng.uniform(0, 2 * np.pi, size=n))
    rad = rng.uniform(0.3, 1.0, size=n) * size
    pts = centre + np.stack([np.cos(ang), np.sin(ang)], axis=1) * rad[:, None]
    try:
        return Polygon(pts)
    except Exception:  # collinear draw: fall back to a box
        return Box(centre, np.array([0.5, 0.3]) * size)


@st.composite
def obstacles_3d(draw, size: float = 1.0):
    """A random 3-D ``Box`` or ball (``Disk`` with a 3-D centre) near the origin."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    centre = rng.normal(size=3) * 0.3 * size
    if draw(st.booleans()):
        return Box(centre, rng.uniform(0.1, 1.0, size=3) * size)
    return Disk(centre, float(rng.uniform(0.1, 1.0) * size))


@st.composite
def checker_cases(draw, d: int = 2, max_generators: int = 5, T: int = 4):
    """``(Parts with batch (2, T), obstacles, footprint)`` with sets placed around the obstacles so that
    collisions, misses and near-touching cases all occur."""
    n_obs = draw(st.integers(1, 2))
    obs = [draw(obstacles_2d() if d == 2 else obstacles_3d()) for _ in range(n_obs)]
    g = draw(st.integers(0, max_generators))
    rank = draw(st.integers(0, d))
    seed = draw(st.integers(0, 2**32 - 1))
    gs = draw(st.sampled_from([0.02, 0.2]))
    ss = draw(st.sampled_from([0.02, 0.2]))
    footprint = draw(st.sampled_from([0.0, 0.0, 0.1]))
    rng = np.random.default_rng(seed)
    batch = (2, T)
    c = rng.normal(size=batch + (d,)) * 1.2
    G = rng.normal(size=batch + (d, g)) * gs
    S = psd(rng, batch, d, rank, ss)
    return Parts(c, G, S), obs, footprint
