"""One emulated XM430 servo: its control table and the rules the firmware enforces on it.

Modelled firmware rules (ROBOTIS e-manual, XM430):
- EEPROM fields (addresses < 64) cannot be written while Torque Enable (64) is 1: Access error.
- Read-only fields, undefined addresses and partly written fields are refused (Access / Data Length error);
  values outside a field's range get a Data Range error; Goal PWM beyond PWM Limit (36) a Data Limit error.
- Bus Watchdog (98), unit 20 ms: while torque is on, if no instruction packet arrives for that long the
  servo stops (Goal PWM 0), the register becomes -1 and Goal values turn read-only (writes get a Data Range
  error) until 0 is written to the register.
- Present Temperature above Temperature Limit (31) sets the overheating bit of Hardware Error Status (70)
  (when Shutdown (63) selects it), switches torque off and raises the alert bit in every status packet.
- Only PWM mode (16) drives the emulated motor; in every other mode the motor is passive (0 V).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from mpmlctl.emulator import control_table as ct
from mpmlctl.emulator.protocol import ALERT_BIT, ErrorCode

EEPROM_END = 64
RECENT_WRITES = 16


@dataclass(frozen=True, slots=True)
class _Write:
    field: ct.Field
    value: int


class Servo:
    """The control table of one servo plus its watchdog timer. Not thread-safe: the bus holds a lock."""

    def __init__(
        self,
        servo_id: int,
        model_number: int = ct.MODEL_XM430_W210,
        firmware: int = 45,
        supply_voltage: float = 12.0,
    ) -> None:
        self.model_number = model_number
        self.firmware = firmware
        self.supply_voltage = supply_voltage
        self.memory = bytearray(ct.TABLE_SIZE)
        self._pending: tuple[int, bytes] | None = None
        self._last_instruction = 0.0
        self.recent_writes: deque[tuple[str, int]] = deque(maxlen=RECENT_WRITES)
        """(field name, value) of the last writes a client made, oldest first: what tests read back."""
        self.factory_reset(0xFF)
        self.set(ct.ID, servo_id)

    # ---- raw access
    def get(self, field: ct.Field) -> int:
        return ct.decode(field, bytes(self.memory[field.address : field.address + field.size]))

    def set(self, field: ct.Field, value: int) -> None:
        """Firmware-side write (no access rules)."""
        lo, hi = (
            (-(2 ** (8 * field.size - 1)), 2 ** (8 * field.size - 1) - 1)
            if field.signed
            else (0, 2 ** (8 * field.size) - 1)
        )
        self.memory[field.address : field.address + field.size] = ct.encode(field, min(max(value, lo), hi))

    @property
    def servo_id(self) -> int:
        return self.get(ct.ID)

    @property
    def torque_enabled(self) -> bool:
        return self.get(ct.TORQUE_ENABLE) == 1

    @property
    def status_error(self) -> int:
        """Alert bit for status packets."""
        return ALERT_BIT if self.get(ct.HARDWARE_ERROR_STATUS) else 0

    # ---- instructions
    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """(error, data) for a Read of ``length`` bytes at ``address``; reserved bytes read as 0."""
        if length < 1 or address < 0 or address + length > ct.TABLE_SIZE:
            return ErrorCode.ACCESS | self.status_error, b""
        return self.status_error, bytes(self.memory[address : address + length])

    def write(self, address: int, data: bytes) -> int:
        """Apply a Write instruction; all fields or none. Returns the status error byte."""
        writes, error = self._check_write(address, data)
        if error:
            return error | self.status_error
        for write in writes:
            self._apply(write)
        return self.status_error

    def register(self, address: int, data: bytes) -> int:
        """Reg Write: check now, apply at Action."""
        _, error = self._check_write(address, data)
        if error:
            return error | self.status_error
        self._pending = (address, data)
        self.set(ct.BY_NAME["registered_instruction"], 1)
        return self.status_error

    def action(self) -> None:
        if self._pending is not None:
            address, data = self._pending
            self._pending = None
            self.set(ct.BY_NAME["registered_instruction"], 0)
            self.write(address, data)

    def reboot(self) -> None:
        """Reboot: RAM back to defaults (torque off, errors cleared), EEPROM kept."""
        for field in ct.FIELDS:
            if field.address >= EEPROM_END and field.writable:
                self.set(field, field.default)
        self.set(ct.HARDWARE_ERROR_STATUS, 0)
        self._pending = None

    def factory_reset(self, option: int) -> None:
        """0xFF: everything; 0x01: all but ID; 0x02: all but ID and baud rate."""
        keep = {0x01: ("id",), 0x02: ("id", "baud_rate")}.get(option, ())
        kept = {name: self.get(ct.BY_NAME[name]) for name in keep}
        for field in ct.FIELDS:
            self.set(field, field.default)
        for name, value in kept.items():
            self.set(ct.BY_NAME[name], value)
        self.set(ct.MODEL_NUMBER, self.model_number)
        self.set(ct.FIRMWARE_VERSION, self.firmware)
        self.set(ct.PRESENT_INPUT_VOLTAGE, round(self.supply_voltage / ct.VOLT_PER_VOLTAGE_UNIT))

    def _check_write(self, address: int, data: bytes) -> tuple[list[_Write], int]:
        writes: list[_Write] = []
        end = address + len(data)
        position = address
        while position < end:
            field = ct.BY_ADDRESS.get(position)
            if field is None:
                return [], ErrorCode.ACCESS
            if position + field.size > end:
                return [], ErrorCode.DATA_LENGTH
            if not field.writable:
                return [], ErrorCode.ACCESS
            if field.address < EEPROM_END and self.torque_enabled:
                return [], ErrorCode.ACCESS  # EEPROM is locked while torque is on
            value = ct.decode(field, data[position - address : position - address + field.size])
            error = self._value_error(field, value)
            if error:
                return [], error
            writes.append(_Write(field, value))
            position += field.size
        return writes, ErrorCode.NONE

    def _value_error(self, field: ct.Field, value: int) -> int:
        if field.name in ct.GOAL_FIELDS and self.get(ct.BUS_WATCHDOG) == -1:
            return ErrorCode.DATA_RANGE
        if field is ct.BUS_WATCHDOG and value < 0:
            return ErrorCode.DATA_RANGE
        if field.name == "operating_mode" and value not in ct.VALID_OPERATING_MODES:
            return ErrorCode.DATA_RANGE
        if not field.minimum <= value <= field.maximum:
            return ErrorCode.DATA_RANGE
        if field is ct.GOAL_PWM and abs(value) > self.get(ct.PWM_LIMIT):
            return ErrorCode.DATA_LIMIT
        if field is ct.TORQUE_ENABLE and value == 1 and self.get(ct.HARDWARE_ERROR_STATUS):
            return ErrorCode.RESULT_FAIL  # a hardware error needs a reboot first
        return ErrorCode.NONE

    def _apply(self, write: _Write) -> None:
        self.set(write.field, write.value)
        self.recent_writes.append((write.field.name, write.value))

    # ---- time
    def heard(self, now: float) -> None:
        """An instruction packet arrived (feeds the Bus Watchdog)."""
        self._last_instruction = now

    def tick(self, now: float) -> None:
        """Run the firmware's timers: Bus Watchdog and the temperature shutdown."""
        watchdog = self.get(ct.BUS_WATCHDOG)
        if self.torque_enabled and watchdog > 0 and now - self._last_instruction > watchdog * ct.WATCHDOG_PERIOD_S:
            self.set(ct.BUS_WATCHDOG, -1)
            self.set(ct.GOAL_PWM, 0)
        temperature = self.get(ct.PRESENT_TEMPERATURE)
        if temperature > self.get(ct.TEMPERATURE_LIMIT) and self.get(ct.SHUTDOWN) & ct.HardwareErrorBit.OVERHEATING:
            self.set(ct.HARDWARE_ERROR_STATUS, self.get(ct.HARDWARE_ERROR_STATUS) | ct.HardwareErrorBit.OVERHEATING)
            self.set(ct.TORQUE_ENABLE, 0)
        self.set(ct.BY_NAME["realtime_tick"], int(now * 1000.0) % 32768)

    # ---- motor interface for the physics
    @property
    def drive_voltage(self) -> float:
        """Voltage across the motor, V (0 unless torque is on in PWM mode without a watchdog error)."""
        if not self.torque_enabled or self.get(ct.OPERATING_MODE) != ct.OperatingMode.PWM:
            return 0.0
        if self.get(ct.BUS_WATCHDOG) == -1:
            return 0.0
        return self.get(ct.GOAL_PWM) / ct.PWM_FULL_SCALE * self.supply_voltage

    def sense(self, angle: float, rate: float, current: float, temperature: float) -> None:
        """Fill the present values from the motor's state (servo-side units: rad, rad/s, A, degC)."""
        self.set(ct.PRESENT_POSITION, ct.rad_to_position(angle))
        self.set(ct.PRESENT_VELOCITY, ct.rad_s_to_velocity(rate))
        self.set(ct.PRESENT_CURRENT, round(current / ct.AMPERE_PER_CURRENT_UNIT))
        self.set(ct.PRESENT_TEMPERATURE, round(temperature))
        self.set(ct.PRESENT_INPUT_VOLTAGE, round(self.supply_voltage / ct.VOLT_PER_VOLTAGE_UNIT))
        driving = self.drive_voltage != 0.0
        self.set(ct.PRESENT_PWM, self.get(ct.GOAL_PWM) if driving else 0)
        self.set(ct.BY_NAME["moving"], int(abs(rate) > 0.02))


@dataclass(frozen=True, slots=True)
class ServoSpec:
    """Where a servo sits on the robot: joint angle q = direction * (horn angle - zero_offset)."""

    servo_id: int
    joint: int
    """Joint index in (ankle, knee, hip, arm)."""
    direction: int = 1
    zero_offset: float = 0.0
    """Horn angle (rad, 0 at the centre pulse 2048) at which the joint angle is 0."""
    name: str = ""
    model_number: int = ct.MODEL_XM430_W210
