"""Fault injection for the emulated bus: corrupted bytes, dropped replies, latency, a vanishing port."""

from __future__ import annotations

import threading

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class FaultConfig(BaseModel):
    """Faults applied to the emulator's status packets (instruction packets are never altered)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    corrupt_probability: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="Probability that a status packet gets one byte flipped (per packet).",
    )
    drop_probability: float = Field(
        0.0, ge=0.0, le=1.0, description="Probability that a status packet is not sent at all (per packet)."
    )
    latency_ms: float = Field(0.0, ge=0.0, le=1000.0, description="Extra delay before each reply, ms.")
    mute_after_s: float | None = Field(
        None, gt=0.0, description="Stop answering (port stays open) this many seconds after the start, s."
    )
    vanish_after_s: float | None = Field(
        None,
        gt=0.0,
        description="Close the pty master (the port disappears) this many seconds after the start, s.",
    )
    seed: int = Field(0, description="Seed of the fault generator (faults are reproducible per seed).")


class FaultInjector:
    """Decides, per reply, what goes wrong. ``mute()`` and ``vanish()`` trigger the port faults on demand."""

    def __init__(self, config: FaultConfig | None = None) -> None:
        self.config = config or FaultConfig()
        self._rng = np.random.default_rng(self.config.seed)
        self.muted = threading.Event()
        self.vanished = threading.Event()
        self.dropped = 0
        self.corrupted = 0

    def mute(self) -> None:
        self.muted.set()

    def unmute(self) -> None:
        self.muted.clear()

    def vanish(self) -> None:
        self.vanished.set()

    def update(self, elapsed: float) -> None:
        """Trigger the timed port faults, ``elapsed`` seconds after the emulator started."""
        if self.config.mute_after_s is not None and elapsed >= self.config.mute_after_s:
            self.muted.set()
        if self.config.vanish_after_s is not None and elapsed >= self.config.vanish_after_s:
            self.vanished.set()

    @property
    def latency_s(self) -> float:
        return self.config.latency_ms / 1000.0

    def apply(self, reply: bytes) -> bytes | None:
        """The reply as it reaches the wire, or None when it is dropped."""
        if self.muted.is_set():
            return None
        if self.config.drop_probability and self._rng.random() < self.config.drop_probability:
            self.dropped += 1
            return None
        if self.config.corrupt_probability and self._rng.random() < self.config.corrupt_probability:
            self.corrupted += 1
            damaged = bytearray(reply)
            index = int(self._rng.integers(0, len(damaged)))
            damaged[index] ^= int(self._rng.integers(1, 256))
            return bytes(damaged)
        return reply
