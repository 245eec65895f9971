"""Servos moved by the pybullet plant: PWM -> voltage -> plant -> present values, mirrored per leg."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from mpmlctl.emulator import SITTING, Emulator, Physics, Servo, ServoSpec, pybullet_plant
from mpmlctl.emulator import control_table as ct

SPECS = [
    ServoSpec(1, 1, direction=1, zero_offset=0.1, name="left_knee"),
    ServoSpec(2, 1, direction=-1, zero_offset=-0.2, name="right_knee"),
    ServoSpec(3, 3, direction=1, name="shoulder"),
]


def _physics() -> tuple[Physics, dict[int, Servo]]:
    servos = {s.servo_id: Servo(s.servo_id) for s in SPECS}
    return Physics(pybullet_plant({"friction": "coulomb"}), servos, SPECS, threading.Lock()), servos


def _horn(servo: Servo) -> float:
    return ct.position_to_rad(servo.get(ct.PRESENT_POSITION))


def test_present_values_mirror_the_plant_state_through_direction_and_offset() -> None:
    _, servos = _physics()
    knee = SITTING[1]
    assert _horn(servos[1]) == pytest.approx(knee + 0.1, abs=ct.RAD_PER_PULSE)
    assert _horn(servos[2]) == pytest.approx(-knee - 0.2, abs=ct.RAD_PER_PULSE)
    assert _horn(servos[3]) == pytest.approx(SITTING[3], abs=ct.RAD_PER_PULSE)


def test_an_unpowered_robot_holds_still() -> None:
    physics, servos = _physics()
    before = [s.get(ct.PRESENT_POSITION) for s in servos.values()]
    for _ in range(20):
        physics.tick()
    assert physics.steps == 0
    assert [s.get(ct.PRESENT_POSITION) for s in servos.values()] == before


def test_pwm_becomes_joint_voltage_and_moves_both_legs_alike() -> None:
    physics, servos = _physics()
    for servo in servos.values():
        servo.set(ct.OPERATING_MODE, ct.OperatingMode.PWM)
        servo.set(ct.TORQUE_ENABLE, 1)
    # +3 V on the knee joint: the mirrored servo gets the opposite PWM
    servos[1].set(ct.GOAL_PWM, round(3.0 / 12.0 * 885))
    servos[2].set(ct.GOAL_PWM, -round(3.0 / 12.0 * 885))
    u = physics.joint_voltages()
    assert u is not None
    assert u[1] == pytest.approx(3.0, abs=0.02)
    assert u[0] == u[2] == u[3] == 0.0
    q0 = physics.obs.q.copy()
    for _ in range(5):
        obs = physics.tick()
    assert physics.steps == 5
    assert obs.q[1] != q0[1]
    left = _horn(servos[1]) - 0.1
    right = -(_horn(servos[2]) + 0.2)
    assert left == pytest.approx(obs.q[1], abs=ct.RAD_PER_PULSE) and right == pytest.approx(
        left, abs=2 * ct.RAD_PER_PULSE
    )
    rate = ct.velocity_to_rad_s(servos[1].get(ct.PRESENT_VELOCITY))
    assert rate == pytest.approx(obs.qdot[1], abs=ct.RAD_S_PER_VELOCITY_UNIT)
    # current from the motor model, i = (u - Kt G qdot) / R, signed like the servo
    expected = (3.0 - 1.3447 * obs.qdot[1]) / 4.6
    current = servos[1].get(ct.PRESENT_CURRENT) * ct.AMPERE_PER_CURRENT_UNIT
    assert current == pytest.approx(expected, abs=0.01)
    assert servos[2].get(ct.PRESENT_CURRENT) == -servos[1].get(ct.PRESENT_CURRENT)
    assert servos[1].get(ct.PRESENT_TEMPERATURE) == round(obs.temperature)


def test_emulator_runs_physics_on_the_wall_clock() -> None:
    with Emulator(SPECS, plant=pybullet_plant({"friction": "coulomb"})) as emu:
        assert emu.physics is not None
        with emu.lock:
            for servo in emu.servos.values():
                servo.set(ct.OPERATING_MODE, ct.OperatingMode.PWM)
                servo.set(ct.TORQUE_ENABLE, 1)
        start = time.monotonic()
        time.sleep(0.6)
        elapsed = time.monotonic() - start
        steps = emu.physics.steps
    assert steps == pytest.approx(elapsed / 0.03, abs=4)
    assert np.isfinite(emu.physics.obs.q).all()
