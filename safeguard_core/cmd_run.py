"""CLI: ``safeguard run`` — the main demo: the planner alone vs safeguarded on one world, with rollouts."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import click
import numpy as np

from .errors import InputError
from .scenario import BIAS_MODELS


def plan_json(result: Any, stack: Any) -> dict[str, Any]:
    """Both planned references (x̃, ũ per step, dt) with start, obstacles and goal: replayable anywhere."""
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
            "outcome": plan.outcome, "dt": ref.dt, "tail_start": ref.segment_end,
            "x_ref": ref.x.round(10).tolist(), "u_ref": ref.u.round(10).tolist(),
            "segments": [s.__dict__ for s in plan.segments],
        }
    return {
        "state": ["x", "y", "theta", "v"] if stack.dynamics.n_x == 4 else list(range(stack.dynamics.n_x)),
        "start": np.asarray(world.start).tolist(),
        "obstacles": [obstacle(o) for o in world.obstacles],
        "goal": {"center": world.goal.center.tolist(), "half_sizes": world.goal.half_sizes.tolist()},
        "footprint": world.footprint,
        "plans": plans,
    }


def plot_run(path: Path, result: Any, stack: Any) -> None:
    """Fig. 3/4-style picture: both plans with their m-level position sets and rollouts."""
    from .plotting import draw_reference, draw_rollouts, draw_sets, draw_world, new_figure
    from .reach import reach

    sc = stack.scenario
    fig, axes = new_figure(2)
    P0 = np.asarray(stack.estimator.P0, dtype=float)
    for ax, name in zip(axes, ("direct", "safeguarded")):
        plan, sim, met = result.plans[name], result.rollouts[name], result.metrics[name]
        draw_world(ax, result.world)
        res = reach(plan.reference, stack.dynamics, stack.sensor, stack.estimator, stack.controller,
                    stack.set_type, sc.m, P0=P0, linearization=sc.linearization)
        draw_sets(ax, res.position, sc.m)
        draw_rollouts(ax, sim, tuple(stack.dynamics.position_dims[:2]), max_lines=100)
        draw_reference(ax, plan.reference, tuple(stack.dynamics.position_dims[:2]))
        title = "planner alone" if name == "direct" else "safeguarded"
        ax.set_title(f"{title}: {plan.outcome}, safe {met['safe_fraction']:.0%}, goal {met['goal_fraction']:.0%}")
    fig.suptitle(f"{sc.name}: m = {sc.m:g} position sets (orange), rollouts (blue; red = collided)")
    fig.savefig(str(path))


def register(main: click.Group, bench: click.Group) -> None:
    from .cli import emit_json, scenario_option

    @main.command("run")
    @scenario_option
    @click.option("--seed", type=click.IntRange(min=0), default=None, help="Seed (default: [scenario] seed).")
    @click.option("--rollouts", type=click.IntRange(min=1), default=None,
                  help="Rollouts per plan (default: [simulation] rollouts).")
    @click.option("--bias", "bias_model", type=click.Choice(list(BIAS_MODELS)), default=None,
                  help="Bias model of the rollouts (default: [simulation] bias_model).")
    @click.option("--candidates", type=click.IntRange(min=0), default=200, show_default=True,
                  help="Sampled candidates per segment when the mode is unsafe (reproducible budget).")
    @click.option("--out", type=click.Path(file_okay=False), required=True, help="Output directory.")
    @click.option("--json", "as_json", is_flag=True, help="Also print summary.json.")
    def run_cmd(scenario_path, seed, rollouts, bias_model, candidates, out, as_json):
        """The main job: plan with the planner alone and safeguarded, simulate rollouts of both, write
        summary.json, plan.json and run.png to OUT."""
        from .experiments.episode import run_episode
        from .registry import Session
        from .safeguard import SafeguardConfig
        from .scenario import load_scenario

        t0 = time.perf_counter()
        scenario = load_scenario(scenario_path)
        stack = scenario.build(Session())
        seed = scenario.seed if seed is None else seed
        n = scenario.simulation["rollouts"] if rollouts is None else rollouts
        bias = bias_model or scenario.simulation["bias_model"]
        out_dir = Path(out)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--out: expected a writable directory, got {out!r} ({exc.strerror})") from None
        rng = np.random.default_rng(seed)
        result = run_episode(stack, scenario.world, rng, n, bias_model=bias,
                             config=SafeguardConfig(max_candidates=candidates))
        summary = {
            "scenario": scenario.name, "seed": seed, "rollouts": n, "bias_model": bias, "m": scenario.m,
            "linearization": scenario.linearization, "candidates_budget": candidates,
            "direct": result.metrics["direct"], "safeguarded": result.metrics["safeguarded"],
            "elapsed_s": time.perf_counter() - t0,
            "files": ["summary.json", "plan.json", "run.png"],
        }
        (out_dir / "plan.json").write_text(json.dumps(plan_json(result, stack), indent=1))
        plot_run(out_dir / "run.png", result, stack)
        summary["elapsed_s"] = time.perf_counter() - t0
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
        if as_json:
            emit_json(summary)
        else:
            for name in ("direct", "safeguarded"):
                m = result.metrics[name]
                click.echo(f"{name:>11}: {m['outcome']:<12} safe {m['safe_fraction']:6.1%}  goal {m['goal_fraction']:6.1%}"
                           f"  segments {m['segments']:>2}  candidates/segment {m['candidates_per_segment']:7.1f}"
                           f"  planning {1e3 * m['planning_time_per_segment_s']:7.1f} ms/segment")
            click.echo(f"wrote {out_dir}/summary.json, plan.json, run.png ({summary['elapsed_s']:.1f} s)")
