"""The demo (``safeguard run``): one episode of the planner alone and safeguarded, its files and its figure."""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..contract.plain import to_plain
from ..output.atomic import Outputs, make_output_dir, remove_created, write_atomic

RUN_PNG = "run.png"
RUN_OUTPUTS = ("summary.json", "plan.json", RUN_PNG)


def plan_json(result: Any, stack: Any) -> dict[str, Any]:
    """Both planned references (x̃, ũ per step at full precision, dt) with the gain schedule that runs (``K``), the
    world, and the safeguarded plan's certificate (:func:`safeguard_core.analysis.certificate.certificate_json`):
    replayable
    anywhere, and re-checkable by ``safeguard verify``."""
    from ..analysis.certificate import certificate_json, world_data
    from ..contract.references import state_names

    world = result.world
    wd = world_data(world)
    plans = {}
    for name, plan in result.plans.items():
        ref = plan.reference
        entry: dict[str, Any] = {
            "outcome": plan.outcome,
            "dt": ref.dt,
            "tail_start": ref.segment_end,
            "x_ref": ref.x.tolist(),
            "u_ref": ref.u.tolist(),
            "K": np.asarray(plan.gains).tolist(),
            "segments": [s.__dict__ for s in plan.segments],
        }
        if plan.certificate is not None:
            entry["certificate"] = certificate_json(plan.certificate)
        plans[name] = entry
    return {
        "state": state_names(stack.dynamics),
        "world": wd,
        "start": wd["start"],
        "obstacles": wd["obstacles"],
        "goal": wd["goal"],
        "footprint": wd["footprint"],
        "plans": plans,
    }


def run_png(result: Any, stack: Any) -> bytes:
    """:func:`run_figure` as PNG bytes (``run.png``)."""
    import io

    buf = io.BytesIO()
    run_figure(result, stack).savefig(buf, format="png")
    return buf.getvalue()


def run_figure(result: Any, stack: Any, fig: Any = None) -> Any:
    """Fig. 3/4-style picture of an episode (``run_episode``'s result): both plans with their m-level position
    sets and rollouts. Drawn into ``fig`` if given (a pyplot figure, say), else into a new Agg figure; returned.

    The safeguarded plan shows its certificate's sets, coloured by the level each step is certified clear at: the
    sets Algorithm 1 verified, not a second analysis; in continuous mode the time-interval sets it checked between
    the steps are outlined in grey (rebuilt exactly from the certificate's step sets and chord deviations). The
    planner alone was never verified: its sets come from an analysis of its plan with its own gain schedule (dashed
    outline); steps where that analysis diverged are marked
    as a fault (a red cross and a note), never drawn as a filled region.

    Two position coordinates: one top view per plan (left: planner alone, right: safeguarded). Three: one row
    per plan with a 3-D view, the top view (first–second coordinate) and the side view (first–third).
    A plan that failed safe at its first segment has a reference of one state and no input: its panels show
    the world, the start and the rollouts (which stay at the start).
    """
    from ..analysis.certificate import ScheduledGains
    from ..analysis.reach import reach_with_stack
    from ..contract.references import position_names
    from ..output.plotting import (
        diverged_steps,
        draw_reference,
        draw_rollouts,
        draw_sets,
        draw_world,
        level_colorbar,
        new_figure,
        new_grid,
        position_views,
    )

    sc, dyn = stack.scenario, stack.dynamics
    pos = tuple(int(i) for i in dyn.position_dims)
    names = position_names(dyn)
    views = position_views(len(pos))
    if len(views) == 1:
        fig, axes = new_figure(2, fig=fig)
        rows = [[ax] for ax in axes]
    else:
        fig, rows = new_grid(2, views, fig=fig)
    bounds = np.asarray(result.world.bounds, dtype=float)
    extent = 10.0 * float(np.max(bounds[:, 1] - bounds[:, 0]))
    for row, name in zip(rows, ("direct", "safeguarded")):
        plan, sim, met = result.plans[name], result.rollouts[name], result.metrics[name]
        cert = plan.certificate
        # (sets, their executed steps, levels) to draw
        layers: list[tuple[Any, np.ndarray, np.ndarray]] = []
        fault: str | None = None
        intervals = None
        if cert is not None:
            layers = [(sp.sets, sp.local, cert.levels[sp.offset + sp.local]) for sp in cert.spans]
            try:  # continuous mode: the interval sets it checked between the steps, outlined
                intervals = cert.interval_sets()
            except Exception:  # noqa: BLE001 - a picture, not a check: a set type that cannot rebuild them
                intervals = None
        elif plan.reference.n_steps:
            try:
                sets = reach_with_stack(stack, plan.reference, controller=ScheduledGains(plan.gains)).position
                steps = np.arange(plan.reference.n_steps + 1)
                bad = diverged_steps(sets, sc.m, extent)
                if bad.size:
                    fault = f"analysis diverged from step {int(bad[0])} (not drawn)"
                layers = [(sets, np.setdiff1d(steps, bad), result.risks[name].levels[np.setdiff1d(steps, bad)])]
            except Exception as exc:  # noqa: BLE001 - the baseline's picture: its analysis may fault
                fault = f"no sets: {type(exc).__name__}"
        title = "planner alone" if name == "direct" else "safeguarded"
        bound = met.get("risk_bound")
        claim = met.get("risk_claim", "approximation")
        risk_text = (
            "no risk bound (the sets claim nothing)"
            if bound is None
            else f"P(collision) ≤ {bound:.2g}" + ("" if claim == "sound" else " (approx.)")
        )
        for ax, view in zip(row, views):
            sdims = tuple(pos[i] for i in view)  # state coordinates of this view
            draw_world(ax, result.world, view, names)
            if not plan.reference.n_steps:  # fail-safe at segment 0: mark the start
                start = np.asarray(result.world.start, dtype=float)
                ax.plot(*(start[i] for i in sdims), "k^", ms=6, label="start")
            for sets, steps, levels in layers:
                if steps.size:
                    style = {} if cert is not None else {"linestyle": "--"}
                    draw_sets(ax, sets, sc.m, view, levels=levels, select=steps, **style)
            if intervals is not None:
                draw_sets(ax, intervals, sc.m, view, facecolor="none", edgecolor="0.25", alpha=0.5, lw=0.3)
            if fault is not None:
                x_bad = plan.reference.x[-1]
                ax.plot(*(x_bad[i] for i in sdims), "rx", ms=10, mew=2)
                ax.text(0.02, 0.02, fault, transform=ax.transAxes, color="red", fontsize="small")
            draw_rollouts(ax, sim, sdims, max_lines=100)
            draw_reference(ax, plan.reference, sdims)
            head = (
                f"{title}: {plan.outcome}, safe {met['safe_fraction']:.0%}, goal {met['goal_fraction']:.0%}, "
                + risk_text
            )
            ax.set_title(head if view == views[0] else ("top" if view == (0, 1) else "side"), fontsize="medium")
        level_colorbar(fig, row[-1])
    fig.suptitle(
        f"{sc.name}: m = {sc.m:g} position sets coloured by the level at which each is certified clear "
        "(safeguarded: the verified sets), rollouts (blue; red = collided)"
    )
    return fig


def _json(data: Any) -> str:
    """Strict JSON of ``data`` (numpy converted, no NaN), indented: the text of summary.json."""
    return json.dumps(to_plain(data), indent=2, allow_nan=False)


def write_run_outputs(out_dir: Path, result: Any, stack: Any, summary: dict[str, Any], t0: float) -> dict[str, Any]:
    """summary.json and plan.json first (together), then run.png; returns the final summary.

    The picture is drawn last so that a plotting failure cannot cost the results: it is recorded in
    summary.json (``plot_error``; ``files`` lists what was written) instead. An ``OSError`` is one
    ``InputError`` line; every file is complete or left as it was.
    """
    summary = dict(summary, files=["summary.json", "plan.json"])
    created = make_output_dir(out_dir)
    stale = out_dir / RUN_PNG
    try:
        with Outputs(out_dir) as outputs:
            outputs.add("plan.json", json.dumps(to_plain(plan_json(result, stack)), indent=1, allow_nan=False))
            summary["elapsed_s"] = time.perf_counter() - t0
            outputs.add("summary.json", _json(summary))
            outputs.commit()
    except BaseException:  # nothing new was written: the previous outputs, run.png included, stay as they were
        remove_created(created)
        raise
    # an earlier run's picture must not stay beside the new results, even if Ctrl-C comes while drawing
    with contextlib.suppress(FileNotFoundError):
        stale.unlink()
    try:
        png: bytes | None = run_png(result, stack)
    except Exception as exc:  # a drawing bug (a plugin's sets, matplotlib) must not lose the summary
        png = None
        summary["plot_error"] = f"{RUN_PNG} not drawn: {type(exc).__name__}: {exc}"
    if png is not None:
        write_atomic(stale, png)
        summary["files"].append(RUN_PNG)
    else:  # a picture of an earlier run would contradict the new summary
        with contextlib.suppress(FileNotFoundError):
            stale.unlink()
    summary["elapsed_s"] = time.perf_counter() - t0
    write_atomic(out_dir / "summary.json", _json(summary))
    return summary


def run_and_write(
    stack: Any, scenario: Any, seed: int, n: int, bias: str, candidates: Any, config: Any, out_dir: Path, t0: float
) -> dict[str, Any]:
    """The demo's work under the --out lock: both plans, their rollouts, then the files."""
    from .episode import run_episode

    rng = np.random.default_rng(seed)
    result = run_episode(stack, scenario.world, rng, n, bias_model=bias, config=config)
    summary = {
        "scenario": scenario.name,
        "seed": seed,
        "rollouts": n,
        "bias_model": bias,
        "m": scenario.m,
        "linearization": scenario.linearization,
        "candidates_budget": candidates,
        "sampler": scenario.safeguard["sampler"],
        "safeguard": scenario.safeguard,
        "direct": result.metrics["direct"],
        "safeguarded": result.metrics["safeguarded"],
        "elapsed_s": None,
        "files": [],  # filled in as the files are written
    }
    return write_run_outputs(out_dir, result, stack, summary, t0)
