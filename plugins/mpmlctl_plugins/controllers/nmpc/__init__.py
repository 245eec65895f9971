"""Nonlinear MPC for Leo: direct multiple shooting, Gauss-Newton real-time iteration (plugin ``nmpc``).

See docs/nmpc.md for the formulation, the integrator and QP choices (with measurements) and the shift.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import ClassVar

import numpy as np
from pydantic import BaseModel

from mpmlctl.contracts import FloatArray, Observation, State
from mpmlctl.errors import ActionError, ConfigError
from mpmlctl_plugins.controllers.nmpc.config import NmpcConfig, Weights
from mpmlctl_plugins.controllers.nmpc.rti import Rti

__all__ = ["NmpcConfig", "NmpcController", "Weights"]


class NmpcController:
    """Nominal controller: one real-time iteration per ``act`` on the idealized Leo model.

    ``act`` returns the first control of the improved plan. When the QP fails, an input or the QP data
    is not finite, or the step exceeds ``max_step_ms``, it returns the first control of the shifted
    previous plan instead and reports ``info["fallback"] = 1``. The output is always finite and within
    +-``u_max`` V.
    """

    Config: ClassVar[type[BaseModel]] = NmpcConfig

    def __init__(self, config: NmpcConfig) -> None:
        if not isinstance(config, NmpcConfig):
            raise ConfigError(f"nmpc: expected an NmpcConfig, got {type(config).__name__}")
        self.config = config
        self.rti = Rti(config)
        self._info: dict[str, float] = {}
        self._fallbacks = 0
        self._started = False

    @property
    def info(self) -> Mapping[str, float]:
        return self._info

    def reset(self, obs: Observation, h_ref: float) -> None:
        x0 = self._state(obs)
        self.rti.initialize(x0 if np.all(np.isfinite(x0)) else np.zeros_like(x0))
        self._fallbacks = 0
        self._started = True
        iterations = 0
        if np.all(np.isfinite(x0)):
            for _ in range(self.config.init_iterations):
                iterations += self.rti.iterate(x0, h_ref).qp_iter
        self._info = {"fallback": 0.0, "fallback_total": 0.0, "qp_iter": float(iterations)}

    def act(self, obs: Observation, h_ref: float) -> FloatArray:
        start = time.perf_counter()
        x0 = self._state(obs)
        if not self._started:
            self.reset(obs, h_ref)
        limit = self.config.max_step_ms
        backup = self.rti.snapshot() if limit is not None else None
        report = None
        if np.all(np.isfinite(x0)) and np.isfinite(h_ref):
            report = self.rti.iterate(x0, h_ref)
        elapsed_ms = 1e3 * (time.perf_counter() - start)
        timed_out = limit is not None and elapsed_ms > limit
        if timed_out and backup is not None:
            self.rti.restore(backup)
        fallback = report is None or not report.success or timed_out
        u = self._safe(self.rti.U[0])
        self.rti.u_prev[:] = u
        self.rti.shift()
        self._fallbacks += int(fallback)
        self._info = {
            "fallback": float(fallback),
            "fallback_total": float(self._fallbacks),
            "timeout": float(timed_out),
            "qp_iter": float(report.qp_iter if report else 0),
            "step_norm": float(report.step_norm if report else 0.0),
            "defect": float(report.defect if report else 0.0),
            "step_ms": 1e3 * (time.perf_counter() - start),
        }
        return u

    def _safe(self, u: FloatArray) -> FloatArray:
        """The last line of defence: finite and within +-u_max, else zero volts."""
        u_max = self.config.u_max
        out = np.clip(np.asarray(u, dtype=float), -u_max, u_max)
        return out if np.all(np.isfinite(out)) else np.zeros(4)

    @staticmethod
    def _state(obs: Observation) -> FloatArray:
        q = np.asarray(obs.q, dtype=float)
        qdot = np.asarray(obs.qdot, dtype=float)
        if q.shape != (4,) or qdot.shape != (4,):
            raise ActionError(
                f"nmpc: the observation needs q and qdot of shape (4,), got {q.shape} and {qdot.shape}"
            )
        return np.concatenate([q, qdot])

    def snapshot(self) -> State:
        """The warm start: node states X, controls U, last control, QP multipliers, counters."""
        return {
            **self.rti.snapshot(),
            "started": np.array([float(self._started)]),
            "fallbacks": np.array([float(self._fallbacks)]),
        }

    def restore(self, state: State) -> None:
        self.rti.restore(state)
        self._started = bool(state["started"][0])
        self._fallbacks = int(state["fallbacks"][0])
