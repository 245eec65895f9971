"""The Dynamixel plant against the emulated bus on a pty (pybullet physics behind it, thermal friction)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from dxl_emulated import STANDING, Hold, Launcher, fast_config
from mpmlctl_plugins.plants.dynamixel import DynamixelConfig, DynamixelPlant, check, scan

from mpmlctl.conformance import check_plant
from mpmlctl.contracts import Plant
from mpmlctl.emulator import ServoSpec
from mpmlctl.emulator import control_table as ct
from mpmlctl.errors import ActionError, HardwareError


def test_meets_the_plant_protocol_and_reports_its_nature(launch: Launcher) -> None:
    emu = launch()
    with DynamixelPlant(fast_config(emu.port)) as plant:
        assert isinstance(plant, Plant)
        assert plant.realtime and not plant.teleports and plant.dt == 0.03
        state = plant.snapshot()
        plant.restore(state)
        assert plant.stats["steps"] == 0


def test_passes_the_plant_conformance_check(launch: Launcher) -> None:
    emu = launch()
    check_plant(DynamixelPlant, fast_config(emu.port))
    assert not any(emu.torque().values())


def test_setup_configures_pwm_mode_and_watchdog_with_torque_off(launch: Launcher) -> None:
    emu = launch()
    plant = DynamixelPlant(fast_config(emu.port, pwm_limit=800))
    try:
        for servo_id in range(1, 8):
            assert emu.ask("get", servo_id, "operating_mode") == ct.OperatingMode.PWM
            assert emu.ask("get", servo_id, "bus_watchdog") == 5
            assert emu.ask("get", servo_id, "pwm_limit") == 800
            assert emu.ask("get", servo_id, "return_delay_time") == 0  # factory 250 (500 us per reply)
        assert not any(emu.torque().values())
    finally:
        plant.close()


def test_a_missing_servo_is_a_clear_error_before_torque_is_enabled(launch: Launcher) -> None:
    specs = [s for s in DynamixelConfig().servo_specs() if s.servo_id != 5]
    emu = launch(specs)
    with pytest.raises(HardwareError, match=r"right_knee \(ID 5\) do not answer.*torque was not enabled"):
        DynamixelPlant(fast_config(emu.port, retries=1))
    assert not any(emu.torque().values())


def test_a_wrong_model_is_refused(launch: Launcher) -> None:
    specs = [
        ServoSpec(
            s.servo_id,
            s.joint,
            s.direction,
            s.zero_offset,
            s.name,
            ct.MODEL_XM430_W350 if s.servo_id == 2 else s.model_number,
        )
        for s in DynamixelConfig().servo_specs()
    ]
    emu = launch(specs)
    with pytest.raises(HardwareError, match=r"left_knee \(ID 2\) is model 1020 \(XM430-W350\), expected 1030"):
        DynamixelPlant(fast_config(emu.port))
    assert not any(emu.torque().values())


def test_nan_action_is_refused_before_anything_is_sent(launch: Launcher) -> None:
    emu = launch()
    with DynamixelPlant(fast_config(emu.port)) as plant:
        plant.reset(STANDING)
        before = emu.ask("packets")
        with pytest.raises(ActionError, match="finite"):
            plant.step(np.array([0.0, np.nan, 0.0, 0.0]))
        with pytest.raises(ActionError, match="shape"):
            plant.step(np.zeros(3))
        assert emu.ask("packets") == before
        plant.step(np.zeros(4))  # still usable afterwards
        assert emu.ask("packets") > before


def test_voltage_becomes_clipped_goal_pwm_through_the_input_voltage(launch: Launcher) -> None:
    emu = launch()
    with DynamixelPlant(fast_config(emu.port, shoulder="learned", pwm_limit=600)) as plant:
        plant.reset(STANDING)
        plant.step(np.array([3.0, -1.2, 50.0, 0.5]))
        # 12.0 V supply: 3 V -> 221; right leg servos are mirrored (direction -1); 50 V clips to the PWM limit
        assert emu.ask("get", 1, "goal_pwm") == round(3.0 / 12.0 * 885)
        assert emu.ask("get", 4, "goal_pwm") == -round(3.0 / 12.0 * 885)
        assert emu.ask("get", 2, "goal_pwm") == round(-1.2 / 12.0 * 885)
        assert emu.ask("get", 3, "goal_pwm") == 600
        assert emu.ask("get", 6, "goal_pwm") == -600
        assert emu.ask("get", 7, "goal_pwm") == round(0.5 / 12.0 * 885)


def test_dry_run_reads_but_never_enables_torque_or_commands(launch: Launcher) -> None:
    emu = launch()
    with DynamixelPlant(fast_config(emu.port, dry_run=True)) as plant:
        obs = plant.reset(np.zeros(4))  # far away: a dry run does not drive there
        assert obs.q == pytest.approx(STANDING, abs=0.01)
        for _ in range(5):
            obs = plant.step(np.full(4, 5.0))
        assert obs.q == pytest.approx(STANDING, abs=0.01)
        assert not any(emu.torque().values())
        assert all(emu.ask("get", i, "goal_pwm") == 0 for i in range(1, 8))


def test_an_episode_of_300_steps_runs_in_real_time(launch: Launcher) -> None:
    emu = launch()
    with DynamixelPlant(fast_config(emu.port)) as plant:
        obs = plant.reset(STANDING)
        hold = Hold()
        assert obs.time == 0.0
        start_read = plant.read_time
        assert obs.q == pytest.approx(STANDING, abs=0.05)
        assert any(emu.torque().values())
        start = time.monotonic()
        times = []
        for _ in range(300):
            obs = plant.step(hold(obs))
            times.append(plant.read_time)
        elapsed = time.monotonic() - start
        stats = dict(plant.stats)
    assert not any(emu.torque().values())  # close() switched torque off
    assert stats["steps"] == 300
    assert obs.time == pytest.approx(300 * 0.03)  # periods since the reset
    assert times[0] - start_read == pytest.approx(0.03, abs=0.03 * stats["late_steps"] + 0.01)
    assert stats["late_steps"] <= 30, stats  # 10 %: the shared test machine stalls processes
    assert 300 * 0.03 - 0.05 <= elapsed <= 300 * 0.03 + 0.03 * stats["late_steps"] + 0.5
    periods = np.diff(times)
    assert np.all(periods > 0.0)  # every observation is a new read
    assert np.median(periods) == pytest.approx(0.03, abs=0.002)
    assert obs.q == pytest.approx(STANDING, abs=0.15)
    assert obs.temperature > 20.0


def test_scan_and_check(launch: Launcher) -> None:
    specs = [s for s in DynamixelConfig().servo_specs() if s.servo_id != 7]
    emu = launch(specs)
    found = scan(emu.port)
    assert [s.id for s in found] == [1, 2, 3, 4, 5, 6]
    assert all(s.model == "XM430-W210" and s.firmware == 45 and s.input_voltage == 12.0 for s in found)
    assert found[0].position == pytest.approx(STANDING[0], abs=0.01)  # left ankle, direction +1, offset 0
    assert found[3].position == pytest.approx(-STANDING[0], abs=0.01)  # right ankle is mirrored
    assert not any(s.torque_enabled for s in found)
    problems = check(fast_config(emu.port, retries=1))
    assert len(problems) == 1 and problems[0].startswith("shoulder (ID 7): no answer")
