"""What every simulated Leo plant shares: input checks, voltage saturation, motor torques on floats."""

from __future__ import annotations

import math

import numpy as np

from mpmlctl.contracts import FloatArray
from mpmlctl.errors import ActionError
from mpmlctl.leo import params
from mpmlctl.leo.friction import SCALAR, AnyFriction, CoulombFriction, ThermalFriction


def validate_action(u: object, limit: float) -> FloatArray:
    """``u`` as a float array of shape (4,), clipped to +-``limit`` V; ActionError if malformed."""
    try:
        a = np.asarray(u, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ActionError(f"action must be 4 voltages (V) as numbers, got {u!r}: {exc}") from None
    if a.shape != (4,):
        raise ActionError(f"action must have shape (4,) (ankle, knee, hip, arm volts), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ActionError(f"action must be finite, got {a.tolist()}; check the controller or learner output")
    clipped: FloatArray = np.clip(a, -limit, limit)
    return clipped


def validate_pose(q: object) -> FloatArray:
    """``q`` as a float array of shape (4,) of finite angles (rad); ActionError otherwise."""
    try:
        a = np.array(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ActionError(f"reset pose must be 4 angles (rad), got {q!r}: {exc}") from None
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise ActionError(
            f"reset pose must be 4 finite angles (ankle, knee, hip, arm) in rad, got {a.tolist()}"
        )
    return a


class ScalarMotors:
    """The motor model and friction on plain floats, for a simulator's per-substep torque update.

    Same formulas as the CasADi model (``dynamics.leo_rhs``); the thermal state is advanced by
    explicit Euler, which is exact enough at 1.2 ms against a time constant of minutes.
    """

    def __init__(self, friction: AnyFriction) -> None:
        self.friction = friction
        self.thermal = friction.n_states == 4
        self.temperature = (
            [float(t) for t in friction.initial_state()] if self.thermal else [params.AMBIENT_TEMPERATURE] * 4
        )

    def torques(self, qdot: list[float], u: list[float], dt: float) -> list[float]:
        """Joint torques (Nm) for rates ``qdot`` and voltages ``u``; advances the temperatures by ``dt`` s."""
        friction = self.friction
        k_tau = params.TORQUE_PER_VOLT
        k_emf = params.BACK_EMF
        if isinstance(friction, CoulombFriction):
            kc, k = friction.voltage, friction.sharpness
            return [k_tau * (u[j] - kc * math.tanh(k * qdot[j]) - k_emf * qdot[j]) for j in range(4)]
        if isinstance(friction, ThermalFriction):
            out = [0.0, 0.0, 0.0, 0.0]
            temperature = self.temperature
            for j in range(4):
                w, temp = qdot[j], temperature[j]
                u_eff = u[j] - float(friction.loss(w, u[j], temp, SCALAR))
                temperature[j] = temp + dt * float(friction.temperature_rate(w, u_eff, temp))
                out[j] = k_tau * (u_eff - k_emf * w)
            return out
        return [k_tau * (u[j] - k_emf * qdot[j]) for j in range(4)]
