"""Packet layer: CRC against dynamixel-sdk's own table, stuffing, parsing."""

from __future__ import annotations

import dynamixel_sdk as sdk
from hypothesis import given
from hypothesis import strategies as st

from mpmlctl.emulator.protocol import (
    HEADER,
    Instruction,
    PacketParser,
    build_packet,
    build_status,
    crc16,
    stuff,
    unstuff,
)


@given(st.binary(min_size=0, max_size=200))
def test_crc_matches_the_sdk(data: bytes) -> None:
    handler = sdk.PacketHandler(2.0)
    assert crc16(data) == handler.updateCRC(0, list(data), len(data))


def test_crc_of_the_e_manual_ping_example() -> None:
    # e-manual Protocol 2.0 ping example: FF FF FD 00 01 03 00 01 | 19 4E
    assert crc16(bytes.fromhex("FFFFFD0001030001")) == 0x4E19


@given(st.binary(min_size=0, max_size=120))
def test_stuffing_round_trips_and_hides_headers(body: bytes) -> None:
    stuffed = stuff(body)
    assert unstuff(stuffed) == body
    # after stuffing, FF FF FD is always followed by FD: never mistaken for a header
    index = stuffed.find(b"\xff\xff\xfd")
    while index >= 0:
        assert stuffed[index + 3 : index + 4] == b"\xfd"
        index = stuffed.find(b"\xff\xff\xfd", index + 1)


def test_stuffing_example() -> None:
    assert stuff(bytes.fromhex("01FFFFFD02")) == bytes.fromhex("01FFFFFDFD02")


def test_parser_splits_packets_skips_garbage_and_flags_bad_crc() -> None:
    first = build_packet(1, Instruction.PING)
    second = build_packet(2, Instruction.WRITE, bytes([100, 0, 0xFF, 0xFF, 0xFD, 0x01]))
    broken = bytearray(build_packet(3, Instruction.PING))
    broken[-1] ^= 0x55
    parser = PacketParser()
    stream = b"\x00\x13" + first + second + bytes(broken)
    packets = parser.feed(stream[:9]) + parser.feed(stream[9:])
    assert [(p.servo_id, p.instruction, p.crc_ok) for p in packets] == [
        (1, 1, True),
        (2, 3, True),
        (3, 1, False),
    ]
    assert packets[1].params == bytes([100, 0, 0xFF, 0xFF, 0xFD, 0x01])  # unstuffed


def test_status_packet_layout() -> None:
    packet = build_status(7, 0x00, bytes([0x06, 0x04, 0x26]))
    assert packet.startswith(HEADER + bytes([7]))
    assert packet[7] == Instruction.STATUS
    length = packet[5] | (packet[6] << 8)
    assert len(packet) == 7 + length
