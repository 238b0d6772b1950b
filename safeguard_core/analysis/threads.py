"""Candidate-parallel execution of the compiled kernels (they release the GIL), in plain threads.

``SAFEGUARD_THREADS`` sets the number of threads (default: the CPUs this process may use). Worker processes of
a campaign set it to 1, like the BLAS threads, so that processes and threads never oversubscribe the cores.
Results do not depend on the thread count: each thread computes its own candidates with the same arithmetic.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

from ..contract.errors import InputError

#: Fewer candidates than this per thread run in the calling thread alone (thread hand-off costs ~50 µs).
MIN_PER_THREAD = 32

_pool: ThreadPoolExecutor | None = None
_pool_size = 0


def thread_count() -> int:
    """Threads the kernels may use: ``SAFEGUARD_THREADS`` or the CPUs available to this process."""
    raw = os.environ.get("SAFEGUARD_THREADS")
    if raw is None or raw == "":
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except (AttributeError, OSError):
            return max(1, os.cpu_count() or 1)
    n = int(raw) if raw.isascii() and raw.isdigit() else 0  # int() would take "2_0", " 3" or "+4"
    if n < 1:
        raise InputError(f"SAFEGUARD_THREADS: expected a positive integer, got {raw!r}")
    return n


def for_each_range(count: int, fn: Callable[..., Any], *args: Any) -> None:
    """``fn(lo, hi, *args)`` over a split of ``range(count)`` into one contiguous share per thread."""
    global _pool, _pool_size
    threads = min(thread_count(), count // MIN_PER_THREAD)
    if threads <= 1:
        fn(0, count, *args)
        return
    if _pool is None or _pool_size < threads - 1:
        _pool = ThreadPoolExecutor(max_workers=threads - 1, thread_name_prefix="safeguard-kernel")
        _pool_size = threads - 1
    cuts = [t * count // threads for t in range(threads + 1)]
    futures = [_pool.submit(fn, lo, hi, *args) for lo, hi in zip(cuts[1:-1], cuts[2:])]
    fn(cuts[0], cuts[1], *args)  # the calling thread takes the first share
    for f in futures:
        f.result()
