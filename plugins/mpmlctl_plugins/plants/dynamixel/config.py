"""Configuration of the Dynamixel plant: servos, bus, safety limits, real-time and reset behaviour."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from mpmlctl.emulator.servo import ServoSpec
from mpmlctl_plugins.plants.dynamixel import control_table as ct

Quad = tuple[float, float, float, float]

JOINTS = ("ankle", "knee", "hip", "arm")
SERVO_NAMES = ("left_ankle", "left_knee", "left_hip", "right_ankle", "right_knee", "right_hip", "shoulder")
SERVO_JOINT = {
    "left_ankle": 0,
    "left_knee": 1,
    "left_hip": 2,
    "right_ankle": 0,
    "right_knee": 1,
    "right_hip": 2,
    "shoulder": 3,
}
BAUD_RATES = (57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000)


def baud_rate_error(rate: int) -> str | None:
    """Why ``rate`` (bit/s) cannot be the bus speed, or None when it can."""
    if rate in BAUD_RATES:
        return None
    return f"baud rate {rate} is not a Dynamixel rate; use one of {', '.join(map(str, BAUD_RATES))}"


# FACTS section 4 NMPC bounds widened by 0.10 rad: the NMPC may touch its bounds, hardware must not stop.
MARGIN = 0.10
Q_MIN: Quad = (-1.57 - MARGIN, -2.53 - MARGIN, -0.61 - MARGIN, -3.00 - MARGIN)
Q_MAX: Quad = (1.45 + MARGIN, -0.02 + MARGIN, 2.53 + MARGIN, 0.36 + MARGIN)


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ServoConfig(_Frozen):
    """One servo: joint angle q = direction * (horn angle - zero_offset)."""

    id: int = Field(ge=0, le=252, description="Servo ID on the bus (0..252).")
    direction: Literal[1, -1] = Field(1, description="+1 if the horn turns with the joint's positive sense, else -1.")
    zero_offset: float = Field(
        0.0,
        ge=-math.pi,
        le=math.pi,
        description="Horn angle at joint angle 0, rad (0 = Present Position 2048, the centre pulse).",
    )


class Servos(_Frozen):
    """Leo's seven XM430-W210 servos."""

    left_ankle: ServoConfig = Field(ServoConfig(id=1), description="Left ankle servo.")
    left_knee: ServoConfig = Field(ServoConfig(id=2), description="Left knee servo.")
    left_hip: ServoConfig = Field(ServoConfig(id=3), description="Left hip servo.")
    right_ankle: ServoConfig = Field(ServoConfig(id=4, direction=-1), description="Right ankle servo (mirrored).")
    right_knee: ServoConfig = Field(ServoConfig(id=5, direction=-1), description="Right knee servo (mirrored).")
    right_hip: ServoConfig = Field(ServoConfig(id=6, direction=-1), description="Right hip servo (mirrored).")
    shoulder: ServoConfig = Field(ServoConfig(id=7), description="Shoulder servo.")

    @model_validator(mode="after")
    def _unique_ids(self) -> Servos:
        ids = [getattr(self, name).id for name in SERVO_NAMES]
        if len(set(ids)) != len(ids):
            raise ValueError(f"servo IDs must be unique, got {dict(zip(SERVO_NAMES, ids, strict=True))}")
        return self

    def items(self) -> list[tuple[str, ServoConfig]]:
        return [(name, getattr(self, name)) for name in SERVO_NAMES]


class DynamixelConfig(_Frozen):
    """The ``[plant]`` section for ``plugin = "dynamixel"``."""

    port: str = Field("/dev/ttyUSB0", description="Serial device of the USB-RS485/TTL adapter (or an emulator's pty).")
    baudrate: int = Field(1_000_000, description="Bus speed, bit/s; must match every servo's Baud Rate (8).")
    latency_timer_ms: float = Field(
        4.0,
        gt=0.0,
        le=32.0,
        description="USB adapter latency timer assumed in reply timeouts, ms (set the adapter to <= this).",
    )
    servos: Servos = Field(Servos(), description="IDs, directions and zero offsets of the seven servos.")
    model_number: int = Field(ct.MODEL_XM430_W210, description="Expected Model Number (0): XM430-W210 = 1030.")
    dt: float = Field(0.03, gt=0.0, le=0.2, description="Control period, s (FACTS: 0.03 s).")
    late_tolerance: float = Field(
        0.005,
        ge=0.0,
        description="A step whose sensor read ends this much after its period's end is late, s.",
    )
    voltage_limit: float = Field(10.7745, gt=0.0, le=14.8, description="Every joint voltage is clipped to +-this, V.")
    pwm_limit: int = Field(885, ge=0, le=885, description="PWM Limit (36) written to the servos, 885 = 100 % duty.")
    min_input_voltage: float = Field(
        10.0,
        ge=0.0,
        description="Stop when a servo's Present Input Voltage is below this, V (XM430 range 10-14.8 V).",
    )
    temperature_limit: float = Field(
        70.0,
        ge=0.0,
        le=80.0,
        description="Stop when a servo is hotter than this, degC (the XM430's own shutdown is at 80 degC).",
    )
    comm_loss_timeout: float = Field(0.1, gt=0.0, description="Stop when no sensor read succeeded for this long, s.")
    bus_watchdog: int = Field(
        5, ge=1, le=127, description="Bus Watchdog (98) set on every servo, units of 20 ms (5 = 100 ms)."
    )
    return_delay_time: int = Field(
        0, ge=0, le=254, description="Return Delay Time (9) written to the servos, units of 2 us (factory: 250)."
    )
    retries: int = Field(3, ge=0, le=20, description="Extra attempts for a lost or corrupt reply.")
    dry_run: bool = Field(False, description="Read sensors and log the commands that would be sent; torque stays off.")
    shoulder: Literal["learned", "pd"] = Field(
        "pd",
        description="'learned': u[3] drives the shoulder; 'pd': a PD holds shoulder_target (paper).",
    )
    shoulder_target: float = Field(-0.26, description="Shoulder set angle in 'pd' mode, rad (arm along the torso).")
    shoulder_kp: float = Field(10.0, ge=0.0, description="Shoulder PD proportional gain, V/rad.")
    shoulder_kd: float = Field(0.5, ge=0.0, description="Shoulder PD derivative gain, V s/rad.")
    q_min: Quad = Field(Q_MIN, description="Lower joint bounds (ankle, knee, hip, arm), rad: NMPC bounds - 0.10.")
    q_max: Quad = Field(Q_MAX, description="Upper joint bounds (ankle, knee, hip, arm), rad: NMPC bounds + 0.10.")
    max_rate: float = Field(10.0 * math.pi, gt=0.0, description="Stop when any joint rate exceeds this, rad/s.")
    fall_pitch: float = Field(
        1.0, gt=0.0, description="Stop when |torso pitch| = |ankle + knee + hip| exceeds this, rad."
    )
    max_leg_asymmetry: float = Field(
        0.3, gt=0.0, description="Stop when a left and a right joint differ by more than this, rad."
    )
    reset_mode: Literal["drive", "prompt"] = Field(
        "drive",
        description="'drive': a joint PID drives to the start pose; 'prompt': an operator places the robot.",
    )
    reset_kp: float = Field(30.0, ge=0.0, description="Reset PID proportional gain, V/rad.")
    reset_ki: float = Field(10.0, ge=0.0, description="Reset PID integral gain (holds against gravity), V/(rad s).")
    reset_kd: float = Field(1.0, ge=0.0, description="Reset PID derivative gain, V s/rad.")
    reset_voltage: float = Field(8.0, gt=0.0, description="Voltage limit while driving to the start pose, V.")
    reset_ramp_s: float = Field(
        2.0,
        ge=0.0,
        description="The PID's set point moves from the current pose to the start pose in this time, s.",
    )
    reset_tolerance: float = Field(
        0.05, gt=0.0, description="Start pose reached when every |q - q0| is below this, rad."
    )
    reset_rate_tolerance: float = Field(0.1, gt=0.0, description="... and every |qdot| is below this, rad/s.")
    reset_timeout: float = Field(10.0, gt=0.0, description="Give up driving to the start pose after this, s.")

    @model_validator(mode="after")
    def _consistent(self) -> DynamixelConfig:
        if (why := baud_rate_error(self.baudrate)) is not None:
            raise ValueError(why)
        if self.bus_time > 0.5 * self.dt:
            raise ValueError(
                f"at {self.baudrate} bit/s one control step needs {1000 * self.bus_time:.1f} ms on the bus, more than "
                f"half the {1000 * self.dt:.0f} ms period; set the servos and plant.baudrate to 1000000"
            )
        if any(lo >= hi for lo, hi in zip(self.q_min, self.q_max, strict=True)):
            raise ValueError(f"q_min {self.q_min} must be below q_max {self.q_max} for every joint")
        return self

    @property
    def bus_time(self) -> float:
        """Bus time of one control step, s: Sync Read of 21 bytes from 7 servos plus a Sync Write of Goal PWM."""
        n = len(SERVO_NAMES)
        read = 14 + n + n * (11 + ct.SENSOR_LENGTH)  # instruction, then one status packet per servo
        write = 14 + n * (1 + ct.GOAL_PWM.size)
        wire = 10.0 * (read + write) / self.baudrate  # 10 bits per byte (start, 8 data, stop)
        return wire + n * 2e-6 * self.return_delay_time

    @property
    def watchdog_s(self) -> float:
        return self.bus_watchdog * ct.WATCHDOG_PERIOD_S

    def servo_specs(self) -> list[ServoSpec]:
        """The servos as the emulator needs them (``mpmlctl emulate`` builds its bus from these)."""
        return [
            ServoSpec(s.id, SERVO_JOINT[name], s.direction, s.zero_offset, name, self.model_number)
            for name, s in self.servos.items()
        ]
