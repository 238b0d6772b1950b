"""CLI: ``safeguard bench check``: the cost of Algorithm 1's safety check, the unit of its sampling budget (the
work and the figures it reports: ``experiments.bench.bench_check``)."""

from __future__ import annotations

import click

from ..experiments.bench import bench_check

MAX_BATCH = 20_000
MAX_MEMORY_CANDIDATES = 200_000


def register(main: click.Group, bench: click.Group) -> None:
    from . import emit_json, scenario_option

    @bench.command("check")
    @scenario_option
    @click.option(
        "--repeats",
        type=click.IntRange(min=1),
        default=101,
        show_default=True,
        help="Rounds (one batched and five single checks each); the figures are their medians.",
    )
    @click.option("--batch", type=click.IntRange(min=1, max=MAX_BATCH), default=1000, show_default=True)
    @click.option(
        "--memory",
        type=click.IntRange(min=0, max=MAX_MEMORY_CANDIDATES),
        default=0,
        show_default=True,
        help="Also trace the peak memory of one call checking this many candidates (e.g. 100000).",
    )
    @click.option("--json", "as_json", is_flag=True)
    def bench_check_cmd(scenario_path, repeats, batch, memory, as_json):
        """Safety-check cost per candidate (reach + fail-safe tail + collision check), batched and single."""
        data = bench_check(repeats, batch, memory, scenario=scenario_path)
        if as_json:
            emit_json(data)
            return
        click.echo(
            f"check: {data['check_us_per_candidate']:.1f} us/candidate batched ({batch}), "
            f"{data['single_check_ms']:.3f} ms single; "
            f"{data['candidates_per_segment_budget']} candidates fit in "
            f"one {data['segment_duration_s']:g} s segment"
        )
        if memory:
            click.echo(
                f"memory: {data['memory_peak_mb']:.0f} MB peak for {memory} candidates "
                f"({data['memory_kb_per_candidate']:.1f} KB each)"
            )
