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
    """Both planned references (x̃, ũ per step at full precision, dt) with the gain schedule that runs (``K``), the
    world, and the safeguarded plan's certificate (:func:`safeguard_core.certificate.certificate_json`): replayable
    anywhere, and re-checkable by ``safeguard verify``."""
    from ..certificate import certificate_json, world_data
    from ..references import state_names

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
    sets Algorithm 1 verified, not a second analysis. The planner alone was never verified: its sets come from an
    analysis of its plan with its own gain schedule (dashed outline); steps where that analysis diverged are marked
    as a fault (a red cross and a note), never drawn as a filled region.

    Two position coordinates: one top view per plan (left: planner alone, right: safeguarded). Three: one row
    per plan with a 3-D view, the top view (first–second coordinate) and the side view (first–third).
    A plan that failed safe at its first segment has a reference of one state and no input: its panels show
    the world, the start and the rollouts (which stay at the start).
    """
    from ..certificate import ScheduledGains
    from ..plotting import (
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
    from ..reach import reach_with_stack
    from ..references import position_names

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
        if cert is not None:
            layers = [(sp.sets, sp.local, cert.levels[sp.offset + sp.local]) for sp in cert.spans]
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


def _run_and_write(
    stack: Any, scenario: Any, seed: int, n: int, bias: str, candidates: Any, config: Any, out_dir: Path, t0: float
) -> dict[str, Any]:
    """The demo's work under the --out lock: both plans, their rollouts, then the files."""
    from ..experiments.episode import run_episode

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
        from ..experiments.campaign import MAX_ROLLOUTS, budget_candidates, output_lock
        from ..checks import check_rollouts
        from ..registry import Session
        from ..safeguard import Safeguard, SafeguardConfig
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
        dyn = stack.dynamics
        steps = scenario.max_segments * int(dyn.segment_steps) + int(dyn.fail_safe_steps)  # the longest episode
        check_rollouts("--rollouts" if rollouts is not None else "[simulation] rollouts", n, steps, dyn, stack.sensor)
        candidates = budget_candidates(scenario, candidates)  # None: [safeguard] max_candidates
        bias = bias_model or scenario.simulation["bias_model"]
        out_dir = Path(out)
        check_output_dir(out, RUN_OUTPUTS)  # before any work: nothing is created for a bad --out
        config = SafeguardConfig.from_scenario(scenario, max_candidates=candidates)
        Safeguard(stack, config)  # its own checks (max_risk's floor, P0) before any work
        created = make_output_dir(out_dir)
        try:
            with output_lock(out_dir, "run"):  # a campaign or another run into the same --out waits for none
                summary = _run_and_write(stack, scenario, seed, n, bias, candidates, config, out_dir, t0)
        except BaseException:
            remove_created(created)
            raise
        if as_json:
            emit_json(summary)
        else:
            for name in ("direct", "safeguarded"):
                m = summary[name]
                click.echo(
                    f"{name:>11}: {m['outcome']:<12} safe {m['safe_fraction']:6.1%}  "
                    f"goal {m['goal_fraction']:6.1%}"
                    f"  segments {m['segments']:>2}  candidates/segment {m['candidates_per_segment']:7.1f}"
                    f"  planning {1e3 * m['planning_time_per_segment_s']:7.1f} ms/segment"
                )
                for fault in m["faults"]:  # why a plan ended in the fail-safe (or the planner alone stopped)
                    click.echo(f"{'':>11}  fault: {fault}")
                for note in m.get("notes", ()):  # why nothing was verified, when a plugin can tell
                    click.echo(f"{'':>11}  note: {note}")
            click.echo(f"wrote {out_dir}/{', '.join(summary['files'])} ({summary['elapsed_s']:.1f} s)")
        if "plot_error" in summary:
            click.echo(f"warning: {summary['plot_error']}", err=True)
