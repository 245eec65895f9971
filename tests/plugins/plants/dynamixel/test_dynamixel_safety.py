"""Safety of the Dynamixel plant, read back from the emulated control tables over the real pty."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
from dxl_emulated import STANDING, Hold, Launcher, fast_config
from mpmlctl_plugins.plants.dynamixel import DynamixelPlant

from mpmlctl.errors import HardwareError
from mpmlctl.interrupts import Interrupted, deferred, signals_interrupt


@pytest.mark.parametrize(
    ("signum", "raised"),
    [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, SystemExit), (signal.SIGHUP, SystemExit)],
    ids=["SIGINT", "SIGTERM", "SIGHUP"],
)
def test_a_signal_mid_episode_switches_torque_off(launch: Launcher, signum: int, raised: type[BaseException]) -> None:
    emu = launch()
    previous = signal.getsignal(signum)
    plant = DynamixelPlant(fast_config(emu.port))  # guarded from construction on, not only inside a with block
    with pytest.raises(raised) as caught:
        obs = plant.reset(STANDING)
        hold = Hold()
        assert all(emu.torque().values())
        timer = threading.Timer(0.3, os.kill, (os.getpid(), signum))
        timer.start()
        for _ in range(100):
            obs = plant.step(hold(obs))
        pytest.fail("the signal did not interrupt the episode")
    assert not any(emu.torque().values()), "the handler itself switched torque off: the plant is not closed yet"
    if raised is SystemExit:
        assert caught.value.code == 128 + signum
    plant.close()
    assert signal.getsignal(signum) is previous  # handler restored


def test_a_signal_calls_the_previous_handler_after_torque_off(launch: Launcher) -> None:
    emu = launch()
    torque_when_called: list[bool] = []

    class PreviousHandlerError(Exception):
        pass

    def previous(signum: int, frame: object) -> None:
        torque_when_called.append(any(emu.torque().values()))
        raise PreviousHandlerError

    old = signal.signal(signal.SIGTERM, previous)
    try:
        with DynamixelPlant(fast_config(emu.port)) as plant:
            plant.reset(STANDING)
            with pytest.raises(PreviousHandlerError):
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1.0)
            assert signal.getsignal(signal.SIGTERM) != previous  # still guarded until closed
        assert torque_when_called == [False]
        assert signal.getsignal(signal.SIGTERM) is previous
    finally:
        signal.signal(signal.SIGTERM, old)


def test_an_ignored_signal_stays_ignored(launch: Launcher) -> None:
    emu = launch()
    old = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # what nohup does
    try:
        with DynamixelPlant(fast_config(emu.port)) as plant:
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            obs = plant.reset(STANDING)
            os.kill(os.getpid(), signal.SIGHUP)
            plant.step(Hold()(obs))  # still running
            assert all(emu.torque().values())
    finally:
        signal.signal(signal.SIGHUP, old)


def test_silence_on_the_bus_stops_within_the_loss_timeout(launch: Launcher) -> None:
    emu = launch()
    with DynamixelPlant(fast_config(emu.port, comm_loss_timeout=0.1)) as plant:
        obs = plant.reset(STANDING)
        hold = Hold()
        for _ in range(5):
            obs = plant.step(hold(obs))
        emu.ask("mute")  # the servos still obey, but no status packet comes back
        muted = time.monotonic()
        with pytest.raises(HardwareError, match=r"communication lost for .* torque switched off"):
            for _ in range(20):
                obs = plant.step(hold(obs))
        took = time.monotonic() - muted
        assert took < 0.1 + 0.03 + 0.1  # loss timeout + one period + one attempt and the torque-off writes
        assert not any(emu.torque().values())  # the broadcast torque off reached the servos
        with pytest.raises(HardwareError, match="stopped earlier"):
            plant.step(np.zeros(4))


def test_a_vanished_port_is_a_hardware_error(launch: Launcher) -> None:
    emu = launch()
    with DynamixelPlant(fast_config(emu.port)) as plant:
        obs = plant.reset(STANDING)
        hold = Hold()
        emu.ask("vanish")
        start = time.monotonic()
        # The loss shows on whichever comes first after the port closed: the next command or the next read.
        lost = r"(communication lost|could not send the command).*"
        off = r"could not send torque off \(.*torque_enable=0\); the servos' Bus Watchdog, armed at 100 ms, stops them"
        with pytest.raises(HardwareError, match=lost + off) as caught:
            for _ in range(20):
                obs = plant.step(hold(obs))
        assert "torque switched off" not in str(caught.value)  # it was not: the port is gone
        assert time.monotonic() - start < 0.5
        assert plant.stats["port_errors"] > 0


def test_a_fall_switches_torque_off(launch: Launcher) -> None:
    emu = launch()
    with DynamixelPlant(fast_config(emu.port)) as plant:
        obs = plant.reset(STANDING)
        lean_hold = Hold(STANDING + np.array([0.0, 0.0, 1.2, 0.0]))  # the hip pitches the torso forward
        with pytest.raises(HardwareError, match=r"fall: torso pitch \+1\.\d+ rad beyond .* torque switched off"):
            for _ in range(200):
                obs = plant.step(lean_hold(obs))
        assert not any(emu.torque().values())


def test_a_joint_outside_its_bounds_stops(launch: Launcher) -> None:
    emu = launch()
    narrow = (STANDING[1] - 0.3, STANDING[1] + 0.01)
    q_min = (-1.67, narrow[0], -0.71, -3.1)
    q_max = (1.55, narrow[1], 2.63, 0.46)
    with DynamixelPlant(fast_config(emu.port, q_min=q_min, q_max=q_max)) as plant:
        obs = plant.reset(STANDING)
        hold = Hold(STANDING + np.array([0.0, 0.3, 0.0, 0.0]))
        with pytest.raises(HardwareError, match=r"knee angle .* outside its bounds"):
            for _ in range(100):
                obs = plant.step(hold(obs))
        assert not any(emu.torque().values())


def test_an_overheated_servo_stops(launch: Launcher) -> None:
    emu = launch()
    with DynamixelPlant(fast_config(emu.port, temperature_limit=10.0)) as plant:
        with pytest.raises(HardwareError, match=r"degC, above the limit of 10.0 degC"):
            plant.reset(STANDING)
        assert not any(emu.torque().values())


def test_corrupt_and_dropped_replies_are_survived_counted_and_never_stale(launch: Launcher) -> None:
    emu = launch(faults={"corrupt_probability": 0.01, "drop_probability": 0.05, "seed": 3})
    with DynamixelPlant(fast_config(emu.port)) as plant:
        obs = plant.reset(STANDING)
        hold = Hold()
        times = [plant.read_time]
        for _ in range(120):
            obs = plant.step(hold(obs))
            times.append(plant.read_time)
        stats = dict(plant.stats)
    dropped, corrupted = emu.ask("faults")
    assert dropped > 0 and corrupted > 0
    assert stats["dropped_replies"] >= 1 and stats["corrupt_packets"] >= 1
    # the plant sees at most the injected faults: an attempt stops at its first bad reply
    assert stats["dropped_replies"] + stats["corrupt_packets"] <= dropped + corrupted
    assert stats["retries"] >= stats["dropped_replies"] + stats["corrupt_packets"] - 1
    assert np.all(np.diff(times) > 0.0)  # each observation is a fresh read


def test_a_pause_longer_than_the_bus_watchdog_is_recovered_before_commanding(launch: Launcher) -> None:
    emu = launch()
    with DynamixelPlant(fast_config(emu.port, bus_watchdog=3)) as plant:
        plant.reset(STANDING)
        time.sleep(0.25)  # 60 ms watchdog: the servos stop and lock their goals
        assert emu.ask("get", 1, "bus_watchdog") == -1
        plant.step(np.array([1.0, 0.0, 0.0, 0.0]))
        assert emu.ask("get", 1, "bus_watchdog") == 3  # cleared and re-armed before the command
        assert emu.ask("get", 1, "goal_pwm") == round(1.0 / 12.0 * 885)


def test_a_signal_at_the_operator_prompt_stops_at_once_while_lock_step_defers_signals(launch: Launcher) -> None:
    emu = launch()
    waited: list[str] = []

    def operator_who_never_answers(q: object) -> None:
        time.sleep(5.0)
        waited.append("the whole prompt")

    config = fast_config(emu.port, reset_mode="prompt")
    with signals_interrupt(), deferred(), pytest.raises(Interrupted), DynamixelPlant(config) as plant:
        plant.operator_prompt = operator_who_never_answers
        threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT)).start()
        plant.reset(STANDING)
    assert waited == [] and not any(emu.torque().values())
