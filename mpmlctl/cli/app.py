"""The typer application, its error handling and shared output helpers."""

from __future__ import annotations

import functools
import json
import logging
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import typer
from rich.console import Console
from rich.progress import Progress, TaskID

from mpmlctl.errors import MpmlError
from mpmlctl.interrupts import interrupt_exit_code, interrupting_signal, signals_interrupt

app = typer.Typer(
    name="mpmlctl",
    help="NMPC with learned model-plant mismatch compensation (CAL, MPML) for the squatting robot Leo.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
console = Console() if sys.stdout.isatty() else Console(width=160)
"""Wide when piped, so that tables in logs and docs are not cut."""
RATE_WINDOW_S = 300.0
"""Progress bars show the rate, and the time left, over this last stretch of work, s (their
``speed_estimate_period``): the start (code being compiled), a pause or a change of load do not
skew them for the rest of a long run or sweep."""


def recent_rate(bar: Progress, task: TaskID, average: float) -> float:
    """Steps/s over the bar's last ``RATE_WINDOW_S``; ``average`` until the window holds two samples."""
    speed = bar.tasks[task].speed
    return average if speed is None else speed


P = ParamSpec("P")
R = TypeVar("R")

JSON_OPTION = typer.Option(False, "--json", help="Print machine-readable JSON instead of a table.")
SET_OPTION = typer.Option(
    [], "--set", help="Override a profile field: section.key=value (repeatable).", show_default=False
)


class _StderrLog(logging.Handler):
    """One line per record on the current ``sys.stderr`` (looked up per record: rich's live display and
    the test runner replace it)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:  # logging's own convention: a broken stream must not stop the program
            self.handleError(record)


LOG_HANDLER = _StderrLog()
LOG_HANDLER.setFormatter(logging.Formatter("%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))


def configure_logging(verbose: bool) -> None:
    """Warnings and errors always; INFO too with ``-v`` (a hardware dry run logs every command it would send)."""
    root_logger = logging.getLogger()
    if LOG_HANDLER not in root_logger.handlers:
        root_logger.addHandler(LOG_HANDLER)
    level = logging.INFO if verbose else logging.WARNING
    LOG_HANDLER.setLevel(level)
    if verbose:
        root_logger.setLevel(logging.INFO)


def debug_enabled() -> bool:
    return os.environ.get("MPMLCTL_DEBUG", "") not in ("", "0") or "--debug" in sys.argv


@app.callback()
def root(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors."),
    verbose: bool = typer.Option(
        False, "--verbose", "-v", help="Log what is done (INFO) to stderr, e.g. each command a dry run would send."
    ),
) -> None:
    if debug:
        os.environ["MPMLCTL_DEBUG"] = "1"
    configure_logging(verbose)


def command(fn: Callable[P, R]) -> Callable[P, R]:
    """Turn the tool's own errors into one line on stderr and their exit code (no traceback), and SIGINT,
    SIGTERM and SIGHUP into Interrupted and exit code 128 + the signal."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            with signals_interrupt():
                return fn(*args, **kwargs)
        except MpmlError as exc:
            if debug_enabled():
                raise
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt as exc:
            typer.echo(f"interrupted by {interrupting_signal(exc).name}", err=True)
            raise typer.Exit(interrupt_exit_code(exc)) from None

    return wrapper


def distinct_paths(paths: Iterable[Path]) -> list[Path]:
    """``paths`` without repeats of one file or folder (however spelled), each as first given, in order."""
    unique: dict[Path, Path] = {}
    for path in paths:
        unique.setdefault(path.resolve(), path)
    return list(unique.values())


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
