"""Fixed-step integrators built from calls to a compiled right-hand side."""

from __future__ import annotations

from typing import Any

import casadi as ca


def n_params(rhs: ca.Function) -> int:
    """Length of the model parameter p of ``rhs(x, u[, p])``: 0 for the plain model ``rhs(x, u)``."""
    return rhs.size1_in(2) if rhs.n_in() > 2 else 0


def param_symbols(rhs: ca.Function, sym: Any = ca.SX, name: str = "p") -> list[Any]:
    """``[p]``, a ``sym`` (``ca.SX`` or ``ca.MX``) of the length of ``rhs``'s parameter, or ``[]`` for the
    plain model: spliced as ``*p`` into the calls and inputs that carry it."""
    n = n_params(rhs)
    return [sym.sym(name, n)] if n else []


def rk4_control_step(rhs: ca.Function, period: float, substeps: int, name: str = "rk4") -> ca.Function:
    """``name(x, u) -> x_next``: ``substeps`` classical RK4 steps over ``period`` s with u held constant.

    ``rhs(x, u) -> xdot`` is called (not inlined) from an MX graph, so the graph has 4 calls per substep.
    """
    if substeps < 1 or period <= 0.0:
        raise ValueError(f"need substeps >= 1 and period > 0, got {substeps} and {period}")
    nx = rhs.size1_in(0)
    nu = rhs.size1_in(1)
    x = ca.MX.sym("x", nx)
    u = ca.MX.sym("u", nu)
    h = period / substeps
    xs = ca.SX.sym("x", nx)
    us = ca.SX.sym("u", nu)
    k1 = rhs(xs, us)
    k2 = rhs(xs + 0.5 * h * k1, us)
    k3 = rhs(xs + 0.5 * h * k2, us)
    k4 = rhs(xs + h * k3, us)
    stage = ca.Function(f"{name}_substep", [xs, us], [xs + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)])
    xk = x
    for _ in range(substeps):
        xk = stage(xk, u)
    return ca.Function(name, [x, u], [xk], ["x", "u"], ["x_next"])


def rk4_sensitivities(
    rhs: ca.Function, period: float, substeps: int, name: str = "rk4_sensitivities", wrt_state: bool = True
) -> ca.Function:
    """``name(x, u[, p]) -> (x_next, d x_next / d(x, u))``: ``substeps`` RK4 steps over ``period`` s.

    ``rhs(x, u[, p])``: u and p are held; the sensitivities are propagated stage by stage from the
    Jacobians of ``rhs`` (forward mode), not by differentiating the unrolled steps. Without
    ``wrt_state`` only ``d x_next / d u`` is propagated (about a third of the work).
    """
    if substeps < 1 or period <= 0.0:
        raise ValueError(f"need substeps >= 1 and period > 0, got {substeps} and {period}")
    nx, nu = rhs.size1_in(0), rhs.size1_in(1)
    xs = ca.SX.sym("x", nx)
    us = ca.SX.sym("u", nu)
    ps = param_symbols(rhs)
    fx = rhs(xs, us, *ps)
    jac = ca.Function("rhs_jac", [xs, us, *ps], [fx, ca.jacobian(fx, ca.vertcat(xs, us))])
    h = period / substeps
    x = ca.MX.sym("x", nx)
    u = ca.MX.sym("u", nu)
    p = param_symbols(rhs, ca.MX)
    S = ca.horzcat(ca.MX.eye(nx), ca.MX.zeros(nx, nu)) if wrt_state else ca.MX.zeros(nx, nu)
    E = ca.horzcat(ca.MX.zeros(nu, nx), ca.MX.eye(nu)) if wrt_state else ca.MX.eye(nu)
    xk = x
    for _ in range(substeps):
        k1, J1 = jac(xk, u, *p)
        d1 = J1 @ ca.vertcat(S, E)
        k2, J2 = jac(xk + h / 2 * k1, u, *p)
        d2 = J2 @ ca.vertcat(S + h / 2 * d1, E)
        k3, J3 = jac(xk + h / 2 * k2, u, *p)
        d3 = J3 @ ca.vertcat(S + h / 2 * d2, E)
        k4, J4 = jac(xk + h * k3, u, *p)
        d4 = J4 @ ca.vertcat(S + h * d3, E)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        S = S + h / 6 * (d1 + 2 * d2 + 2 * d3 + d4)
    return ca.Function(name, [x, u, *p], [xk, S], ["x", "u", *["p"] * len(p)], ["x_next", "sens"])
