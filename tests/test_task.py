"""The squatting task's rules (FACTS section 3) on hand-made states."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from mpmlctl.contracts import Observation
from mpmlctl.errors import ConfigError
from mpmlctl.leo import kinematics as kin
from mpmlctl.leo import params
from mpmlctl.task import (
    SquatTask,
    TaskConfig,
    constraint_excess,
    constraint_violation,
    cost,
    is_failure,
    is_fall,
    mismatch,
    next_setpoint,
)

CFG = TaskConfig()
ZERO = np.zeros(4)


def obs(q: np.ndarray, qdot: np.ndarray = ZERO, t: float = 0.03) -> Observation:
    return Observation(q=np.asarray(q, dtype=float), qdot=np.asarray(qdot, dtype=float), temperature=25.0, time=t)


def rates_with_zdot(q: np.ndarray, zdot: float) -> np.ndarray:
    """Joint rates (rad/s) giving CoM vertical velocity ``zdot`` (m/s) at ``q``."""
    J = np.array([kin.com_z_velocity(q, e) for e in np.eye(4)], dtype=float)
    rates: np.ndarray = zdot * J / (J @ J)
    return rates


def test_config_defaults_and_strictness() -> None:
    assert (CFG.h_low, CFG.h_high, CFG.tolerance, CFG.zdot_tolerance) == (0.28, 0.35, 0.01, 0.01)
    assert CFG.episode_duration == 15.0 and not CFG.randomize_starts and CFG.randomization_amplitude == 0.01
    with pytest.raises(ValidationError):
        TaskConfig(setpoint=0.3)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        CFG.tolerance = 0.02  # type: ignore[misc]
    with pytest.raises(ConfigError):
        SquatTask(TaskConfig(h_low=0.35, h_high=0.28))
    assert SquatTask().episode_steps == 500


def test_cost_matches_the_code_formula() -> None:
    q, qdot = params.STANDING, np.array([0.1, -0.2, 0.3, -0.4])
    h, xc, pitch = kin.root_height(q), kin.com_x(q), q[0] + q[1] + q[2]
    expected = 0.001 * (
        (50 * (h - 0.28)) ** 2 + (100 * (xc - 0.0405)) ** 2 + (50 * (pitch - 0.3)) ** 2 + np.sum((3 * qdot) ** 2)
    )
    assert cost(q, qdot, 0.28) == pytest.approx(float(expected), rel=1e-12)
    assert cost(q, ZERO, 0.35) < cost(q, ZERO, 0.28)


def test_low_switch_needs_both_height_and_zdot() -> None:
    q = params.SITTING  # h = 0.2801
    assert next_setpoint(q, ZERO, 0.28, CFG) == 0.35
    assert next_setpoint(q, rates_with_zdot(q, 0.009), 0.28, CFG) == 0.35
    assert next_setpoint(q, rates_with_zdot(q, 0.011), 0.28, CFG) == 0.28
    assert next_setpoint(q, rates_with_zdot(q, -0.011), 0.28, CFG) == 0.28
    far = params.SITTING + np.array([-0.2, 0.4, -0.2, 0.0])  # higher root, still at rest
    assert abs(kin.root_height(far) - 0.28) > 0.01 and abs(kin.root_height(far) - 0.35) > 0.01
    assert next_setpoint(far, ZERO, 0.28, CFG) == 0.28


def test_high_switch_needs_only_height() -> None:
    q = params.STANDING  # h = 0.3500
    assert next_setpoint(q, rates_with_zdot(q, 0.5), 0.35, CFG) == 0.28
    assert next_setpoint(q, ZERO, 0.35, CFG) == 0.28


def test_fall_threshold_is_strict() -> None:
    at = np.array([0.5, -0.5, 1.0, 0.0])
    assert kin.torso_pitch(at) == 1.0
    assert not is_fall(at, CFG)
    assert is_fall(at + np.array([0, 0, 1e-9, 0]), CFG)
    assert is_fall(-at - np.array([0, 0, 1e-9, 0]), CFG)
    assert not is_fall(-at, CFG)


def test_other_failures() -> None:
    q = params.STANDING
    limit = 10 * math.pi
    assert not is_failure(q, np.array([limit, 0, 0, 0]), CFG)
    assert is_failure(q, np.array([0, 0, 0, -limit - 1e-9]), CFG)
    under = np.array([2.6, 0.4, -2.5, 0.0])
    assert kin.root_height(under) < 0.0 and not is_fall(under, CFG)
    assert is_failure(under, ZERO, CFG)
    assert is_failure(q, np.array([np.nan, 0, 0, 0]), CFG)


def test_constraint_violation() -> None:
    q = params.STANDING.copy()
    assert not constraint_violation(q)
    for j, bound in [(0, 1.46), (0, -1.58), (1, -0.01), (1, -2.54), (2, -0.62), (2, 2.54)]:
        bad = q.copy()
        bad[j] = bound
        assert constraint_violation(bad), (j, bound)
    arm = q.copy()
    arm[3] = 1.0  # the arm's bounds are not a counted constraint
    assert not constraint_violation(arm)
    forward = q + np.array([0.3, 0.0, 0.0, 0.0])
    assert kin.com_x(forward) > kin.tip_x() and constraint_violation(forward)
    backward = q + np.array([-0.3, 0.0, 0.0, 0.0])
    assert kin.com_x(backward) < kin.heel_x() and constraint_violation(backward)


@given(st.lists(st.floats(-3.2, 3.2), min_size=4, max_size=4))
def test_the_excess_of_each_constraint_is_positive_exactly_where_one_is_violated(angles: list[float]) -> None:
    q = np.array(angles)
    excess = constraint_excess(q)
    assert set(excess) == {"ankle", "knee", "hip", "com_x"} and min(excess.values()) >= 0.0
    assert (max(excess.values()) > 0.0) == constraint_violation(q)


def test_constraint_excess_measures_how_far() -> None:
    q = params.STANDING.copy()
    q[1] = -2.63  # the knee 0.1 rad past its lower bound
    excess = constraint_excess(q)
    assert excess["knee"] == pytest.approx(0.1) and excess["ankle"] == excess["hip"] == 0.0


def test_episode_counts_switches_squats_and_violations() -> None:
    task = SquatTask()
    q0, h_ref = task.start(0)
    np.testing.assert_array_equal(q0, params.SITTING)
    assert h_ref == 0.35
    out = task.step(obs(params.SITTING))
    assert not out.switched and out.h_ref_next == 0.35
    out = task.step(obs(params.STANDING))
    assert out.switched and out.h_ref_next == 0.28
    assert out.cost == pytest.approx(cost(params.STANDING, ZERO, 0.35))  # the step's own setpoint
    out = task.step(obs(params.STANDING))
    assert not out.switched
    bad = params.STANDING + np.array([0.2, 0.0, 0.0, 0.0])  # CoM beyond the toe tip
    out = task.step(obs(bad))
    assert out.violation and not out.failed
    out = task.step(obs(params.SITTING))
    assert out.switched and out.h_ref_next == 0.35
    assert (task.switches, task.squats, task.violations, task.steps) == (2, 1.0, 1, 5)
    # a new episode clears the counters
    task.start(1)
    assert (task.switches, task.violations, task.steps, task.h_ref) == (0, 0, 0, 0.28)


def test_failure_is_absorbing() -> None:
    task = SquatTask()
    task.start(1)
    out = task.step(obs(np.array([0.5, -0.5, 1.1, 0.0])))
    assert out.failed and out.fell and out.done and not out.switched
    with pytest.raises(RuntimeError):
        task.step(obs(params.STANDING))


def test_timeout_after_the_episode_duration() -> None:
    task = SquatTask(TaskConfig(episode_duration=0.09))
    task.start(0)
    outcomes = [task.step(obs(params.SITTING)) for _ in range(3)]
    assert [o.timeout for o in outcomes] == [False, False, True]
    assert not any(o.failed for o in outcomes)


def test_start_poses_index_alternates_and_generator_picks_both() -> None:
    task = SquatTask(TaskConfig(randomize_starts=True))
    assert task.start(2)[1] == 0.35 and task.start(3)[1] == 0.28
    np.testing.assert_array_equal(task.start(1)[0], params.STANDING)  # indices are never randomized
    rng = np.random.default_rng(0)
    draws = [task.start(rng) for _ in range(40)]
    assert {h for _, h in draws} == {0.28, 0.35}
    for q, h in draws:
        base = params.SITTING if h == 0.35 else params.STANDING
        delta = q - base
        assert np.all(np.abs(delta) <= 0.01) and np.any(delta != 0.0)
    plain = SquatTask()
    q, h = plain.start(np.random.default_rng(1))
    assert any(np.array_equal(q, p) for p in params.START_POSES)
    with pytest.raises(TypeError):
        plain.start("sitting")  # type: ignore[arg-type]


def test_mismatch_is_the_angle_norm() -> None:
    a = np.array([0.0, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0, 5.0])
    b = np.array([0.3, 0.4, 0.0, 0.0])
    assert mismatch(a, b) == pytest.approx(0.5)
