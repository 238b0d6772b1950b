"""Table I: the recursive analysis against the non-recursive baseline, timed (``safeguard bench reach``)."""

from __future__ import annotations

from typing import Any, TypedDict

import numpy as np

from .reach_report import analysis_stack


class Table1Row(TypedDict):
    """One row of ``safeguard bench reach``'s Table I: the run's time after ``segment`` segments, both analyses."""

    segment: int
    recursive_ms: float
    nonrecursive_ms: float | None  # None: the estimator has no non-recursive baseline


# Millisecond-scale timings (one candidate, recursive Table I rows) take this many times more samples than the
# batched ones: their medians are then stable to a few percent on a noisy 2-core VM.
CHEAP_REPEAT_FACTOR = 15


def bench_reach(repeats: int = 7, batch: int = 1000, segments: int = 20, scenario: Any = None) -> dict[str, Any]:
    """(a) one candidate unbatched, (b) ``batch`` candidates at once, (c) Table I: per-segment time of the
    recursive and the non-recursive analysis at segments 1, 5, 10, 15, 20 of a ``segments``-segment run.

    Medians of ``repeats`` calls (``repeats`` x ``CHEAP_REPEAT_FACTOR`` for (a) and the recursive rows of
    (c)) after a warm-up; the rows of (c) are sampled round-robin, so their ratios survive slow phases of a
    shared machine. ``batched_gains_ms`` is the part of (b) spent in the estimator's and controller's
    ``gains`` (plugin code, the same for every set type). ``threads``: the kernels' thread count
    (``SAFEGUARD_THREADS``; batches of 64 candidates and more are split over them).

    Any robot: ``scenario`` (a name, file or ``Scenario``; default the rover). The single candidate is the
    scenario's ``[simulation] reference_params``; the batch is uniform in the dynamics' limits; Table I's
    segments are drawn around the reference parameters (±15 % of each parameter's range)."""
    from ..analysis.baseline import reach_nonrecursive
    from ..analysis.reach import initial_start, reach
    from ..analysis.threads import thread_count
    from ..contract.references import make_references
    from .timing import median_time, median_times_interleaved

    stack = analysis_stack(scenario)
    sc, dyn = stack.scenario, stack.dynamics
    args = (stack.dynamics, stack.sensor, stack.estimator, stack.controller, stack.set_type, sc.m)
    rng = np.random.default_rng(0)
    x0 = np.asarray(sc.world.start, dtype=float)

    ref_params = np.asarray(sc.simulation["reference_params"], dtype=float)
    one = make_references(dyn, x0, ref_params)
    P0 = stack.estimator.P0
    cheap = repeats * CHEAP_REPEAT_FACTOR
    single = median_time(lambda: reach(one, *args, P0=P0), cheap)
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(batch, dyn.n_params))
    many = make_references(dyn, np.broadcast_to(x0, (batch, dyn.n_x)), params)
    batched = median_time(lambda: reach(many, *args, P0=P0), repeats)
    gains = median_time(lambda: (stack.estimator.gains(many, P0), stack.controller.gains(many)), repeats)

    # Table I: a run of `segments` segments; segment s is analysed from the stored end of segment s-1
    # (recursive) or from time 0 over the whole run so far plus the new segment's tail (non-recursive).
    lo, hi = np.asarray(dyn.param_low, dtype=float), np.asarray(dyn.param_high, dtype=float)
    seg_params = np.clip(ref_params + 0.15 * (hi - lo) * rng.uniform(-1.0, 1.0, (segments, lo.size)), lo, hi)
    refs, starts = [], []
    start = initial_start(stack.set_type, P0, sc.m, dyn.n_x)
    x = x0
    from ..analysis.safety import finite_sets
    from ..contract.errors import SafeguardError

    for s in range(segments):
        ref = make_references(dyn, x, seg_params[s])
        refs.append(ref)
        starts.append(start)
        start = reach(ref, *args, start=start).end
        if not np.all(finite_sets(start.joint, sc.m)):  # reach's own message, for the chained Table I run
            raise SafeguardError(
                f"bench reach: the reach sets diverged to NaN or infinity at segment {s + 1} of the {segments}-segment "
                "Table I run (the uncertainty in Q, R, P0 or bias_bound is too large for the analysis to bound)"
            )
        x = ref.x[ref.segment_end]
    # The non-recursive baseline models filters evaluated at their estimate: one whose ErrorModel has an offset or
    # a spread (a UKF) has no baseline row (null, with the reason), instead of no benchmark at all.
    from ..analysis.reach import plugin_error_model
    from ..contract.kinds import Reference

    model = plugin_error_model(one, dyn, stack.estimator, *stack.estimator.gains(one, P0))
    baseline = model is None or (model.offset is None and model.spread is None)
    rows = [s for s in (1, 5, 10, 15, 20) if s <= segments]
    recursive, nonrecursive = [], []
    for s in rows:
        ref, st = refs[s - 1], starts[s - 1]
        recursive.append(lambda ref=ref, st=st: reach(ref, *args, start=st))
        # the whole run so far: segments 1..s-1 (their segment parts) + segment s with its tail
        xs = [r.x[: r.segment_end] for r in refs[: s - 1]] + [ref.x]
        us = [r.u[: r.segment_end] for r in refs[: s - 1]] + [ref.u]
        run = Reference(np.concatenate(xs), np.concatenate(us), ref.dt, sum(r.segment_end for r in refs[:s]))
        nonrecursive.append(lambda run=run: reach_nonrecursive(run, *args, P0=P0, linearization="gaussian"))
    rec = median_times_interleaved(recursive, cheap)
    non = median_times_interleaved(nonrecursive, max(1, min(repeats, 3))) if baseline else [None] * len(rows)
    table: list[Table1Row] = [
        {"segment": s, "recursive_ms": a * 1e3, "nonrecursive_ms": None if b is None else b * 1e3}
        for s, a, b in zip(rows, rec, non)
    ]
    first, last = table[0], table[-1]
    non_first, non_last = first["nonrecursive_ms"], last["nonrecursive_ms"]
    extra = (
        {}
        if baseline
        else {
            "nonrecursive_skipped": f"{type(stack.estimator).__name__}.error_model declares an "
            "offset or spread, which the baseline does not model"
        }
    )
    return {
        **extra,
        "single_ms": single * 1e3,
        "batched_us_per_candidate": batched / batch * 1e6,
        "batched_gains_ms": gains * 1e3,
        "batch": batch,
        "steps_per_candidate": int(one.n_steps),
        "table1": table,
        "recursive_ratio_last_first": last["recursive_ms"] / first["recursive_ms"],
        "nonrecursive_ratio_last_first": (
            non_last / non_first if non_first is not None and non_last is not None else None  # None: no baseline
        ),
        "repeats": repeats,
        "threads": thread_count(),
    }
