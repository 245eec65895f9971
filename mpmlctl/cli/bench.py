"""``mpmlctl bench``: run the registered benchmarks and report their figures."""

from __future__ import annotations

import typer
from rich.table import Table

from mpmlctl import bench
from mpmlctl.cli.app import JSON_OPTION, app, command, console, print_json
from mpmlctl.errors import ConfigError


@app.command("bench")
@command
def bench_command(
    only: str | None = typer.Option(None, "--only", help="Run only benchmarks whose group contains this text."),
    quick: bool = typer.Option(False, "--quick", help="Few repetitions: a smoke run, not a measurement."),
    json_out: bool = JSON_OPTION,
) -> None:
    """Measure the tool's speed on this machine: medians and percentiles over repetitions."""
    groups = bench.discover()
    if only is not None and not any(only in g for g in groups):
        raise ConfigError(f"--only '{only}' matches no benchmark; known: {', '.join(groups) or 'none'}")
    ctx = bench.BenchContext(quick=quick)
    if json_out:
        figures = bench.run(only, ctx)
        print_json({f.name: f.value for f in figures})
        return
    with console.status("benchmarking") as status:
        figures = bench.run(only, ctx, on_start=lambda g: status.update(f"benchmarking {g}"))
    table = Table(title="mpmlctl bench" + (" (quick: smoke run only)" if quick else ""))
    for column in ("figure", "median", "p10", "p90", "n", "unit"):
        table.add_column(column, justify="right" if column not in ("figure", "unit") else "left")
    for f in figures:
        table.add_row(f.name, _number(f.value), _number(f.p10), _number(f.p90), str(f.n), f.unit)
    console.print(table)
    console.print("p10/p90: spread over the repetitions of a median; n: measurements behind the figure")


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.4g}"
