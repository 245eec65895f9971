"""Moves the emulated servos with a simulated plant, in real time.

Every plant period (0.03 s for Leo): the Goal PWM of every servo becomes a motor voltage
(Goal PWM / 885 x supply voltage, 0 when torque is off), the voltages of the servos on one joint
(left and right leg) are averaged into the joint voltage of the one-leg model, the plant steps, and
the plant's state is written back into every servo's present values (position and velocity mirrored
to both legs through each servo's direction and zero offset, current from the motor model
i = (u - Kt G qdot) / R, temperature from the plant's observation).

While every servo has torque off the plant is not stepped: the gearbox (212.6:1) holds an unpowered
Leo in place, which is what the real robot does on its static friction.
"""

from __future__ import annotations

import importlib
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mpmlctl.contracts import FloatArray, Observation, Plant
from mpmlctl.emulator.servo import Servo, ServoSpec
from mpmlctl.errors import ConfigError
from mpmlctl.leo import params

N_JOINTS = 4
MAX_CATCH_UP = 5
SITTING = (1.0586571916803691, -2.1266836153365212, 1.2680264236561250, -0.26)
"""Leo's sitting start pose (FACTS section 3): where an unpowered robot rests."""


def pybullet_plant(options: Mapping[str, Any] | None = None) -> Plant:
    """The ``pybullet`` plant plugin built from ``options`` (keys of its Config), loaded by the registry."""
    registry = importlib.import_module("mpmlctl.registry")
    cls = registry.load_plugin("plants", "pybullet")
    plant: Plant = cls(cls.Config(**dict(options or {})))
    return plant


class Physics:
    """Couples servos to a plant: ``tick()`` advances one plant period, ``run()`` ticks on the wall clock."""

    def __init__(
        self,
        plant: Plant,
        servos: Mapping[int, Servo],
        specs: Sequence[ServoSpec],
        lock: threading.Lock,
        initial_q: Sequence[float] = SITTING,
    ) -> None:
        joints = {spec.joint for spec in specs}
        if not joints <= set(range(N_JOINTS)):
            raise ConfigError(f"servo joints must be in 0..3 (ankle, knee, hip, arm), got {sorted(joints)}")
        self.plant = plant
        self.servos = servos
        self.specs = list(specs)
        self.lock = lock
        self.steps = 0
        q0 = np.asarray(initial_q, dtype=np.float64)
        with lock:
            self.obs = plant.reset(q0)
            self._write_back(self.obs, np.zeros(N_JOINTS))

    def joint_voltages(self) -> FloatArray | None:
        """Mean voltage per joint (V), or None while no servo has torque on."""
        if not any(self.servos[s.servo_id].torque_enabled for s in self.specs):
            return None
        sums = np.zeros(N_JOINTS)
        counts = np.zeros(N_JOINTS)
        for spec in self.specs:
            sums[spec.joint] += spec.direction * self.servos[spec.servo_id].drive_voltage
            counts[spec.joint] += 1
        return np.where(counts > 0, sums / np.maximum(counts, 1), 0.0)

    def tick(self) -> Observation:
        """One plant period. The servos' own timers (watchdog, overheating) are ticked by the bus thread,
        after it has read all pending input: a stalled emulator must not blame the client for its stall."""
        with self.lock:
            u = self.joint_voltages()
        if u is not None:
            obs = self.plant.step(u)
            with self.lock:
                self.obs = obs
                self._write_back(obs, u)
            self.steps += 1
        return self.obs

    def _write_back(self, obs: Observation, u: FloatArray) -> None:
        current = (u - params.BACK_EMF * obs.qdot) / params.RESISTANCE
        for spec in self.specs:
            servo = self.servos[spec.servo_id]
            j = spec.joint
            servo.sense(
                angle=spec.direction * obs.q[j] + spec.zero_offset,
                rate=spec.direction * obs.qdot[j],
                current=spec.direction * current[j],
                temperature=obs.temperature,
            )

    def run(self, stop: threading.Event) -> None:
        """Tick every plant period until ``stop`` is set.

        After a stall the missed ticks are caught up (emulated time keeps pace with the wall clock),
        up to ``MAX_CATCH_UP`` periods; a longer stall restarts the schedule.
        """
        period = self.plant.dt
        deadline = time.monotonic() + period
        while not stop.is_set():
            delay = deadline - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            self.tick()
            deadline += period
            if time.monotonic() - deadline > MAX_CATCH_UP * period:
                deadline = time.monotonic() + period
