"""Fixed-step integrators built from calls to a compiled right-hand side."""

from __future__ import annotations

import casadi as ca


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
