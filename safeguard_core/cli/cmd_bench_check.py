"""``safeguard bench check``: the cost of Algorithm 1's safety check, the unit of its sampling budget.

One check is what ``Safeguard`` does per candidate: build the reference (segment + fail-safe tail), run the
recursive reach from the segment's start set, and collision-check every step's position set. Candidates start
at the scenario's start with parameters uniform in the dynamics' limits (seed 0), against the scenario's
obstacles. Figures are medians of repeats after a warm-up, measured in one run; the batched and the single checks
are sampled round-robin (each round: one batched call, then five single ones), so that a slow phase of a shared
machine hits both alike, and there are 101 rounds by default, about 4 s: the shared 2-core machine has slow phases
of about a second, and a bench shorter than a few of them sits in one (7 rounds left the median of a batch
anywhere between 47 and 128 µs per candidate; 21 rounds gave 32 to 73 in eight runs; 101 rounds gave 30.5 to 31.4
in five):

- ``check_us_per_candidate``: a batch of ``--batch`` candidates in one call, per candidate;
- ``single_check_ms``: one candidate per call;
- ``candidates_per_segment_budget``: how many batched checks fit in one segment's duration
  (``segment_steps · dt``; the rover: 3 s), the budget a wall-clock ``max_seconds`` buys;
- with ``--memory N``: the peak of traced allocations (``tracemalloc``; numpy's buffers) of one call checking
  ``N`` candidates, total and per candidate (the check works in chunks of ``safeguard.CHECK_CHUNK`` candidates,
  fewer for long candidates: ``Safeguard.check_chunk``, reported as ``chunk``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import click
import numpy as np

MAX_BATCH = 20_000
MAX_MEMORY_CANDIDATES = 200_000


SINGLE_PER_ROUND = 5


def bench_check(repeats: int = 101, batch: int = 1000, memory: int = 0, scenario: Any = None) -> dict[str, Any]:
    """The figures of the module docstring as a dict."""
    from ..reach import initial_start
    from ..registry import Session
    from ..safeguard import Safeguard
    from ..scenario import resolve_scenario
    from ..threads import thread_count

    sc = resolve_scenario(scenario)
    stack = sc.build(Session())
    guard = Safeguard(stack)
    guard.warm_up()
    dyn = stack.dynamics
    start = initial_start(stack.set_type, guard.P0, sc.m, dyn.n_x)
    x0 = np.asarray(sc.world.start, dtype=float)
    rng = np.random.default_rng(0)
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(batch, dyn.n_params))
    one = params[:1]
    _, safe = guard._candidates(x0, params, start, 0)  # warm-up
    guard._candidates(x0, one, start, 0)
    t_batch: list[float] = []
    t_single: list[float] = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        guard._candidates(x0, params, start, 0)
        t_batch.append(time.perf_counter() - t0)
        for _ in range(SINGLE_PER_ROUND):
            t0 = time.perf_counter()
            guard._candidates(x0, one, start, 0)
            t_single.append(time.perf_counter() - t0)
    batched, single = float(np.median(t_batch)), float(np.median(t_single))
    per = batched / batch
    segment_s = float(dyn.segment_steps) * float(dyn.dt)
    out: dict[str, Any] = {
        "scenario": sc.name,
        "check_us_per_candidate": per * 1e6,
        "single_check_ms": single * 1e3,
        "candidates_per_segment_budget": int(math.floor(segment_s / per)),
        "segment_duration_s": segment_s,
        "batch": batch,
        "safe_fraction": float(np.mean(safe)),
        "steps_per_candidate": int(dyn.segment_steps) + int(dyn.fail_safe_steps),
        "chunk": guard.check_chunk(int(dyn.segment_steps) + int(dyn.fail_safe_steps)),  # candidates per reach call
        "repeats": repeats,
        "threads": thread_count(),
    }
    if memory:
        import tracemalloc

        many = np.random.default_rng(1).uniform(dyn.param_low, dyn.param_high, size=(memory, dyn.n_params))
        tracemalloc.start()
        try:
            t0 = time.perf_counter()
            guard._candidates(x0, many, start, 0)
            elapsed = time.perf_counter() - t0
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        out.update(
            {
                "memory_candidates": memory,
                "memory_peak_mb": peak / 2**20,
                "memory_kb_per_candidate": peak / memory / 1024,
                "memory_check_us_per_candidate": elapsed / memory * 1e6,
            }
        )
    return out


def register(main: click.Group, bench: click.Group) -> None:
    from . import emit_json, scenario_option

    @bench.command("check")
    @scenario_option
    @click.option(
        "--repeats",
        type=click.IntRange(min=1),
        default=101,
        show_default=True,
        help="Rounds (one batched and five single checks each); the figures are their medians.",
    )
    @click.option("--batch", type=click.IntRange(min=1, max=MAX_BATCH), default=1000, show_default=True)
    @click.option(
        "--memory",
        type=click.IntRange(min=0, max=MAX_MEMORY_CANDIDATES),
        default=0,
        show_default=True,
        help="Also trace the peak memory of one call checking this many candidates (e.g. 100000).",
    )
    @click.option("--json", "as_json", is_flag=True)
    def bench_check_cmd(scenario_path, repeats, batch, memory, as_json):
        """Safety-check cost per candidate (reach + fail-safe tail + collision check), batched and single."""
        data = bench_check(repeats, batch, memory, scenario=scenario_path)
        if as_json:
            emit_json(data)
            return
        click.echo(
            f"check: {data['check_us_per_candidate']:.1f} us/candidate batched ({batch}), "
            f"{data['single_check_ms']:.3f} ms single; "
            f"{data['candidates_per_segment_budget']} candidates fit in "
            f"one {data['segment_duration_s']:g} s segment"
        )
        if memory:
            click.echo(
                f"memory: {data['memory_peak_mb']:.0f} MB peak for {memory} candidates "
                f"({data['memory_kb_per_candidate']:.1f} KB each)"
            )
