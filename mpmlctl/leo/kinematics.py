"""Planar kinematics of Leo on numpy arrays and on CasADi symbols alike.

Every function takes ``q`` = (ankle, knee, hip, arm) in rad, either a numpy array of shape (..., 4)
(batched over the leading axes) or a CasADi SX/MX column of length 4, and returns a value of the
same kind. Points are (x, z) pairs in the world frame, m. A rotation by ``theta`` about +y maps a
body-frame vector (x, z) to (x cos theta + z sin theta, -x sin theta + z cos theta).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from mpmlctl.leo import params

Expr = Any
"""A float, a numpy array, or a CasADi SX/MX expression."""

COM_MASS = sum(body.mass for body in params.MOVING_BODIES)
"""Mass in the CoM x_c: shin, thigh, torso and arm (the fixed foot is left out, as RBDL does), kg."""
TOTAL_MASS = COM_MASS + params.FOOT.mass
"""Whole model incl. the foot, kg."""


def _is_symbolic(value: object) -> bool:
    return isinstance(value, ca.SX | ca.MX | ca.DM)


def _trig(value: object) -> tuple[Callable[[Expr], Expr], Callable[[Expr], Expr]]:
    return (ca.cos, ca.sin) if _is_symbolic(value) else (np.cos, np.sin)


def joints(q: Expr) -> tuple[Expr, Expr, Expr, Expr]:
    """Split ``q`` into its four angles (scalars or arrays over the batch axes)."""
    if _is_symbolic(q):
        return q[0], q[1], q[2], q[3]
    a = np.asarray(q, dtype=float)
    return a[..., 0], a[..., 1], a[..., 2], a[..., 3]


def _rotate(
    x: float, z: float, theta: Expr, cos: Callable[[Expr], Expr], sin: Callable[[Expr], Expr]
) -> tuple[Expr, Expr]:
    c, s = cos(theta), sin(theta)
    return x * c + z * s, -x * s + z * c


@dataclass(frozen=True)
class Chain:
    """Absolute pitches, joint points and CoMs of the moving bodies, for one ``q``."""

    pitch: tuple[Expr, Expr, Expr, Expr]
    """Absolute pitch of shin, thigh, torso, arm, rad."""
    joint: tuple[tuple[Expr, Expr], ...]
    """Ankle, knee, hip, shoulder in the world (x, z), m."""
    root: tuple[Expr, Expr]
    """The root point (torso frame origin), m."""
    com: tuple[tuple[Expr, Expr], ...]
    """CoM of shin, thigh, torso, arm in the world (x, z), m."""


def chain(q: Expr) -> Chain:
    """Forward kinematics of the whole chain (FACTS section 1)."""
    cos, sin = _trig(q)
    a, b, hip, arm = joints(q)
    pitch = (a, a + b, a + b + hip, a + b + hip + arm + params.ARM_OFFSET)
    ankle = (params.FOOT.origin[0], params.FOOT.origin[2])

    def offset(point: tuple[Expr, Expr], vec: tuple[float, float, float], theta: Expr) -> tuple[Expr, Expr]:
        dx, dz = _rotate(vec[0], vec[2], theta, cos, sin)
        return point[0] + dx, point[1] + dz

    knee = offset(ankle, params.SHIN.origin, pitch[0])
    hip_point = offset(knee, params.THIGH.origin, pitch[1])
    root = offset(hip_point, params.TORSO.origin, pitch[2])
    shoulder = offset(root, params.ARM.origin, pitch[2])
    com = (
        offset(knee, params.SHIN.com, pitch[0]),
        offset(hip_point, params.THIGH.com, pitch[1]),
        offset(root, params.TORSO.com, pitch[2]),
        offset(shoulder, params.ARM.com, pitch[3]),
    )
    return Chain(pitch=pitch, joint=(ankle, knee, hip_point, shoulder), root=root, com=com)


def root_height(q: Expr) -> Expr:
    """Height h of the root point (torso frame origin) above the ground, m."""
    return chain(q).root[1]


def root_x(q: Expr) -> Expr:
    """World x of the root point, m."""
    return chain(q).root[0]


def torso_pitch(q: Expr) -> Expr:
    """Absolute torso pitch a + b + hip, rad (a fall when its magnitude exceeds 1.0)."""
    a, b, hip, _ = joints(q)
    return a + b + hip


def com(q: Expr) -> tuple[Expr, Expr]:
    """Mass-weighted CoM (x, z) of shin, thigh, torso and arm (``COM_MASS`` kg), m."""
    coms = chain(q).com
    x = sum(body.mass * c[0] for body, c in zip(params.MOVING_BODIES, coms, strict=True)) / COM_MASS
    z = sum(body.mass * c[1] for body, c in zip(params.MOVING_BODIES, coms, strict=True)) / COM_MASS
    return x, z


def com_x(q: Expr) -> Expr:
    """CoM x_c, m (the cost wants it at x_sc = 0.0405; the NMPC keeps it in [heel, tip])."""
    return com(q)[0]


def com_z(q: Expr) -> Expr:
    """CoM height, m."""
    return com(q)[1]


def com_z_velocity(q: Expr, qdot: Expr) -> Expr:
    """Vertical CoM velocity d(com_z)/dt, m/s (the switching rule needs |zdot| < 0.01).

    Exact: the derivative of each body's CoM height along its pitch, chained through the joints.
    """
    cos, sin = _trig(q)
    qd = joints(qdot)
    rates = (qd[0], qd[0] + qd[1], qd[0] + qd[1] + qd[2], qd[0] + qd[1] + qd[2] + qd[3])
    ch = chain(q)

    # For a point p = origin + R(theta) v, dp_z/dt = dorigin_z/dt - (v_x cos theta + v_z sin theta) thetadot.
    def dz(vec: tuple[float, float, float], theta: Expr, rate: Expr) -> Expr:
        return -(vec[0] * cos(theta) + vec[2] * sin(theta)) * rate

    knee = dz(params.SHIN.origin, ch.pitch[0], rates[0])
    hip = knee + dz(params.THIGH.origin, ch.pitch[1], rates[1])
    root = hip + dz(params.TORSO.origin, ch.pitch[2], rates[2])
    shoulder = root + dz(params.ARM.origin, ch.pitch[2], rates[2])
    vz = (
        knee + dz(params.SHIN.com, ch.pitch[0], rates[0]),
        hip + dz(params.THIGH.com, ch.pitch[1], rates[1]),
        root + dz(params.TORSO.com, ch.pitch[2], rates[2]),
        shoulder + dz(params.ARM.com, ch.pitch[3], rates[3]),
    )
    return sum(body.mass * v for body, v in zip(params.MOVING_BODIES, vz, strict=True)) / COM_MASS


def heel_x(q: Expr | None = None) -> float:
    """World x of the heel, m: the foot is fixed, so it does not depend on ``q``."""
    return params.HEEL_X


def tip_x(q: Expr | None = None) -> float:
    """World x of the toe tip, m (independent of ``q``)."""
    return params.TIP_X


def potential_energy(q: Expr) -> Expr:
    """Gravitational potential energy of the moving bodies relative to z = 0, J."""
    return params.GRAVITY * COM_MASS * com_z(q)
