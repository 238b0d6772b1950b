"""CLI: ``safeguard simulate`` (Monte Carlo along the scenario's fixed reference) and ``safeguard bench simulate``
(the work: ``experiments.rollouts``)."""

from __future__ import annotations

from pathlib import Path

import click

from ..contract.errors import InputError
from ..experiments.rollouts import OUT_FILES, bench_simulate, fixed_reference, simulate_rollouts, write_simulate_outputs
from ..simulation.simulate import BIAS_MODELS


def _check_bias(bias: str | None, default: str) -> str:
    """``--bias``: the named bias model, or ``default`` without one (one line naming the choices otherwise)."""
    model = default if bias is None else bias
    if model not in BIAS_MODELS:
        raise InputError(f"--bias: expected one of {', '.join(BIAS_MODELS)}, got {model!r}")
    return model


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
        from ..contract.checks import check_rollouts
        from ..output.atomic import check_output_dir

        check_output_dir(out, OUT_FILES)
        out_dir = Path(out)
        scenario, stack, reference, P0 = fixed_reference(scenario_path)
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
        result, summary = simulate_rollouts(scenario, stack, reference, P0, n, model, seed)
        write_simulate_outputs(out_dir, scenario, stack, result, summary)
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
    def bench_simulate_cmd(scenario_path: str | None, rollouts: int, repeats: int, bias: str, as_json: bool) -> None:
        """Batched closed-loop Monte Carlo throughput (EKF + LQR + nonlinear step + noise + collision flag)."""
        from ..contract.checks import check_rollouts

        model = _check_bias(bias, "constant")
        scenario, stack, reference, P0 = fixed_reference(scenario_path)
        check_rollouts("--rollouts", rollouts, reference.n_steps, stack.dynamics, stack.sensor)
        data = bench_simulate(scenario, stack, reference, P0, rollouts, repeats, model)
        if as_json:
            emit_json(data)
        else:
            med = data["median_s"]
            click.echo(
                f"simulate: {data['rollout_steps_per_s']:,.0f} rollout-steps/s "
                f"({rollouts} rollouts x {reference.n_steps} steps, median of {repeats}: {med * 1e3:.1f} ms)"
            )
