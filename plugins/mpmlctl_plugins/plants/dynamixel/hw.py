"""Bus tools behind ``mpmlctl hw scan`` and ``mpmlctl hw check``: they never enable torque."""

from __future__ import annotations

from dataclasses import dataclass

from mpmlctl.errors import ConfigError, HardwareError
from mpmlctl_plugins.plants.dynamixel import control_table as ct
from mpmlctl_plugins.plants.dynamixel.bus import ServoBus
from mpmlctl_plugins.plants.dynamixel.config import DynamixelConfig, baud_rate_error


@dataclass(frozen=True, slots=True)
class ServoInfo:
    """What one servo reports about itself."""

    id: int
    model_number: int
    model: str
    firmware: int
    temperature: float
    """degC"""
    input_voltage: float
    """V"""
    operating_mode: int
    position: float
    """Horn angle, rad (0 at the centre pulse 2048): what ``zero_offset`` is calibrated from."""
    torque_enabled: bool
    hardware_error: int
    """Hardware Error Status (70) bits."""


def _info(bus: ServoBus, servo_id: int, model: int, firmware: int) -> ServoInfo:
    return ServoInfo(
        id=servo_id,
        model_number=model,
        model=ct.MODEL_NAMES.get(model, f"model {model}"),
        firmware=firmware,
        temperature=float(bus.read_field(servo_id, ct.PRESENT_TEMPERATURE)),
        input_voltage=bus.read_field(servo_id, ct.PRESENT_INPUT_VOLTAGE) * ct.VOLT_PER_VOLTAGE_UNIT,
        operating_mode=bus.read_field(servo_id, ct.OPERATING_MODE),
        position=ct.position_to_rad(bus.read_field(servo_id, ct.PRESENT_POSITION)),
        torque_enabled=bus.read_field(servo_id, ct.TORQUE_ENABLE) == 1,
        hardware_error=bus.read_field(servo_id, ct.HARDWARE_ERROR_STATUS),
    )


def scan(port: str, baudrate: int = 1_000_000, latency_timer_ms: float = 4.0) -> list[ServoInfo]:
    """Every servo answering a broadcast ping on ``port``, sorted by ID (HardwareError if the port fails)."""
    if (why := baud_rate_error(baudrate)) is not None:
        raise ConfigError(why)
    bus = ServoBus(port, baudrate, retries=2, latency_timer_ms=latency_timer_ms)
    bus.open()
    try:
        found = bus.broadcast_ping()
        return [_info(bus, servo_id, model, firmware) for servo_id, (model, firmware) in sorted(found.items())]
    finally:
        bus.close()


def check(config: DynamixelConfig) -> list[str]:
    """Problems between a profile's servo configuration and the bus (empty: ready to run). Read-only."""
    bus = ServoBus(config.port, config.baudrate, retries=config.retries, latency_timer_ms=config.latency_timer_ms)
    try:
        bus.open()
    except HardwareError as exc:
        return [str(exc)]
    problems: list[str] = []
    try:
        for name, servo in config.servos.items():
            where = f"{name} (ID {servo.id})"
            model = bus.ping(servo.id)
            if model is None:
                problems.append(f"{where}: no answer on {config.port} at {config.baudrate} bit/s")
                continue
            if model != config.model_number:
                problems.append(
                    f"{where}: model {model} ({ct.MODEL_NAMES.get(model, '?')}), expected {config.model_number}"
                )
            try:
                firmware = bus.read_field(servo.id, ct.FIRMWARE_VERSION)
                info = _info(bus, servo.id, model, firmware)
            except HardwareError as exc:
                problems.append(f"{where}: {exc}")
                continue
            if firmware < 38:
                problems.append(f"{where}: firmware v{firmware} has no Bus Watchdog (needs v38 or later)")
            if info.hardware_error:
                problems.append(f"{where}: Hardware Error Status 0x{info.hardware_error:02x}; reboot the servo")
            if info.temperature > config.temperature_limit:
                problems.append(f"{where}: {info.temperature:.0f} degC above the limit {config.temperature_limit}")
            if info.input_voltage < config.min_input_voltage:
                problems.append(f"{where}: input voltage {info.input_voltage:.1f} V below {config.min_input_voltage} V")
            if info.torque_enabled:
                problems.append(f"{where}: torque is on (another program is driving it?)")
            limit = bus.read_field(servo.id, ct.TEMPERATURE_LIMIT)
            if limit < config.temperature_limit:
                problems.append(
                    f"{where}: servo Temperature Limit (31) {limit} degC is below the profile's "
                    f"{config.temperature_limit} degC: the servo would shut down first"
                )
    finally:
        bus.close()
    return problems
