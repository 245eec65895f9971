"""The servo bus as the plant sees it: dynamixel-sdk transactions with bounded retries and counters.

Every failure is counted: a reply that never came (``dropped_replies``), a reply with a bad CRC or
a wrong length (``corrupt_packets``), a serial-port exception (``port_errors``), and every repeated
attempt (``retries``). A transaction that still fails after its retries raises :class:`BusError`;
nothing from a failed attempt is ever returned.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import stat
import termios
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import dynamixel_sdk as sdk
import serial

from mpmlctl.emulator.protocol import ErrorCode
from mpmlctl.errors import ConfigError, HardwareError
from mpmlctl_plugins.plants.dynamixel import control_table as ct

log = logging.getLogger(__name__)

POLL_S = 0.0005
COUNTERS = ("retries", "corrupt_packets", "dropped_replies", "port_errors", "tx_failures")

ERROR_NAMES: dict[int, str] = {
    ErrorCode.RESULT_FAIL: "result fail",
    ErrorCode.INSTRUCTION: "instruction error",
    ErrorCode.CRC: "CRC error",
    ErrorCode.DATA_RANGE: "data range error",
    ErrorCode.DATA_LENGTH: "data length error",
    ErrorCode.DATA_LIMIT: "data limit error",
    ErrorCode.ACCESS: "access error (read-only field, or EEPROM while torque is on)",
}


class BusError(HardwareError):
    """A transaction failed after all its retries (no reply, corrupt replies, or a lost port)."""


class ServoRefusedError(HardwareError):
    """A servo answered with an error status."""


class _Port(sdk.PortHandler):  # type: ignore[misc]
    """PortHandler with the adapter's real latency timer in its reply timeout, and no busy waiting.

    The SDK polls a non-blocking port in a tight loop while it waits for a reply, which burns a core
    (the NMPC's) and, in one process with the emulator, starves it of the GIL. An empty read here
    waits up to 0.5 ms for the port to become readable instead.
    """

    def __init__(self, port_name: str, latency_timer_ms: float) -> None:
        super().__init__(port_name)
        self.latency_timer_ms = latency_timer_ms

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 (SDK name)
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + 2.0 * self.latency_timer_ms + 2.0

    def readPort(self, length: int) -> bytes:  # noqa: N802 (SDK name)
        data: bytes = self.ser.read(length)
        if not data:
            select.select([self.ser.fileno()], [], [], POLL_S)
        return data


class ServoBus:
    """One serial port with Protocol 2.0 servos on it."""

    def __init__(self, port: str, baudrate: int, *, retries: int = 3, latency_timer_ms: float = 4.0) -> None:
        self.port_name = port
        self.baudrate = baudrate
        self.retries = retries
        self.stats: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._last_send = 0.0
        self._max_gap = 0.0
        self._port = _Port(port, latency_timer_ms)
        self._ph = sdk.PacketHandler(2.0)
        self._open = False

    # ---- port
    def open(self) -> None:
        """Open the port; ConfigError for a path that is not a serial device, HardwareError when opening fails."""
        try:
            is_device = stat.S_ISCHR(os.stat(self.port_name).st_mode)
        except FileNotFoundError:
            raise ConfigError(
                f"servo port {self.port_name} does not exist: check the device path and that the adapter is "
                "plugged in (ls /dev/ttyUSB* /dev/ttyACM*)"
            ) from None
        except OSError:
            is_device = True  # cannot tell (permissions): opening it says what is wrong
        if not is_device:
            raise ConfigError(f"servo port {self.port_name} is not a serial device; give one such as /dev/ttyUSB0")
        try:
            ok = self._port.openPort() and self._port.setBaudRate(self.baudrate)
        except (OSError, serial.SerialException) as exc:
            raise HardwareError(
                f"cannot open servo port {self.port_name}: {exc}; check the cable, the device path "
                "and that your user may use it (group 'dialout')"
            ) from exc
        if not ok:
            raise HardwareError(f"servo port {self.port_name} refused baud rate {self.baudrate}")
        self._open = True

    def close(self) -> None:
        if self._open:
            with contextlib.suppress(Exception):
                self._port.closePort()
            self._open = False

    def interrupt(self) -> None:
        """Abandon a transaction cut short (by a signal handler) so that the next packet can go out."""
        self._port.is_using = False

    def _reopen(self) -> None:
        """After a serial exception: the SDK left the port marked busy; try to get the device back."""
        self._port.is_using = False
        with contextlib.suppress(Exception):
            self._port.closePort()
        with contextlib.suppress(Exception):
            self._port.openPort()

    def take_silence(self) -> float:
        """The longest time between two instruction packets (or since the last one) since the previous call, s.

        The servos' Bus Watchdog measures exactly this; a value near it means a watchdog error may have
        made their goals read-only (and a Sync Write gets no reply to say so).
        """
        silence = max(self._max_gap, time.monotonic() - self._last_send)
        self._max_gap = 0.0
        return silence

    def _call(self, fn: Callable[..., Any], *args: Any, sends: bool = True) -> Any:
        """Run one SDK call; a serial exception becomes a failed result (COMM_TX_FAIL)."""
        if sends:  # an instruction packet goes out: this is what feeds the servos' Bus Watchdog
            now = time.monotonic()
            if self._last_send:
                self._max_gap = max(self._max_gap, now - self._last_send)
            self._last_send = now
        try:
            return fn(self._port, *args)
        except (OSError, termios.error, serial.SerialException) as exc:
            # termios.error: pyserial's flush on a tty whose other side vanished
            self.stats["port_errors"] += 1
            log.warning("servo port %s: %s", self.port_name, exc)
            self._reopen()
            return None

    def _count_failure(self, result: int) -> None:
        if result == sdk.COMM_RX_TIMEOUT:
            self.stats["dropped_replies"] += 1
        elif result == sdk.COMM_RX_CORRUPT:
            self.stats["corrupt_packets"] += 1
        else:
            self.stats["tx_failures"] += 1

    def _before_retry(self) -> None:
        self.stats["retries"] += 1
        time.sleep(0.001)  # let late bytes of the failed attempt arrive, then drop them
        with contextlib.suppress(Exception):
            self._port.clearPort()

    @staticmethod
    def _check_status(servo_id: int, error: int, what: str) -> None:
        code = error & 0x7F
        if code:
            name = ERROR_NAMES.get(code, f"error {code}")
            raise ServoRefusedError(f"servo {servo_id} refused {what}: {name}")

    # ---- transactions
    def ping(self, servo_id: int) -> int | None:
        """Model number of ``servo_id``, or None when it does not answer after the retries."""
        for attempt in range(1 + self.retries):
            if attempt:
                self._before_retry()
            out = self._call(self._ph.ping, servo_id)
            if out is None:
                continue
            model, result, _ = out
            if result == sdk.COMM_SUCCESS:
                return int(model)
            self._count_failure(result)
        return None

    def broadcast_ping(self) -> dict[int, tuple[int, int]]:
        """{id: (model number, firmware)} of every servo that answers a broadcast ping."""
        out = self._call(self._ph.broadcastPing)
        if out is None:
            return {}
        found, result = out
        if result != sdk.COMM_SUCCESS and not found:
            return {}
        return {int(k): (int(v[0]), int(v[1])) for k, v in found.items()}

    def read(self, servo_id: int, address: int, length: int, give_up_at: float | None = None) -> tuple[bytes, int]:
        """(data, error byte) of a Read, retried on lost or corrupt replies; ServoRefusedError on an error."""
        for attempt in range(1 + self.retries):
            if attempt:
                if give_up_at is not None and time.monotonic() > give_up_at:
                    break
                self._before_retry()
            out = self._call(self._ph.readTxRx, servo_id, address, length)
            if out is None:
                continue
            data, result, error = out
            if result == sdk.COMM_SUCCESS and len(data) != length:
                result = sdk.COMM_RX_CORRUPT
            if result == sdk.COMM_SUCCESS:
                self._check_status(servo_id, error, f"a read of {length} bytes at address {address}")
                return bytes(data), int(error)
            self._count_failure(result)
        raise BusError(
            f"servo {servo_id} did not answer a read at address {address} after {self.retries} retries "
            f"on {self.port_name}"
        )

    def read_field(self, servo_id: int, field: ct.Field) -> int:
        data, _ = self.read(servo_id, field.address, field.size)
        return ct.decode(field, data)

    def write_field(self, servo_id: int, field: ct.Field, value: int) -> None:
        """A verified Write (waits for the status packet); retried on lost/corrupt replies."""
        payload = list(ct.encode(field, value))
        for attempt in range(1 + self.retries):
            if attempt:
                self._before_retry()
            out = self._call(self._ph.writeTxRx, servo_id, field.address, field.size, payload)
            if out is None:
                continue
            result, error = out
            if result == sdk.COMM_SUCCESS:
                self._check_status(servo_id, error, f"writing {field.name}={value}")
                return
            self._count_failure(result)
        raise BusError(
            f"servo {servo_id} did not confirm writing {field.name}={value} after {self.retries} retries "
            f"on {self.port_name}"
        )

    def sync_read(
        self, ids: Sequence[int], address: int, length: int, give_up_at: float | None = None
    ) -> tuple[dict[int, bytes], int]:
        """({id: data}, OR of the error bytes) of one Sync Read.

        Replies arrive in ID order; when one is lost or corrupt, the servos from it on are asked again
        in a new Sync Read (a retry), those before it keep the reply they gave in this same call.
        ``give_up_at`` (time.monotonic()) stops retrying early: the plant's communication-loss deadline.
        """
        data: dict[int, bytes] = {}
        errors = 0
        pending = list(ids)
        for attempt in range(1 + self.retries):
            if attempt:
                if give_up_at is not None and time.monotonic() > give_up_at:
                    break
                self._before_retry()
            more_errors, result = self._sync_read_once(pending, address, length, data)
            errors |= more_errors
            pending = [i for i in pending if i not in data]
            if not pending:
                return data, errors
            self._count_failure(result)
        raise BusError(f"sync read of servos {list(ids)} failed after {self.retries} retries on {self.port_name}")

    def _sync_read_once(self, ids: Sequence[int], address: int, length: int, into: dict[int, bytes]) -> tuple[int, int]:
        """One Sync Read; good replies go into ``into`` up to the first bad one. Returns (errors, result)."""
        result = self._call(self._ph.syncReadTx, address, length, list(ids), len(ids), False)
        if result is None:
            return 0, sdk.COMM_TX_FAIL
        if result != sdk.COMM_SUCCESS:
            return 0, int(result)
        errors = 0
        for servo_id in ids:
            out = self._call(self._ph.readRx, servo_id, length, sends=False)
            if out is None:
                return errors, sdk.COMM_TX_FAIL
            chunk, rx_result, error = out
            if rx_result == sdk.COMM_SUCCESS and len(chunk) != length:
                rx_result = sdk.COMM_RX_CORRUPT
            if rx_result != sdk.COMM_SUCCESS:
                return errors, int(rx_result)
            if error & 0x7F:
                self._check_status(servo_id, error, f"a sync read at address {address}")
            into[servo_id] = bytes(chunk)
            errors |= int(error)
        return errors, sdk.COMM_SUCCESS

    def sync_write(self, field: ct.Field, values: Mapping[int, int]) -> None:
        """One Sync Write of ``field`` (no status packets come back, so only a failed send is retried)."""
        params: list[int] = []
        for servo_id, value in values.items():
            params.append(servo_id)
            params.extend(ct.encode(field, value))
        for attempt in range(1 + self.retries):
            if attempt:
                self._before_retry()
            result = self._call(self._ph.syncWriteTxOnly, field.address, field.size, params, len(params))
            if result == sdk.COMM_SUCCESS:
                return
            self.stats["tx_failures"] += 1
        raise BusError(f"sync write of {field.name} could not be sent on {self.port_name}")
