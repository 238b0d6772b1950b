"""Benchmark timing: medians of repeats after a warm-up (speed lives in benchmarks, never in tests)."""
from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np


def median_time(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall-clock seconds of ``repeats`` calls of ``fn`` after one warm-up call."""
    fn()
    ts = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))
