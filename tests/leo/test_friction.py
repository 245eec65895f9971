"""Friction models: selection by ``kind``, the formulas, and the thermal model's behaviour."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import BaseModel, ValidationError

from mpmlctl.leo import dynamics, params
from mpmlctl.leo.friction import (
    NUMPY,
    SCALAR,
    CoulombFriction,
    FrictionModel,
    NoFriction,
    ThermalFriction,
)


class Holder(BaseModel):
    friction: FrictionModel


def test_selected_by_name_or_table() -> None:
    assert isinstance(Holder(friction="none").friction, NoFriction)
    assert isinstance(Holder(friction="coulomb").friction, CoulombFriction)
    thermal = Holder.model_validate({"friction": {"kind": "thermal", "time_constant": 60.0}}).friction
    assert isinstance(thermal, ThermalFriction) and thermal.time_constant == 60.0


def test_unknown_kind_and_extra_keys_are_rejected() -> None:
    with pytest.raises(ValidationError):
        Holder(friction="viscous")
    with pytest.raises(ValidationError):
        Holder.model_validate({"friction": {"kind": "coulomb", "volt": 0.3}})


def test_coulomb_defaults_from_facts() -> None:
    f = CoulombFriction()
    assert (f.voltage, f.sharpness) == (0.2, 2000.0)
    assert f.loss(1.0, 0.0, 0.0, SCALAR) == pytest.approx(0.2 * math.tanh(2000.0))
    assert f.loss(-1.0, 0.0, 0.0, SCALAR) == pytest.approx(-0.2 * math.tanh(2000.0))


def test_thermal_friction_grows_with_temperature_and_torque() -> None:
    f = ThermalFriction()
    cold = f.magnitude(0.0, 0.0, 25.0, SCALAR)
    hot = f.magnitude(0.0, 0.0, 38.0, SCALAR)
    loaded = f.magnitude(0.0, 5.0, 25.0, SCALAR)
    assert cold == pytest.approx(f.voltage)
    assert hot == pytest.approx(f.voltage * (1 + f.temperature_coefficient * 13.0))
    assert loaded > cold
    # never negative, however cold
    assert f.magnitude(0.0, 0.0, -100.0, SCALAR) >= 0.0


def test_thermal_heating_and_cooling_rates() -> None:
    """dT/dt = (R_th i^2 R - (T - T_amb)) / tau_th: stall heating, cooling with no current."""
    f = ThermalFriction(time_constant=1.0)
    step = dynamics.one_step(f)
    x = np.concatenate([params.STANDING, np.zeros(4), np.full(4, 25.0)])
    rhs = dynamics.leo_rhs(f)
    u = np.full(4, 2.0)
    # the temperature rate at rest is the heating of the stall current
    rate = np.asarray(rhs(x, u)).ravel()[8:]
    u_eff = u - f.loss(np.zeros(4), u, x[8:], NUMPY)
    current = u_eff / params.RESISTANCE
    np.testing.assert_allclose(rate, f.thermal_resistance * current**2 * params.RESISTANCE / f.time_constant)
    # with no current the motor cools towards ambient with time constant tau_th
    hot = np.concatenate([params.STANDING, np.zeros(4), np.full(4, 45.0)])
    np.testing.assert_allclose(np.asarray(rhs(hot, np.zeros(4))).ravel()[8:], -20.0 / f.time_constant)
    # and a plant-length run really heats: 2 s at a steady 5 V stall-like load on the knee
    x_run = x.copy()
    for _ in range(67):
        x_run = step(x_run, np.array([0.0, 5.0, 0.0, 0.0]))
    assert x_run[9] > 25.5
    assert step.__doc__


def test_no_friction_is_zero() -> None:
    assert NoFriction().loss(np.ones(4), np.ones(4), None, NUMPY).tolist() == [0.0] * 4
