"""CLI: ``safeguard compare`` — scenario variants side by side (sets, Monte Carlo coverage, a small campaign)."""

from __future__ import annotations

from pathlib import Path

import click


def register(main: click.Group, bench: click.Group) -> None:
    from . import candidates_option, emit_json, scenario_option

    @main.command("compare", short_help="Scenario variants side by side: set sizes, coverage, a small campaign.")
    @scenario_option
    @click.option(
        "--variant",
        "variants",
        multiple=True,
        required=True,
        metavar="SECTION.KEY=VALUE[;...]",
        help="One variant of the scenario as --set overrides joined by ';' (repeat: one per variant), "
        "e.g. --variant estimator.plugin=ekf --variant estimator.plugin=ukf.",
    )
    @click.option(
        "--rollouts",
        type=click.IntRange(min=10),
        default=2000,
        show_default=True,
        help="Monte Carlo rollouts per bias model for the coverage.",
    )
    @click.option(
        "--alpha",
        type=click.FloatRange(1e-9, 0.5),
        default=1e-3,
        show_default=True,
        help="False-alarm rate of each coverage test.",
    )
    @click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
    @click.option(
        "--envs",
        type=click.IntRange(min=1),
        default=10,
        show_default=True,
        help="Environments of the small campaign (the same for every variant).",
    )
    @click.option(
        "--campaign-rollouts",
        type=click.IntRange(min=1),
        default=20,
        show_default=True,
        help="Rollouts per plan and environment in the campaign.",
    )
    @click.option("--workers", type=click.IntRange(min=1), default=None, help="Campaign workers (default: CPUs).")
    @candidates_option
    @click.option(
        "--out",
        type=click.Path(file_okay=False),
        default=None,
        help="Output directory for compare.json, compare.md and the campaigns (default: none; the table is printed "
        "and nothing is kept).",
    )
    @click.option("--json", "as_json", is_flag=True, help="Print compare.json.")
    def compare_cmd(
        scenario_path, variants, rollouts, alpha, seed, envs, campaign_rollouts, workers, candidates, out, as_json
    ):
        """Run each variant of the scenario on the same reference, seeds and environments; print the comparison (a
        Markdown table) and, with --out, write compare.json and compare.md there. Exits 1 when a variant's coverage
        test fails."""
        import tempfile

        from ..experiments.compare import compare_markdown, run_compare

        if alpha != alpha:
            raise click.BadParameter("expected a number, got nan", param_hint="'--alpha'")
        with tempfile.TemporaryDirectory(prefix="safeguard-compare-") as scratch:
            data = run_compare(
                scenario_path,
                list(variants),
                out if out is not None else str(Path(scratch) / "compare"),  # no --out: nothing is kept
                rollouts=rollouts,
                alpha=alpha,
                seed=seed,
                envs=envs,
                campaign_rollouts=campaign_rollouts,
                workers=workers,
                candidates=candidates,
            )
        if as_json:
            emit_json(data)
        else:
            click.echo(compare_markdown(data).rstrip())
        if not all(c["passed"] for r in data["variants"] for c in r["coverage"].values()):
            raise click.exceptions.Exit(1)
