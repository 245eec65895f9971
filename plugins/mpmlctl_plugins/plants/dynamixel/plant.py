"""Leo on its seven XM430-W210 servos (Dynamixel Protocol 2.0, PWM mode).

## Action (V, shape (4,))
| index | joint | servos | notes |
|---|---|---|---|
| 0 | ankle | left_ankle, right_ankle | the same voltage to both legs |
| 1 | knee | left_knee, right_knee | |
| 2 | hip | left_hip, right_hip | |
| 3 | arm | shoulder | ignored in ``shoulder = "pd"`` mode: a PD holds ``shoulder_target`` |

Each voltage is checked (ActionError if not finite, before anything is sent), clipped to
``+-voltage_limit`` and sent as Goal PWM (100) = u / V_in x 885, V_in the servo's last Present Input
Voltage (144), clipped to ``pwm_limit``; one Sync Write per step.

## Observation
Left/right means of the angles and rates (q = direction x (horn angle - zero_offset)) and the mean
knee-servo temperature, from one Sync Read of 126..146; ``time`` is the number of periods since the
reset times ``dt`` (the wall clock's view is in ``stats`` and ``read_time``).

## Timing (``realtime = True``)
Periods are a fixed grid of ``dt`` anchored at the end of ``reset``. ``step(u)`` sends the command at
once, sleeps to the end of the period, then reads the sensors and returns. Whatever the caller does
between two steps (controller, learner update) is the control delay; it runs after the previous
command went out. A step is *late* when it is called after its period ended, or when its read ends
more than ``late_tolerance`` after it; the grid then restarts from that read. ``stats`` counts them.

## Reset (``teleports = False``)
``reset_mode = "drive"``: torque on, a joint-space PID in voltage drives to q until every
|q - q0| < reset_tolerance and |qdot| < reset_rate_tolerance (HardwareError after reset_timeout).
``"prompt"``: torque off, ``operator_prompt(q)`` waits for an operator to place the robot.

## Safety
See ``docs/hardware.md``: model check at start, torque off on every exit path, fall / bounds /
rate / temperature / voltage / asymmetry limits, communication-loss timeout, Bus Watchdog, dry run.
"""

from __future__ import annotations

import atexit
import logging
import sys
import time
from collections.abc import Callable, Mapping
from types import TracebackType
from typing import ClassVar

import numpy as np

from mpmlctl import interrupts
from mpmlctl.contracts import FloatArray, Observation, State
from mpmlctl.errors import HardwareError, RunError
from mpmlctl_plugins.plants.dynamixel import control_table as ct
from mpmlctl_plugins.plants.dynamixel.bus import BusError, ServoBus
from mpmlctl_plugins.plants.dynamixel.config import SERVO_JOINT, SERVO_NAMES, DynamixelConfig
from mpmlctl_plugins.plants.dynamixel.hw import check, scan
from mpmlctl_plugins.plants.dynamixel.safety import Reading, SignalGuard, checked_action, limit_problem

log = logging.getLogger(__name__)

LEG_JOINTS = 3
LOGGED_LATE_STEPS = 5
"""Late steps logged one by one; after these only every 100th (all are counted in ``stats``)."""
SETTLED_READS = 3
"""Consecutive reads inside the tolerances that count as 'settled' at the start pose."""

STAT_NAMES = (
    "steps",
    "late_steps",
    "retries",
    "corrupt_packets",
    "dropped_replies",
    "port_errors",
    "tx_failures",
    "max_control_delay_ms",
)


def ask_operator(q: FloatArray) -> None:
    """Default ``operator_prompt``: ask on the terminal and wait for Enter."""
    print(
        f"Place Leo at q = {np.round(q, 3).tolist()} rad (ankle, knee, hip, arm), then press Enter.",
        file=sys.stderr,
    )
    input()


class DynamixelPlant:
    """The real Leo. While it is open, SIGINT, SIGTERM and SIGHUP switch torque off first (``SignalGuard``)."""

    Config: ClassVar[type[DynamixelConfig]] = DynamixelConfig
    realtime = True
    teleports = False
    scan = staticmethod(scan)
    """``scan(port, baudrate=1000000) -> list[ServoInfo]``, for ``mpmlctl hw scan`` (torque stays off)."""
    check = staticmethod(check)
    """``check(config) -> list[str]`` of problems between a profile and the bus, for ``mpmlctl hw check``."""

    def __init__(self, config: DynamixelConfig) -> None:
        self.config = config
        self.dt = config.dt
        self.operator_prompt: Callable[[FloatArray], None] = ask_operator
        self._names = list(SERVO_NAMES)
        self._servos = [config.servos.items()[i][1] for i in range(len(SERVO_NAMES))]
        self._ids = [s.id for s in self._servos]
        self._direction = np.array([s.direction for s in self._servos], dtype=np.float64)
        self._offset = np.array([s.zero_offset for s in self._servos], dtype=np.float64)
        self._joint = np.array([SERVO_JOINT[n] for n in SERVO_NAMES])
        self._bus = ServoBus(
            config.port, config.baudrate, retries=config.retries, latency_timer_ms=config.latency_timer_ms
        )
        self._late = 0
        self._steps = 0
        self._max_delay = 0.0
        self._torque_on = False
        self._closed = False
        self._stopped: str | None = None
        self._guard = SignalGuard(self._emergency_stop)
        self._period = 0
        self._resetting = False
        self.read_time = 0.0
        """time.monotonic() of the sensor read behind the last observation, s."""
        self._deadline = 0.0
        self._last_read_end = 0.0
        self._reading: Reading | None = None
        self._bus.open()
        atexit.register(self.close)
        self._guard.__enter__()
        try:
            self._setup()
        except BaseException:
            self.close()
            raise

    # ---- setup
    def _setup(self) -> None:
        """Ping and check every servo, then configure them with torque off. Torque is enabled by reset()."""
        missing = []
        for name, servo_id in zip(self._names, self._ids, strict=True):
            model = self._bus.ping(servo_id)
            if model is None:
                missing.append(f"{name} (ID {servo_id})")
            elif model != self.config.model_number:
                found = ct.MODEL_NAMES.get(model, "unknown model")
                raise HardwareError(
                    f"servo {name} (ID {servo_id}) is model {model} ({found}), expected "
                    f"{self.config.model_number} ({ct.MODEL_NAMES.get(self.config.model_number, '?')}); "
                    "fix plant.model_number or the wiring"
                )
        if missing:
            raise HardwareError(
                f"servo(s) {', '.join(missing)} do not answer on {self.config.port} "
                f"at {self.config.baudrate} bit/s; "
                "check power, cables and IDs (mpmlctl hw scan); torque was not enabled"
            )
        self._torque_off()
        for servo_id in self._ids:
            # EEPROM fields (torque is off): written only when they differ, to spare the EEPROM
            self._ensure(servo_id, ct.OPERATING_MODE, ct.OperatingMode.PWM)
            self._ensure(servo_id, ct.PWM_LIMIT, self.config.pwm_limit)
            self._ensure(servo_id, ct.RETURN_DELAY_TIME, self.config.return_delay_time)
            self._bus.write_field(servo_id, ct.BUS_WATCHDOG, 0)  # clears a watchdog error left from before
            self._bus.write_field(servo_id, ct.BUS_WATCHDOG, self.config.bus_watchdog)
        self._reading = self._read(give_up_at=time.monotonic() + self.config.comm_loss_timeout)

    def _ensure(self, servo_id: int, field: ct.Field, value: int) -> None:
        if self._bus.read_field(servo_id, field) != value:
            self._bus.write_field(servo_id, field, value)

    # ---- context manager and exit paths
    def __enter__(self) -> DynamixelPlant:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Torque off (verified when the bus still answers), release the port and the signals. Idempotent."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        try:
            log.info("close: %s", self._torque_off())
            self._verify_torque_off()
        finally:
            self._bus.close()
            self._guard.__exit__(None, None, None)

    def _emergency_stop(self) -> None:
        if self._closed:
            return
        self._stopped = "stopped by a signal"
        self._bus.interrupt()  # the signal may have arrived in the middle of a transaction
        log.info("stopped by a signal: %s", self._torque_off())

    def _torque_off(self) -> str:
        """Goal PWM 0 and Torque Enable 0 on every servo, as broadcast Sync Writes (nothing to wait for).

        Returns what happened, for messages: only a sent Torque Enable 0 counts as switched off.
        """
        failed = []
        for field in (ct.GOAL_PWM, ct.TORQUE_ENABLE):
            try:
                self._bus.sync_write(field, dict.fromkeys(self._ids, 0))
            except (HardwareError, OSError) as exc:
                log.error("torque off: could not send %s=0: %s", field.name, exc)
                failed.append(field.name)
        was_on, self._torque_on = self._torque_on, False
        if ct.TORQUE_ENABLE.name not in failed:
            return "torque switched off"
        unsent = f"could not send torque off ({', '.join(f'{name}=0' for name in failed)})"
        if not was_on:
            return f"{unsent}, but this plant had not switched torque on"
        return (
            f"{unsent}; the servos' Bus Watchdog, armed at {1000 * self.config.watchdog_s:.0f} ms, stops them "
            "when no packet arrives"
        )

    def _verify_torque_off(self) -> None:
        still_on = []
        for servo_id in self._ids:
            try:
                if self._bus.read_field(servo_id, ct.TORQUE_ENABLE) != 0:
                    still_on.append(servo_id)
            except HardwareError as exc:
                log.error("torque off: servo %d could not be checked: %s", servo_id, exc)
                return
        if still_on:
            log.error("torque off: servos %s still report torque on", still_on)

    def _fail(self, reason: str) -> HardwareError:
        """Torque off, remember why, and build the error to raise."""
        where = "while driving to the start pose" if self._resetting else f"at step {self._period} of the episode"
        self._stopped = f"{reason} {where}"
        return HardwareError(f"{reason} {where}; {self._torque_off()}")

    def _check_running(self) -> None:
        if self._closed:
            raise HardwareError("the Dynamixel plant is closed; create a new one")
        if self._stopped is not None:
            raise HardwareError(f"the Dynamixel plant stopped earlier ({self._stopped}); fix the cause and restart")

    # ---- bus helpers
    def _read(self, give_up_at: float) -> Reading:
        """One Sync Read of 126..146 on all servos; BusError when it fails after its retries."""
        data, errors = self._bus.sync_read(self._ids, ct.SENSOR_START, ct.SENSOR_LENGTH, give_up_at=give_up_at)
        end = time.monotonic()

        def field(f: ct.Field) -> FloatArray:
            start = f.address - ct.SENSOR_START
            return np.array([ct.decode(f, data[i][start : start + f.size]) for i in self._ids], dtype=np.float64)

        horn = (field(ct.PRESENT_POSITION) - ct.POSITION_CENTER) * ct.RAD_PER_PULSE
        reading = Reading(
            angle=self._direction * (horn - self._offset),
            rate=self._direction * field(ct.PRESENT_VELOCITY) * ct.RAD_S_PER_VELOCITY_UNIT,
            temperature=field(ct.PRESENT_TEMPERATURE),
            input_voltage=field(ct.PRESENT_INPUT_VOLTAGE) * ct.VOLT_PER_VOLTAGE_UNIT,
            current=self._direction * field(ct.PRESENT_CURRENT) * ct.AMPERE_PER_CURRENT_UNIT,
            time=end,
            alert=bool(errors & 0x80),
        )
        self._last_read_end = end
        return reading

    def _joint_state(self, reading: Reading) -> tuple[FloatArray, FloatArray]:
        q = np.empty(4)
        qdot = np.empty(4)
        for j in range(4):
            mask = self._joint == j
            q[j] = reading.angle[mask].mean()
            qdot[j] = reading.rate[mask].mean()
        return q, qdot

    def _observe(self, reading: Reading) -> Observation:
        q, qdot = self._joint_state(reading)
        problem = limit_problem(reading, q, qdot, self.config)
        if problem is not None:
            raise self._fail(problem)
        knees = [i for i, n in enumerate(self._names) if n.endswith("knee")]
        return Observation(
            q=q,
            qdot=qdot,
            temperature=float(reading.temperature[knees].mean()),
            time=self._period * self.dt,
        )

    def _sense(self) -> Reading:
        """A fresh reading, or HardwareError (torque off) when the bus is lost for comm_loss_timeout."""
        give_up_at = self._last_read_end + self.config.comm_loss_timeout
        try:
            reading = self._read(give_up_at=max(give_up_at, time.monotonic()))
        except BusError as exc:
            silent = time.monotonic() - self._last_read_end
            raise self._fail(f"communication lost for {silent:.3f} s ({exc})") from exc
        self._reading = reading
        self.read_time = reading.time
        return reading

    def _send(self, u: FloatArray) -> None:
        """Goal PWM for every servo from joint voltages ``u`` (already checked and clipped)."""
        assert self._reading is not None
        v_in = np.maximum(self._reading.input_voltage, 1.0)
        servo_u = self._direction * u[self._joint]
        pwm = np.clip(np.rint(servo_u / v_in * ct.PWM_FULL_SCALE), -self.config.pwm_limit, self.config.pwm_limit)
        command = {servo_id: int(p) for servo_id, p in zip(self._ids, pwm, strict=True)}
        if self.config.dry_run:
            log.info("dry run: would send Goal PWM %s (joint voltages %s V)", command, np.round(u, 3).tolist())
            return
        try:
            if self._bus.take_silence() > 0.5 * self.config.watchdog_s:
                self._rearm_watchdog()  # at half the time: the servos' clocks and ours differ a little
            self._bus.sync_write(ct.GOAL_PWM, command)
        except BusError as exc:
            raise self._fail(f"could not send the command ({exc})") from exc

    def _rearm_watchdog(self) -> None:
        """The bus was silent for a while: clear a Bus Watchdog error (it makes goals read-only), re-arm.

        Two broadcast Sync Writes: nothing to wait for, so a lost reply cannot delay the command.
        """
        self._bus.sync_write(ct.BUS_WATCHDOG, dict.fromkeys(self._ids, 0))
        self._bus.sync_write(ct.BUS_WATCHDOG, dict.fromkeys(self._ids, self.config.bus_watchdog))

    def _voltages(self, u: FloatArray, q: FloatArray, qdot: FloatArray) -> FloatArray:
        v = np.clip(u, -self.config.voltage_limit, self.config.voltage_limit)
        if self.config.shoulder == "pd":
            arm = self.config.shoulder_kp * (self.config.shoulder_target - q[3]) - self.config.shoulder_kd * qdot[3]
            v[3] = float(np.clip(arm, -self.config.voltage_limit, self.config.voltage_limit))
        return v

    def _torque_enable(self) -> None:
        if self.config.dry_run or self._torque_on:
            return
        self._torque_on = True  # before the first write: from here on some servo may hold torque
        try:
            for servo_id in self._ids:
                self._bus.write_field(servo_id, ct.BUS_WATCHDOG, 0)
                self._bus.write_field(servo_id, ct.BUS_WATCHDOG, self.config.bus_watchdog)
                self._bus.write_field(servo_id, ct.GOAL_PWM, 0)
                self._bus.write_field(servo_id, ct.TORQUE_ENABLE, 1)
        except Exception:
            self._torque_off()  # no servo keeps torque that the others did not get
            raise

    # ---- Plant protocol
    def reset(self, q: FloatArray) -> Observation:
        """Bring the robot to ``q`` (rad, shape (4,)) at rest; see the module doc for the two modes."""
        self._check_running()
        target = np.asarray(q, dtype=np.float64)
        if target.shape != (4,) or not np.all(np.isfinite(target)):
            raise HardwareError(f"reset pose must be 4 finite angles (ankle, knee, hip, arm), got {q!r}")
        with interrupts.immediate():  # seconds long: a signal must not wait for the pose or the operator
            reading = self._reach(target)
        self._period = 0
        self._deadline = reading.time + self.dt
        return self._observe(reading)

    def _reach(self, target: FloatArray) -> Reading:
        try:
            if self.config.dry_run:
                log.info("dry run: would switch torque on and drive to q = %s rad", np.round(target, 3).tolist())
                reading = self._sense()
            elif self.config.reset_mode == "prompt":
                self._torque_off()
                self.operator_prompt(target)
                self._sense()
                self._torque_enable()
                reading = self._sense()
            else:
                self._torque_enable()
                self._resetting = True
                reading = self._drive_to(target)
        except BusError as exc:
            raise self._fail(f"servo bus failed ({exc})") from exc
        finally:
            self._resetting = False
        return reading

    def _drive_to(self, target: FloatArray) -> Reading:
        c = self.config
        start = time.monotonic()
        settled = 0
        deadline = start
        integral = np.zeros(4)
        q_start, _ = self._joint_state(self._sense())
        while True:
            reading = self._sense()
            q, qdot = self._joint_state(reading)
            ramp = 1.0 if c.reset_ramp_s == 0.0 else min(1.0, (reading.time - start) / c.reset_ramp_s)
            set_point = q_start + (target - q_start) * (3.0 * ramp**2 - 2.0 * ramp**3)  # smooth start and stop
            self._observe(reading)  # safety limits apply while driving too
            if np.all(np.abs(q - target) < c.reset_tolerance) and np.all(np.abs(qdot) < c.reset_rate_tolerance):
                settled += 1
                if settled >= SETTLED_READS:
                    return reading
            else:
                settled = 0
            if reading.time - start > c.reset_timeout:
                raise self._fail(
                    f"start pose {np.round(target, 3).tolist()} not reached within {c.reset_timeout} s "
                    f"(at {np.round(q, 3).tolist()}); raise reset_kp/reset_voltage or use reset_mode='prompt'"
                )
            error = set_point - q
            if c.reset_ki > 0.0:  # integrate, but never beyond what the voltage limit can use (anti-windup)
                integral = np.clip(
                    integral + error * self.dt, -c.reset_voltage / c.reset_ki, c.reset_voltage / c.reset_ki
                )
            u = np.clip(
                c.reset_kp * error + c.reset_ki * integral - c.reset_kd * qdot,
                -c.reset_voltage,
                c.reset_voltage,
            )
            self._send(np.clip(u, -c.voltage_limit, c.voltage_limit))
            deadline += self.dt
            time.sleep(max(0.0, deadline - time.monotonic()))

    def step(self, u: FloatArray) -> Observation:
        """Send ``u`` now, wait for the period's end, read; see the module doc."""
        action = checked_action(u)  # before anything touches the bus
        self._check_running()
        if self._reading is None or (not self._torque_on and not self.config.dry_run):
            raise HardwareError("step() before reset(): call reset(q) to enable torque and start an episode")
        called = time.monotonic()
        self._max_delay = max(self._max_delay, called - self._reading.time)
        q_prev, qdot_prev = self._joint_state(self._reading)
        self._send(self._voltages(action, q_prev, qdot_prev))
        late = called > self._deadline
        time.sleep(max(0.0, self._deadline - time.monotonic()))
        reading = self._sense()
        late = late or reading.time > self._deadline + self.config.late_tolerance
        self._steps += 1
        self._period += 1
        if late:
            self._late += 1
            if self._late <= LOGGED_LATE_STEPS or self._late % 100 == 0:
                log.warning(
                    "late step %d: read ended %.1f ms after the period's end (%d late so far%s)",
                    self._steps,
                    1000.0 * (reading.time - self._deadline),
                    self._late,
                    "; only every 100th is logged from now on" if self._late == LOGGED_LATE_STEPS else "",
                )
            self._deadline = reading.time + self.dt
        else:
            self._deadline += self.dt
        return self._observe(reading)

    @property
    def stats(self) -> Mapping[str, float]:
        """Counters since construction: steps, late_steps, retries, corrupt_packets, dropped_replies, ..."""
        counters: dict[str, float] = {k: float(v) for k, v in self._bus.stats.items()}
        counters.update(
            steps=float(self._steps),
            late_steps=float(self._late),
            max_control_delay_ms=1000.0 * self._max_delay,
        )
        return {name: counters[name] for name in STAT_NAMES}

    def snapshot(self) -> State:
        """The counters (so a resumed run keeps counting); the robot's physical state cannot be stored."""
        return {"stats": np.array([self.stats[name] for name in STAT_NAMES], dtype=np.float64)}

    def restore(self, state: State) -> None:
        values = state.get("stats")
        if values is None or values.shape != (len(STAT_NAMES),):
            raise RunError(f"Dynamixel plant state needs 'stats' of shape ({len(STAT_NAMES)},)")
        named = dict(zip(STAT_NAMES, values.tolist(), strict=True))
        self._steps, self._late = int(named["steps"]), int(named["late_steps"])
        self._max_delay = named["max_control_delay_ms"] / 1000.0
        for key in self._bus.stats:
            self._bus.stats[key] = int(named[key])
