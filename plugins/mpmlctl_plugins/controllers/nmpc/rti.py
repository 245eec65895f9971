"""Gauss-Newton real-time iteration (RTI) on the condensed multiple-shooting QP.

Per control step: linearise every interval at the current iterate (one compiled call, or one for a
batch of controllers), condense, solve one QP with the measured x0 and h_ref (feedback), take the full
step, then shift the plan by one control period for the next step (preparation). ``reset`` runs a few
iterations without shift.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from mpmlctl.contracts import FloatArray, State
from mpmlctl.leo.dynamics import leo_rhs
from mpmlctl_plugins.controllers.nmpc import ocp
from mpmlctl_plugins.controllers.nmpc.codegen import Batched
from mpmlctl_plugins.controllers.nmpc.config import NmpcConfig
from mpmlctl_plugins.controllers.nmpc.qp import Condenser, QpSolver

NX, NU = ocp.NX, ocp.NU


@dataclass(frozen=True)
class StepReport:
    """What one iteration did."""

    success: bool
    qp_iter: int
    step_norm: float
    """max |du| of the QP step, V (0 on failure)."""
    defect: float
    """max |x_{k+1} - F(x_k, u_k)| of the iterate before the step (shooting gaps), rad or rad/s."""


@functools.lru_cache(maxsize=8)
def machinery(cfg: NmpcConfig) -> tuple[ca.Function, Batched]:
    """The idealized right-hand side and the compiled linearisation (for any batch size), once per config."""
    rhs = leo_rhs()
    return rhs, Batched(ocp.linearization(rhs, cfg), cfg.compile)


class Rti:
    """The iterate (node states X (N+1, 8), controls U (N, 4)) and the machinery to improve it.

    One iteration is ``inputs`` (the compiled call's arguments), the compiled call (``batched``, for
    one or many controllers of the same config), then ``step`` on its outputs (QP solve and update).
    """

    def __init__(self, cfg: NmpcConfig) -> None:
        self.cfg = cfg
        self.n = cfg.intervals
        self.rhs, self.batched = machinery(cfg)
        self.compiled = self.batched.compiled
        self.condenser = Condenser(cfg)
        self.qp = QpSolver(cfg, self.condenser.n_z, self.condenser.n_rows)
        self.X = np.zeros((self.n + 1, NX))
        self.U = np.zeros((self.n, NU))
        self.u_prev = np.zeros(NU)
        self._x0 = np.zeros(NX)
        self._href = np.zeros(1)
        self.theta = cfg.control_period / cfg.interval_s if cfg.shift == "interpolate" else 0.0
        self.seconds = {"condense": 0.0, "qp": 0.0}
        """Time of the last ``step``'s numpy condensing and QP solve (working rows and DAQP), s."""

    def initialize(self, x0: FloatArray) -> None:
        """A cold iterate: every node at x0, every control at the voltage holding x0 still."""
        self.X[:] = x0
        hold = ocp.hold_voltage(self.rhs, x0)
        if not np.all(np.isfinite(hold)):
            hold = np.zeros(NU)
        self.U[:] = np.clip(hold, -self.cfg.u_max, self.cfg.u_max)
        self.u_prev[:] = self.U[0]
        self.qp.reset()

    def inputs(self, x0: FloatArray, h_ref: float) -> list[FloatArray]:
        """The compiled call's flat arguments at the current iterate (views, valid until ``step``)."""
        self._x0[:] = x0
        self._href[0] = h_ref
        return [self.X.ravel(), self.U.ravel(), self._href]

    def iterate(self, x0: FloatArray, h_ref: float) -> StepReport:
        """One Gauss-Newton SQP iteration with the full step (a batch of one)."""
        return self.step(self.batched([self.inputs(x0, h_ref)])[0])

    def step(self, lin: list[FloatArray]) -> StepReport:
        """Condense the compiled call's outputs ``lin``, solve the QP, take the full step; unchanged on failure."""
        start = time.perf_counter()
        self.seconds["condense"] = self.seconds["qp"] = 0.0
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite data is caught just below
            qp = self.condenser.condense(self._x0, self.X, self.U, self.u_prev, lin)
        defect = float(np.max(np.abs(self.condenser.gaps)))
        condensed = time.perf_counter()
        self.seconds["condense"] = condensed - start
        if not np.isfinite(qp.H.sum() + qp.g.sum() + qp.A.sum()):  # NaN and inf propagate through sums
            self.qp.reset()
            return StepReport(False, 0, 0.0, defect)
        result = self.qp.solve(qp)
        self.seconds["qp"] = time.perf_counter() - condensed
        if not result.success:
            return StepReport(False, result.iterations, 0.0, defect)
        du = result.z[: self.condenser.n_du]
        X_new = self.X + (qp.G @ du) + qp.c
        U_new = self.U + du.reshape(self.n, NU)
        if not (np.isfinite(X_new).all() and np.isfinite(U_new).all()):
            self.qp.reset()
            return StepReport(False, result.iterations, 0.0, defect)
        self.X[:] = X_new
        np.clip(U_new, -self.cfg.u_max, self.cfg.u_max, out=self.U)
        return StepReport(True, result.iterations, float(np.max(np.abs(du))), defect)

    def shift(self) -> None:
        """Move the plan forward by one control period (linear interpolation between nodes)."""
        t = self.theta
        if t == 0.0:
            return
        self.X[:-1] += t * (self.X[1:] - self.X[:-1])
        self.U[:-1] += t * (self.U[1:] - self.U[:-1])

    def snapshot(self) -> State:
        return {"X": self.X.copy(), "U": self.U.copy(), "u_prev": self.u_prev.copy(), **self._dual_state()}

    def _dual_state(self) -> State:
        dual = self.qp.dual
        return {"dual": np.zeros(0) if dual is None else dual.copy()}

    def restore(self, state: State) -> None:
        self.X[:] = state["X"]
        self.U[:] = state["U"]
        self.u_prev[:] = state["u_prev"]
        dual = np.asarray(state["dual"], dtype=float)
        self.qp.dual = dual.copy() if dual.size else None
