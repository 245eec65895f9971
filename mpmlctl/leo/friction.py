"""Joint friction models, chosen per profile by ``kind`` (a pydantic discriminated union).

All models act on the voltage before the motor formula, as the original code does (FACTS section 2):
``u_eff = u - F tanh(k qdot)``, ``tau = (Kt G / R)(u_eff - Kt G qdot)``, with a magnitude ``F >= 0`` so
friction never adds energy. The formulas are written once with scalar operations and run on floats,
numpy arrays and CasADi symbols; ``ops`` picks the elementwise functions (``NUMPY`` or ``CASADI``).

- ``none``: the idealized model.
- ``coulomb``: the "realistic" model, F = 0.2 V, k = 2000 (FACTS section 2).
- ``thermal``: the project's own design (the sources have no model of it, see ``docs/model.md``):
  F grows with motor temperature and with the transmitted torque, and each motor has a first-order
  thermal model heated by i^2 R. Its state is the four motor temperatures, degC.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import casadi as ca
import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

from mpmlctl.leo import params

Expr = Any
"""A float, a numpy array or a CasADi expression."""


@dataclass(frozen=True, slots=True)
class Ops:
    """Elementwise functions of one backend."""

    tanh: Callable[[Expr], Expr]
    sqrt: Callable[[Expr], Expr]
    fmax: Callable[[Expr, Expr], Expr]


NUMPY = Ops(np.tanh, np.sqrt, np.maximum)
CASADI = Ops(ca.tanh, ca.sqrt, ca.fmax)
SCALAR = Ops(math.tanh, math.sqrt, max)
"""Plain Python floats: the cheapest for a per-substep loop over four joints."""


LOAD_SMOOTHING = 0.01
"""e in the smooth |tau0| = sqrt(tau0^2 + e^2) - e of the thermal model, Nm."""


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class _Stateless(_Model):
    """A friction model without state of its own: no motor temperatures."""

    @property
    def n_states(self) -> int:
        """Extra state variables the model adds to (q, qdot)."""
        return 0

    def initial_state(self) -> list[float]:
        return []

    def loss(self, qdot: Expr, u: Expr, temperature: Expr, ops: Ops) -> Expr:
        """Friction voltage subtracted from ``u`` (V); elementwise over joints (floats, arrays or symbols).

        ``temperature`` is the motor temperature (degC) for models with ``n_states == 4``, else ignored.
        """
        return 0.0 * qdot

    def temperature_rate(self, qdot: Expr, u_eff: Expr, temperature: Expr) -> Expr:
        """dT/dt (degC/s) elementwise, for models with ``n_states == 4``; zero otherwise."""
        return 0.0 * qdot


class NoFriction(_Stateless):
    """No friction: the idealized model."""

    kind: Literal["none"] = Field("none", description="Model selector.")


class CoulombFriction(_Stateless):
    """Smoothed Coulomb friction on the voltage: u <- u - Kc tanh(k qdot) (FACTS section 2)."""

    kind: Literal["coulomb"] = Field("coulomb", description="Model selector.")
    voltage: float = Field(0.2, ge=0.0, description="Friction magnitude Kc, V (0.2 V ~ 0.0585 Nm at the joint).")
    sharpness: float = Field(2000.0, gt=0.0, description="Slope k of tanh(k qdot), s/rad.")

    def loss(self, qdot: Expr, u: Expr, temperature: Expr, ops: Ops) -> Expr:
        return self.voltage * ops.tanh(self.sharpness * qdot)


class ThermalFriction(_Model):
    """Temperature- and torque-dependent Coulomb friction with a first-order motor thermal model.

    Per joint j with motor temperature T_j (degC), the friction-free motor torque
    tau0 = (Kt G / R)(u - Kt G qdot) and |tau0|_s = sqrt(tau0^2 + e^2) - e (a smooth |tau0|, e = 0.01 Nm):

        F_j    = Kc0 max(0, 1 + alpha (T_j - T_amb)) + beta |tau0_j|_s         V
        u_eff  = u - F_j tanh(k qdot_j)
        i_j    = (u_eff - Kt G qdot_j) / R                                     A
        dT_j/dt = (R_th i_j^2 R - (T_j - T_amb)) / tau_th                      degC/s
    """

    kind: Literal["thermal"] = Field("thermal", description="Model selector.")
    voltage: float = Field(0.15, ge=0.0, description="Friction magnitude Kc0 at ambient temperature, V.")
    sharpness: float = Field(2000.0, gt=0.0, description="Slope k of tanh(k qdot), s/rad.")
    temperature_coefficient: float = Field(
        0.03, ge=0.0, description="Relative growth alpha of Kc0 per degree above ambient, 1/degC."
    )
    torque_coefficient: float = Field(
        0.05, ge=0.0, description="Growth beta of the friction voltage with the transmitted torque, V/Nm."
    )
    ambient: float = Field(params.AMBIENT_TEMPERATURE, description="Ambient temperature T_amb, degC.")
    thermal_resistance: float = Field(12.0, gt=0.0, description="Winding-to-ambient resistance R_th, degC/W.")
    time_constant: float = Field(300.0, gt=0.0, description="Thermal time constant tau_th, s.")
    initial_temperature: float | None = Field(
        None, description="Motor temperature when the plant is created, degC (None: ambient)."
    )

    @property
    def n_states(self) -> int:
        return 4

    def initial_state(self) -> list[float]:
        start = self.ambient if self.initial_temperature is None else self.initial_temperature
        return [start] * 4

    def magnitude(self, qdot: Expr, u: Expr, temperature: Expr, ops: Ops) -> Expr:
        """Friction magnitude F (V) of one joint or elementwise."""
        eps = LOAD_SMOOTHING
        tau0 = params.TORQUE_PER_VOLT * (u - params.BACK_EMF * qdot)
        load = ops.sqrt(tau0 * tau0 + eps * eps) - eps
        heat = ops.fmax(0.0, 1.0 + self.temperature_coefficient * (temperature - self.ambient))
        return self.voltage * heat + self.torque_coefficient * load

    def loss(self, qdot: Expr, u: Expr, temperature: Expr, ops: Ops) -> Expr:
        return self.magnitude(qdot, u, temperature, ops) * ops.tanh(self.sharpness * qdot)

    def temperature_rate(self, qdot: Expr, u_eff: Expr, temperature: Expr) -> Expr:
        current = (u_eff - params.BACK_EMF * qdot) / params.RESISTANCE
        heating = self.thermal_resistance * current * current * params.RESISTANCE
        return (heating - (temperature - self.ambient)) / self.time_constant


def _from_name(value: object) -> object:
    """Let a profile say ``friction = "coulomb"`` for the defaults of a model."""
    return {"kind": value} if isinstance(value, str) else value


FrictionModel = Annotated[
    NoFriction | CoulombFriction | ThermalFriction, Field(discriminator="kind"), BeforeValidator(_from_name)
]
"""Any friction model; a plain string selects a model with its defaults."""
AnyFriction = NoFriction | CoulombFriction | ThermalFriction
StatelessFriction = Annotated[NoFriction | CoulombFriction, Field(discriminator="kind"), BeforeValidator(_from_name)]
"""A friction model without states of its own (the ones a controller's model can hold)."""
