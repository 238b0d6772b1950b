"""CLI: ``safeguard run`` — the main demo: the planner alone vs safeguarded on one world, with rollouts."""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any

import click
import numpy as np

from ..atomic import (
    Outputs,
    check_output_dir,
    make_output_dir,
    remove_created,
    write_atomic,
)
from ..errors import InputError
from ..plain import to_plain
from ..scenario import BIAS_MODELS

RUN_PNG = "run.png"
RUN_OUTPUTS = ("summary.json", "plan.json", RUN_PNG)


def plan_json(result: Any, stack: Any) -> dict[str, Any]:
    """Both planned references (x̃, ũ per step, dt) with start, obstacles and goal: replayable anywhere."""
    from .cmd_reach import state_names

    world = result.world

    def obstacle(o: Any) -> dict[str, Any]:
        o = o.at(0)
        if hasattr(o, "half_sizes"):
            return {"type": "box", "center": o.center.tolist(), "half_sizes": o.half_sizes.tolist()}
        if hasattr(o, "radius"):
            return {"type": "disk", "center": o.center.tolist(), "radius": o.radius}
        return {"type": "polygon", "vertices": o.vertices.tolist()}

    plans = {}
    for name, plan in result.plans.items():
        ref = plan.reference
        plans[name] = {
            "outcome": plan.outcome,
            "dt": ref.dt,
            "tail_start": ref.segment_end,
            "x_ref": ref.x.round(10).tolist(),
            "u_ref": ref.u.round(10).tolist(),
            "segments": [s.__dict__ for s in plan.segments],
        }
    return {
        "state": state_names(stack.dynamics),
        "start": np.asarray(world.start).tolist(),
        "obstacles": [obstacle(o) for o in world.obstacles],
        "goal": {"center": world.goal.center.tolist(), "half_sizes": world.goal.half_sizes.tolist()},
        "footprint": world.footprint,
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

    Two position coordinates: one top view per plan (left: planner alone, right: safeguarded). Three: one row
    per plan with a 3-D view, the top view (first–second coordinate) and the side view (first–third).
    A plan that failed safe at its first segment has a reference of one state and no input: its panels show
    the world, the start and the rollouts (which stay at the start), and no reachable sets.
    """
    from ..plotting import (
        draw_reference,
        draw_rollouts,
        draw_sets,
        draw_world,
        level_colorbar,
        new_figure,
        new_grid,
        position_views,
    )
    from ..reach import reach_with_stack
    from .cmd_reach import position_names

    sc, dyn = stack.scenario, stack.dynamics
    pos = tuple(int(i) for i in dyn.position_dims)
    names = position_names(dyn)
    views = position_views(len(pos))
    if len(views) == 1:
        fig, axes = new_figure(2, fig=fig)
        rows = [[ax] for ax in axes]
    else:
        fig, rows = new_grid(2, views, fig=fig)
    for row, name in zip(rows, ("direct", "safeguarded")):
        plan, sim, met = result.plans[name], result.rollouts[name], result.metrics[name]
        levels = result.risks[name].levels
        res = None
        if plan.reference.n_steps:
            res = reach_with_stack(stack, plan.reference)
        title = "planner alone" if name == "direct" else "safeguarded"
        for ax, view in zip(row, views):
            sdims = tuple(pos[i] for i in view)  # state coordinates of this view
            draw_world(ax, result.world, view, names)
            if res is None:  # fail-safe at segment 0: nothing to reach; mark the start instead
                start = np.asarray(result.world.start, dtype=float)
                ax.plot(*(start[i] for i in sdims), "k^", ms=6, label="start")
            else:
                draw_sets(ax, res.position, sc.m, view, levels=levels)
            draw_rollouts(ax, sim, sdims, max_lines=100)
            draw_reference(ax, plan.reference, sdims)
            head = (
                f"{title}: {plan.outcome}, safe {met['safe_fraction']:.0%}, goal {met['goal_fraction']:.0%},"
                f" P(collision) ≤ {met['risk_bound']:.2g}"
            )
            ax.set_title(head if view == views[0] else ("top" if view == (0, 1) else "side"), fontsize="medium")
        level_colorbar(fig, row[-1])
    fig.suptitle(
        f"{sc.name}: m = {sc.m:g} position sets coloured by the level m* at which each is certified clear, "
        "rollouts (blue; red = collided)"
    )
    return fig


def plot_run(path: Path, result: Any, stack: Any) -> None:
    """``run_png`` written to ``path`` (complete or not at all)."""
    write_atomic(path, run_png(result, stack))


def _json(data: Any) -> str:
    return json.dumps(to_plain(data), indent=2, allow_nan=False)


def write_run_outputs(out_dir: Path, result: Any, stack: Any, summary: dict[str, Any], t0: float) -> dict[str, Any]:
    """summary.json and plan.json first (together), then run.png; returns the final summary.

    The picture is drawn last so that a plotting failure cannot cost the results: it is recorded in
    summary.json (``plot_error``; ``files`` lists what was written) instead. An ``OSError`` is one
    ``InputError`` line; every file is complete or left as it was.
    """
    summary = dict(summary, files=["summary.json", "plan.json"])
    created = make_output_dir(out_dir)
    try:
        with Outputs(out_dir) as outputs:
            outputs.add("plan.json", json.dumps(to_plain(plan_json(result, stack)), indent=1, allow_nan=False))
            summary["elapsed_s"] = time.perf_counter() - t0
            outputs.add("summary.json", _json(summary))
            outputs.commit()
    except BaseException:
        remove_created(created)
        raise
    stale = out_dir / RUN_PNG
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


def register(main: click.Group, bench: click.Group) -> None:
    from . import candidates_option, emit_json, scenario_option

    @main.command("run")
    @scenario_option
    @click.option("--seed", type=click.IntRange(min=0), default=None, help="Seed (default: [scenario] seed).")
    @click.option(
        "--rollouts",
        type=click.IntRange(min=1),
        default=None,
        help="Rollouts per plan (default: [simulation] rollouts).",
    )
    @click.option(
        "--bias",
        "bias_model",
        type=click.Choice(list(BIAS_MODELS)),
        default=None,
        help="Bias model of the rollouts (default: [simulation] bias_model).",
    )
    @candidates_option
    @click.option("--out", type=click.Path(file_okay=False), required=True, help="Output directory.")
    @click.option("--json", "as_json", is_flag=True, help="Also print summary.json.")
    def run_cmd(scenario_path, seed, rollouts, bias_model, candidates, out, as_json):
        """The main job: plan with the planner alone and safeguarded, simulate rollouts of both, write
        summary.json and plan.json, then run.png, to OUT (if the picture cannot be drawn, summary.json
        records why in plot_error)."""
        from ..experiments.campaign import MAX_ROLLOUTS, budget_candidates
        from ..experiments.episode import run_episode
        from ..registry import Session
        from ..safeguard import SafeguardConfig
        from ..scenario import load_scenario

        t0 = time.perf_counter()
        scenario = load_scenario(scenario_path)
        stack = scenario.build(Session())
        seed = scenario.seed if seed is None else seed
        n = scenario.simulation["rollouts"] if rollouts is None else rollouts
        if n > MAX_ROLLOUTS:  # the rollout batch is held in memory (≈ 40 kB per rollout, see campaign.py)
            where = "--rollouts" if rollouts is not None else f"{scenario.source}: [simulation] rollouts"
            raise InputError(
                f"{where}: expected an integer in [1, {MAX_ROLLOUTS}] (each rollout batch is held in memory), got {n}"
            )
        candidates = budget_candidates(scenario, candidates)  # None: [safeguard] max_candidates
        bias = bias_model or scenario.simulation["bias_model"]
        out_dir = Path(out)
        check_output_dir(out, RUN_OUTPUTS)  # before any work: nothing is created for a bad --out
        rng = np.random.default_rng(seed)
        result = run_episode(
            stack,
            scenario.world,
            rng,
            n,
            bias_model=bias,
            config=SafeguardConfig.from_scenario(scenario, max_candidates=candidates),
        )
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
        summary = write_run_outputs(out_dir, result, stack, summary, t0)
        if as_json:
            emit_json(summary)
        else:
            for name in ("direct", "safeguarded"):
                m = result.metrics[name]
                click.echo(
                    f"{name:>11}: {m['outcome']:<12} safe {m['safe_fraction']:6.1%}  "
                    f"goal {m['goal_fraction']:6.1%}"
                    f"  segments {m['segments']:>2}  candidates/segment {m['candidates_per_segment']:7.1f}"
                    f"  planning {1e3 * m['planning_time_per_segment_s']:7.1f} ms/segment"
                )
                for fault in m["faults"]:  # why a plan ended in the fail-safe (or the planner alone stopped)
                    click.echo(f"{'':>11}  fault: {fault}")
            click.echo(f"wrote {out_dir}/{', '.join(summary['files'])} ({summary['elapsed_s']:.1f} s)")
        if "plot_error" in summary:
            click.echo(f"warning: {summary['plot_error']}", err=True)
