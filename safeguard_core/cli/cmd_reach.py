"""CLI: ``safeguard reach``, ``safeguard validate`` and ``safeguard bench reach``."""

from __future__ import annotations

import itertools
from typing import Any, TypedDict

import click
import numpy as np

from ..errors import InputError
from ..references import check_candidate, expected_params, param_names, position_names, state_names
from ..scenario import ANALYSIS_KINDS, BIAS_MODELS
from ..validate import check_finite_result, validate_scenario


FACTORS = (1, 2, 3)


class Table1Row(TypedDict):
    """One row of ``safeguard bench reach``'s Table I: the run's time after ``segment`` segments, both analyses."""

    segment: int
    recursive_ms: float
    nonrecursive_ms: float | None  # None: the estimator has no non-recursive baseline


def _stack(scenario_path: str | None):
    from ..registry import Session
    from ..scenario import load_scenario

    return load_scenario(scenario_path).build(Session(), ANALYSIS_KINDS)


def parse_params(stack, text: str, name: str = "--params") -> np.ndarray:
    """``--params v1,v2,...``: the candidate's trajectory parameters, checked against the dynamics' names and
    limits (wrong count, non-numbers, NaN and values outside the limits are one line naming both)."""
    dyn = stack.dynamics
    try:
        values: Any = [float(v) for v in text.split(",")]
    except ValueError:
        values = None
    try:
        return check_candidate(stack, values, name)
    except InputError:
        raise InputError(f"{name}: expected {expected_params(dyn)}, got {text!r}") from None


def reach_json(stack, params: np.ndarray, linearization: str = "gaussian") -> dict[str, Any]:
    """Position sets of one candidate (segment + braking tail) from the scenario's start, as JSON data."""
    from ..reach import reach_with_stack
    from ..references import make_references

    sc = stack.scenario
    ref = make_references(stack.dynamics, sc.world.start, params)
    res = reach_with_stack(stack, ref, linearization=linearization)
    c, G, E = res.position.confidence_parts(sc.m)
    from scipy import stats

    from ..validate import tail_probability

    r = float(np.sqrt(stats.chi2.isf(tail_probability(sc.m), c.shape[-1])))  # accurate where erf rounds to 1
    cov = E @ np.swapaxes(E, -1, -2) / (r * r)
    check_finite_result("reach", c, G, cov, np.array(r))
    steps = []
    for k in range(c.shape[0]):
        g = G[k]
        g = g[:, np.any(g != 0, axis=0)]
        steps.append(
            {
                "k": k,
                "reference": ref.x[k].tolist(),
                "center": c[k].tolist(),
                "generators": g.tolist(),
                "covariance": cov[k].tolist(),
                "radius": r,
            }
        )
    dyn = stack.dynamics
    return {
        "params": np.asarray(params).tolist(),
        "param_names": param_names(dyn),
        "state_names": state_names(dyn),
        "position_dims": [int(i) for i in dyn.position_dims],
        "position_names": position_names(dyn),
        "m": sc.m,
        "segment_end": ref.segment_end,
        "dt": ref.dt,
        "linearization": linearization,
        "steps": steps,
    }


def reach_text(data: dict[str, Any]) -> list[str]:
    """``reach``'s table: per step the reference's position coordinates, the number of generators and the
    position set's standard deviations (one column per position coordinate, named by ``state_names``)."""
    names, dims = data["position_names"], data["position_dims"]
    lines = [
        f"{'k':>3} "
        + " ".join(f"{n + '_ref':>8}" for n in names)
        + f" {'gens':>5} "
        + " ".join(f"{'sd_' + n:>8}" for n in names)
    ]
    for s in data["steps"]:
        sd = np.sqrt(np.diagonal(np.asarray(s["covariance"])))
        gens = len(s["generators"][0]) if s["generators"] else 0
        lines.append(
            f"{s['k']:>3} "
            + " ".join(f"{s['reference'][i]:8.3f}" for i in dims)
            + f" {gens:>5} "
            + " ".join(f"{v:8.4f}" for v in sd)
        )
    return lines


def _nan_option(name: str) -> float:
    raise click.BadParameter("expected a number, got nan", param_hint=f"'{name}'")


# Millisecond-scale timings (one candidate, recursive Table I rows) take this many times more samples than the
# batched ones: their medians are then stable to a few percent on a noisy 2-core VM.
CHEAP_REPEAT_FACTOR = 15
#: Largest ``bench reach --batch`` (memory of the batched analysis grows with it).
MAX_BENCH_BATCH = 20_000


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
    from ..reach import initial_start, reach
    from ..reach_nonrecursive import reach_nonrecursive
    from ..references import make_references
    from ..threads import thread_count
    from ..timing import median_time, median_times_interleaved

    stack = _stack(scenario)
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
    from ..errors import SafeguardError
    from ..safety import finite_sets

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
    from ..interfaces import Reference

    # The non-recursive baseline models filters evaluated at their estimate: one whose ErrorModel has an offset or
    # a spread (a UKF) has no baseline row (null, with the reason), instead of no benchmark at all.
    from ..reach import plugin_error_model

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


def register(main: click.Group, bench: click.Group) -> None:
    from . import emit_json, scenario_option

    @main.command("reach")
    @scenario_option
    @click.option(
        "--params",
        "params_text",
        default=None,
        metavar="V1,V2,...",
        help="Trajectory parameters of the candidate, comma-separated, in the order of the dynamics' "
        "param_names (default: the scenario's [simulation] reference_params).",
    )
    @click.option(
        "--linearization",
        type=click.Choice(["gaussian", "zonotope", "off"]),
        default=None,
        help="Override the scenario's linearization-error model.",
    )
    @click.option("--json", "as_json", is_flag=True, help="Print the per-step position sets as JSON.")
    def reach_cmd(scenario_path, params_text, linearization, as_json):
        """Position sets of one candidate (segment + braking tail) from the scenario's start."""
        stack = _stack(scenario_path)
        if params_text is None:
            params = check_candidate(
                stack, stack.scenario.simulation["reference_params"], "[simulation] reference_params"
            )
        else:
            params = parse_params(stack, params_text)
        data = reach_json(stack, params, linearization or stack.scenario.linearization)
        if as_json:
            emit_json(data)
            return
        for line in reach_text(data):
            click.echo(line)

    @main.command("validate")
    @scenario_option
    @click.option("--rollouts", type=click.IntRange(min=10), default=2000, show_default=True)
    @click.option(
        "--bias", "bias_model", type=click.Choice(list(BIAS_MODELS) + ["all"]), default="all", show_default=True
    )
    @click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
    @click.option(
        "--alpha",
        type=click.FloatRange(1e-9, 0.5),
        default=1e-3,
        show_default=True,
        callback=lambda ctx, param, v: v if v == v else _nan_option("--alpha"),  # NaN passes FloatRange
        help="False-alarm rate of each validation (Bonferroni over steps).",
    )
    @click.option("--set-type", default=None, help="Override the scenario's set type (e.g. gaussian).")
    @click.option(
        "--linearization",
        type=click.Choice(["gaussian", "zonotope", "off"]),
        default=None,
        help="Override the scenario's linearization-error model.",
    )
    @click.option("--sweep", is_flag=True, help="All 27 (Q, R, b) factor scenarios of the paper.")
    @click.option("--json", "as_json", is_flag=True)
    def validate_cmd(scenario_path, rollouts, bias_model, seed, alpha, set_type, linearization, sweep, as_json):
        """Monte Carlo coverage of the m-level state and position sets; exits 1 when significantly below p."""
        from ..checks import check_rollouts
        from ..registry import Session
        from ..scenario import load_scenario

        base = load_scenario(scenario_path)
        if set_type is not None:
            base = base.with_component("set_type", set_type)
        models = list(BIAS_MODELS) if bias_model == "all" else [bias_model]
        factors = list(itertools.product(FACTORS, repeat=3)) if sweep else [(1, 1, 1)]
        session = Session()
        # every scenario is built (and so validated) before the first Monte Carlo run
        stacks = [
            (q, r, b, (base.scaled_uncertainty(q, r, b, session) if sweep else base).build(session, ANALYSIS_KINDS))
            for (q, r, b) in factors
        ]
        dyn, sensor = stacks[0][3].dynamics, stacks[0][3].sensor
        check_rollouts("--rollouts", rollouts, int(dyn.segment_steps) + int(dyn.fail_safe_steps), dyn, sensor)
        for _, _, _, st in stacks:
            check_candidate(st, st.scenario.simulation["reference_params"], "[simulation] reference_params")
        results = []
        for q, r, b, stack in stacks:
            sc = stack.scenario
            for model in models:
                res = validate_scenario(stack, rollouts, model, seed, alpha, linearization or sc.linearization)
                res.update({"q": q, "r": r, "b": b})
                results.append(res)
                if not as_json:
                    mark = "ok  " if res["passed"] else "FAIL"
                    click.echo(
                        f"{mark} q={q} r={r} b={b} bias={model:<8} min_coverage={res['min_coverage']:.4f} "
                        f"nominal={res['nominal']:.4f} lower_bound={res['lower_bound']:.4f}"
                    )
        passed = all(r["passed"] for r in results)
        summary = {
            "passed": passed,
            "min_coverage": min(r["min_coverage"] for r in results),
            "nominal": results[0]["nominal"],
            "lower_bound": min(r["lower_bound"] for r in results),
            "rollouts": rollouts,
            "alpha": alpha,
            "set_type": base.plugin("set_type"),
            "runs": results if (sweep or len(models) > 1) else None,
        }
        if len(results) == 1:
            summary.update(results[0])
        if as_json:
            emit_json(summary)
        else:
            click.echo(
                f"{'passed' if passed else 'FAILED'}: {sum(r['passed'] for r in results)}/{len(results)} validations"
            )
        if not passed:
            raise click.exceptions.Exit(1)

    @bench.command("reach")
    @scenario_option
    @click.option("--repeats", type=click.IntRange(min=1), default=7, show_default=True)
    @click.option("--batch", type=click.IntRange(min=1, max=MAX_BENCH_BATCH), default=1000, show_default=True)
    @click.option("--json", "as_json", is_flag=True)
    def bench_reach_cmd(scenario_path, repeats, batch, as_json):
        """Reach timing: single candidate, batched, and the paper's Table I (recursive vs non-recursive)."""
        data = bench_reach(repeats, batch, scenario=scenario_path)
        if as_json:
            emit_json(data)
        else:
            click.echo(
                f"single: {data['single_ms']:.3f} ms; batched: {data['batched_us_per_candidate']:.2f} us/candidate"
            )
            for row in data["table1"]:
                non = "n/a" if row["nonrecursive_ms"] is None else f"{row['nonrecursive_ms']:9.2f} ms"
                click.echo(f"segment {row['segment']:>2}: recursive {row['recursive_ms']:8.3f} ms, non-recursive {non}")
            if "nonrecursive_skipped" in data:
                click.echo(f"non-recursive baseline skipped: {data['nonrecursive_skipped']}")
