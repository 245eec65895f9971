"""Software safety of the Dynamixel plant: action checks, sensor limits, and signal handling.

Everything here runs before a command leaves or right after a sensor read; a tripped limit makes the
plant switch torque off and raise HardwareError (see ``plant.py``).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType, TracebackType
from typing import Any

import numpy as np

from mpmlctl.contracts import FloatArray
from mpmlctl.errors import ActionError
from mpmlctl_plugins.plants.dynamixel.config import JOINTS, SERVO_NAMES, DynamixelConfig


def checked_action(u: object) -> FloatArray:
    """``u`` as a float array of shape (4,); ActionError for a wrong shape or a non-finite entry."""
    try:
        array = np.asarray(u, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ActionError(f"action must be 4 voltages (ankle, knee, hip, arm), got {u!r}") from exc
    if array.shape != (4,):
        raise ActionError(f"action must have shape (4,) (ankle, knee, hip, arm), got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ActionError(f"action must be finite, got {array.tolist()}; nothing was sent to the servos")
    return array


@dataclass(frozen=True, slots=True)
class Reading:
    """One sensor read of the seven servos in SERVO_NAMES order (joint side: rad, rad/s, degC, V, A)."""

    angle: FloatArray
    rate: FloatArray
    temperature: FloatArray
    input_voltage: FloatArray
    current: FloatArray
    time: float
    """time.monotonic() when the read completed, s."""
    alert: bool
    """A servo flagged a hardware error in its status packet."""


def limit_problem(reading: Reading, q: FloatArray, qdot: FloatArray, config: DynamixelConfig) -> str | None:
    """The first safety limit that ``reading`` violates, as a sentence, or None."""
    pitch = float(q[0] + q[1] + q[2])
    if abs(pitch) > config.fall_pitch:
        return f"fall: torso pitch {pitch:+.3f} rad beyond +-{config.fall_pitch} rad"
    for j, name in enumerate(JOINTS):
        if not config.q_min[j] <= q[j] <= config.q_max[j]:
            return f"{name} angle {q[j]:+.3f} rad outside its bounds [{config.q_min[j]}, {config.q_max[j]}] rad"
    fastest = int(np.argmax(np.abs(qdot)))
    if abs(qdot[fastest]) > config.max_rate:
        return f"{JOINTS[fastest]} rate {qdot[fastest]:+.2f} rad/s beyond +-{config.max_rate:.2f} rad/s"
    for j in range(3):
        gap = abs(reading.angle[j] - reading.angle[j + 3])
        if gap > config.max_leg_asymmetry:
            return (
                f"left and right {JOINTS[j]} differ by {gap:.3f} rad (> {config.max_leg_asymmetry}): "
                "check directions, zero offsets and the horns"
            )
    hottest = int(np.argmax(reading.temperature))
    if reading.temperature[hottest] > config.temperature_limit:
        return (
            f"servo {SERVO_NAMES[hottest]} at {reading.temperature[hottest]:.0f} degC, above the limit of "
            f"{config.temperature_limit} degC: let it cool down"
        )
    weakest = int(np.argmin(reading.input_voltage))
    if reading.input_voltage[weakest] < config.min_input_voltage:
        return (
            f"servo {SERVO_NAMES[weakest]} input voltage {reading.input_voltage[weakest]:.1f} V below "
            f"{config.min_input_voltage} V: check the power supply"
        )
    if reading.alert:
        return "a servo reports a hardware error (alert bit): read Hardware Error Status (70), reboot the servo"
    return None


class SignalGuard:
    """While active, SIGINT, SIGTERM and SIGHUP first call ``stop`` (torque off), then the handler that was there.

    Under ``mpmlctl`` that handler raises a KeyboardInterrupt (``mpmlctl/cli/app.py``), so a run saves its
    checkpoint and exits 128 + the signal. Without one, SIGINT raises KeyboardInterrupt and SIGTERM and
    SIGHUP raise SystemExit(128 + signal), so ``finally`` blocks and context managers still run. A signal
    that was ignored (``nohup``) stays ignored. Only the main thread can install handlers; elsewhere the
    guard does nothing.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self, stop: Callable[[], None]) -> None:
        self._stop = stop
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        try:
            self._stop()
        finally:
            previous = self._previous.get(signum)
            if callable(previous):
                previous(signum, frame)
            elif signum == signal.SIGINT:
                raise KeyboardInterrupt
            else:
                raise SystemExit(128 + signum)

    def __enter__(self) -> SignalGuard:
        if threading.current_thread() is threading.main_thread() and not self._previous:
            for signum in self.SIGNALS:
                if signal.getsignal(signum) is not signal.SIG_IGN:
                    self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        for signum, handler in self._previous.items():
            if signal.getsignal(signum) == self._handle:  # a handler set on top of ours stays
                signal.signal(signum, handler)
        self._previous.clear()
