"""CLI: ``safeguard reach``, ``safeguard validate`` and ``safeguard bench reach`` (the work: ``experiments``)."""

from __future__ import annotations

from typing import Any

import click
import numpy as np

from ..contract.errors import InputError
from ..contract.references import check_candidate, expected_params
from ..experiments.reach_report import analysis_stack, reach_json, reach_text
from ..experiments.table1 import bench_reach
from ..experiments.validation import iter_validations, validation_stacks, validation_summary
from ..scenarios.scenario import BIAS_MODELS
from . import moved_names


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


def tightness_line(t: dict[str, Any]) -> str:
    """The text line of one validation's tightness (``validate_scenario``'s ``"tightness"``): per family the worst
    step's scale and the mean over the steps."""
    st, pos = t["state"], t["position"]
    return (
        f"     tightness: state {st['tightness_scale']:.4g} (mean {st['mean_scale']:.4g}) "
        f"position {pos['tightness_scale']:.4g} (mean {pos['mean_scale']:.4g}); "
        f"Monte Carlo, {t['rank']} of {t['rollouts']} rollouts"
    )


def _nan_option(name: str) -> float:
    raise click.BadParameter("expected a number, got nan", param_hint=f"'{name}'")


#: Largest ``bench reach --batch`` (memory of the batched analysis grows with it).
MAX_BENCH_BATCH = 20_000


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
        stack = analysis_stack(scenario_path)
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
    @click.option(
        "--continuous",
        is_flag=True,
        help="Sub-stepped rollouts ([simulation] substeps): test the time-interval sets at every sub-step too.",
    )
    @click.option("--json", "as_json", is_flag=True)
    def validate_cmd(
        scenario_path, rollouts, bias_model, seed, alpha, set_type, linearization, sweep, continuous, as_json
    ):
        """Monte Carlo coverage of the m-level state and position sets; exits 1 when significantly below p."""
        from ..contract.checks import check_rollouts
        from ..scenarios.files import load_scenario

        base = load_scenario(scenario_path)
        if set_type is not None:
            base = base.with_component("set_type", set_type)
        models = list(BIAS_MODELS) if bias_model == "all" else [bias_model]
        stacks = validation_stacks(base, sweep)  # every scenario built (and so validated) before any Monte Carlo
        dyn, sensor = stacks[0][3].dynamics, stacks[0][3].sensor
        check_rollouts("--rollouts", rollouts, int(dyn.segment_steps) + int(dyn.fail_safe_steps), dyn, sensor)
        for _, _, _, st in stacks:
            check_candidate(st, st.scenario.simulation["reference_params"], "[simulation] reference_params")
        results = []
        for res in iter_validations(stacks, models, rollouts, seed, alpha, linearization, continuous):
            results.append(res)
            if not as_json:
                mark = "ok  " if res["passed"] else "FAIL"
                click.echo(
                    f"{mark} q={res['q']} r={res['r']} b={res['b']} bias={res['bias_model']:<8} "
                    f"min_coverage={res['min_coverage']:.4f} "
                    f"nominal={res['nominal']:.4f} lower_bound={res['lower_bound']:.4f}"
                )
                click.echo(tightness_line(res["tightness"]))
                if "intervals" in res:
                    iv = res["intervals"]
                    click.echo(
                        f"     intervals: violations={iv['violations']} min_coverage={iv['min_coverage']:.4f} "
                        f"nominal={iv['nominal']:.4f} lower_bound={iv['lower_bound']:.4f} "
                        f"({iv['substeps']} substeps, max chord deviation {iv['max_chord_deviation']:.3g} m)"
                    )
        passed = all(r["passed"] for r in results)
        summary = validation_summary(results, rollouts, alpha, base.plugin("set_type"), sweep or len(models) > 1)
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


#: Names this module held before the CLI became a thin face (issue #25), and where they live now: still importable
#: from here for a release, with a ``DeprecationWarning``.
__getattr__ = moved_names(
    __name__,
    {
        "Table1Row": "experiments.table1",
        "CHEAP_REPEAT_FACTOR": "experiments.table1",
        "FACTORS": "experiments.validation",
    },
)
