"""Benchmark timing: medians of repeats after a warm-up (speed lives in benchmarks, never in tests)."""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import numpy as np


def median_time(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall-clock seconds of ``repeats`` calls of ``fn`` after one warm-up call."""
    return median_times_interleaved([fn], repeats)[0]


def median_times_interleaved(fns: Sequence[Callable[[], Any]], repeats: int) -> list[float]:
    """Median wall-clock seconds of each of ``fns``, sampled round-robin (one call of each per round, after one
    warm-up round), so that slow phases of a shared machine hit every function alike and their ratios hold."""
    for fn in fns:
        fn()
    ts: list[list[float]] = [[] for _ in fns]
    for _ in range(max(1, repeats)):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            ts[i].append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in ts]
