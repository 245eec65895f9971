"""The NMPC's problem through CasADi's plain ``sqpmethod``: the reference the benchmark compares with.

Same multiple-shooting discretisation (the interval integrator of ``ocp``, here differentiated by
CasADi's AD), objective and bounds, but hard state bounds, the exact Hessian (sqpmethod has no
Gauss-Newton option), CasADi's VM (no code generation) and a sparse QP (qrqp by default: it takes
under 1 ms of a call here and prints no banner).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from mpmlctl.contracts import FloatArray
from mpmlctl.leo import kinematics as kin
from mpmlctl.leo import params
from mpmlctl.leo.dynamics import leo_rhs
from mpmlctl_plugins.controllers.nmpc import ocp
from mpmlctl_plugins.controllers.nmpc.config import NmpcConfig


@dataclass
class PlainSqp:
    """One sqpmethod iteration per ``step`` call, warm-started from the previous call."""

    solver: ca.Function
    bounds: dict[str, FloatArray]
    guess: FloatArray
    lam_g: FloatArray

    def step(self, x0: FloatArray, h_ref: float) -> FloatArray:
        """The first control (V) after one SQP iteration from the previous solution."""
        sol = self.solver(x0=self.guess, p=np.r_[x0, h_ref], lam_g0=self.lam_g, **self.bounds)
        self.guess = np.asarray(sol["x"], dtype=float).ravel()
        self.lam_g = np.asarray(sol["lam_g"], dtype=float).ravel()
        n = (self.guess.size - 8) // 12  # 8 (N + 1) node states, then 4 N controls
        return np.asarray(self.guess[8 * (n + 1) : 8 * (n + 1) + 4], dtype=float)


QP_OPTIONS: dict[str, dict[str, Any]] = {
    "qrqp": {"print_iter": False, "print_header": False},
    "qpoases": {"printLevel": "none"},
    "osqp": {"osqp": {"verbose": False}},
}


def plain_sqp(cfg: NmpcConfig, x0: FloatArray, qpsol: str = "qrqp", hessian: str = "exact") -> PlainSqp:
    """Build the reference solver, initialised with every node at ``x0`` and zero controls.

    ``qpsol`` is one of ``QP_OPTIONS``; ``hessian`` is sqpmethod's ``hessian_approximation``.
    """
    n, T = cfg.intervals, cfg.interval_s
    interval = ocp.interval_function(leo_rhs(), cfg, sensitivities=False)
    residual = ocp.residuals(cfg)
    X = ca.MX.sym("X", 8, n + 1)
    U = ca.MX.sym("U", 4, n)
    p = ca.MX.sym("p", 9)  # x0 (8), h_ref
    objective: Any = 0
    constraints = [X[:, 0] - p[:8]]
    for k in range(n):
        constraints.append(X[:, k + 1] - interval(X[:, k], U[:, k]))
        r = residual(X[:, k + 1], p[8])[0]
        objective += (T if k < n - 1 else T / 2) * ca.dot(r, r)
        constraints.append(kin.com_x(X[:4, k + 1]))
    nlp: dict[str, Any] = {"x": ca.veccat(X, U), "p": p, "f": objective, "g": ca.vertcat(*constraints)}
    quiet = {"print_header": False, "print_iteration": False, "print_status": False, "print_time": False}
    options: dict[str, Any] = {
        **quiet,
        "max_iter": 1,
        "hessian_approximation": hessian,
        "qpsol": qpsol,
        "qpsol_options": {**QP_OPTIONS[qpsol], "error_on_fail": False},
        "error_on_fail": False,
    }
    solver = ca.nlpsol("plain_sqp", "sqpmethod", nlp, options)
    lo, hi = ocp.constraint_bounds(cfg)
    lbx = np.r_[np.tile(lo[:8], n + 1), np.full(4 * n, -cfg.u_max)]
    ubx = np.r_[np.tile(hi[:8], n + 1), np.full(4 * n, cfg.u_max)]
    lbx[:8], ubx[:8] = -np.inf, np.inf  # node 0 is pinned by the first constraint
    lbg = np.r_[np.zeros(8), np.tile(np.r_[np.zeros(8), params.HEEL_X], n)]
    ubg = np.r_[np.zeros(8), np.tile(np.r_[np.zeros(8), params.TIP_X], n)]
    bounds = {"lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
    guess = np.r_[np.tile(x0, n + 1), np.zeros(4 * n)]
    return PlainSqp(solver, bounds, guess, np.zeros(lbg.size))
