"""The emulated bus on a real pty, with dynamixel-sdk as the client (no mocked port anywhere)."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import dynamixel_sdk as sdk
import pytest
import serial

from mpmlctl.emulator import Emulator, FaultConfig, ServoSpec, serve
from mpmlctl.emulator import control_table as ct
from mpmlctl.emulator.protocol import ErrorCode, Instruction, PacketParser, build_packet
from mpmlctl.errors import ConfigError

IDS = (1, 2, 3)
LED = ct.BY_NAME["led"].address


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    with Emulator([ServoSpec(i, 0) for i in IDS]) as emu:
        yield emu


@pytest.fixture
def port(emulator: Emulator) -> Iterator[sdk.PortHandler]:
    handler = sdk.PortHandler(emulator.port)
    assert handler.openPort()
    yield handler
    handler.closePort()


PH = sdk.PacketHandler(2.0)


def test_ping_answers_model_and_misses_unknown_ids(port: sdk.PortHandler) -> None:
    assert PH.ping(port, 2) == (ct.MODEL_XM430_W210, sdk.COMM_SUCCESS, 0)
    assert PH.ping(port, 9)[1] == sdk.COMM_RX_TIMEOUT
    found, result = PH.broadcastPing(port)
    assert result == sdk.COMM_SUCCESS
    assert found == {i: [ct.MODEL_XM430_W210, 45] for i in IDS}


def test_read_and_write(port: sdk.PortHandler, emulator: Emulator) -> None:
    assert PH.read1ByteTxRx(port, 1, ct.OPERATING_MODE.address) == (3, sdk.COMM_SUCCESS, 0)
    assert PH.write1ByteTxRx(port, 1, ct.OPERATING_MODE.address, 16) == (sdk.COMM_SUCCESS, 0)
    assert emulator.servos[1].get(ct.OPERATING_MODE) == 16
    assert PH.read1ByteTxRx(port, 1, ct.OPERATING_MODE.address)[0] == 16
    assert PH.read2ByteTxRx(port, 3, ct.MODEL_NUMBER.address)[0] == 1030
    assert PH.read2ByteTxRx(port, 3, ct.PRESENT_INPUT_VOLTAGE.address)[0] == 120  # 12.0 V in 0.1 V


def test_eeprom_write_while_torque_on_is_an_access_error(port: sdk.PortHandler, emulator: Emulator) -> None:
    assert PH.write1ByteTxRx(port, 2, ct.TORQUE_ENABLE.address, 1) == (sdk.COMM_SUCCESS, 0)
    assert PH.write1ByteTxRx(port, 2, ct.OPERATING_MODE.address, 16) == (sdk.COMM_SUCCESS, ErrorCode.ACCESS)
    assert emulator.servos[2].get(ct.OPERATING_MODE) == 3
    assert PH.write1ByteTxRx(port, 2, ct.TORQUE_ENABLE.address, 0) == (sdk.COMM_SUCCESS, 0)
    assert PH.write1ByteTxRx(port, 2, ct.OPERATING_MODE.address, 16) == (sdk.COMM_SUCCESS, 0)


def test_write_errors(port: sdk.PortHandler, emulator: Emulator) -> None:
    pwm_limit = ct.PWM_LIMIT.address
    assert PH.write2ByteTxRx(port, 1, pwm_limit, 886)[1] == ErrorCode.DATA_RANGE
    assert PH.write1ByteTxRx(port, 1, ct.OPERATING_MODE.address, 2)[1] == ErrorCode.DATA_RANGE
    assert PH.write2ByteTxRx(port, 1, ct.MODEL_NUMBER.address, 1)[1] == ErrorCode.ACCESS  # read only
    assert PH.write1ByteTxRx(port, 1, ct.PWM_LIMIT.address, 1)[1] == ErrorCode.DATA_LENGTH  # half a field
    assert PH.write2ByteTxRx(port, 1, pwm_limit, 300) == (sdk.COMM_SUCCESS, 0)
    assert PH.write2ByteTxRx(port, 1, ct.GOAL_PWM.address, 301)[1] == ErrorCode.DATA_LIMIT  # beyond PWM Limit
    assert PH.write2ByteTxRx(port, 1, ct.GOAL_PWM.address, (-300) & 0xFFFF) == (sdk.COMM_SUCCESS, 0)
    assert emulator.servos[1].get(ct.GOAL_PWM) == -300


def test_sync_read_sync_write_and_bulk_read(port: sdk.PortHandler, emulator: Emulator) -> None:
    writer = sdk.GroupSyncWrite(port, PH, ct.GOAL_PWM.address, 2)
    for servo_id, value in zip(IDS, (100, -200, 300), strict=True):
        assert writer.addParam(servo_id, list(ct.encode(ct.GOAL_PWM, value)))
    assert writer.txPacket() == sdk.COMM_SUCCESS
    time.sleep(0.05)
    assert [emulator.servos[i].get(ct.GOAL_PWM) for i in IDS] == [100, -200, 300]

    reader = sdk.GroupSyncRead(port, PH, ct.GOAL_PWM.address, 2)
    for servo_id in IDS:
        reader.addParam(servo_id)
    assert reader.txRxPacket() == sdk.COMM_SUCCESS
    assert [reader.getData(i, ct.GOAL_PWM.address, 2) for i in IDS] == [100, (-200) & 0xFFFF, 300]

    bulk = sdk.GroupBulkRead(port, PH)
    assert bulk.addParam(1, ct.MODEL_NUMBER.address, 2)
    assert bulk.addParam(3, ct.PRESENT_POSITION.address, 4)
    assert bulk.txRxPacket() == sdk.COMM_SUCCESS
    assert bulk.getData(1, ct.MODEL_NUMBER.address, 2) == 1030
    assert bulk.getData(3, ct.PRESENT_POSITION.address, 4) == 2048


def test_byte_stuffing_of_a_value_containing_ff_ff_fd(port: sdk.PortHandler, emulator: Emulator) -> None:
    homing_offset = ct.BY_NAME["homing_offset"]
    value = -131073  # Homing Offset (20, 4 bytes), little-endian FF FF FD FF: a header inside the parameters
    raw = ct.encode(homing_offset, value)
    assert raw[:3] == b"\xff\xff\xfd"
    # Client -> servo: a correctly stuffed Write. (dynamixel-sdk 4.1.0 cannot send one: its addStuffing
    # builds the stuffed packet in a new list that txPacket never sees.)
    packet = build_packet(2, Instruction.WRITE, ct.encode(ct.ID, 20) + b"\x00" + raw)
    assert b"\xff\xff\xfd\xfd" in packet
    with serial.Serial(emulator.port, timeout=0.5) as client:
        client.write(packet)
        reply = PacketParser().feed(client.read(11))
    assert reply[0].params == bytes([ErrorCode.NONE])
    assert emulator.servos[2].get(homing_offset) == value
    # Servo -> client: the status packet carrying the value is stuffed, and the SDK unstuffs it.
    data, result, error = PH.readTxRx(port, 2, homing_offset.address, 4)
    assert (bytes(data), result, error) == (raw, sdk.COMM_SUCCESS, 0)


def test_crc_error_gets_a_crc_error_status(emulator: Emulator) -> None:
    with serial.Serial(emulator.port, timeout=0.5) as raw:
        packet = bytearray(build_packet(1, Instruction.PING))
        packet[-2] ^= 0xFF
        raw.write(bytes(packet))
        reply = PacketParser().feed(raw.read(11))
    assert len(reply) == 1 and reply[0].crc_ok
    assert reply[0].params[0] == ErrorCode.CRC
    assert emulator.crc_errors == 1


def test_unknown_instruction_is_an_instruction_error(emulator: Emulator) -> None:
    with serial.Serial(emulator.port, timeout=0.5) as raw:
        raw.write(build_packet(3, 0x7E))
        reply = PacketParser().feed(raw.read(11))
    assert reply[0].params[0] == ErrorCode.INSTRUCTION


def test_status_return_level_one_answers_reads_only(port: sdk.PortHandler) -> None:
    # the new level already applies to the status of the write that sets it
    assert PH.write1ByteTxRx(port, 1, ct.STATUS_RETURN_LEVEL.address, 1)[0] == sdk.COMM_RX_TIMEOUT
    assert PH.read1ByteTxRx(port, 1, ct.STATUS_RETURN_LEVEL.address) == (1, sdk.COMM_SUCCESS, 0)
    assert PH.write1ByteTxRx(port, 1, LED, 1)[0] == sdk.COMM_RX_TIMEOUT
    assert PH.read1ByteTxRx(port, 1, LED) == (1, sdk.COMM_SUCCESS, 0)


def test_reboot_switches_torque_off_and_factory_reset_restores_defaults(
    port: sdk.PortHandler, emulator: Emulator
) -> None:
    assert PH.write1ByteTxRx(port, 1, ct.OPERATING_MODE.address, 16)[1] == 0
    assert PH.write1ByteTxRx(port, 1, ct.TORQUE_ENABLE.address, 1)[1] == 0
    assert PH.reboot(port, 1) == (sdk.COMM_SUCCESS, 0)
    assert not emulator.servos[1].torque_enabled
    assert emulator.servos[1].get(ct.OPERATING_MODE) == 16  # EEPROM survives a reboot
    assert PH.factoryReset(port, 1, 0x02) == (sdk.COMM_SUCCESS, 0)
    assert emulator.servos[1].get(ct.OPERATING_MODE) == 3
    assert emulator.servos[1].servo_id == 1


def test_bus_watchdog_stops_the_servo_and_locks_goals(port: sdk.PortHandler, emulator: Emulator) -> None:
    servo = 3
    assert PH.write1ByteTxRx(port, servo, ct.OPERATING_MODE.address, 16)[1] == 0
    assert PH.write1ByteTxRx(port, servo, ct.BUS_WATCHDOG.address, 2)[1] == 0  # 40 ms
    assert PH.write1ByteTxRx(port, servo, ct.TORQUE_ENABLE.address, 1)[1] == 0
    assert PH.write2ByteTxRx(port, servo, ct.GOAL_PWM.address, 400)[1] == 0
    assert emulator.servos[servo].drive_voltage == pytest.approx(400 / 885 * 12.0)
    time.sleep(0.12)  # silence on the bus
    assert PH.read1ByteTxRx(port, servo, ct.BUS_WATCHDOG.address)[0] == 0xFF  # -1: watchdog error
    assert emulator.servos[servo].get(ct.GOAL_PWM) == 0
    assert emulator.servos[servo].drive_voltage == 0.0
    assert PH.write2ByteTxRx(port, servo, ct.GOAL_PWM.address, 100)[1] == ErrorCode.DATA_RANGE
    assert PH.write1ByteTxRx(port, servo, ct.BUS_WATCHDOG.address, 0)[1] == 0  # clears the error
    assert PH.write2ByteTxRx(port, servo, ct.GOAL_PWM.address, 100)[1] == 0


def test_faults_drop_and_corrupt_replies() -> None:
    with Emulator([ServoSpec(1, 0)], faults=FaultConfig(drop_probability=0.5, corrupt_probability=0.3)) as emu:
        handler = sdk.PortHandler(emu.port)
        assert handler.openPort()
        results = [PH.read2ByteTxRx(handler, 1, 0)[1] for _ in range(60)]
        handler.closePort()
    # a stall of this shared machine beyond the SDK's 34 ms timeout adds a timeout now and then
    assert emu.faults.dropped > 10
    assert results.count(sdk.COMM_RX_TIMEOUT) == pytest.approx(emu.faults.dropped, abs=3)
    corrupt = results.count(sdk.COMM_RX_CORRUPT)
    assert 0 < corrupt <= emu.faults.corrupted  # a flipped length byte may look like a timeout instead
    assert results.count(sdk.COMM_SUCCESS) > 5


def test_a_vanished_port_breaks_the_client_and_removes_the_link(tmp_path: Path) -> None:
    link = tmp_path / "ttyDXL"
    with Emulator([ServoSpec(1, 0)], link=link) as emu:
        assert os.path.realpath(link).startswith("/dev/pts/")
        with serial.Serial(str(link), timeout=0.2) as client:
            client.write(build_packet(1, Instruction.PING))
            assert len(client.read(14)) == 14
            emu.faults.vanish()
            time.sleep(0.1)
            assert not link.exists()
            with pytest.raises(serial.SerialException):
                client.write(build_packet(1, Instruction.PING))
                client.read(14)


def test_a_link_replaces_an_old_link_but_never_a_file(tmp_path: Path) -> None:
    link = tmp_path / "ttyDXL"
    link.symlink_to("/dev/pts/999")  # left by an emulator that was killed
    with Emulator([ServoSpec(1, 0)], link=link):
        assert os.path.realpath(link).startswith("/dev/pts/") and os.path.realpath(link) != "/dev/pts/999"
    link.write_text("a user's file")
    with pytest.raises(ConfigError, match="cannot be made"):
        Emulator([ServoSpec(1, 0)], link=link).start()
    assert link.read_text() == "a user's file"


def test_serve_runs_in_a_thread_until_stopped(tmp_path: Path) -> None:
    link = tmp_path / "ttyLEO"
    stop = threading.Event()
    ports: list[str] = []
    result: list[Emulator] = []
    thread = threading.Thread(
        target=lambda: result.append(serve([ServoSpec(4, 0)], link=link, stop_event=stop, on_ready=ports.append))
    )
    thread.start()
    deadline = time.monotonic() + 5.0
    while not ports and time.monotonic() < deadline:
        time.sleep(0.01)
    assert ports == [str(link)]
    handler = sdk.PortHandler(ports[0])
    assert handler.openPort()
    assert PH.ping(handler, 4)[1] == sdk.COMM_SUCCESS
    handler.closePort()
    stop.set()
    thread.join(timeout=5.0)
    assert not thread.is_alive() and not link.exists()
    assert result[0].packets == 1
