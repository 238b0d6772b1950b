"""Monte Carlo along the scenario's fixed reference (``safeguard simulate``, ``safeguard bench simulate``): the
rollouts, their summary, their picture and the simulator's throughput."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..contract.errors import PluginError
from ..simulation.simulate import Rollouts, simulate

STACK_KINDS = ("dynamics", "sensor", "estimator", "controller")
OUT_FILES = ("simulate.json", "simulate.png")


def fixed_reference(scenario: Any) -> tuple[Any, Any, Any, np.ndarray]:
    """Load and build the scenario; the fixed reference from the world start with ``reference_params``."""
    from ..contract.references import check_candidate, make_references
    from ..contract.registry import Session
    from ..scenarios.files import load_scenario

    scenario = load_scenario(scenario)
    stack = scenario.build(Session(), kinds=STACK_KINDS)  # also checks the start against the dynamics
    params = check_candidate(stack, scenario.simulation["reference_params"], "[simulation] reference_params")
    dyn = stack.dynamics
    start = np.asarray(scenario.world.start, dtype=float)
    reference = make_references(dyn, start, params)
    P0 = getattr(stack.estimator, "P0", None)
    if P0 is None:
        raise PluginError(f"estimator {scenario.plugin('estimator')!r} has no attribute P0 (initial covariance)")
    return scenario, stack, reference, np.asarray(P0, dtype=float)


def simulate_rollouts(
    scenario: Any, stack: Any, reference: Any, P0: np.ndarray, n: int, model: str, seed: int
) -> tuple[Rollouts, dict[str, Any]]:
    """``n`` rollouts tracking ``reference`` (bias model ``model``, numpy Generator seeded with ``seed``) and the
    summary ``simulate.json`` holds."""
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
        substeps=int(scenario.simulation["substeps"]),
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
        "substeps": result.substeps,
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
    return result, summary


def write_simulate_outputs(out_dir: Path, scenario: Any, stack: Any, result: Rollouts, summary: dict[str, Any]) -> None:
    """simulate.json (``summary``) and simulate.png (:func:`plot_rollouts`) into ``out_dir``: both complete, or
    neither replaced."""
    from ..contract.references import position_names
    from ..output.atomic import Outputs, make_output_dir, remove_created

    text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
    dyn = stack.dynamics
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


def plot_rollouts(
    path: Any, scenario: Any, result: Rollouts, dims: tuple[int, ...], max_lines: int = 200, names: Any = None
) -> None:
    """Write a PNG (to a path or a binary file) of the world (bounds, obstacles, goal), the reference and up
    to ``max_lines`` rollouts. ``dims``: the dynamics' position dimensions (two: one top view; three: a 3-D
    view, the top and the side view); ``names``: their names (default x, y, z)."""
    from ..output.plotting import draw_reference, draw_rollouts, draw_world, new_figure, new_grid, position_views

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


def bench_simulate(
    scenario: Any, stack: Any, reference: Any, P0: np.ndarray, rollouts: int, repeats: int, model: str
) -> dict[str, Any]:
    """Batched closed-loop Monte Carlo throughput: the median of ``repeats`` batches of ``rollouts`` rollouts along
    ``reference`` after a warm-up, wall-clock and CPU time, as a dict."""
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
    return {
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
