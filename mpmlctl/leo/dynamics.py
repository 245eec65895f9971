"""Leo's equations of motion: a planar articulated-body algorithm driven by the voltage motor model.

State x = (q, qdot[, T]): 4 angles (rad), 4 rates (rad/s) and, for the thermal friction model only,
4 motor temperatures (degC). Input u: 4 voltages (V), taken as applied (clipping to +-10.7745 V is the
plant's job). Motor (FACTS section 2): u_eff = u - friction, tau = (Kt G / R)(u_eff - Kt G qdot).

The forward dynamics is Featherstone's articulated-body algorithm specialised to planar motion:
spatial vectors are (omega_y, v_x, v_z) / (n_y, f_x, f_z) expressed in the world frame at the world
origin, so no coordinate transforms are needed. It is O(n) scalar arithmetic with no matrix solve,
which keeps the right-hand side small (DESIGN.md section 4, expression swell).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np

from mpmlctl.contracts import FloatArray
from mpmlctl.leo import kinematics as kin
from mpmlctl.leo import params
from mpmlctl.leo.compiled import CompiledFunction
from mpmlctl.leo.friction import CASADI, AnyFriction, NoFriction
from mpmlctl.leo.integrate import rk4_control_step

Expr = Any
Vec3 = tuple[Expr, Expr, Expr]
Mat3 = tuple[Vec3, Vec3, Vec3]


def _dot(a: Vec3, b: Vec3) -> Expr:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _matvec(m: Mat3, v: Vec3) -> Vec3:
    return (_dot(m[0], v), _dot(m[1], v), _dot(m[2], v))


def _add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _scale(a: Vec3, s: Expr) -> Vec3:
    return (a[0] * s, a[1] * s, a[2] * s)


def _cross_motion(v: Vec3, m: Vec3) -> Vec3:
    """v x m for planar motion vectors (omega, vx, vz)."""
    return (0.0 * v[0], v[0] * m[2] - v[2] * m[0], v[1] * m[0] - v[0] * m[1])


def _cross_force(v: Vec3, f: Vec3) -> Vec3:
    """v x* f for a planar motion vector v and force vector f = (n_y, fx, fz)."""
    return (v[2] * f[1] - v[1] * f[2], v[0] * f[2], -v[0] * f[1])


def _inertia_at_origin(mass: float, iyy: float, c: tuple[Expr, Expr]) -> Mat3:
    cx, cz = c
    return (
        (iyy + mass * (cx * cx + cz * cz), mass * cz, -mass * cx),
        (mass * cz, mass, 0.0 * cx),
        (-mass * cx, 0.0 * cx, mass),
    )


def forward_dynamics(q: Expr, qdot: Sequence[Expr], tau: Sequence[Expr]) -> list[Expr]:
    """Joint accelerations (rad/s^2) for joint torques ``tau`` (Nm), by the planar ABA.

    ``q`` is a length-4 CasADi column or numpy array; ``qdot`` and ``tau`` index to 4 scalars.
    """
    ch = kin.chain(q)
    bodies = params.MOVING_BODIES
    S: list[Vec3] = [(1.0, -p[1], p[0]) for p in ch.joint]
    v: list[Vec3] = []
    c: list[Vec3] = []
    prev: Vec3 = (0.0, 0.0, 0.0)
    for i in range(4):
        vj = _scale(S[i], qdot[i])
        vi = _add(prev, vj)
        v.append(vi)
        c.append(_cross_motion(vi, vj))
        prev = vi
    IA = [_inertia_at_origin(b.mass, b.iyy, ch.com[i]) for i, b in enumerate(bodies)]
    pA = [_cross_force(v[i], _matvec(IA[i], v[i])) for i in range(4)]
    U: list[Vec3] = [(0.0, 0.0, 0.0)] * 4
    D: list[Expr] = [0.0] * 4
    u: list[Expr] = [0.0] * 4
    for i in range(3, -1, -1):
        U[i] = _matvec(IA[i], S[i])
        D[i] = _dot(S[i], U[i])
        u[i] = tau[i] - _dot(S[i], pA[i])
        if i > 0:
            Ui, Di = U[i], D[i]
            Ia = tuple(tuple(IA[i][r][k] - Ui[r] * Ui[k] / Di for k in range(3)) for r in range(3))
            pa = _add(_add(pA[i], _matvec(Ia, c[i])), _scale(Ui, u[i] / Di))  # type: ignore[arg-type]
            IA[i - 1] = tuple(  # type: ignore[assignment]
                tuple(IA[i - 1][r][k] + Ia[r][k] for k in range(3)) for r in range(3)
            )
            pA[i - 1] = _add(pA[i - 1], pa)
    a: Vec3 = (0.0, 0.0, params.GRAVITY)  # base acceleration = -gravity
    qdd: list[Expr] = []
    for i in range(4):
        ai = _add(a, c[i])
        qddi = (u[i] - _dot(U[i], ai)) / D[i]
        qdd.append(qddi)
        a = _add(ai, _scale(S[i], qddi))
    return qdd


def motor_torque(u_eff: Expr, qdot: Expr) -> Expr:
    """Joint torque (Nm) of the voltage-driven motor: (Kt G / R)(u_eff - Kt G qdot)."""
    return params.TORQUE_PER_VOLT * (u_eff - params.BACK_EMF * qdot)


def state_size(friction: AnyFriction | None = None) -> int:
    """Length of x for a friction model: 8, or 12 with motor temperatures."""
    return 8 + (friction or NoFriction()).n_states


def _rhs_expr(x: ca.SX, u: ca.SX, friction: AnyFriction) -> Any:
    q, qdot = x[0:4], x[4:8]
    temperature = x[8:12] if friction.n_states else ca.SX.zeros(4)
    u_eff = u - friction.loss(qdot, u, temperature, CASADI)
    tau = motor_torque(u_eff, qdot)
    qdd = forward_dynamics(q, [qdot[i] for i in range(4)], [tau[i] for i in range(4)])
    parts: list[Any] = [qdot, ca.vertcat(*qdd)]
    if friction.n_states:
        parts.append(friction.temperature_rate(qdot, u_eff, temperature))
    return ca.vertcat(*parts)


def leo_rhs(friction: AnyFriction | None = None) -> ca.Function:
    """The ODE right-hand side as a CasADi Function ``leo_rhs(x, u) -> xdot``.

    x has ``state_size(friction)`` entries (8, or 12 for thermal friction), u 4 volts. Built in SX (a
    few hundred operations); call it with MX arguments inside integrators to keep graphs small.
    """
    friction = friction or NoFriction()
    nx = state_size(friction)
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", 4)
    return ca.Function("leo_rhs", [x, u], [_rhs_expr(x, u, friction)], ["x", "u"], ["xdot"])


@functools.lru_cache(maxsize=16)
def _cached_rhs(friction: AnyFriction) -> ca.Function:
    return leo_rhs(friction)


def accelerations(
    q: FloatArray,
    qdot: FloatArray,
    u: FloatArray,
    friction: AnyFriction | None = None,
    temperature: FloatArray | None = None,
) -> FloatArray:
    """Numpy convenience: joint accelerations (rad/s^2) for voltages ``u`` (V)."""
    friction = friction or NoFriction()
    parts = [q, qdot] + (
        [temperature if temperature is not None else friction.initial_state()] if friction.n_states else []
    )
    x = np.concatenate([np.asarray(p, dtype=float) for p in parts])
    xdot = np.asarray(_cached_rhs(friction)(x, np.asarray(u, dtype=float))).ravel()
    return xdot[4:8]


def mass_matrix(q: Expr) -> Expr:
    """Joint-space mass matrix M(q) (kg m^2) from the CoM Jacobians: an independent check of the ABA.

    Works on CasADi symbols; for numpy input it returns a (4, 4) array.
    """
    if not isinstance(q, ca.SX | ca.MX):
        return np.asarray(_mass_matrix_function()(np.asarray(q, dtype=float)))
    ch = kin.chain(q)
    M: Any = ca.SX.zeros(4, 4) if isinstance(q, ca.SX) else ca.MX.zeros(4, 4)
    for i, body in enumerate(params.MOVING_BODIES):
        Jv: Any = ca.jacobian(ca.vertcat(*ch.com[i]), q)
        Jw: Any = ca.jacobian(ch.pitch[i], q)
        M = M + body.mass * (Jv.T @ Jv) + body.iyy * (Jw.T @ Jw)
    return M


@functools.cache
def _mass_matrix_function() -> ca.Function:
    q = ca.SX.sym("q", 4)
    return ca.Function("mass_matrix", [q], [mass_matrix(q)])


def kinetic_energy(q: Expr, qdot: Expr) -> Expr:
    """Kinetic energy 1/2 qdot^T M(q) qdot, J."""
    if not isinstance(q, ca.SX | ca.MX):
        qd = np.asarray(qdot, dtype=float)
        return float(0.5 * qd @ mass_matrix(q) @ qd)
    return 0.5 * ca.dot(qdot, mass_matrix(q) @ qdot)


def mechanical_energy(x: FloatArray) -> float:
    """Kinetic plus potential energy (J) of the state (q, qdot, ...), numpy."""
    x = np.asarray(x, dtype=float)
    return kinetic_energy(x[0:4], x[4:8]) + float(kin.potential_energy(x[0:4]))  # type: ignore[no-any-return]


def one_step_function(
    friction: AnyFriction | None = None,
    period: float = params.CONTROL_PERIOD,
    substeps: int = params.SUBSTEPS,
) -> ca.Function:
    """One control step as a CasADi Function ``one_step(x, u) -> x_next``.

    Fixed-step RK4, ``substeps`` steps over ``period`` s, u held constant (zero-order hold), built from
    calls to ``leo_rhs`` (an MX graph, so it stays small).
    """
    return rk4_control_step(leo_rhs(friction), period, substeps, name="one_step")


def one_step(friction: AnyFriction | None = None) -> Callable[[FloatArray, FloatArray], FloatArray]:
    """A numpy-callable control step ``(x, u) -> x_next``: RK4, 25 substeps of 1.2 ms, zero-order hold.

    Compiled C (CasADi codegen + gcc, cached on disk, see ``mpmlctl.leo.compiled``) called through
    ctypes with preallocated buffers: one native call per control step.
    """
    compiled = CompiledFunction(one_step_function(friction))

    def step(x: FloatArray, u: FloatArray) -> FloatArray:
        return compiled(x, u)[0]

    step.__doc__ = one_step.__doc__
    return step
