"""Test support: the emulator in a child process (its own GIL, like ``mpmlctl emulate``), driven over a pipe.

The plant under test talks to it through the real pty; the pipe only lets a test look into the
emulated control tables and trigger port faults.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
from mpmlctl_plugins.plants.dynamixel import DynamixelConfig

from mpmlctl.contracts import Observation
from mpmlctl.emulator import Emulator, FaultConfig, ServoSpec, pybullet_plant
from mpmlctl.emulator import control_table as ct

STANDING = np.array([0.458644, -1.19249, 1.03384, -0.191774])


def _child(
    specs: Sequence[ServoSpec],
    link: Path,
    faults: dict[str, Any],
    initial_q: Sequence[float],
    conn: Connection,
) -> None:
    emulator = Emulator(
        specs,
        plant=pybullet_plant({"friction": "thermal"}),
        link=link,
        faults=FaultConfig(**faults),
        initial_q=initial_q,
    )
    emulator.start()
    conn.send("ready")
    try:
        while True:
            if not conn.poll(0.02):
                continue
            command, *args = conn.recv()
            if command == "stop":
                break
            emulator.settle()  # packets still in the pty are handled before the question
            with emulator.lock:
                if command == "torque":
                    conn.send({i: s.torque_enabled for i, s in emulator.servos.items()})
                elif command == "get":
                    servo_id, name = args
                    conn.send(emulator.servos[servo_id].get(ct.BY_NAME[name]))
                elif command == "writes":
                    conn.send({i: list(s.recent_writes) for i, s in emulator.servos.items()})
                elif command == "packets":
                    conn.send(emulator.packets)
                elif command == "mute":
                    emulator.faults.mute()
                    conn.send(None)
                elif command == "vanish":
                    emulator.faults.vanish()
                    conn.send(None)
                elif command == "faults":
                    conn.send((emulator.faults.dropped, emulator.faults.corrupted))
    finally:
        emulator.stop()


class EmulatorProcess:
    def __init__(self, conn: Connection, process: mp.process.BaseProcess, port: str) -> None:
        self.conn = conn
        self.process = process
        self.port = port

    def ask(self, *command: Any) -> Any:
        self.conn.send(command)
        return self.conn.recv()

    def torque(self) -> dict[int, bool]:
        result: dict[int, bool] = self.ask("torque")
        return result

    def last_writes(self) -> dict[int, list[tuple[str, int]]]:
        """Per servo ID, the last writes it received, (field name, value), oldest first."""
        result: dict[int, list[tuple[str, int]]] = self.ask("writes")
        return result

    def stop(self) -> None:
        if self.process.is_alive():
            self.conn.send(("stop",))
            self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.kill()


Launcher = Callable[..., EmulatorProcess]


def launcher(tmp_path: Path, started: list[EmulatorProcess]) -> Launcher:
    def start(
        specs: Sequence[ServoSpec] | None = None,
        faults: dict[str, Any] | None = None,
        initial_q: Sequence[float] = tuple(STANDING),
    ) -> EmulatorProcess:
        link = tmp_path / f"ttyDXL{len(started)}"
        ours, theirs = mp.Pipe()
        chosen = list(specs if specs is not None else DynamixelConfig().servo_specs())
        process = mp.get_context("fork").Process(
            target=_child, args=(chosen, link, faults or {}, initial_q, theirs), daemon=True
        )
        process.start()
        if not ours.poll(20):
            process.kill()
            raise RuntimeError("the emulator process did not start")
        assert ours.recv() == "ready"
        emu = EmulatorProcess(ours, process, str(link))
        started.append(emu)
        return emu

    return start


def fast_config(port: str, **overrides: Any) -> DynamixelConfig:
    """Defaults, except: a short reset ramp (tests start at the pose), a pty's latency (no USB adapter),
    and a loss timeout and retries that ride out the test machine's own stalls. Measured on the shared
    2-core machine: an emulator process (with or without physics) sometimes answers 100-150 ms late
    (p99.9 of sync reads about 20-100 ms), which a real bus does not do. Tests of the loss timeout
    set ``comm_loss_timeout`` themselves.
    """
    settings: dict[str, Any] = {"reset_ramp_s": 0.3, "latency_timer_ms": 2.0, "comm_loss_timeout": 1.0, "retries": 10}
    settings.update(overrides)
    return DynamixelConfig(port=port, **settings)


class Hold:
    """A joint PID standing in for the NMPC: holds Leo at ``target``.

    The gains sit in the middle of the stable range. Measured with the PyBullet plant in lockstep (thermal
    friction, shoulder PD, 0.024 rad/s velocity steps) over 900 steps, with the command applied 0 or 1 period
    late (the emulator ticks on its own clock) and with 0.1-0.15 s stalls: 10-20 V/rad lets Leo sag and
    rock on its foot until it falls, 50 V/rad oscillates when late and stalled, 30-40 V/rad holds within
    0.01 rad in every case."""

    KP, KI, KD = 30.0, 20.0, 0.6

    def __init__(self, target: np.ndarray = STANDING, dt: float = 0.03) -> None:
        self.target = np.asarray(target, dtype=np.float64)
        self.dt = dt
        self.integral = np.zeros(4)

    def __call__(self, obs: Observation) -> np.ndarray:
        error = self.target - obs.q
        self.integral = np.clip(self.integral + error * self.dt, -0.25, 0.25)
        return np.clip(self.KP * error + self.KI * self.integral - self.KD * obs.qdot, -10.0, 10.0)
