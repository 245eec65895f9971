"""A Protocol 2.0 servo-bus emulator on a real pseudo-terminal (``mpmlctl emulate``).

``serve(specs, plant=..., link=..., faults=..., stop_event=...)`` runs it; ``Emulator`` is the same as a
context manager for tests. The servos' motion comes from any Plant (the ``pybullet`` plugin by default
in the CLI, see :func:`pybullet_plant`).
"""

from mpmlctl.emulator.bus import Emulator, serve
from mpmlctl.emulator.faults import FaultConfig, FaultInjector
from mpmlctl.emulator.physics import SITTING, Physics, pybullet_plant
from mpmlctl.emulator.servo import Servo, ServoSpec

__all__ = [
    "SITTING",
    "Emulator",
    "FaultConfig",
    "FaultInjector",
    "Physics",
    "Servo",
    "ServoSpec",
    "pybullet_plant",
    "serve",
]
