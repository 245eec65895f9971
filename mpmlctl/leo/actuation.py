"""What every simulated Leo plant shares: checks of the actions and poses it is given."""

from __future__ import annotations

import numpy as np

from mpmlctl.contracts import FloatArray
from mpmlctl.errors import ActionError
from mpmlctl.leo.params import VOLTAGE_LIMIT


def applied_command(u_nominal: FloatArray, action: FloatArray) -> FloatArray:
    """What the core loop sends to the plant (V): nominal plus learned action, clipped to +-VOLTAGE_LIMIT."""
    return np.minimum(np.maximum(u_nominal + action, -VOLTAGE_LIMIT), VOLTAGE_LIMIT)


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
