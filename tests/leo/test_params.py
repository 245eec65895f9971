"""The constants of FACTS section 2 and their derived values."""

from __future__ import annotations

import numpy as np
import pytest

from mpmlctl.leo import params


def test_motor_constants() -> None:
    assert round(params.TORQUE_PER_VOLT, 5) == 0.29233
    assert round(params.TORQUE_PER_VOLT * params.BACK_EMF, 5) == 0.39310
    assert round(0.2 * params.TORQUE_PER_VOLT, 4) == 0.0585


def test_timing() -> None:
    assert pytest.approx(params.CONTROL_PERIOD) == params.SUBSTEPS * params.SUBSTEP
    assert pytest.approx(1.2e-3) == params.SUBSTEP


def test_start_poses_are_read_only_and_inside_bounds() -> None:
    for pose in params.START_POSES:
        assert np.all(pose[:3] >= params.Q_LOWER[:3]) and np.all(pose[:3] <= params.Q_UPPER[:3])
        with pytest.raises(ValueError):
            pose[0] = 0.0
