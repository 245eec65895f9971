"""``mpmlctl hw scan|check`` for the servo bus, and ``mpmlctl emulate`` for a bus without the robot."""

from __future__ import annotations

import dataclasses
import signal
import threading
from pathlib import Path
from types import FrameType
from typing import Any

import typer
from pydantic import ValidationError
from rich.table import Table

from mpmlctl.cli.app import JSON_OPTION, SET_OPTION, app, command, console, print_json
from mpmlctl.errors import ConfigError, HardwareError
from mpmlctl.profiles import load_profile
from mpmlctl.registry import load_plugin

hw = typer.Typer(help="Inspect the Dynamixel servo bus (torque is never enabled).", no_args_is_help=True)
app.add_typer(hw, name="hw")


FAULT_OPTIONS = {
    "corrupt_probability": "--corrupt",
    "drop_probability": "--drop",
    "latency_ms": "--latency-ms",
    "vanish_after_s": "--vanish-after",
}


def _dynamixel_plugin(profile: str, overrides: list[str]) -> tuple[Any, Any]:
    resolved = load_profile(profile, overrides)
    if resolved.plant.plugin != "dynamixel":
        raise ConfigError(
            f"profile '{resolved.name}' uses plant '{resolved.plant.plugin}'; give a dynamixel profile,"
            " for example real-leo"
        )
    return load_plugin("plants", "dynamixel"), resolved.plant.config


@hw.command("scan")
@command
def scan_command(
    port: str = typer.Option(..., "--port", help="Serial device, e.g. /dev/ttyUSB0 (or an emulator's link)."),
    baudrate: int = typer.Option(1_000_000, "--baudrate", help="Bus speed, bit/s (factory servos: 57600)."),
    json_out: bool = JSON_OPTION,
) -> None:
    """List the servos that answer on PORT: ID, model, firmware, temperature, voltage, mode."""
    found = load_plugin("plants", "dynamixel").scan(port, baudrate)
    if json_out:
        print_json([dataclasses.asdict(s) for s in found])
        return
    table = Table(title=f"Servos on {port} at {baudrate} bit/s")
    for column in ("id", "model", "firmware", "temperature", "voltage", "mode", "torque", "horn angle", "error"):
        table.add_column(column, justify="right")
    for s in found:
        table.add_row(
            str(s.id),
            f"{s.model} ({s.model_number})",
            str(s.firmware),
            f"{s.temperature:.0f} °C",
            f"{s.input_voltage:.1f} V",
            str(s.operating_mode),
            "on" if s.torque_enabled else "off",
            f"{s.position:+.3f} rad",
            str(s.hardware_error),
        )
    console.print(table if found else f"no servo answered on {port} at {baudrate} bit/s")


@hw.command("check")
@command
def check_command(
    profile: str = typer.Option("real-leo", "--profile", "-p", help="Dynamixel profile to check."),
    overrides: list[str] = SET_OPTION,
) -> None:
    """Check PROFILE's servos against the bus: IDs, models, firmware, errors, temperature, voltage."""
    plugin, config = _dynamixel_plugin(profile, overrides)
    problems = plugin.check(config)
    for problem in problems:
        console.print(f"[red]✗[/red] {problem}")
    if problems:
        raise HardwareError(f"{len(problems)} problem(s) between profile '{profile}' and the bus on {config.port}")
    console.print(f"[green]✓[/green] all servos of '{profile}' answer on {config.port} and are ready")


@app.command("emulate")
@command
def emulate_command(
    profile: str = typer.Option("real-leo", "--profile", "-p", help="Dynamixel profile whose servos to emulate."),
    overrides: list[str] = SET_OPTION,
    link: Path | None = typer.Option(None, "--link", help="Also make a symlink to the pty here."),
    friction: str = typer.Option(
        "thermal", "--friction", help="Friction of the simulated robot: none, coulomb, thermal."
    ),
    corrupt: float = typer.Option(0.0, "--corrupt", help="Probability of a corrupted reply byte."),
    drop: float = typer.Option(0.0, "--drop", help="Probability of a dropped reply."),
    latency_ms: float = typer.Option(0.0, "--latency-ms", help="Extra delay before each reply, ms."),
    vanish_after: float | None = typer.Option(None, "--vanish-after", help="Close the port after this many s."),
) -> None:
    """Answer as Leo's servo bus on a pseudo-terminal, moved by a PyBullet simulation in real time."""
    from mpmlctl.emulator import FaultConfig, pybullet_plant, serve

    _, config = _dynamixel_plugin(profile, overrides)
    try:
        faults = FaultConfig(
            corrupt_probability=corrupt, drop_probability=drop, latency_ms=latency_ms, vanish_after_s=vanish_after
        )
    except ValidationError as exc:
        err = exc.errors()[0]
        raise ConfigError(f"{FAULT_OPTIONS[str(err['loc'][0])]}: {err['msg']}, found {err['input']!r}") from None
    stop = threading.Event()

    def request_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)

    def ready(port: str) -> None:
        shown = f"{port} (link {link})" if link else port
        console.print(
            f"emulating {len(config.servo_specs())} servos on {shown}; Ctrl-C stops."
            f" Try: mpmlctl hw scan --port {link or port}"
        )

    try:
        plant = pybullet_plant({"friction": friction})
    except ValidationError:
        raise ConfigError(f"--friction '{friction}': expected none, coulomb or thermal") from None
    emulator = serve(
        config.servo_specs(),
        plant=plant,
        link=link,
        faults=faults,
        stop_event=stop,
        on_ready=ready,
    )
    console.print(f"stopped after {emulator.packets} packets")
