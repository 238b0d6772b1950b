"""``safeguard simulate`` (Monte Carlo along the scenario's fixed reference) and ``safeguard bench simulate``."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import click
import numpy as np

from ..errors import InputError, PluginError
from ..simulate import BIAS_MODELS, Rollouts, simulate

STACK_KINDS = ("dynamics", "sensor", "estimator", "controller")
OUT_FILES = ("simulate.json", "simulate.png")


def _setup(scenario_path: str | None) -> tuple[Any, Any, Any, np.ndarray]:
    """Load and build the scenario; the fixed reference from the world start with ``reference_params``."""
    from ..references import make_references
    from ..registry import Session
    from ..scenario import load_scenario
    from ..references import check_candidate

    scenario = load_scenario(scenario_path)
    stack = scenario.build(Session(), kinds=STACK_KINDS)  # also checks the start against the dynamics
    params = check_candidate(stack, scenario.simulation["reference_params"], "[simulation] reference_params")
    dyn = stack.dynamics
    start = np.asarray(scenario.world.start, dtype=float)
    reference = make_references(dyn, start, params)
    P0 = getattr(stack.estimator, "P0", None)
    if P0 is None:
        raise PluginError(f"estimator {scenario.plugin('estimator')!r} has no attribute P0 (initial covariance)")
    return scenario, stack, reference, np.asarray(P0, dtype=float)


def _check_bias(bias: str | None, default: str) -> str:
    model = default if bias is None else bias
    if model not in BIAS_MODELS:
        raise InputError(f"--bias: expected one of {', '.join(BIAS_MODELS)}, got {model!r}")
    return model


def plot_rollouts(
    path: Any, scenario: Any, result: Rollouts, dims: tuple[int, ...], max_lines: int = 200, names: Any = None
) -> None:
    """Write a PNG (to a path or a binary file) of the world (bounds, obstacles, goal), the reference and up
    to ``max_lines`` rollouts. ``dims``: the dynamics' position dimensions (two: one top view; three: a 3-D
    view, the top and the side view); ``names``: their names (default x, y, z)."""
    from ..plotting import (
        draw_reference,
        draw_rollouts,
        draw_world,
        new_figure,
        new_grid,
        position_views,
    )

    names = list(names) if names is not None else ["x", "y", "z"]
    views = position_views(len(dims))
    if len(views) == 1:
        fig, (ax,) = new_figure()
        axes = [ax]
    else:
        fig, (axes,) = new_grid(1, views)
    title = (
        f"{scenario.name}: {result.n_rollouts} rollouts, bias {result.bias_model}, "
        f"{int(result.collided.sum())} collided"
    )
    for ax, view in zip(axes, views):
        sdims = tuple(dims[i] for i in view)
        draw_world(ax, scenario.world, view, names)
        draw_rollouts(ax, result, sdims, max_lines)
        draw_reference(ax, result.reference, sdims)
        ax.set_title(title if view == views[0] else ("top" if view == (0, 1) else "side"))
    axes[0].legend(loc="upper right", fontsize=8)
    fig.savefig(path, format="png")


def register(main: click.Group, bench: click.Group) -> None:
    """Attach ``simulate`` and ``bench simulate``."""
    from . import emit_json, scenario_option

    @main.command("simulate")
    @scenario_option
    @click.option(
        "--rollouts",
        type=click.IntRange(min=1),
        default=None,
        help="Number of rollouts (default: [simulation] rollouts).",
    )
    @click.option(
        "--bias",
        "bias",
        type=str,
        default=None,
        help=f"Bias model: {' | '.join(BIAS_MODELS)} (default: [simulation] bias_model).",
    )
    @click.option(
        "--seed",
        type=click.IntRange(min=0),
        default=None,
        help="Seed of the numpy Generator (default: [scenario] seed).",
    )
    @click.option(
        "--out",
        "out",
        type=click.Path(file_okay=False),
        required=True,
        help="Directory for simulate.json and simulate.png.",
    )
    def simulate_cmd(
        scenario_path: str | None, rollouts: int | None, bias: str | None, seed: int | None, out: str
    ) -> None:
        """Monte Carlo rollouts tracking the scenario's fixed reference; writes a JSON summary and a plot."""
        from ..atomic import Outputs, check_output_dir, make_output_dir, remove_created
        from ..checks import check_rollouts

        check_output_dir(out, OUT_FILES)
        out_dir = Path(out)
        scenario, stack, reference, P0 = _setup(scenario_path)
        model = _check_bias(bias, scenario.simulation["bias_model"])
        n = scenario.simulation["rollouts"] if rollouts is None else rollouts
        n = check_rollouts(
            "--rollouts" if rollouts is not None else "[simulation] rollouts",
            n,
            reference.n_steps,
            stack.dynamics,
            stack.sensor,
        )
        seed = scenario.seed if seed is None else seed
        dyn = stack.dynamics
        result = simulate(
            reference,
            dyn,
            stack.sensor,
            stack.estimator,
            stack.controller,
            P0,
            np.random.default_rng(seed),
            n,
            model,
            scenario.world.obstacles,
            scenario.world.footprint,
        )
        dev = result.max_position_deviation(dyn)
        summary = {
            "scenario": scenario.name,
            "source": scenario.source,
            "rollouts": n,
            "collisions": int(result.collided.sum()),
            "collision_fraction": result.collision_fraction,
            "seed": seed,
            "bias_model": model,
            "footprint": scenario.world.footprint,
            "max_deviation": float(dev.max()),
            "mean_max_deviation": float(dev.mean()),
            "reference": {
                "params": scenario.simulation["reference_params"],
                "x0": reference.x[0].tolist(),
                "n_steps": reference.n_steps,
                "segment_end": reference.segment_end,
                "dt": reference.dt,
                "x_end": reference.x[-1].tolist(),
            },
            "png": "simulate.png",
        }
        text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
        from ..references import position_names

        pnames = position_names(dyn)
        created = make_output_dir(out_dir)
        try:
            with Outputs(out_dir) as outputs:  # both complete, or neither replaced
                outputs.add("simulate.json", text)
                outputs.add(
                    "simulate.png",
                    lambda fh: plot_rollouts(fh, scenario, result, tuple(dyn.position_dims), names=pnames),
                )
                outputs.commit()
        except BaseException:
            remove_created(created)
            raise
        click.echo(
            f"{n} rollouts ({model} bias, seed {seed}): {summary['collisions']} collided "
            f"({summary['collision_fraction']:.1%}), max deviation {summary['max_deviation']:.3f} m "
            f"-> {out_dir / 'simulate.json'}, {out_dir / 'simulate.png'}"
        )

    @bench.command("simulate")
    @scenario_option
    @click.option(
        "--rollouts", type=click.IntRange(min=1), default=10000, show_default=True, help="Rollouts per batch."
    )
    @click.option(
        "--repeats", type=click.IntRange(min=1), default=5, show_default=True, help="Timed repeats (median reported)."
    )
    @click.option("--bias", "bias", type=str, default="constant", show_default=True, help="Bias model.")
    @click.option("--json", "as_json", is_flag=True, help="Print JSON.")
    def bench_simulate(scenario_path: str | None, rollouts: int, repeats: int, bias: str, as_json: bool) -> None:
        """Batched closed-loop Monte Carlo throughput (EKF + LQR + nonlinear step + noise + collision flag)."""
        from ..checks import check_rollouts

        model = _check_bias(bias, "constant")
        scenario, stack, reference, P0 = _setup(scenario_path)
        check_rollouts("--rollouts", rollouts, reference.n_steps, stack.dynamics, stack.sensor)
        args = (reference, stack.dynamics, stack.sensor, stack.estimator, stack.controller, P0)
        simulate(*args, np.random.default_rng(0), min(rollouts, 1000), model, scenario.world.obstacles)  # warm-up
        times, cpu = [], []
        for rep in range(repeats):
            rng = np.random.default_rng(rep)
            t0, c0 = time.perf_counter(), time.process_time()
            simulate(*args, rng, rollouts, model, scenario.world.obstacles, scenario.world.footprint)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        med = float(np.median(times))
        steps = rollouts * reference.n_steps
        data = {
            "benchmark": "simulate",
            "rollout_steps_per_s": steps / med,
            "rollouts": rollouts,
            "steps_per_rollout": reference.n_steps,
            "repeats": repeats,
            "median_s": med,
            "times_s": times,
            # CPU time of this process: less sensitive to other load on the machine than wall-clock time.
            "rollout_steps_per_cpu_s": steps / float(np.median(cpu)),
            "bias_model": model,
            "includes": (
                "controller.gains + per step: LQR law, nonlinear step, motion/sensor noise, bias, EKF, collision flag"
            ),
            "target_rollout_steps_per_s": 2_000_000,
        }
        if as_json:
            emit_json(data)
        else:
            click.echo(
                f"simulate: {data['rollout_steps_per_s']:,.0f} rollout-steps/s "
                f"({rollouts} rollouts x {reference.n_steps} steps, median of {repeats}: {med * 1e3:.1f} ms)"
            )
