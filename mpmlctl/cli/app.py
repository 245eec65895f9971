"""The typer application, its error handling and shared output helpers."""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable
from typing import Any, ParamSpec, TypeVar

import typer
from rich.console import Console

from mpmlctl.errors import MpmlError

app = typer.Typer(
    name="mpmlctl",
    help="NMPC with learned model-plant mismatch compensation (CAL, MPML) for the squatting robot Leo.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
console = Console() if sys.stdout.isatty() else Console(width=160)
"""Wide when piped, so that tables in logs and docs are not cut."""
P = ParamSpec("P")
R = TypeVar("R")

JSON_OPTION = typer.Option(False, "--json", help="Print machine-readable JSON instead of a table.")
SET_OPTION = typer.Option(
    [], "--set", help="Override a profile field: section.key=value (repeatable).", show_default=False
)


def debug_enabled() -> bool:
    return os.environ.get("MPMLCTL_DEBUG", "") not in ("", "0") or "--debug" in sys.argv


@app.callback()
def root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors.")) -> None:
    if debug:
        os.environ["MPMLCTL_DEBUG"] = "1"


def command(fn: Callable[P, R]) -> Callable[P, R]:
    """Turn the tool's own errors into one line on stderr and their exit code (no traceback)."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return fn(*args, **kwargs)
        except MpmlError as exc:
            if debug_enabled():
                raise
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None

    return wrapper


def print_json(data: Any) -> None:
    """Every --json output: strict JSON, with null for a non-finite number (NaN: no data)."""

    def strict(value: Any) -> Any:
        if isinstance(value, float) and (value != value or abs(value) == float("inf")):
            return None
        if isinstance(value, dict):
            return {k: strict(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [strict(v) for v in value]
        return value

    typer.echo(json.dumps(strict(data), indent=2, sort_keys=False, allow_nan=False))


def main() -> None:
    app()
