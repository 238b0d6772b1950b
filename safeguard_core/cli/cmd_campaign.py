"""CLI: ``safeguard campaign`` — the paper's Fig. 4: all (Q, R, b̄) factor scenarios × random environments."""

from __future__ import annotations

import click


def register(main: click.Group, bench: click.Group) -> None:
    from . import candidates_option, emit_json, scenario_option

    @main.command(
        "campaign", short_help="The paper's Fig. 4 campaign: every (Q, R, b̄) scenario, both planners, rollouts."
    )
    @scenario_option
    @click.option(
        "--factors",
        default="1,2,3",
        show_default=True,
        help="Comma-separated factors in (0, 1000]; each of Q, R and b̄ is scaled by each (len**3 scenarios).",
    )
    @click.option(
        "--envs",
        type=click.IntRange(min=1),
        default=50,
        show_default=True,
        help="Random environments (the same ones for every scenario).",
    )
    @click.option(
        "--rollouts",
        type=click.IntRange(min=1),
        default=100,
        show_default=True,
        help="Rollouts per plan and environment.",
    )
    @click.option("--seed", type=click.IntRange(min=0), default=None, help="Seed (default: [scenario] seed).")
    @click.option(
        "--workers", type=click.IntRange(min=1), default=None, help="Parallel workers (default: the number of CPUs)."
    )
    @click.option(
        "--backend",
        type=click.Choice(["local", "ray"]),
        default="local",
        show_default=True,
        help="local: a process pool; ray: Ray tasks (needs safeguard-core[ray]).",
    )
    @candidates_option
    @click.option(
        "--out",
        type=click.Path(file_okay=False),
        required=True,
        help="Output directory (holds the resumable journal; rerun with it to resume).",
    )
    @click.option("--no-progress", is_flag=True, help="No progress bar on stderr.")
    @click.option("--json", "as_json", is_flag=True, help="Print campaign.json.")
    def campaign_cmd(
        scenario_path, factors, envs, rollouts, seed, workers, backend, candidates, out, no_progress, as_json
    ):
        """Fig. 4: for every (Q, R, b̄) factor scenario, plan with the planner alone and safeguarded in the
        same random environments and simulate rollouts; writes campaign.json, campaign.csv and fig4a.png
        to OUT. Interrupted campaigns resume from OUT/journal.jsonl; one campaign at a time per OUT."""
        from ..experiments.campaign import parse_factors, run_campaign

        data = run_campaign(
            scenario_path,
            parse_factors(factors),
            envs,
            rollouts,
            seed,
            workers,
            backend,
            out,
            candidates,
            progress=not no_progress,
        )
        assert data is not None  # not check_only
        if "plot_error" in data:
            click.echo(f"warning: {data['plot_error']}", err=True)
        if as_json:
            emit_json(data)
            return
        click.echo(
            f"{'q':>4} {'r':>4} {'b':>4}  {'safe direct':>11} {'safe safeguarded':>16} {'fail-safe':>9}"
            f" {'goal direct':>11} {'goal safeg.':>11}"
        )
        for s in sorted(data["scenarios"], key=lambda s: (s["total"], s["q"], s["r"], s["b"])):
            d, g = s["direct"], s["safeguarded"]
            click.echo(
                f"{s['q']:>4g} {s['r']:>4g} {s['b']:>4g}  {d['safe_fraction']:>11.2%} "
                f"{g['safe_fraction']:>16.2%}"
                f" {g['failsafe_fraction']:>9.0%} {d['goal_fraction']:>11.2%} {g['goal_fraction']:>11.2%}"
            )
        click.echo(
            f"collisions: direct {data['direct_collisions']}, safeguarded {data['safeguarded_collisions']}"
            f" of {data['total_rollouts_per_planner']} rollouts each; {data['computed_units']} units computed,"
            f" {data['resumed_units']} resumed; {data['elapsed_s']:.1f} s"
        )
        click.echo(f"wrote {out}/{', '.join(f for f in data['files'] if f != 'journal.jsonl')}")

    @main.command("campaign-table", short_help="Finished campaigns side by side, as a Markdown table.")
    @click.argument("directories", nargs=-1, required=True, type=click.Path(file_okay=False))
    @click.option("--label", "labels", multiple=True, help="A column label per directory (default: the directory).")
    def campaign_table_cmd(directories, labels):
        """Print the campaign.json of each DIRECTORY side by side: per scenario, the planner alone's goal fraction
        and each campaign's safeguarded goal, fail-safe and safe fractions, path length, candidates and planning
        time per segment and mean risk bound. The campaigns must share environments, seeds and rollouts."""
        from ..contract.errors import InputError
        from ..experiments.campaign import campaigns_markdown, read_campaign

        if labels and len(labels) != len(directories):
            raise InputError(f"--label: expected one per directory ({len(directories)}), got {len(labels)}")
        for label in labels:  # a Markdown table cell: not empty, one line, no column separator
            if not label.strip() or "|" in label or not label.isprintable():
                raise InputError(f"--label: expected a non-empty one-line label without a vertical bar, got {label!r}")
        campaigns = [read_campaign(d) for d in directories]
        click.echo(campaigns_markdown(list(labels) or list(directories), campaigns), nl=False)
