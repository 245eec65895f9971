"""The XM430 control table (Protocol 2.0), shared by the Dynamixel plant and the bus emulator.

Addresses, sizes, access and ranges follow the ROBOTIS e-manual for the XM430-W210/-W350
(firmware v38 or later: the Bus Watchdog needs it). Only the plant's plugin and the emulator
read this module; there is exactly one copy of every address.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

MODEL_XM430_W210 = 1030
MODEL_XM430_W350 = 1020
MODEL_NAMES = {MODEL_XM430_W210: "XM430-W210", MODEL_XM430_W350: "XM430-W350"}

TABLE_SIZE = 228
"""Bytes of the modelled table (addresses 0..227: everything up to the indirect data area)."""


class Area(IntEnum):
    EEPROM = 0
    RAM = 1


@dataclass(frozen=True, slots=True)
class Field:
    name: str
    address: int
    size: int
    writable: bool
    area: Area
    minimum: int
    maximum: int
    default: int

    @property
    def signed(self) -> bool:
        return self.minimum < 0


def _f(name: str, address: int, size: int, rw: str, lo: int, hi: int, default: int) -> Field:
    area = Area.EEPROM if address < 64 else Area.RAM
    return Field(name, address, size, rw == "RW", area, lo, hi, default)


FIELDS: tuple[Field, ...] = (
    _f("model_number", 0, 2, "R", 0, 65535, MODEL_XM430_W210),
    _f("model_information", 2, 4, "R", 0, 2**32 - 1, 0),
    _f("firmware_version", 6, 1, "R", 0, 255, 45),
    _f("id", 7, 1, "RW", 0, 252, 1),
    _f("baud_rate", 8, 1, "RW", 0, 7, 1),
    _f("return_delay_time", 9, 1, "RW", 0, 254, 250),
    _f("drive_mode", 10, 1, "RW", 0, 13, 0),
    _f("operating_mode", 11, 1, "RW", 0, 16, 3),
    _f("secondary_id", 12, 1, "RW", 0, 255, 255),
    _f("protocol_type", 13, 1, "RW", 1, 2, 2),
    _f("homing_offset", 20, 4, "RW", -1044479, 1044479, 0),
    _f("moving_threshold", 24, 4, "RW", 0, 1023, 10),
    _f("temperature_limit", 31, 1, "RW", 0, 100, 80),
    _f("max_voltage_limit", 32, 2, "RW", 60, 140, 140),
    _f("min_voltage_limit", 34, 2, "RW", 60, 140, 60),
    _f("pwm_limit", 36, 2, "RW", 0, 885, 885),
    _f("current_limit", 38, 2, "RW", 0, 1193, 1193),
    _f("velocity_limit", 44, 4, "RW", 0, 1023, 330),
    _f("max_position_limit", 48, 4, "RW", 0, 4095, 4095),
    _f("min_position_limit", 52, 4, "RW", 0, 4095, 0),
    _f("shutdown", 63, 1, "RW", 0, 255, 52),
    _f("torque_enable", 64, 1, "RW", 0, 1, 0),
    _f("led", 65, 1, "RW", 0, 1, 0),
    _f("status_return_level", 68, 1, "RW", 0, 2, 2),
    _f("registered_instruction", 69, 1, "R", 0, 1, 0),
    _f("hardware_error_status", 70, 1, "R", 0, 255, 0),
    _f("velocity_i_gain", 76, 2, "RW", 0, 16383, 1920),
    _f("velocity_p_gain", 78, 2, "RW", 0, 16383, 100),
    _f("position_d_gain", 80, 2, "RW", 0, 16383, 0),
    _f("position_i_gain", 82, 2, "RW", 0, 16383, 0),
    _f("position_p_gain", 84, 2, "RW", 0, 16383, 800),
    _f("bus_watchdog", 98, 1, "RW", -1, 127, 0),
    _f("goal_pwm", 100, 2, "RW", -885, 885, 0),
    _f("goal_current", 102, 2, "RW", -1193, 1193, 0),
    _f("goal_velocity", 104, 4, "RW", -1023, 1023, 0),
    _f("profile_acceleration", 108, 4, "RW", 0, 32767, 0),
    _f("profile_velocity", 112, 4, "RW", 0, 32767, 0),
    _f("goal_position", 116, 4, "RW", -1048575, 1048575, 0),
    _f("realtime_tick", 120, 2, "R", 0, 32767, 0),
    _f("moving", 122, 1, "R", 0, 1, 0),
    _f("moving_status", 123, 1, "R", 0, 255, 0),
    _f("present_pwm", 124, 2, "R", -885, 885, 0),
    _f("present_current", 126, 2, "R", -32768, 32767, 0),
    _f("present_velocity", 128, 4, "R", -(2**31), 2**31 - 1, 0),
    _f("present_position", 132, 4, "R", -(2**31), 2**31 - 1, 2048),
    _f("velocity_trajectory", 136, 4, "R", -(2**31), 2**31 - 1, 0),
    _f("position_trajectory", 140, 4, "R", -(2**31), 2**31 - 1, 0),
    _f("present_input_voltage", 144, 2, "R", 0, 65535, 120),
    _f("present_temperature", 146, 1, "R", 0, 255, 25),
)

BY_NAME: dict[str, Field] = {f.name: f for f in FIELDS}
BY_ADDRESS: dict[int, Field] = {f.address: f for f in FIELDS}

MODEL_NUMBER = BY_NAME["model_number"]
FIRMWARE_VERSION = BY_NAME["firmware_version"]
ID = BY_NAME["id"]
BAUD_RATE = BY_NAME["baud_rate"]
OPERATING_MODE = BY_NAME["operating_mode"]
RETURN_DELAY_TIME = BY_NAME["return_delay_time"]
TEMPERATURE_LIMIT = BY_NAME["temperature_limit"]
MAX_VOLTAGE_LIMIT = BY_NAME["max_voltage_limit"]
MIN_VOLTAGE_LIMIT = BY_NAME["min_voltage_limit"]
PWM_LIMIT = BY_NAME["pwm_limit"]
SHUTDOWN = BY_NAME["shutdown"]
TORQUE_ENABLE = BY_NAME["torque_enable"]
STATUS_RETURN_LEVEL = BY_NAME["status_return_level"]
HARDWARE_ERROR_STATUS = BY_NAME["hardware_error_status"]
BUS_WATCHDOG = BY_NAME["bus_watchdog"]
GOAL_PWM = BY_NAME["goal_pwm"]
PRESENT_PWM = BY_NAME["present_pwm"]
PRESENT_CURRENT = BY_NAME["present_current"]
PRESENT_VELOCITY = BY_NAME["present_velocity"]
PRESENT_POSITION = BY_NAME["present_position"]
PRESENT_INPUT_VOLTAGE = BY_NAME["present_input_voltage"]
PRESENT_TEMPERATURE = BY_NAME["present_temperature"]

GOAL_FIELDS = frozenset({"goal_pwm", "goal_current", "goal_velocity", "goal_position"})
"""Goal values that a Bus Watchdog error makes read-only (writes get a Data Range error)."""

SENSOR_START = PRESENT_CURRENT.address
SENSOR_LENGTH = PRESENT_TEMPERATURE.address + PRESENT_TEMPERATURE.size - SENSOR_START
"""One sync read of 126..146 inclusive (21 bytes) covers current, velocity, position, voltage, temperature."""


class OperatingMode(IntEnum):
    CURRENT = 0
    VELOCITY = 1
    POSITION = 3
    EXTENDED_POSITION = 4
    CURRENT_BASED_POSITION = 5
    PWM = 16


VALID_OPERATING_MODES = frozenset(int(m) for m in OperatingMode)

BAUD_RATES = {
    0: 9600,
    1: 57600,
    2: 115200,
    3: 1_000_000,
    4: 2_000_000,
    5: 3_000_000,
    6: 4_000_000,
    7: 4_500_000,
}
"""Baud Rate (8) register value -> bit/s."""


class HardwareErrorBit(IntEnum):
    INPUT_VOLTAGE = 0x01
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20


# Units (e-manual): one position pulse is 360/4096 deg (0.088 deg), one velocity unit 0.229 rpm,
# one current unit 2.69 mA, one input-voltage unit 0.1 V, Goal PWM 885 = 100 % duty.
POSITION_CENTER = 2048
RAD_PER_PULSE = 2.0 * math.pi / 4096.0
RAD_S_PER_VELOCITY_UNIT = 0.229 * 2.0 * math.pi / 60.0
AMPERE_PER_CURRENT_UNIT = 2.69e-3
VOLT_PER_VOLTAGE_UNIT = 0.1
PWM_FULL_SCALE = 885
WATCHDOG_PERIOD_S = 0.020
"""Unit of Bus Watchdog (98)."""


def decode(field: Field, raw: bytes) -> int:
    """Little-endian register bytes -> integer value (two's complement for signed fields)."""
    return int.from_bytes(raw[: field.size], "little", signed=field.signed)


def encode(field: Field, value: int) -> bytes:
    """Integer value -> little-endian register bytes (two's complement for signed fields)."""
    return int(value).to_bytes(field.size, "little", signed=field.signed)


def position_to_rad(pulses: int) -> float:
    """Present Position (pulses) -> servo horn angle, rad, zero at the centre pulse 2048."""
    return (pulses - POSITION_CENTER) * RAD_PER_PULSE


def rad_to_position(angle: float) -> int:
    return round(angle / RAD_PER_PULSE) + POSITION_CENTER


def velocity_to_rad_s(units: int) -> float:
    return units * RAD_S_PER_VELOCITY_UNIT


def rad_s_to_velocity(rate: float) -> int:
    return round(rate / RAD_S_PER_VELOCITY_UNIT)
