"""The shooting-interval integrator: accuracy against fine RK4 and exact sensitivities."""

from __future__ import annotations

import numpy as np
import pytest
from mpmlctl_plugins.controllers.nmpc import NmpcConfig, ocp

from mpmlctl.leo import params
from mpmlctl.leo.dynamics import leo_rhs
from mpmlctl.leo.integrate import rk4_control_step


def _cases() -> list[tuple[np.ndarray, np.ndarray]]:
    """States between the start poses with moderate rates, voltages over the whole +-10 V range."""
    rng = np.random.default_rng(4)
    cases = []
    for _ in range(12):
        q = params.SITTING + rng.uniform(0, 1) * (params.STANDING - params.SITTING)
        cases.append((np.r_[q, rng.normal(0, 0.5, 4)], rng.uniform(-10, 10, 4)))
    return cases


@pytest.mark.parametrize(
    ("integrator", "steps", "newton", "tolerance"),
    [("radau", 3, 4, 3e-3), ("radau", 2, 5, 1e-2), ("radau", 2, 3, 3e-2), ("rk4", 10, 1, 5e-3)],
)
def test_interval_matches_fine_rk4(integrator: str, steps: int, newton: int, tolerance: float) -> None:
    cfg = NmpcConfig.model_validate({"integrator": integrator, "integrator_steps": steps, "newton_iterations": newton})
    rhs = leo_rhs()
    interval = ocp.interval_function(rhs, cfg)
    reference = rk4_control_step(rhs, cfg.interval_s, 400)
    for x, u in _cases():
        got = np.asarray(interval(x, u)[0]).ravel()
        want = np.asarray(reference(x, u)).ravel()
        assert np.max(np.abs(got[:4] - want[:4])) < tolerance


@pytest.mark.parametrize(("steps", "newton"), [(3, 8), (2, 20)])
def test_radau_sensitivities_match_finite_differences(steps: int, newton: int) -> None:
    """Exact for the converged stage equations (the Newton iterations here converge them)."""
    cfg = NmpcConfig(integrator_steps=steps, newton_iterations=newton)
    interval = ocp.interval_function(leo_rhs(), cfg)
    x, u = _cases()[0]
    z = np.r_[x, u]
    S = np.asarray(interval(x, u)[1])
    eps = 1e-6
    fd = np.zeros_like(S)
    for j in range(12):
        step = np.zeros(12)
        step[j] = eps
        hi = np.asarray(interval((z + step)[:8], (z + step)[8:])[0]).ravel()
        lo = np.asarray(interval((z - step)[:8], (z - step)[8:])[0]).ravel()
        fd[:, j] = (hi - lo) / (2 * eps)
    assert np.max(np.abs(S - fd)) < 1e-4 * max(1.0, np.max(np.abs(fd)))


# Measured in Fig. 4's CAL cell at sigma 0.25 (2026-12-21): exploration had thrown the robot about, and
# from this state 3 simplified Newton iterations per Radau step do not converge (the arm's rate of
# -5.3 rad/s dies out within a step under the back-EMF).
THROWN = np.array([-0.012, -0.585, 0.935, -1.785, -2.252, 4.312, -0.813, -5.302])
THROWN_U = np.array([0.797, -1.050, -2.215, -0.457])


def test_the_last_newton_correction_flags_an_integration_that_did_not_converge() -> None:
    cfg, rhs = NmpcConfig(), leo_rhs()
    want = np.asarray(rk4_control_step(rhs, cfg.interval_s, 400)(THROWN, THROWN_U)).ravel()
    coarse = ocp.interval_function(rhs, cfg)(THROWN, THROWN_U)
    assert float(coarse[2]) > 100 * cfg.newton_tolerance  # type: ignore[operator]
    assert np.max(np.abs(np.asarray(coarse[0]).ravel() - want)) > 100.0  # rad/s: the integration is lost
    fine = ocp.interval_function(rhs, cfg.refined)(THROWN, THROWN_U)
    assert float(fine[2]) < 1e-2
    assert np.max(np.abs(np.asarray(fine[0]).ravel() - want)) < 1e-3


def test_hold_voltage_keeps_the_robot_still() -> None:
    rhs = leo_rhs()
    for pose in params.START_POSES:
        x = np.r_[pose, np.zeros(4)]
        u = ocp.hold_voltage(rhs, x)
        assert np.max(np.abs(np.asarray(rhs(x, u)).ravel()[4:])) < 1e-9


def test_residuals_follow_the_task_cost() -> None:
    from mpmlctl.task import COST_SCALE, cost

    res = ocp.residuals(NmpcConfig())
    x = np.r_[params.STANDING, 0.1, -0.2, 0.3, 0.05]
    r = np.asarray(res(x, params.H_LOW)[0]).ravel()
    assert COST_SCALE * float(r @ r) == pytest.approx(cost(x[:4], x[4:], params.H_LOW), rel=1e-9)


def test_default_integrator_on_the_intervals_the_controller_plans() -> None:
    """Closed loop from the sitting start: every planned interval within 2e-4 rad of fine RK4."""
    from mpmlctl_plugins.controllers.nmpc import NmpcController
    from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig

    cfg = NmpcConfig()
    rhs = leo_rhs()
    controller, plant = NmpcController(cfg), IdealPlant(IdealPlantConfig())
    interval = ocp.interval_function(rhs, cfg)
    reference = rk4_control_step(rhs, cfg.interval_s, 400)
    obs = plant.reset(params.SITTING)
    controller.reset(obs, params.H_HIGH)
    worst = 0.0
    for step in range(90):
        obs = plant.step(controller.act(obs, params.H_HIGH))
        if step % 10 == 0:
            for x, u in zip(controller.rti.X[:-1], controller.rti.U, strict=True):
                got = np.asarray(interval(x, u)[0]).ravel()
                worst = max(worst, float(np.max(np.abs(got[:4] - np.asarray(reference(x, u)).ravel()[:4]))))
    assert worst < 2e-4
