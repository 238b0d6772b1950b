"""CLI: ``safeguard run`` — the main demo: the planner alone vs safeguarded on one world, with rollouts (the work:
``experiments.run``)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from ..contract.errors import InputError
from ..experiments.run import RUN_OUTPUTS, run_and_write
from ..output.atomic import check_output_dir, make_output_dir, remove_created
from ..scenarios.scenario import BIAS_MODELS
from . import moved_names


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
        from ..contract.checks import check_rollouts
        from ..contract.registry import Session
        from ..experiments.campaign import MAX_ROLLOUTS, budget_candidates, output_lock
        from ..planning.safeguard import Safeguard, SafeguardConfig
        from ..scenarios.files import load_scenario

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
                summary = run_and_write(stack, scenario, seed, n, bias, candidates, config, out_dir, t0)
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


#: Names this module held before the CLI became a thin face (issue #25), and where they live now: still importable
#: from here for a release, with a ``DeprecationWarning``.
__getattr__ = moved_names(
    __name__,
    {
        "run_figure": "experiments.run",
        "run_png": "experiments.run",
        "plan_json": "experiments.run",
        "write_run_outputs": "experiments.run",
        "RUN_PNG": "experiments.run",
    },
)
