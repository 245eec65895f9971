"""Leo's constants: the one source of truth for the model, the simulators and the task.

Every number comes from ``/work/shared/leo/FACTS.md`` (read from the GRL sources: model file
``leo_fb_sl.lua``, task ``rbdl_leo_squatting_task.cpp``); the section is named next to each value.
Joint order everywhere: (ankle, knee, hip, arm). Angles in rad, lengths in m, masses in kg,
inertias in kg m^2 about the body's CoM (only Iyy matters: the motion is planar in x-z).

Frames (FACTS section 1): world x forward, z up, y left; every joint turns about +y, positive angle
tips an upward segment forward. A body frame sits at the segment's *distal* end (the shin frame at the
knee, the thigh frame at the hip, the torso frame at the root point); ``origin`` below is that frame's
origin in the parent frame, ``com`` the body's CoM in its own frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpmlctl.contracts import FloatArray


@dataclass(frozen=True, slots=True)
class Body:
    """One rigid body of the planar chain (FACTS section 1, table)."""

    name: str
    mass: float
    """kg."""
    com: tuple[float, float, float]
    """CoM in the body frame (x, y, z), m."""
    iyy: float
    """Inertia about the CoM around y, kg m^2."""
    origin: tuple[float, float, float]
    """Origin of this body's frame in the parent body's frame (x, y, z), m."""


FOOT = Body("foot", 0.14638, (0.00948, 0.0, -0.03098), 9.7624e-5, (0.0315, 0.03195, 0.04859))
"""Fixed to the world; ``origin`` is the ankle in world coordinates (FACTS section 1)."""
SHIN = Body("shin", 0.27382, (0.01209, 0.0, -0.06292), 3.06758e-4, (-0.00405, 0.0, 0.1085))
"""Turns about the ankle (at the foot origin); frame origin = knee, relative to the ankle."""
THIGH = Body("thigh", 0.39956, (0.00285, 0.0, -0.06281), 5.46266e-4, (0.0, 0.0, 0.116))
"""Turns about the knee; frame origin = hip, relative to the knee."""
TORSO = Body("torso", 0.94226, (-0.00102, 0.0, 0.009945), 0.004676374, (-0.00273, -0.03195, 0.120775))
"""Turns about the hip; frame origin = root point, relative to the hip."""
ARM = Body("arm", 0.095, (0.05308, 0.0, -0.14260), 8.7318718e-4, (-0.00543, 0.12475, 0.091275))
"""Turns about the shoulder; ``origin`` = shoulder in the torso frame, and the CoM is relative to it."""

MOVING_BODIES: tuple[Body, ...] = (SHIN, THIGH, TORSO, ARM)
"""The four bodies moved by the joints, in joint order."""

ARM_OFFSET = 0.26
"""rad. The shoulder joint frame is pre-rotated by +0.26 about y, so the arm is parallel to the
torso at q_arm = -0.26 (FACTS section 1): arm pitch = a + b + hip + q_arm + 0.26."""

GRAVITY = 9.81
"""m/s^2, along -z (FACTS section 1)."""

HEEL_X = 0.0
"""World x of the heel, m (FACTS section 1)."""
TIP_X = 0.081
"""World x of the toe tip, m (FACTS section 1)."""
X_SC = 0.0405
"""Support centre x (middle of the foot), m: the CoM target of the cost (FACTS sections 1, 3)."""

# --- Actuation (FACTS section 2: Dynamixel XM430-W210, voltage control) ---
KT = 0.006325081
"""Motor torque constant, Nm/A."""
GEAR = 212.6
"""Gear ratio G."""
RESISTANCE = 4.6
"""Winding resistance R, Ohm."""
TORQUE_PER_VOLT = KT * GEAR / RESISTANCE
"""Kt G / R = 0.29233 Nm/V."""
BACK_EMF = KT * GEAR
"""Kt G = 1.3447 V s/rad: the voltage induced per joint rate."""
VOLTAGE_LIMIT = 10.7745
"""Applied voltages are clipped to +-10.7745 V (code; the paper prints +-10 V). FACTS section 2."""
NMPC_VOLTAGE_LIMIT = 10.0
"""The NMPC bounds its own controls at +-10 V (FACTS section 4)."""

# --- Bounds (FACTS sections 3, 4) ---
JOINTS = ("ankle", "knee", "hip", "arm")
"""Joint names in the order of every array."""
N_JOINTS = len(JOINTS)

Q_LOWER = np.array([-1.57, -2.53, -0.61, -3.00])
"""Joint lower bounds (ankle, knee, hip, arm), rad."""
Q_UPPER = np.array([1.45, -0.02, 2.53, 0.36])
"""Joint upper bounds, rad."""
RATE_LIMIT = 10.0
"""NMPC bound on every joint rate, rad/s (FACTS section 4)."""
FAILURE_RATE = 10.0 * np.pi
"""A rate above 10 pi rad/s in magnitude is a failure (FACTS section 3)."""
FALL_PITCH = 1.0
"""|torso pitch| strictly above 1.0 rad is a fall (FACTS section 3)."""
PITCH_REF = 0.3
"""Torso pitch target of the cost, rad (FACTS section 3)."""

# --- Timing (FACTS section 2) ---
CONTROL_PERIOD = 0.03
"""s (code; the paper says 33.3 ms)."""
SUBSTEPS = 25
"""Fixed-step RK4 substeps per control step (1.2 ms each)."""
SUBSTEP = CONTROL_PERIOD / SUBSTEPS
"""s."""

# --- Task (FACTS section 3) ---
H_LOW = 0.28
"""Low root-height setpoint, m."""
H_HIGH = 0.35
"""High root-height setpoint, m."""
SITTING = np.array([1.0586571916803691, -2.1266836153365212, 1.2680264236561250, -0.26])
"""Start pose, rad; its first setpoint is ``H_HIGH`` (root height 0.2801 m, derived)."""
STANDING = np.array([0.458644, -1.19249, 1.03384, -0.191774])
"""Start pose, rad; its first setpoint is ``H_LOW`` (root height 0.3500 m, CoM x 0.0405 m, derived)."""
START_POSES: tuple[FloatArray, ...] = (SITTING, STANDING)
START_SETPOINTS: tuple[float, ...] = (H_HIGH, H_LOW)
"""The setpoint each start pose begins with (same index as ``START_POSES``)."""

AMBIENT_TEMPERATURE = 25.0
"""degC; the temperature a plant without a thermal model reports (FACTS section 5)."""

for _a in (Q_LOWER, Q_UPPER, SITTING, STANDING):
    _a.setflags(write=False)
