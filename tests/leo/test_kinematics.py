"""Derived values of FACTS section 1/3 and numpy-CasADi agreement of the kinematics."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from mpmlctl.leo import kinematics as kin
from mpmlctl.leo import params


def test_derived_heights_and_com() -> None:
    assert round(float(kin.root_height(params.SITTING)), 4) == 0.2801
    assert round(float(kin.root_height(params.STANDING)), 4) == 0.3500
    assert round(float(kin.com_x(params.STANDING)), 4) == 0.0405
    assert round(float(kin.root_height(np.zeros(4))), 5) == 0.39387


def test_masses() -> None:
    assert round(kin.COM_MASS, 5) == 1.71064
    assert round(kin.TOTAL_MASS, 5) == 1.85702


def test_root_height_matches_the_closed_form() -> None:
    rng = np.random.default_rng(3)
    q = rng.uniform(params.Q_LOWER, params.Q_UPPER, size=(50, 4))
    a, b, phi = q[:, 0], q[:, 0] + q[:, 1], q[:, 0] + q[:, 1] + q[:, 2]
    closed = (
        0.04859
        + 0.1085 * np.cos(a)
        + 0.00405 * np.sin(a)
        + 0.116 * np.cos(b)
        + 0.120775 * np.cos(phi)
        + 0.00273 * np.sin(phi)
    )
    np.testing.assert_allclose(kin.root_height(q), closed, rtol=0, atol=1e-12)


def test_arm_parallel_to_torso_at_minus_026() -> None:
    q = np.array([0.1, -0.5, 0.3, -0.26])
    assert float(kin.chain(q).pitch[3]) == pytest.approx(float(kin.torso_pitch(q)), abs=1e-15)


@pytest.mark.parametrize("fn", [kin.root_height, kin.com_x, kin.com_z, kin.torso_pitch, kin.root_x])
def test_symbolic_and_numeric_agree(fn: object) -> None:
    q = ca.SX.sym("q", 4)
    f = ca.Function("f", [q], [fn(q)])  # type: ignore[operator]
    rng = np.random.default_rng(4)
    for qv in rng.uniform(params.Q_LOWER, params.Q_UPPER, size=(10, 4)):
        assert float(f(qv)) == pytest.approx(float(fn(qv)), abs=1e-14)  # type: ignore[operator]


def test_com_z_velocity_is_the_time_derivative() -> None:
    rng = np.random.default_rng(5)
    for _ in range(10):
        q = rng.uniform(params.Q_LOWER, params.Q_UPPER)
        qdot = rng.normal(size=4)
        eps = 1e-6
        numeric = (kin.com_z(q + eps * qdot) - kin.com_z(q - eps * qdot)) / (2 * eps)
        assert float(kin.com_z_velocity(q, qdot)) == pytest.approx(float(numeric), abs=1e-8)
    assert float(kin.com_z_velocity(params.STANDING, np.zeros(4))) == 0.0


def test_heel_and_tip() -> None:
    assert kin.heel_x() == 0.0
    assert kin.tip_x(params.SITTING) == 0.081
    assert (kin.heel_x() + kin.tip_x()) / 2 == pytest.approx(params.X_SC)
