"""The squatting task (FACTS section 3, following the GRL code where it differs from the paper).

## Description
Leo stands on its fixed foot and moves its root point (the torso frame origin) between two heights:
whenever it is within 0.01 m of the current setpoint the setpoint switches to the other one. Two
switches make one squat.

## State (what the task reads from an ``Observation``)
| index | quantity | unit | bounds (NMPC) |
|---|---|---|---|
| 0 | ankle angle | rad | [-1.57, 1.45] |
| 1 | knee angle | rad | [-2.53, -0.02] |
| 2 | hip angle | rad | [-0.61, 2.53] |
| 3 | arm (shoulder) angle | rad | [-3.00, 0.36] |
| 4-7 | joint rates | rad/s | +-10 (failure beyond +-10 pi) |
| - | setpoint h_ref | m | {0.28, 0.35} |

## Action (the plant's input)
| index | quantity | unit | bounds |
|---|---|---|---|
| 0-3 | motor voltage of ankle, knee, hip, arm | V | +-10.7745 (the plant clips) |

## Cost (per step, evaluated at the next state with the setpoint in force during the step)
L = 0.001 [(50 (h - h_ref))^2 + (100 (x_c - 0.0405))^2 + (50 (a + b + hip - 0.3))^2 + sum_j (3 qdot_j)^2],
h = root height, x_c = CoM x (shin, thigh, torso, arm). The learners turn it into their rewards
(``docs/learners.md``): -L for CAL and DPG (-100 on a failure), -||q - q_ideal|| for MPML.

## Start states
Sitting (h_ref 0.35) or standing (h_ref 0.28), zero rates. Test episodes take a pose by index
(alternating); learning episodes pick one with the given Generator and, if enabled, add U(-1, 1) x 0.01 rad
to each angle.

## Termination
- fall: |a + b + hip| > 1.0 rad (strictly), absorbing;
- other failures: any |qdot| > 10 pi rad/s, root height < 0, or a non-finite state; absorbing;
- time limit: 15 s (500 steps of 0.03 s), not a failure.
NMPC constraint violations (ankle, knee or hip outside its bounds, or x_c outside [heel, tip]) are
counted per step, not terminal.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mpmlctl.contracts import FloatArray, Observation
from mpmlctl.errors import ConfigError
from mpmlctl.leo import kinematics as kin
from mpmlctl.leo import params
from mpmlctl.leo.compiled import CompiledFunction

COST_SCALE = 0.001
HEIGHT_WEIGHT = 50.0
"""Per metre of root-height error."""
COM_WEIGHT = 100.0
"""Per metre of CoM x error from x_sc."""
PITCH_WEIGHT = 50.0
"""Per radian of torso-pitch error from 0.3 rad."""
RATE_WEIGHT = 3.0
"""Per rad/s of each joint rate."""
MAX_ROOT_HEIGHT = 0.4
"""m: a root-height setpoint above this is out of reach (0.394 m with every joint at 0)."""


class TaskConfig(BaseModel):
    """The ``[task]`` section of a profile."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    h_low: float = Field(
        params.H_LOW, gt=0.0, le=MAX_ROOT_HEIGHT, description="Low root-height setpoint, m (Leo's reach: 0.39 m)."
    )
    h_high: float = Field(
        params.H_HIGH, gt=0.0, le=MAX_ROOT_HEIGHT, description="High root-height setpoint, m (Leo's reach: 0.39 m)."
    )
    tolerance: float = Field(0.01, gt=0.0, le=0.05, description="Switch when |h - setpoint| is below this, m.")
    zdot_tolerance: float = Field(
        0.01, gt=0.0, description="At the low setpoint also require |CoM z velocity| below this, m/s."
    )
    episode_duration: float = Field(
        15.0, gt=0.0, le=3600.0, description="Episode length, s (500 steps of 0.03 s; at most an hour)."
    )
    fall_pitch: float = Field(
        params.FALL_PITCH, gt=0.0, le=math.pi, description="A fall when |torso pitch| exceeds this, rad."
    )
    failure_rate: float = Field(
        params.FAILURE_RATE, gt=0.0, description="A failure when any |joint rate| exceeds this, rad/s."
    )
    randomize_starts: bool = Field(
        False, description="Perturb learning-episode start angles by U(-1, 1) x randomization_amplitude."
    )
    randomization_amplitude: float = Field(
        0.01, ge=0.0, le=0.5, description="Amplitude of the start perturbation, rad (at most 0.5)."
    )


@dataclass(frozen=True, slots=True)
class StepOutcome:
    """The task's verdict on one control step."""

    cost: float
    """L at the next state with the step's setpoint, 1."""
    h_ref_next: float
    """Setpoint for the next step, m."""
    switched: bool
    """The setpoint changed at this step."""
    failed: bool
    """A fall or another failure: absorbing, the episode ends."""
    fell: bool
    """|torso pitch| > fall_pitch."""
    violation: bool
    """An NMPC constraint was violated at the next state (counted, not terminal)."""
    timeout: bool
    """The episode reached its duration (not a failure)."""

    @property
    def done(self) -> bool:
        return self.failed or self.timeout


def cost(q: FloatArray, qdot: FloatArray, h_ref: float) -> float:
    """The per-step cost L of a state (FACTS section 3, the code's weights)."""
    rates = np.asarray(qdot, dtype=float).tolist()
    return _cost(float(kin.root_height(q)), float(kin.com_x(q)), float(kin.torso_pitch(q)), rates, h_ref)


def next_setpoint(q: FloatArray, qdot: FloatArray, h_ref: float, config: TaskConfig) -> float:
    """The switching rule (FACTS section 3), on the state after a step.

    Near the low setpoint *and* with |zdot_com| below tolerance -> high; otherwise near the high
    setpoint -> low; otherwise unchanged.
    """
    return _setpoint(float(kin.root_height(q)), float(kin.com_z_velocity(q, qdot)), h_ref, config)


def is_fall(q: FloatArray, config: TaskConfig) -> bool:
    """|a + b + hip| strictly greater than ``fall_pitch``."""
    return _fall(float(kin.torso_pitch(q)), config)


def is_failure(q: FloatArray, qdot: FloatArray, config: TaskConfig) -> bool:
    """A fall, a joint rate beyond ``failure_rate``, the root below the ground, or a non-finite state."""
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qdot))):
        return True
    rates = np.asarray(qdot, dtype=float).tolist()
    return _failure(rates, float(kin.root_height(q)), float(kin.torso_pitch(q)), config)


def constraint_violation(q: FloatArray) -> bool:
    """Ankle, knee or hip outside its NMPC bounds, or CoM x outside [heel, tip] (the arm is not checked)."""
    q = np.asarray(q, dtype=float)
    return _violation(q.tolist(), float(kin.com_x(q)))


def constraint_excess(q: FloatArray) -> dict[str, float]:
    """How far each constraint of ``constraint_violation`` is exceeded at ``q``: ankle, knee and hip beyond
    their bounds (rad) and "com_x" outside [heel, tip] (m); 0 where it holds."""
    q = np.asarray(q, dtype=float)
    excess = {
        joint: max(lo - value, value - hi, 0.0)
        for joint, value, (lo, hi) in zip(params.JOINTS, q.tolist(), _BOUNDED, strict=False)
    }
    xc = float(kin.com_x(q))
    excess["com_x"] = max(kin.heel_x() - xc, xc - kin.tip_x(), 0.0)
    return excess


# The rules on the kinematic terms (h, x_c, pitch, zdot), in plain floats: the functions above and
# ``SquatTask.step`` differ only in how they evaluate the terms (numpy, or one compiled call a step).


def _cost(h: float, xc: float, pitch: float, rates: list[float], h_ref: float) -> float:
    terms = (
        (HEIGHT_WEIGHT * (h - h_ref)) ** 2
        + (COM_WEIGHT * (xc - params.X_SC)) ** 2
        + (PITCH_WEIGHT * (pitch - params.PITCH_REF)) ** 2
        + sum((RATE_WEIGHT * r) ** 2 for r in rates)
    )
    return COST_SCALE * terms


def _setpoint(h: float, zdot: float, h_ref: float, config: TaskConfig) -> float:
    if abs(zdot) < config.zdot_tolerance and abs(h - config.h_low) < config.tolerance:
        return config.h_high
    if abs(h - config.h_high) < config.tolerance:
        return config.h_low
    return h_ref


def _fall(pitch: float, config: TaskConfig) -> bool:
    return abs(pitch) > config.fall_pitch


def _failure(rates: list[float], h: float, pitch: float, config: TaskConfig) -> bool:
    return _fall(pitch, config) or max(map(abs, rates)) > config.failure_rate or h < 0.0


_BOUNDED = tuple(zip(params.Q_LOWER[:3].tolist(), params.Q_UPPER[:3].tolist(), strict=True))
"""(lower, upper) of ankle, knee and hip, rad; the arm is not checked."""


def _violation(q: list[float], xc: float) -> bool:
    outside = any(not lo <= value <= hi for value, (lo, hi) in zip(q, _BOUNDED, strict=False))
    return outside or not (kin.heel_x() <= xc <= kin.tip_x())


@functools.cache
def _compiled_terms() -> CompiledFunction:
    """``terms(x) -> (h, x_c, pitch, zdot)`` (m, m, rad, m/s) at the state x = (q, qdot), compiled."""
    x = ca.SX.sym("x", 8)
    q, qdot = x[:4], x[4:]
    out = ca.vertcat(kin.root_height(q), kin.com_x(q), kin.torso_pitch(q), kin.com_z_velocity(q, qdot))
    return CompiledFunction(ca.Function("task_terms", [x], [out]))


def mismatch(q_next: FloatArray, q_ideal_next: FloatArray) -> float:
    """||q_plant(t+1) - q_ideal(t+1)||_2 over the four angles, rad (the MPML reward is its negative)."""
    q_next = np.asarray(q_next, dtype=float)[:4]
    return float(np.linalg.norm(q_next - np.asarray(q_ideal_next, dtype=float)[:4]))


class SquatTask:
    """One episode's bookkeeping: setpoint, switches, violations, failure, time limit."""

    def __init__(self, config: TaskConfig | None = None, dt: float = params.CONTROL_PERIOD) -> None:
        self.config = config or TaskConfig()
        if self.config.h_low >= self.config.h_high:
            raise ConfigError(f"task: h_low ({self.config.h_low} m) must be below h_high ({self.config.h_high} m)")
        if dt <= 0.0:
            raise ConfigError(f"task: control period must be positive, got {dt} s")
        self.dt = dt
        self.episode_steps = max(1, math.floor(self.config.episode_duration / dt + 1e-9))
        self.h_ref = self.config.h_high
        self.steps = 0
        self.switches = 0
        self.violations = 0
        self.failed = False

    @property
    def squats(self) -> float:
        """The paper's number of squats: switches / 2."""
        return self.switches / 2.0

    def start_poses(self) -> tuple[tuple[FloatArray, float], ...]:
        """(angles, first setpoint) of the sitting and the standing pose."""
        setpoints = (self.config.h_high, self.config.h_low)
        return tuple((pose.copy(), h) for pose, h in zip(params.START_POSES, setpoints, strict=True))

    def start(self, pose: int | np.random.Generator) -> tuple[FloatArray, float]:
        """Begin an episode; return the start angles (rad) and the first setpoint (m).

        ``pose`` an int: that pose (0 sitting, 1 standing; any int is taken modulo 2, so a test loop can
        pass its episode counter), never randomized. A Generator: a random pose, perturbed if
        ``randomize_starts``.
        """
        poses = self.start_poses()
        if isinstance(pose, np.random.Generator):
            q0, h_ref = poses[int(pose.integers(len(poses)))]
            if self.config.randomize_starts:
                q0 = q0 + pose.uniform(-1.0, 1.0, size=4) * self.config.randomization_amplitude
        elif isinstance(pose, int | np.integer):
            q0, h_ref = poses[int(pose) % len(poses)]
        else:
            raise TypeError(f"start() takes a pose index or a numpy Generator, got {type(pose).__name__}")
        self.h_ref = h_ref
        self.steps = 0
        self.switches = 0
        self.violations = 0
        self.failed = False
        return q0, h_ref

    def step(self, obs_next: Observation) -> StepOutcome:
        """Judge the step that led to ``obs_next`` and advance the setpoint."""
        if self.failed:
            raise RuntimeError("SquatTask.step after a failure: call start() for a new episode")
        q, qdot = obs_next.q, obs_next.qdot
        config = self.config
        angles, rates = q.tolist(), qdot.tolist()
        if all(map(math.isfinite, angles)) and all(map(math.isfinite, rates)):
            h, xc, pitch, zdot = _compiled_terms()(np.concatenate((q, qdot)))[0].tolist()
            failed = _failure(rates, h, pitch, config)
            fell = _fall(pitch, config)
            step_cost = _cost(h, xc, pitch, rates, self.h_ref)
            violation = _violation(angles, xc)
            h_next = self.h_ref if failed else _setpoint(h, zdot, self.h_ref, config)
        else:
            q_finite = all(map(math.isfinite, angles))
            failed, h_next = True, self.h_ref
            fell = q_finite and is_fall(q, config)
            violation = q_finite and constraint_violation(q)
            step_cost = math.inf
        switched = h_next != self.h_ref
        self.steps += 1
        self.switches += int(switched)
        self.violations += int(violation)
        self.failed = failed
        self.h_ref = h_next
        return StepOutcome(
            cost=step_cost,
            h_ref_next=h_next,
            switched=switched,
            failed=failed,
            fell=fell,
            violation=violation,
            timeout=not failed and self.steps >= self.episode_steps,
        )
