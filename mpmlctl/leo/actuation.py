"""What every simulated Leo plant shares: input checks, voltage saturation, motor torques on floats."""

from __future__ import annotations

import math

import numpy as np

from mpmlctl.contracts import FloatArray
from mpmlctl.errors import ActionError
from mpmlctl.leo import params
from mpmlctl.leo.friction import LOAD_SMOOTHING, AnyFriction, CoulombFriction, ThermalFriction


def validate_action(u: object, limit: float) -> FloatArray:
    """``u`` as a new float array of shape (4,), clipped to +-``limit`` V; ActionError if malformed."""
    if isinstance(u, np.ndarray) and u.dtype == np.float64:
        a = u
    else:
        try:
            a = np.asarray(u, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ActionError(f"action must be 4 voltages (V) as numbers, got {u!r}: {exc}") from None
    if a.shape != (4,):
        raise ActionError(f"action must have shape (4,) (ankle, knee, hip, arm volts), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ActionError(f"action must be finite, got {a.tolist()}; check the controller or learner output")
    clipped: FloatArray = np.minimum(np.maximum(a, -limit), limit)
    return clipped


def validate_pose(q: object) -> FloatArray:
    """``q`` as a float array of shape (4,) of finite angles (rad); ActionError otherwise."""
    try:
        a = np.array(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ActionError(f"reset pose must be 4 angles (rad), got {q!r}: {exc}") from None
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise ActionError(f"reset pose must be 4 finite angles (ankle, knee, hip, arm) in rad, got {a.tolist()}")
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

    def torques(self, qdot: list[float], u: list[float], dt: float, slip: list[float] | None = None) -> list[float]:
        """Joint torques (Nm) for rates ``qdot`` (rad/s) and voltages ``u`` (V); advances temperatures by ``dt`` s.

        ``slip`` (rad/s, default ``qdot``) is the rate the tanh of the friction is evaluated at; a
        simulator may pass a different estimate of the same rate (see ``plants/bullet.py``).
        """
        friction = self.friction
        k_tau = params.TORQUE_PER_VOLT
        k_emf = params.BACK_EMF
        w_slip = qdot if slip is None else slip
        if isinstance(friction, CoulombFriction):
            kc, k = friction.voltage, friction.sharpness
            return [k_tau * (u[j] - kc * math.tanh(k * w_slip[j]) - k_emf * qdot[j]) for j in range(4)]
        if isinstance(friction, ThermalFriction):
            return self._thermal_torques(friction, qdot, w_slip, u, dt)
        return [k_tau * (u[j] - k_emf * qdot[j]) for j in range(4)]

    def _thermal_torques(
        self, f: ThermalFriction, qdot: list[float], slip: list[float], u: list[float], dt: float
    ) -> list[float]:
        # ThermalFriction.magnitude / loss / temperature_rate, inlined on floats (this runs 25x per step)
        k_tau, k_emf, r = params.TORQUE_PER_VOLT, params.BACK_EMF, params.RESISTANCE
        eps, ambient, kc = LOAD_SMOOTHING, f.ambient, f.voltage
        alpha, beta = f.temperature_coefficient, f.torque_coefficient
        k, heat_gain, rate = f.sharpness, f.thermal_resistance * r, dt / f.time_constant
        tanh, sqrt = math.tanh, math.sqrt
        temperature = self.temperature
        out = [0.0, 0.0, 0.0, 0.0]
        for j in range(4):
            w, temp, uj = qdot[j], temperature[j], u[j]
            tau0 = k_tau * (uj - k_emf * w)
            load = sqrt(tau0 * tau0 + eps * eps) - eps
            magnitude = kc * max(0.0, 1.0 + alpha * (temp - ambient)) + beta * load
            u_eff = uj - magnitude * tanh(k * slip[j])
            current = (u_eff - k_emf * w) / r
            temperature[j] = temp + rate * (heat_gain * current * current - (temp - ambient))
            out[j] = k_tau * (u_eff - k_emf * w)
        return out
