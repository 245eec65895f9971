"""ServoBus against the emulator in this process: retries, counters, and no data from a failed attempt."""

from __future__ import annotations

import pytest
from mpmlctl_plugins.plants.dynamixel.bus import BusError, ServoBus, ServoRefusedError

from mpmlctl.emulator import Emulator, FaultConfig, ServoSpec
from mpmlctl.emulator import control_table as ct

IDS = [1, 2, 3]


def _bus(port: str, retries: int = 3) -> ServoBus:
    bus = ServoBus(port, 1_000_000, retries=retries, latency_timer_ms=2.0)
    bus.open()
    return bus


def test_sync_read_returns_every_servo_and_counts_nothing_on_a_clean_bus() -> None:
    with Emulator([ServoSpec(i, 0) for i in IDS]) as emu:
        emu.servos[2].set(ct.PRESENT_POSITION, 1000)
        bus = _bus(emu.port)
        data, errors = bus.sync_read(IDS, ct.SENSOR_START, ct.SENSOR_LENGTH)
        bus.close()
    assert sorted(data) == IDS and all(len(d) == ct.SENSOR_LENGTH for d in data.values())
    offset = ct.PRESENT_POSITION.address - ct.SENSOR_START
    assert ct.decode(ct.PRESENT_POSITION, data[2][offset : offset + 4]) == 1000
    assert errors == 0
    assert not any(bus.stats.values())


def test_lost_replies_are_retried_and_counted() -> None:
    with Emulator([ServoSpec(i, 0) for i in IDS], faults=FaultConfig(drop_probability=0.3, seed=1)) as emu:
        bus = _bus(emu.port, retries=20)
        for _ in range(20):
            data, _ = bus.sync_read(IDS, ct.SENSOR_START, ct.SENSOR_LENGTH)
            assert sorted(data) == IDS
        bus.close()
    assert bus.stats["dropped_replies"] > 0
    assert bus.stats["retries"] == bus.stats["dropped_replies"] + bus.stats["corrupt_packets"]


def test_a_bus_that_never_answers_raises_instead_of_returning_old_data() -> None:
    with Emulator([ServoSpec(i, 0) for i in IDS]) as emu:
        bus = _bus(emu.port, retries=2)
        bus.sync_read(IDS, ct.SENSOR_START, ct.SENSOR_LENGTH)  # a good read first
        emu.faults.mute()
        with pytest.raises(BusError, match="failed after 2 retries"):
            bus.sync_read(IDS, ct.SENSOR_START, ct.SENSOR_LENGTH)
        assert bus.stats["dropped_replies"] == 3 and bus.stats["retries"] == 2
        bus.close()


def test_an_error_status_names_the_servo_and_the_error() -> None:
    with Emulator([ServoSpec(1, 0)]) as emu:
        bus = _bus(emu.port)
        bus.write_field(1, ct.TORQUE_ENABLE, 1)
        with pytest.raises(ServoRefusedError, match=r"servo 1 refused writing operating_mode=16: access error"):
            bus.write_field(1, ct.OPERATING_MODE, 16)
        bus.close()
