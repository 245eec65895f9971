"""Gauss-Newton real-time iteration (RTI) on the condensed multiple-shooting QP.

Per control step: linearise every interval at the current iterate (one compiled call, or one for a
batch of controllers), condense, solve one QP with the measured x0 and h_ref (feedback), take the full
step, then shift the plan by one control period for the next step (preparation). ``reset`` runs a few
iterations without shift.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np

from mpmlctl.contracts import FloatArray, State
from mpmlctl.leo.dynamics import leo_rhs
from mpmlctl.leo.integrate import n_params
from mpmlctl_plugins.controllers.nmpc import ocp
from mpmlctl_plugins.controllers.nmpc.codegen import Batched
from mpmlctl_plugins.controllers.nmpc.config import NmpcConfig
from mpmlctl_plugins.controllers.nmpc.disturbance import disturbed_rhs
from mpmlctl_plugins.controllers.nmpc.qp import Condenser, QpSolver

NX, NU = ocp.NX, ocp.NU


class StepReport(NamedTuple):
    """What one iteration did."""

    success: bool
    qp_iter: int
    step_norm: float
    """max |du| of the QP step, V (0 on failure)."""
    defect: float
    """max |x_{k+1} - F(x_k, u_k)| of the iterate before the step (shooting gaps), rad or rad/s."""
    newton: float
    """The integrator's last simplified-Newton correction, largest over the intervals, times the step: rad/s."""
    refined: bool
    """``newton`` exceeded ``newton_tolerance``: the iterate was linearised again on ``cfg.refined``."""


class Machinery(NamedTuple):
    """What every controller of one config shares."""

    rhs: ca.Function
    """The model's right-hand side: the idealized Leo, with ``model_friction`` if any, as ``rhs(x, u)``;
    with a disturbance ``rhs(x, u, p)``, p the disturbance's parameters (``Rti.model_params``)."""
    batched: Batched
    """The compiled linearisation, any batch size."""
    refined: Batched | None
    """The same on ``cfg.refined``'s finer integrator (None without ``newton_tolerance``)."""
    condenser: Condenser


@functools.lru_cache(maxsize=8)
def machinery(cfg: NmpcConfig) -> Machinery:
    """What every controller of one config shares, made once per config."""
    rhs = leo_rhs(cfg.model_friction)
    if cfg.disturbance is not None:
        rhs = disturbed_rhs(rhs, cfg.disturbance)
    refined = None
    if cfg.newton_tolerance is not None and cfg.integrator == "radau":
        refined = Batched(ocp.linearization(rhs, cfg.refined), cfg.compile)
    return Machinery(rhs, Batched(ocp.linearization(rhs, cfg), cfg.compile), refined, Condenser(cfg))


@dataclass
class Iteration:
    """One RTI iteration of a batch of iterates of one config: the improved plans, not yet taken."""

    plans: FloatArray
    """(B, plan size): ``Rti.plan`` layout after the full step (controls clipped to +-u_max)."""
    ok: list[bool]
    """The QP was solved and the new plan is finite (else the plan must stay as it was)."""
    reports: list[StepReport]
    compiled_s: float
    """The compiled call (shared by the batch), s."""
    condense_s: float
    """The vectorised numpy work: condensing and expanding the solutions (shared by the batch), s."""
    qp_s: list[float]
    """Each QP solve (working rows and DAQP), s."""


def views(cfg: NmpcConfig, plans: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Node states X (B, N+1, 8), controls U (B, N, 4) and last controls (B, 4) of stacked plans (views)."""
    b, n = len(plans), cfg.intervals
    x_end = (n + 1) * NX
    u_end = x_end + n * NU
    return plans[:, :x_end].reshape(b, n + 1, NX), plans[:, x_end:u_end].reshape(b, n, NU), plans[:, u_end:]


def iterate(rtis: Sequence[Rti], plans: FloatArray, x0: FloatArray, h_ref: FloatArray) -> Iteration:
    """One Gauss-Newton iteration with the full step for the stacked ``plans`` of ``rtis`` (one config).

    x0 (B, 8) are the measured states, h_ref (B,) the setpoints. The compiled call, condensing and
    expansion are done once for the batch, the QPs one by one. Only the QP solvers' multipliers change.
    """
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite data is caught where it matters
        return _iterate(rtis, plans, x0, h_ref)


def _iterate(rtis: Sequence[Rti], plans: FloatArray, x0: FloatArray, h_ref: FloatArray) -> Iteration:
    start = time.perf_counter()
    cfg = rtis[0].cfg
    X, U, u_prev = views(cfg, plans)
    inputs = [X, U, h_ref]
    if rtis[0].model_params.size:
        inputs.append(np.array([r.model_params for r in rtis]))
    lin = rtis[0].batched(inputs)
    newton = lin[4][:, 0].tolist()
    refined_by, tolerance = rtis[0].machinery.refined, cfg.newton_tolerance
    rough = [] if refined_by is None or tolerance is None else [i for i, v in enumerate(newton) if not v <= tolerance]
    if refined_by is not None and rough:  # the Newton iterations did not converge: an integration to trust
        lin = [np.array(out) for out in lin]  # own copies: the compiled buffers are reused by the next call
        for i in rough:  # one row at a time: the size built with the controller, never a compile mid-run
            for out, fine in zip(lin, refined_by([a[i : i + 1] for a in inputs]), strict=True):
                out[i] = fine[0]
    compiled = time.perf_counter()
    batch = rtis[0].condenser.condense(x0, X, U, u_prev, lin)
    condensed = time.perf_counter()
    b, nd, x_end = len(rtis), batch.condenser.n_du, X[0].size
    steps = np.zeros((b, 1 + nd))  # (1, du): homogeneous, as ``Batch.nodes`` takes it
    steps[:, 0] = 1.0
    solved = [False] * b
    iterations = [0] * b
    qp_s = [0.0] * b
    finite_data = batch.finite.tolist()
    for i, rti in enumerate(rtis):
        if not finite_data[i]:
            rti.qp.reset()
            continue
        begin = time.perf_counter()
        result = rti.qp.solve(batch.qp(i))
        qp_s[i] = time.perf_counter() - begin
        iterations[i] = result.iterations
        if result.success:
            steps[i, 1:] = result.z[:nd]
            solved[i] = True
    expand = time.perf_counter()
    new = plans.copy()
    new[:, :x_end] += (batch.nodes @ steps[:, None, :, None]).reshape(b, x_end)
    new_U = new[:, x_end : x_end + nd]
    new_U += steps[:, 1:]
    finite: list[bool] = np.asarray(np.isfinite(new).all(axis=1)).tolist()
    np.minimum(np.maximum(new_U, -cfg.u_max, out=new_U), cfg.u_max, out=new_U)
    step_norm = np.abs(steps[:, 1:]).max(axis=1).tolist()
    defect = batch.defect.tolist()
    refined = [i in rough for i in range(b)]
    ok = [s and f for s, f in zip(solved, finite, strict=True)]
    reports = []
    for i, rti in enumerate(rtis):
        if solved[i] and not finite[i]:
            rti.qp.reset()
        reports.append(
            StepReport(ok[i], iterations[i], step_norm[i] if ok[i] else 0.0, defect[i], newton[i], refined[i])
        )
    condense_s = condensed - compiled + time.perf_counter() - expand
    return Iteration(new, ok, reports, compiled - start, condense_s, qp_s)


class Rti:
    """The iterate (node states X (N+1, 8), controls U (N, 4)) and the machinery to improve it.

    ``plan`` holds X, U and the last applied control ``u_prev`` in one vector (they are views of it),
    so a batch stacks and stores them in one operation each. One iteration is ``iterate`` (module
    level, for one or many controllers of the same config); ``Rti.iterate`` is that for this
    controller alone, taking the step.
    """

    def __init__(self, cfg: NmpcConfig) -> None:
        self.cfg = cfg
        self.n = cfg.intervals
        self.machinery = machinery(cfg)
        self.rhs, self.batched, self.condenser = self.machinery.rhs, self.machinery.batched, self.machinery.condenser
        self.qp = QpSolver(cfg, self.condenser.n_z, self.condenser.n_rows)
        self.plan = np.zeros((self.n + 1) * NX + self.n * NU + NU)
        X, U, u_prev = views(cfg, self.plan[None])
        self.X, self.U, self.u_prev = X[0], U[0], u_prev[0]
        self.theta = cfg.control_period / cfg.interval_s if cfg.shift == "interpolate" else 0.0
        self.model_params = np.zeros(n_params(self.rhs))
        """The model parameter p of ``rhs(x, u, p)`` for the next iterations (empty for ``rhs(x, u)``)."""

    def initialize(self, x0: FloatArray) -> None:
        """A cold iterate: every node at x0, every control at the voltage holding x0 still."""
        self.X[:] = x0
        hold = ocp.hold_voltage(self.rhs, x0, self.model_params if self.model_params.size else None)
        if not np.all(np.isfinite(hold)):
            hold = np.zeros(NU)
        self.U[:] = np.clip(hold, -self.cfg.u_max, self.cfg.u_max)
        self.u_prev[:] = self.U[0]
        self.qp.reset()

    def cold_start(self, x0: FloatArray, h_ref: float, iterations: int) -> int:
        """``initialize`` at x0, then ``iterations`` iterations; returns the QP iterations they took."""
        self.initialize(x0)
        return sum(self.iterate(x0, h_ref).qp_iter for _ in range(iterations))

    def iterate(self, x0: FloatArray, h_ref: float) -> StepReport:
        """One iteration for this iterate alone (a batch of one), the step taken unless it failed."""
        it = iterate([self], self.plan[None], x0[None], np.array([h_ref]))
        if it.ok[0]:
            self.plan[:] = it.plans[0]
        return it.reports[0]

    @staticmethod
    def shift(theta: float, X: FloatArray, U: FloatArray) -> None:
        """Move stacked plans X (B, N+1, 8), U (B, N, 4) forward by the fraction ``theta`` of an interval.

        Linear interpolation between nodes, in place; the last node and control are kept.
        """
        if theta == 0.0:
            return
        X[:, :-1] += theta * (X[:, 1:] - X[:, :-1])
        U[:, :-1] += theta * (U[:, 1:] - U[:, :-1])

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
