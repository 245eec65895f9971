"""Nonlinear MPC for Leo: direct multiple shooting, Gauss-Newton real-time iteration (plugin ``nmpc``).

See docs/nmpc.md for the formulation, the integrator and QP choices (with measurements) and the shift.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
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
        return type(self).act_batch([self], [obs], [h_ref])[0]

    @classmethod
    def act_batch(
        cls, controllers: Sequence[NmpcController], obs: Sequence[Observation], h_ref: Sequence[float]
    ) -> list[FloatArray]:
        """``act`` of every controller, with one compiled call per config for all of them.

        Each controller gets exactly what its own ``act`` would give (the mapped call runs the same
        C per controller; the QPs are solved one by one). Its ``step_ms`` (and the ``max_step_ms``
        time-out) counts the whole shared compiled call of its config plus its own QP and bookkeeping.
        """
        if not len(controllers) == len(obs) == len(h_ref):
            raise ActionError(
                f"nmpc: act_batch needs one observation and one h_ref per controller, got "
                f"{len(controllers)} controllers, {len(obs)} observations and {len(h_ref)} setpoints"
            )
        states = [cls._state(o) for o in obs]  # every shape is checked before any controller changes
        if len({id(c) for c in controllers}) != len(controllers):
            raise ActionError("nmpc: act_batch got the same controller twice; each run needs its own controller")
        own = [0.0] * len(controllers)
        groups: dict[int, list[int]] = {}
        backups: list[State | None] = []
        for i, (ctrl, x0, h) in enumerate(zip(controllers, states, h_ref, strict=True)):
            start = time.perf_counter()
            if not ctrl._started:
                ctrl.reset(obs[i], h)
            backups.append(ctrl.rti.snapshot() if ctrl.config.max_step_ms is not None else None)
            if np.all(np.isfinite(x0)) and np.isfinite(h):
                groups.setdefault(id(ctrl.rti.batched), []).append(i)
            own[i] = time.perf_counter() - start
        outputs: dict[int, list[FloatArray]] = {}
        shared = [0.0] * len(controllers)
        for members in groups.values():
            start = time.perf_counter()
            batched = controllers[members[0]].rti.batched
            results = batched([controllers[i].rti.inputs(states[i], h_ref[i]) for i in members])
            elapsed = time.perf_counter() - start
            for i, out in zip(members, results, strict=True):
                outputs[i], shared[i] = out, elapsed
        return [ctrl._finish(outputs.get(i), backups[i], shared[i], own[i]) for i, ctrl in enumerate(controllers)]

    def _finish(
        self, outputs: list[FloatArray] | None, backup: State | None, shared_s: float, own_s: float
    ) -> FloatArray:
        """The rest of one ``act`` after the compiled call (``outputs`` None: nothing was evaluated)."""
        start = time.perf_counter()
        report = self.rti.step(outputs) if outputs is not None else None
        limit = self.config.max_step_ms
        elapsed_ms = 1e3 * (shared_s + own_s + time.perf_counter() - start)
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
            "step_ms": 1e3 * (shared_s + own_s + time.perf_counter() - start),
            "compiled_ms": 1e3 * shared_s,
            "condense_ms": 1e3 * (self.rti.seconds["condense"] if outputs is not None else 0.0),
            "qp_ms": 1e3 * (self.rti.seconds["qp"] if outputs is not None else 0.0),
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
            raise ActionError(f"nmpc: the observation needs q and qdot of shape (4,), got {q.shape} and {qdot.shape}")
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
