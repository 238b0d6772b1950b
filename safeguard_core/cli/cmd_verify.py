"""CLI: ``safeguard verify PLAN.json`` — re-check a plan certificate independently
(:mod:`safeguard_core.planning.verify`)."""

from __future__ import annotations

from typing import Any

import click


def register(main: click.Group, bench: click.Group) -> None:
    from . import emit_json, scenario_option

    @main.command("verify")
    @click.argument("plan_file", metavar="PLAN.json")
    @scenario_option
    @click.option(
        "--plan",
        "plan_name",
        default="safeguarded",
        show_default=True,
        help="Which plan of the file to check (the planner alone has no certificate).",
    )
    @click.option(
        "--world",
        "world",
        type=click.Choice(["scenario", "file"]),
        default="scenario",
        show_default=True,
        help="Check the plan in the scenario's [world] (it must be the file's), or in the world the file carries.",
    )
    @click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
    def verify_cmd(plan_file: str, scenario_path: Any, plan_name: str, world: str, as_json: bool) -> int:
        """Re-check PLAN.json (as `safeguard run` writes it) against the named scenario, like a proof checker: rebuild
        the analysis from P0 along the executed reference with the file's gains and check the fingerprint, the
        dynamics, the fail-safe end at rest, the sets, the obstacles, the levels and the risk bound; the world, the
        level m, the linearization, P0 and dt must be the scenario's. One line per failed claim; exit 0 only if every
        claim holds, 1 if one fails, 2 for a file that is not a plan.json."""
        from ..contract.registry import Session
        from ..planning.verify import read_plan_file, verify_plan
        from ..scenarios.files import load_scenario

        plan = read_plan_file(plan_file, plan_name)  # bad input (exit 2) before any work
        stack = load_scenario(scenario_path).build(Session())
        fails = verify_plan(stack, plan, world)
        steps = plan.u.shape[0] if plan.u.ndim == 2 else 0
        if as_json:
            emit_json({"file": plan_file, "plan": plan_name, "steps": steps, "verified": not fails, "failed": fails})
        else:
            for line in fails:
                click.echo(f"FAILED {line}")
            if not fails:
                click.echo(
                    f"verified: {plan_file} ({plan_name}, {steps} steps"
                    + (", in the file's own world" if world == "file" else "")
                    + "): every claim holds "
                    f"(sets claim: {plan.cert.get('claim')}; fingerprint {plan.cert.get('fingerprint')})"
                )
        return 1 if fails else 0
