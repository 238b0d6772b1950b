"""CLI: ``safeguard bench sets``: throughput of the collision checkers and cost of order reduction (the work and
its scenes: ``experiments.bench.bench_sets``)."""

from __future__ import annotations

from ..experiments.bench import bench_sets


def register(main, bench) -> None:
    """Attach ``safeguard bench sets``."""
    import click

    from . import emit_json

    @bench.command("sets")
    @click.option("--json", "as_json", is_flag=True, help="Print JSON.")
    @click.option(
        "--repeats",
        type=click.IntRange(min=1, max=1000),
        default=5,
        show_default=True,
        help="Timing repeats (medians are reported).",
    )
    def bench_sets_cmd(as_json: bool, repeats: int) -> None:
        """Collision-check throughput (exact, fcl) and order-reduction cost."""
        res = bench_sets(repeats=repeats)
        if as_json:
            emit_json(res)
        else:
            for k, v in res.items():
                click.echo(f"{k:42s} {v:.6g}" if isinstance(v, float) else f"{k:42s} {v}")
