"""Nonlinear MPC for Leo: direct multiple shooting, Gauss-Newton real-time iteration (plugin ``nmpc``).

See docs/nmpc.md for the formulation, the integrator and QP choices (with measurements) and the shift.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import ClassVar

import numpy as np
from pydantic import BaseModel

from mpmlctl.contracts import FloatArray, Observation, State, Transition
from mpmlctl.errors import ActionError, ConfigError
from mpmlctl.leo.actuation import applied_command
from mpmlctl_plugins.controllers.nmpc.config import NmpcConfig, Weights
from mpmlctl_plugins.controllers.nmpc.disturbance import DisturbanceEstimator
from mpmlctl_plugins.controllers.nmpc.rti import Rti, StepReport, iterate, views

__all__ = ["NmpcConfig", "NmpcController", "Weights"]


class NmpcController:
    """Nominal controller: one real-time iteration per ``act`` on the idealized Leo model.

    ``act`` returns the first control of the improved plan. When the QP fails or the QP data or the new
    plan is not finite, the iterate is lost (a diverged plan stays diverged when it is only shifted):
    it restarts from the measured state as at ``reset`` and returns the first control of that plan.
    When the input is not finite, or the step exceeds ``max_step_ms``, it returns the first control of
    the shifted previous plan. Either way it reports ``info["fallback"] = 1`` (``"restart"`` = 1 for
    a restart). The output is always finite and within +-``u_max`` V.

    With a ``disturbance`` in observer mode, each ``act`` first updates the estimate from the last step
    (this controller's command and where the plant went); in learned mode ``update`` learns it from the
    learning episodes' transitions (``learns`` is then True). Either way the plan uses the estimate.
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
        self.disturbance: DisturbanceEstimator | None = None
        if config.disturbance is not None:
            self.disturbance = DisturbanceEstimator(
                config.disturbance, self.rti.rhs, config.control_period, config.compile
            )
        self._last = np.full(12, np.nan)
        """The state and the command of the last act (8 + 4), NaN at an episode start."""

        self.learns = config.learns
        self._observes = self.disturbance is not None and not config.learns

    @property
    def info(self) -> Mapping[str, float]:
        return self._info

    def _observe(self, x: FloatArray) -> None:
        """Observer mode: the estimate after the step from ``_last`` to ``x``, handed to the model."""
        if self.disturbance is not None and self._observes:
            if not np.isnan(self._last[0]):
                self.disturbance.observe(self._last[:8], self._last[8:], x)
            self.rti.model_params[:] = self.disturbance.params

    def update(self, transition: Transition) -> None:
        """Learned mode: learn the disturbance from a learning episode's step (the command that was applied)."""
        if self.disturbance is None or not self.learns or transition.failed:
            return
        u = applied_command(transition.u_nominal, transition.action)
        self.disturbance.observe(transition.obs.x, u, transition.next_obs.x)
        self.rti.model_params[:] = self.disturbance.params

    def reset(self, obs: Observation, h_ref: float) -> None:
        x0 = self._state(obs)
        self._last[:] = np.nan
        if self.disturbance is not None:
            if self._observes:
                self.disturbance.clear()
            self.rti.model_params[:] = self.disturbance.params
        finite = bool(np.all(np.isfinite(x0)))
        start = x0 if finite else np.zeros_like(x0)
        iterations = self.rti.cold_start(start, h_ref, self.config.init_iterations if finite else 0)
        self._fallbacks = 0
        self._started = True
        self._info = {"fallback": 0.0, "fallback_total": 0.0, "qp_iter": float(iterations)}

    def act(self, obs: Observation, h_ref: float) -> FloatArray:
        return type(self).act_batch([self], [obs], [h_ref])[0]

    @classmethod
    def act_batch(
        cls, controllers: Sequence[NmpcController], obs: Sequence[Observation], h_ref: Sequence[float]
    ) -> list[FloatArray]:
        """``act`` of every controller; the controllers of one config share the numpy and compiled work.

        Each controller gets exactly what its own ``act`` would give: ``act`` is this with one
        controller, and every shared operation works controller by controller (``qp`` module). Its
        ``step_ms`` (and the ``max_step_ms`` time-out) counts the whole shared work of its config
        (compiled call, condensing, expansion, bookkeeping) plus its own reset and QP.
        """
        if not len(controllers) == len(obs) == len(h_ref):
            raise ActionError(
                f"nmpc: act_batch needs one observation and one h_ref per controller, got "
                f"{len(controllers)} controllers, {len(obs)} observations and {len(h_ref)} setpoints"
            )
        measured = np.empty((len(controllers), 9))  # x0 and h_ref of each; every shape is checked first
        for row, o, h in zip(measured, obs, h_ref, strict=True):
            row[:4], row[4:8] = cls._checked(o)
            row[8] = h
        if len({id(c) for c in controllers}) != len(controllers):
            raise ActionError("nmpc: act_batch got the same controller twice; each run needs its own controller")
        own = [0.0] * len(controllers)
        groups: dict[int, list[int]] = {}
        for i, ctrl in enumerate(controllers):
            start = time.perf_counter()
            if not ctrl._started:
                ctrl.reset(obs[i], h_ref[i])
            ctrl._observe(measured[i, :8])
            own[i] = time.perf_counter() - start
            groups.setdefault(id(ctrl.rti.batched), []).append(i)
        if len(groups) == 1:  # the common case: one config
            return cls._act_group(list(controllers), measured, own)
        actions: list[FloatArray] = [np.zeros(4)] * len(controllers)
        for members in groups.values():
            group = [controllers[i] for i in members]
            for i, u in zip(members, cls._act_group(group, measured[members], [own[i] for i in members]), strict=True):
                actions[i] = u
        return actions

    @staticmethod
    def _act_group(controllers: list[NmpcController], measured: FloatArray, own_s: list[float]) -> list[FloatArray]:
        """One act of controllers of one config; ``measured`` (B, 9) holds each state x0 and h_ref."""
        start = time.perf_counter()
        rtis = [c.rti for c in controllers]
        cfg = rtis[0].cfg
        plans = np.array([r.plan for r in rtis])
        duals = [r.qp.dual for r in rtis]  # solves replace the array, never change it
        valid: list[bool] = np.asarray(
            np.isfinite(measured).all(axis=1)
        ).tolist()  # the others are left out and fall back
        evaluated = [i for i, v in enumerate(valid) if v]
        everyone = len(evaluated) == len(rtis)
        reports: list[StepReport | None] = [None] * len(rtis)
        qp_s = [0.0] * len(rtis)
        compiled_s = condense_s = 0.0
        if evaluated:
            subset = slice(None) if everyone else evaluated
            it = iterate([rtis[i] for i in evaluated], plans[subset], measured[subset, :8], measured[subset, 8])
            compiled_s, condense_s = it.compiled_s, it.condense_s
            for j, done, seconds in zip(evaluated, it.reports, it.qp_s, strict=True):
                reports[j], qp_s[j] = done, seconds
        # Each controller is charged the shared work and its own reset and QP, not the others' QPs.
        all_qp_s = sum(qp_s)
        offset = [own + qp - all_qp_s for own, qp in zip(own_s, qp_s, strict=True)]
        timed_out = [False] * len(rtis)
        if cfg.max_step_ms is not None:
            elapsed = time.perf_counter() - start
            timed_out = [1e3 * (elapsed + o) > cfg.max_step_ms for o in offset]
            for i in (i for i, late in enumerate(timed_out) if late):
                rtis[i].qp.dual = duals[i]  # the plan from before the step is kept, so are its multipliers
        if evaluated:
            take = [ok and not timed_out[i] for i, ok in zip(evaluated, it.ok, strict=True)]
            if everyone and all(take):
                plans = it.plans
            else:
                plans[[i for i, t in zip(evaluated, take, strict=True) if t]] = it.plans[take]
        X, U, u_prev = views(cfg, plans)
        np.minimum(np.maximum(U[:, 0], -cfg.u_max), cfg.u_max, out=u_prev)  # the output: within +-u_max ...
        if not math.isfinite(u_prev.sum()):  # ... and finite (the last line of defence)
            u_prev[~np.isfinite(u_prev).all(axis=1)] = 0.0
        Rti.shift(rtis[0].theta, X, U)
        elapsed = time.perf_counter() - start
        for i, (ctrl, rti, report) in enumerate(zip(controllers, rtis, reports, strict=True)):
            rti.plan[:] = plans[i]
            restart = report is not None and not report.success and not timed_out[i]
            restart_s = 0.0
            if restart:  # the iterate is lost: a cold one at the measured state, as at reset
                begin = time.perf_counter()
                rti.cold_start(measured[i, :8], measured[i, 8], cfg.init_iterations)
                u_prev[i] = np.clip(rti.U[0], -cfg.u_max, cfg.u_max)
                rti.u_prev[:] = u_prev[i]
                Rti.shift(rti.theta, rti.X[None], rti.U[None])
                restart_s = time.perf_counter() - begin
            if ctrl._observes:
                ctrl._last[:8], ctrl._last[8:] = measured[i, :8], u_prev[i]
            fallback = restart or report is None or timed_out[i]
            ctrl._fallbacks += fallback
            ctrl._info = {
                "fallback": float(fallback),
                "fallback_total": float(ctrl._fallbacks),
                "timeout": float(timed_out[i]),
                "restart": float(restart),
                "qp_iter": float(report.qp_iter if report else 0),
                "step_norm": report.step_norm if report else 0.0,
                "defect": report.defect if report else 0.0,
                "newton": report.newton if report else 0.0,
                "refined": float(report.refined) if report else 0.0,
                "step_ms": 1e3 * (elapsed + offset[i] + restart_s),  # a restart is its own work, like a reset
                "compiled_ms": 1e3 * compiled_s,
                "condense_ms": 1e3 * condense_s,
                "qp_ms": 1e3 * qp_s[i],
            }
        return list(u_prev.copy())

    @staticmethod
    def _checked(obs: Observation) -> tuple[FloatArray, FloatArray]:
        q = np.asarray(obs.q, dtype=float)
        qdot = np.asarray(obs.qdot, dtype=float)
        if q.shape != (4,) or qdot.shape != (4,):
            raise ActionError(f"nmpc: the observation needs q and qdot of shape (4,), got {q.shape} and {qdot.shape}")
        return q, qdot

    @classmethod
    def _state(cls, obs: Observation) -> FloatArray:
        return np.concatenate(cls._checked(obs))

    def snapshot(self) -> State:
        """The warm start: node states X, controls U, last control, QP multipliers, counters."""
        disturbance = {} if self.disturbance is None else self.disturbance.snapshot()
        return {
            **self.rti.snapshot(),
            "started": np.array([float(self._started)]),
            "fallbacks": np.array([float(self._fallbacks)]),
            **{f"disturbance.{k}": v for k, v in disturbance.items()},
            **({"last": self._last.copy()} if self._observes else {}),
        }

    def restore(self, state: State) -> None:
        self.rti.restore(state)
        self._started = bool(state["started"][0])
        self._fallbacks = int(state["fallbacks"][0])
        if self.disturbance is not None:
            prefix = "disturbance."
            self.disturbance.restore({k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)})
            if self._observes:
                self._last[:] = state["last"]
            self.rti.model_params[:] = self.disturbance.params
