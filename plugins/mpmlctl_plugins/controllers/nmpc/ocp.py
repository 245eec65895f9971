"""The NMPC's optimal control problem, discretised by direct multiple shooting, as CasADi functions.

States x = (q, qdot) (rad, rad/s), controls u (V), piecewise constant over N intervals; parameter h_ref (m).

    min   sum_k w_k ||r(x_k, h_ref)||^2 + penalty(slacks)        (Gauss-Newton, trapezoidal weights w_k)
    s.t.  x_0 = measured state,  x_{k+1} = F(x_k, u_k),  |u_k| <= u_max,
          q_lower <= q_k <= q_upper, |qdot_k| <= rate_max, heel <= x_c(q_k) <= tip   (k = 1..N, soft)

``linearization`` evaluates every interval with its sensitivities, the residuals and the constraints
in one mapped call; ``qp.Condenser`` turns that into a dense QP in the controls. The right-hand side stays
one function; integrators and their sensitivities are built from calls to it (DESIGN.md section 4).
"""

from __future__ import annotations

import functools
from typing import Any

import casadi as ca
import numpy as np

from mpmlctl.leo import kinematics as kin
from mpmlctl.leo import params
from mpmlctl.leo.integrate import n_params, param_symbols, rk4_control_step, rk4_sensitivities
from mpmlctl_plugins.controllers.nmpc.config import NmpcConfig

NX, NU, NQ = 8, 4, 4
NR = 7
"""Residuals: height, CoM x, torso pitch, four joint rates."""
NC = 9
"""Softened path constraints per node: 8 state bounds and x_c."""
CONSTRAINT_SCALE = np.array([1.0] * 8 + [0.01])
"""A slack of 1 means 1 rad, 1 rad/s or 0.01 m of violation."""

# 2-stage Radau IIA (order 3, L-stable, stiffly accurate): Butcher matrix, nodes and the matrix squared.
_RADAU_A = np.array([[5.0 / 12.0, -1.0 / 12.0], [3.0 / 4.0, 1.0 / 4.0]])
_RADAU_C = _RADAU_A.sum(axis=1)
_RADAU_A2 = _RADAU_A @ _RADAU_A


def residuals(cfg: NmpcConfig) -> ca.Function:
    """``residual(x, h_ref) -> (r, dr/dx)``: the least-squares residuals of FACTS section 4."""
    x = ca.SX.sym("x", NX)
    href = ca.SX.sym("h_ref")
    q = x[:NQ]
    w = cfg.weights
    r = ca.vertcat(
        w.height * (kin.root_height(q) - href),
        w.com * (kin.com_x(q) - params.X_SC),
        w.pitch * (kin.torso_pitch(q) - params.PITCH_REF),
        w.rate * x[NQ:],
    )
    return ca.Function("residual", [x, href], [r, ca.jacobian(r, x)])


def path_constraints() -> ca.Function:
    """``path(x) -> (c, dc/dx)`` with c = (q, qdot, x_c), before scaling."""
    x = ca.SX.sym("x", NX)
    c = ca.vertcat(x, kin.com_x(x[:NQ]))
    return ca.Function("path", [x], [c, ca.jacobian(c, x)])


def constraint_bounds(cfg: NmpcConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of ``path_constraints`` (rad, rad/s, m)."""
    lower = np.r_[cfg.q_lower, [-cfg.rate_max] * NQ, params.HEEL_X]
    upper = np.r_[cfg.q_upper, [cfg.rate_max] * NQ, params.TIP_X]
    return lower, upper


@functools.lru_cache(maxsize=16)
def _acceleration_jacobian(rhs: ca.Function) -> ca.Function:
    """``acc(x, u[, p]) -> (qddot, d qddot / d(x, u))`` from the right-hand side (rows 4..7 of f).

    Cached per ``rhs``: building it takes about 2.7 ms, and ``hold_voltage`` needs it at every reset."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    extra = param_symbols(rhs)
    a = rhs(x, u, *extra)[NQ:]
    return ca.Function("acc", [x, u, *extra], [a, ca.jacobian(a, ca.vertcat(x, u))])


def _lu_factor(n: int) -> ca.Function:
    """``lu(M) -> LU``: Doolittle LU without pivoting (SX, n x n), L (unit diagonal) below, U on and above.

    Used on I - h (A kron J)-type matrices whose diagonal is dominated by 1 + h a_ii (damping) > 0.
    """
    M = ca.SX.sym("M", n, n)
    a = [[M[i, j] for j in range(n)] for i in range(n)]
    for p in range(n):
        inv = 1.0 / a[p][p]
        for i in range(p + 1, n):
            a[i][p] = a[i][p] * inv
            for j in range(p + 1, n):
                a[i][j] = a[i][j] - a[i][p] * a[p][j]
    return ca.Function(f"lu_{n}", [M], [ca.vertcat(*[ca.horzcat(*row) for row in a])])


def _lu_solve(n: int, k: int) -> ca.Function:
    """``solve(LU, B) -> M^-1 B`` from the packed factors of ``_lu_factor`` (SX, B n x k)."""
    LU = ca.SX.sym("LU", n, n)
    B = ca.SX.sym("B", n, k)
    y: list[list[Any]] = [[B[i, j] for j in range(k)] for i in range(n)]
    for i in range(n):
        for m in range(i):
            y[i] = [y[i][j] - LU[i, m] * y[m][j] for j in range(k)]
    for i in reversed(range(n)):
        for m in range(i + 1, n):
            y[i] = [y[i][j] - LU[i, m] * y[m][j] for j in range(k)]
        y[i] = [y[i][j] / LU[i, i] for j in range(k)]
    return ca.Function(f"lu_solve_{n}_{k}", [LU, B], [ca.vertcat(*[ca.horzcat(*row) for row in y])])


def _radau_interval(rhs: ca.Function, cfg: NmpcConfig, sensitivities: bool = True) -> ca.Function:
    """One shooting interval by Radau IIA steps, with sensitivities by the implicit function theorem.

    The position stages are eliminated (Kq_i = qdot + h sum_j a_ij Kv_j), so each step solves only for
    the stage accelerations (4 per stage) by ``newton_iterations`` simplified Newton steps with the
    Jacobian at the step start (its LU factors computed once per step). The sensitivity uses the
    Jacobians at the final stage points; the last stage is the next step's start, so its Jacobian is
    reused there.
    """
    A, c, A2 = _RADAU_A, _RADAU_C, _RADAU_A2
    s = len(c)
    acc = _acceleration_jacobian(rhs)
    xs = ca.SX.sym("x", NX)
    us = ca.SX.sym("u", NU)
    ps = param_symbols(rhs)
    # Value only: a call computes every output, so the Newton iterations must not call ``acc``.
    acc_value = ca.Function("acc_value", [xs, us, *ps], [rhs(xs, us, *ps)[NQ:]])
    lu = _lu_factor(NQ * s)
    solve1 = _lu_solve(NQ * s, 1)
    solve12 = _lu_solve(NQ * s, NX + NU)
    h = cfg.interval_s / cfg.integrator_steps
    x = ca.MX.sym("x", NX)
    u = ca.MX.sym("u", NU)
    p = param_symbols(rhs, ca.MX)  # constant over the interval
    q, v = x[:NQ], x[NQ:]
    S = ca.horzcat(ca.MX.eye(NX), ca.MX.zeros(NX, NU))
    E = ca.horzcat(ca.MX.zeros(NU, NX), ca.MX.eye(NU))
    I4 = ca.MX.eye(NQ)

    def combine(coefficients: np.ndarray, k: list[Any]) -> Any:
        return sum((coefficients[j] * k[j] for j in range(s)), start=0 * k[0])

    def stages(q: Any, v: Any, kv: list[Any]) -> list[tuple[Any, Any]]:
        return [(q + h * c[i] * v + h * h * combine(A2[i], kv), v + h * combine(A[i], kv)) for i in range(s)]

    def newton_matrix(jq: list[Any], jv: list[Any]) -> Any:
        return ca.vertcat(
            *[
                ca.horzcat(*[(I4 if i == j else 0) - h * h * A2[i, j] * jq[i] - h * A[i, j] * jv[i] for j in range(s)])
                for i in range(s)
            ]
        )

    a0, J0 = acc(ca.vertcat(q, v), u, *p)
    unconverged: Any = 0  # the largest last Newton correction times h, rad/s
    for _ in range(cfg.integrator_steps):
        factors = lu(newton_matrix([J0[:, :NQ]] * s, [J0[:, NQ:NX]] * s))
        kv = [a0] * s
        for _ in range(cfg.newton_iterations):
            g = ca.vertcat(*[kv[i] - acc_value(ca.vertcat(*st), u, *p) for i, st in enumerate(stages(q, v, kv))])
            step = solve1(factors, g)
            kv = [kv[i] - step[NQ * i : NQ * (i + 1)] for i in range(s)]
        unconverged = ca.fmax(unconverged, h * ca.mmax(ca.fabs(step)))
        st = stages(q, v, kv)
        if not sensitivities:
            q, v = st[-1]
            a0, J0 = acc(ca.vertcat(q, v), u, *p)
            continue
        evaluated = [acc(ca.vertcat(*point), u, *p) for point in st]
        jac = [e[1] for e in evaluated]
        jq = [j[:, :NQ] for j in jac]
        jv = [j[:, NQ:NX] for j in jac]
        ju = [j[:, NX:] for j in jac]
        Sq, Sv = S[:NQ, :], S[NQ:, :]
        rhs_sens = ca.vertcat(*[jq[i] @ (Sq + h * c[i] * Sv) + jv[i] @ Sv + ju[i] @ E for i in range(s)])
        dkv = solve12(lu(newton_matrix(jq, jv)), rhs_sens)
        dk = [dkv[NQ * i : NQ * (i + 1), :] for i in range(s)]
        q, v = st[-1]  # stiffly accurate: the last stage is the step's end point
        a0, J0 = evaluated[-1]  # ... so its Jacobian is the next step's Newton Jacobian
        S = ca.vertcat(Sq + h * Sv + h * h * combine(A2[-1], dk), Sv + h * combine(A[-1], dk))
    if not sensitivities:
        return ca.Function("interval_end", [x, u, *p], [ca.vertcat(q, v)], ["x", "u", *_p_name(p)], ["x_next"])
    outputs = [ca.vertcat(q, v), S, unconverged]
    return ca.Function("interval", [x, u, *p], outputs, ["x", "u", *_p_name(p)], ["x_next", "sens", "newton"])


def _p_name(p: list[Any]) -> list[str]:
    return ["p"] * len(p)


def _rk4_interval(rhs: ca.Function, cfg: NmpcConfig, sensitivities: bool = True) -> ca.Function:
    """One shooting interval by classical RK4, forward sensitivities propagated stage by stage."""
    if sensitivities:
        return rk4_sensitivities(rhs, cfg.interval_s, cfg.integrator_steps, name="interval")
    if n_params(rhs):
        raise ValueError("the rk4 interval without sensitivities takes no model parameter")
    return rk4_control_step(rhs, cfg.interval_s, cfg.integrator_steps, name="interval_end")


def interval_function(rhs: ca.Function, cfg: NmpcConfig, sensitivities: bool = True) -> ca.Function:
    """``interval(x, u) -> (x_next, d x_next / d(x, u))`` for the configured integrator.

    Without ``sensitivities``: ``interval_end(x, u) -> x_next`` only (for solvers that differentiate it).
    """
    if cfg.integrator == "radau":
        return _radau_interval(rhs, cfg, sensitivities)
    return _rk4_interval(rhs, cfg, sensitivities)


def trapezoid_weights(cfg: NmpcConfig) -> np.ndarray:
    """The objective's weights w_k of nodes 1..N (s): T each, T/2 at the last; node 0 is fixed (a constant)."""
    weights = np.full(cfg.intervals, cfg.interval_s)
    weights[-1] /= 2
    return weights


def linearization(rhs: ca.Function, cfg: NmpcConfig) -> ca.Function:
    """Everything the RTI needs from CasADi at one iterate, in one (compiled) call, ready to condense.

    ``linearize(X, U, h_ref[, P]) -> (S, R, C, defect)`` with X the (8 x N+1) node states and U the (4 x N) controls:
    S (8 x 13N) holds [A_k d_k B_k] per interval (sensitivities of the integrated interval end, and
    the shooting gap d_k = F(X_k, U_k) - X_{k+1}); R (7 x 9N) holds [dr/dx r] at the nodes 1..N
    (residuals and their state Jacobian) scaled by sqrt(w_k), C (9 x 9N) likewise [dc/dx c] for the
    path constraints, divided by ``CONSTRAINT_SCALE`` (node 0 is the fixed measured state). The last
    column of each block multiplies the constant 1 of the condenser's homogeneous node rows. ``defect``
    is the largest shooting gap max |d_k| (rad or rad/s). P is the parameter of a model ``rhs(x, u, p)``
    (a learned or estimated disturbance), held over the horizon; the plain model ``rhs(x, u)`` has none.
    """
    n = cfg.intervals
    X = ca.MX.sym("X", NX, n + 1)
    U = ca.MX.sym("U", NU, n)
    href = ca.MX.sym("h_ref")
    P = param_symbols(rhs, ca.MX, "P")  # the model parameter, one for the horizon
    Xn, sens, *newton = interval_function(rhs, cfg).map(n)(X[:, :n], U, *[ca.repmat(p, 1, n) for p in P])
    gaps = Xn - X[:, 1:]
    m = NX + NU
    S = ca.horzcat(
        *[ca.horzcat(sens[:, m * k : m * k + NX], gaps[:, k], sens[:, m * k + NX : m * (k + 1)]) for k in range(n)]
    )
    r, r_x = residuals(cfg).map(n)(X[:, 1:], ca.repmat(href, 1, n))
    c, c_x = path_constraints().map(n)(X[:, 1:])
    sqrt_w = np.sqrt(trapezoid_weights(cfg))
    inv_scale = 1.0 / CONSTRAINT_SCALE
    R = ca.horzcat(*[sqrt_w[k] * ca.horzcat(r_x[:, NX * k : NX * (k + 1)], r[:, k]) for k in range(n)])
    C = ca.horzcat(*[ca.diag(inv_scale) @ ca.horzcat(c_x[:, NX * k : NX * (k + 1)], c[:, k]) for k in range(n)])
    defect = ca.mmax(ca.fabs(gaps))
    unconverged = ca.mmax(newton[0]) if newton else ca.MX(0)
    outputs = [ca.densify(o) for o in (S, R, C, defect, unconverged)]
    names = ["X", "U", "h_ref", *["P"] * len(P)]
    return ca.Function("nmpc_linearize", [X, U, href, *P], outputs, names, ["S", "R", "C", "defect", "newton"])


def hold_voltage(rhs: ca.Function, x: np.ndarray, p: np.ndarray | None = None) -> np.ndarray:
    """Voltages that give zero joint acceleration at state ``x`` (V) under model parameter ``p``: the
    initial control guess."""
    acc = _acceleration_jacobian(rhs)
    a, J = acc(x, np.zeros(NU), *([] if p is None else [p]))
    du = np.linalg.solve(np.asarray(J)[:, NX:], -np.asarray(a).ravel())
    return np.asarray(du, dtype=float)
