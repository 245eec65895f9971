"""The emulated servo bus on a real pseudo-terminal.

A client opens the pty's slave side (or the symlink at ``link``) like a USB serial adapter and talks
Protocol 2.0 to it. The bus answers ping, read, write, reg write / action, sync read, sync write,
bulk read, bulk write, reboot and factory reset, with the status-return-level, CRC and error rules of
the XM430 (see ``servo.py``). Baud rate is irrelevant on a pty; the Baud Rate register is only stored.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import threading
import time
import tty
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType

from mpmlctl.contracts import Plant
from mpmlctl.emulator import control_table as ct
from mpmlctl.emulator.faults import FaultConfig, FaultInjector
from mpmlctl.emulator.physics import SITTING, Physics
from mpmlctl.emulator.protocol import BROADCAST_ID, ErrorCode, Instruction, Packet, PacketParser, build_status
from mpmlctl.emulator.servo import Servo, ServoSpec
from mpmlctl.errors import ConfigError

_READS = {Instruction.READ, Instruction.SYNC_READ, Instruction.BULK_READ}


def _word(params: bytes, index: int) -> int:
    return params[index] | (params[index + 1] << 8)


class Emulator:
    """Servos on a pty; use as a context manager or ``start()``/``stop()``."""

    def __init__(
        self,
        specs: Sequence[ServoSpec],
        *,
        plant: Plant | None = None,
        link: Path | None = None,
        faults: FaultConfig | FaultInjector | None = None,
        supply_voltage: float = 12.0,
        initial_q: Sequence[float] = SITTING,
    ) -> None:
        ids = [s.servo_id for s in specs]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"emulated servo IDs must be unique, got {ids}")
        self.specs = list(specs)
        self.servos = {s.servo_id: Servo(s.servo_id, s.model_number, supply_voltage=supply_voltage) for s in specs}
        self.faults = faults if isinstance(faults, FaultInjector) else FaultInjector(faults)
        self.link = link
        self.lock = threading.Lock()
        self.physics = Physics(plant, self.servos, specs, self.lock, initial_q) if plant is not None else None
        self.packets = 0
        self.crc_errors = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._master = -1
        self._slave = -1
        self._parser = PacketParser()
        self._handling = False
        self._started = 0.0
        self.port = ""

    # ---- lifecycle
    def start(self) -> str:
        """Open the pty, start serving; returns the port path to open (the link when given)."""
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line discipline: the client sees bytes as sent
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        if self.link is not None:
            try:
                if self.link.is_symlink():  # an earlier emulator's link; a file or folder there is never removed
                    self.link.unlink()
                self.link.symlink_to(self.port)
            except OSError as exc:
                self._close_port()
                raise ConfigError(
                    f"emulator link '{self.link}': cannot be made ({exc.strerror}); give a new path or an old link"
                ) from None
            self.port = str(self.link)
        self._started = time.monotonic()
        self._threads = [threading.Thread(target=self._serve, name="dxl-emulator-bus", daemon=True)]
        if self.physics is not None:
            self._threads.append(
                threading.Thread(target=self.physics.run, args=(self._stop,), name="dxl-emulator-physics", daemon=True)
            )
        for thread in self._threads:
            thread.start()
        return self.port

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._close_port()

    def __enter__(self) -> Emulator:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return not self._stop.is_set() and self._master >= 0

    def wait(self, stop_event: threading.Event | None = None) -> None:
        """Block until ``stop_event`` is set or the port vanished."""
        while self.running and not (stop_event is not None and stop_event.is_set()):
            time.sleep(0.05)

    def _close_port(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1
        if self.link is not None and self.link.is_symlink():
            with contextlib.suppress(OSError):
                self.link.unlink()

    # ---- serving
    def _serve(self) -> None:
        while not self._stop.is_set():
            self.faults.update(time.monotonic() - self._started)
            if self.faults.vanished.is_set():
                self._close_port()
                self._stop.set()
                return
            ready, _, _ = select.select([self._master], [], [], 0.005)
            if ready:
                self._handling = True
                try:
                    self._receive()
                finally:
                    self._handling = False
            now = time.monotonic()
            with self.lock:
                for servo in self.servos.values():
                    servo.tick(now)

    def _receive(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:  # no client has the slave open right now
                time.sleep(0.005)
                return
            raise
        for packet in self._parser.feed(data):
            for reply in self.handle(packet):
                self._send(reply)

    def settle(self, timeout: float = 1.0) -> bool:
        """Wait until every byte sent so far has been handled (for tests and tools); False on timeout."""
        end = time.monotonic() + timeout
        quiet = 0
        while time.monotonic() < end and self._master >= 0:
            pending = bool(select.select([self._master], [], [], 0)[0])
            quiet = 0 if pending or self._handling else quiet + 1
            if quiet >= 2:
                return True
            time.sleep(0.002)
        return self._master < 0

    def _send(self, reply: bytes) -> None:
        wire = self.faults.apply(reply)
        if wire is None:
            return
        if self.faults.latency_s:
            time.sleep(self.faults.latency_s)
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._master, wire)

    def handle(self, packet: Packet) -> list[bytes]:
        """The status packets answering one instruction packet (in bus order)."""
        self.packets += 1
        with self.lock:
            if not packet.crc_ok:
                self.crc_errors += 1
                servo = self.servos.get(packet.servo_id)
                return [build_status(servo.servo_id, ErrorCode.CRC | servo.status_error)] if servo else []
            now = time.monotonic()
            for servo in self.servos.values():
                servo.heard(now)
            replies = self._dispatch(packet)
        return replies

    def _by_id(self, servo_id: int) -> Servo | None:
        for servo in self.servos.values():
            if servo.servo_id == servo_id:
                return servo
        return None

    def _targets(self, servo_id: int) -> list[Servo]:
        if servo_id == BROADCAST_ID:
            return sorted(self.servos.values(), key=lambda s: s.servo_id)
        servo = self._by_id(servo_id)
        return [servo] if servo is not None else []

    @staticmethod
    def _answers(servo: Servo, instruction: int) -> bool:
        level = servo.get(ct.STATUS_RETURN_LEVEL)
        return instruction == Instruction.PING or level == 2 or (level == 1 and instruction in _READS)

    def _dispatch(self, packet: Packet) -> list[bytes]:
        inst, p, sid = packet.instruction, packet.params, packet.servo_id
        broadcast = sid == BROADCAST_ID
        replies: list[tuple[Servo, int, bytes]] = []
        if inst == Instruction.PING:
            for servo in self._targets(sid):
                info = ct.encode(ct.MODEL_NUMBER, servo.model_number) + bytes([servo.firmware])
                replies.append((servo, servo.status_error, info))
        elif inst in (Instruction.READ, Instruction.WRITE, Instruction.REG_WRITE):
            minimum = 4 if inst == Instruction.READ else 3
            for servo in self._targets(sid):
                if len(p) < minimum:
                    replies.append((servo, ErrorCode.INSTRUCTION, b""))
                elif inst == Instruction.READ:
                    error, data = servo.read(_word(p, 0), _word(p, 2))
                    replies.append((servo, error, data))
                elif inst == Instruction.WRITE:
                    replies.append((servo, servo.write(_word(p, 0), p[2:]), b""))
                else:
                    replies.append((servo, servo.register(_word(p, 0), p[2:]), b""))
            if broadcast:
                replies = []  # nobody answers a broadcast read or write
        elif inst == Instruction.ACTION:
            for servo in self._targets(sid):
                servo.action()
        elif inst == Instruction.SYNC_READ and broadcast and len(p) >= 4:
            address, length = _word(p, 0), _word(p, 2)
            for servo_id in p[4:]:
                target = self._by_id(servo_id)
                if target is not None:
                    error, data = target.read(address, length)
                    replies.append((target, error, data))
        elif inst == Instruction.SYNC_WRITE and broadcast and len(p) >= 4:
            address, length = _word(p, 0), _word(p, 2)
            chunk = 1 + length
            for start in range(4, len(p) - chunk + 1, chunk):
                target = self._by_id(p[start])
                if target is not None:
                    target.write(address, p[start + 1 : start + chunk])
        elif inst == Instruction.BULK_READ and broadcast:
            for start in range(0, len(p) - 4, 5):
                target = self._by_id(p[start])
                if target is not None:
                    error, data = target.read(_word(p, start + 1), _word(p, start + 3))
                    replies.append((target, error, data))
        elif inst == Instruction.BULK_WRITE and broadcast:
            start = 0
            while start + 5 <= len(p):
                length = _word(p, start + 3)
                target = self._by_id(p[start])
                if target is not None:
                    target.write(_word(p, start + 1), p[start + 5 : start + 5 + length])
                start += 5 + length
        elif inst == Instruction.REBOOT:
            for servo in self._targets(sid):
                replies.append((servo, ErrorCode.NONE, b""))
                servo.reboot()
            if broadcast:
                replies = []
        elif inst == Instruction.FACTORY_RESET:
            for servo in self._targets(sid):
                if servo.torque_enabled:
                    replies.append((servo, ErrorCode.ACCESS | servo.status_error, b""))
                else:
                    replies.append((servo, ErrorCode.NONE, b""))
                    servo.factory_reset(p[0] if p else 0xFF)
            if broadcast:
                replies = []
        else:
            for servo in self._targets(sid):
                replies.append((servo, ErrorCode.INSTRUCTION | servo.status_error, b""))
            if broadcast:
                replies = []
        return [build_status(s.servo_id, error, data) for s, error, data in replies if self._answers(s, inst)]


def serve(
    specs: Sequence[ServoSpec],
    *,
    plant: Plant | None = None,
    link: Path | None = None,
    faults: FaultConfig | None = None,
    stop_event: threading.Event | None = None,
    supply_voltage: float = 12.0,
    initial_q: Sequence[float] = SITTING,
    on_ready: Callable[[str], None] | None = None,
) -> Emulator:
    """Run an emulated bus until ``stop_event`` is set or the port vanishes; returns the stopped emulator.

    ``on_ready`` (a callable taking the port path) is called once the port is open: the CLI prints it.
    Works in a thread (pass a ``stop_event``) or as a process body (a signal handler sets the event).
    """
    emulator = Emulator(
        specs, plant=plant, link=link, faults=faults, supply_voltage=supply_voltage, initial_q=initial_q
    )
    port = emulator.start()
    try:
        if on_ready is not None:
            on_ready(port)
        emulator.wait(stop_event)
    finally:
        emulator.stop()
    return emulator
