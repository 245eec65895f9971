"""Behaviour of the NMPC plugin: squatting, bounds, fallback, warm start, determinism, snapshot."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mpmlctl_plugins.controllers.nmpc import NmpcConfig, NmpcController, ocp
from mpmlctl_plugins.controllers.nmpc.qp import QpResult
from pydantic import ValidationError

from mpmlctl.conformance import check_controller
from mpmlctl.contracts import Observation
from mpmlctl.leo import params
from mpmlctl.registry import load_plugin

from .conftest import observation, squat_episode

STANDING = np.r_[params.STANDING, np.zeros(4)]
SITTING = np.r_[params.SITTING, np.zeros(4)]


def test_entry_point_and_conformance(controller: NmpcController) -> None:
    assert load_plugin("controllers", "nmpc") is NmpcController
    check_controller(NmpcController, NmpcConfig())


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValidationError):
        NmpcConfig(q_lower=(0.0, 0.0, 0.0, 0.0), q_upper=(1.0, -1.0, 1.0, 1.0))
    with pytest.raises(ValidationError):
        NmpcConfig(horizon=1.0)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        NmpcConfig(intervals=100, horizon_s=1.0)


@pytest.mark.parametrize("pose", [0, 1], ids=["sitting", "standing"])
def test_idealized_model_squats(controller: NmpcController, pose: int) -> None:
    result = squat_episode(controller, pose)
    assert result["failed"] == 0.0
    assert result["violations"] == 0
    assert result["switches"] >= 6  # FACTS section 6: 3 squats in 15 s
    assert result["fallbacks"] == 0


def test_coulomb_friction_stalls_short_of_the_setpoints(controller: NmpcController) -> None:
    """Paper Table I: with 0.2 V Coulomb friction the NMPC reaches neither switching point."""
    for pose in (0, 1):
        result = squat_episode(controller, pose, friction=0.2, steps=300)
        assert result["failed"] == 0.0
        assert result["switches"] == 0


ORACLE = {"model_friction": {"kind": "coulomb", "voltage": 0.2, "sharpness": 20.0}, "compile": False}


@pytest.mark.parametrize("pose", [0, 1], ids=["sitting", "standing"])
def test_friction_aware_oracle_squats_on_the_coulomb_plant(
    make_controller: Callable[..., NmpcController], pose: int
) -> None:
    """With the plant's 0.2 V friction in its model (smoothed to tanh(20 qdot)) the NMPC squats 3 times."""
    result = squat_episode(make_controller(**ORACLE), pose, friction=0.2)
    assert result["failed"] == 0.0
    assert result["violations"] == 0
    assert result["switches"] >= 6


def test_model_friction_must_be_stateless() -> None:
    with pytest.raises(ValidationError, match="'none', 'coulomb'"):
        NmpcConfig.model_validate({"model_friction": "thermal"})


box_low = np.r_[params.Q_LOWER, [-10.0] * 4]
box_high = np.r_[params.Q_UPPER, [10.0] * 4]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    fractions=st.lists(st.floats(-0.05, 1.05), min_size=8, max_size=8),
    h_ref=st.sampled_from([params.H_LOW, params.H_HIGH]),
)
def test_controls_within_bounds_in_and_slightly_outside_the_box(
    controller: NmpcController, fractions: list[float], h_ref: float
) -> None:
    x = box_low + np.asarray(fractions) * (box_high - box_low)
    controller.reset(observation(STANDING), params.H_LOW)
    u = controller.act(observation(x), h_ref)
    assert u.shape == (4,)
    assert np.all(np.isfinite(u))
    assert np.all(np.abs(u) <= controller.config.u_max)
    u = controller.act(observation(x + 0.01), h_ref)
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= controller.config.u_max)


def _expected_fallback(controller: NmpcController) -> np.ndarray:
    """The first control of the shifted previous plan: what a fallback must return."""
    u_max = controller.config.u_max
    return np.asarray(np.clip(controller.rti.U[0], -u_max, u_max), dtype=float)


def test_fallback_on_nan_state(controller: NmpcController) -> None:
    controller.reset(observation(STANDING), params.H_LOW)
    controller.act(observation(STANDING), params.H_LOW)
    expected = _expected_fallback(controller)
    total = controller.info["fallback_total"]
    x = STANDING.copy()
    x[5] = np.nan
    u = controller.act(observation(x), params.H_LOW)
    assert np.array_equal(u, expected)
    assert controller.info["fallback"] == 1.0
    assert controller.info["fallback_total"] == total + 1


def _restarted(make_controller: Callable[..., NmpcController], obs: Observation, h_ref: float) -> np.ndarray:
    """What a restart must return: the first control of a controller freshly reset at ``obs``."""
    fresh = make_controller()
    fresh.reset(obs, h_ref)
    return _expected_fallback(fresh)


def test_qp_failure_restarts_from_the_measured_state(
    controller: NmpcController, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A failed iteration loses the iterate (before 2026-12-18 it was only shifted, and a diverged plan
    stayed diverged: Fig. 4's CAL at sigma 0.25 fell after runs of fallbacks). Here every QP fails, so
    the restart's iterations fail too and leave the cold iterate: the holding voltage at the measured state."""
    controller.reset(observation(SITTING), params.H_HIGH)
    controller.act(observation(SITTING), params.H_HIGH)
    monkeypatch.setattr(controller.rti.qp, "solve", lambda qp: QpResult(np.full(qp.g.size, np.nan), False, 7))
    x = SITTING + 0.01
    u = controller.act(observation(x), params.H_HIGH)
    hold = np.clip(ocp.hold_voltage(controller.rti.rhs, x), -controller.config.u_max, controller.config.u_max)
    np.testing.assert_array_equal(u, hold)
    assert controller.info["fallback"] == 1.0 and controller.info["restart"] == 1.0
    assert controller.info["qp_iter"] == 7.0
    np.testing.assert_array_equal(controller.rti.X, np.tile(x, (controller.rti.n + 1, 1)))


def test_a_diverged_plan_is_restarted_as_at_reset(
    controller: NmpcController, make_controller: Callable[..., NmpcController]
) -> None:
    """A plan whose integration overflows (as after a huge QP step) gives non-finite QP data; the
    controller then plans afresh from the measurement, exactly as ``reset`` does, and recovers."""
    controller.reset(observation(STANDING), params.H_LOW)
    controller.act(observation(STANDING), params.H_LOW)
    controller.rti.X[1:, 4:] = 1e150  # node rates no integrator survives
    u = controller.act(observation(STANDING), params.H_LOW)
    assert controller.info["fallback"] == 1.0 and controller.info["restart"] == 1.0
    np.testing.assert_array_equal(u, _restarted(make_controller, observation(STANDING), params.H_LOW))
    controller.act(observation(STANDING), params.H_LOW)
    assert controller.info["fallback"] == 0.0 and controller.info["restart"] == 0.0


def test_non_finite_linearisation_restarts(
    controller: NmpcController, make_controller: Callable[..., NmpcController], monkeypatch: pytest.MonkeyPatch
) -> None:
    controller.reset(observation(STANDING), params.H_LOW)
    controller.act(observation(STANDING), params.H_LOW)
    real = controller.rti.batched
    calls = []

    def poisoned_once(inputs: list[np.ndarray]) -> list[np.ndarray]:
        out = real(inputs)
        if not calls:
            out[0][0, 3] = np.inf  # one sensitivity entry (output 0 of the only instance)
        calls.append(1)
        return out

    monkeypatch.setattr(controller.rti, "batched", poisoned_once)
    u = controller.act(observation(STANDING), params.H_LOW)
    assert controller.info["fallback"] == 1.0 and controller.info["restart"] == 1.0
    np.testing.assert_array_equal(u, _restarted(make_controller, observation(STANDING), params.H_LOW))


@pytest.mark.parametrize("tolerance", [2.0, None], ids=["refined", "never-refined"])
def test_an_unconverged_integration_is_refined_not_followed(
    make_controller: Callable[..., NmpcController], tolerance: float | None
) -> None:
    """At a state where the default integrator's Newton iterations diverge (test_ocp.THROWN), the
    controller linearises again on the finer integrator and keeps a sane plan. Without that (before
    2026-12-21) the diverged integration made a 12 V step to saturated controls, then a restart, and
    CAL fell at sigma 0.25 in Fig. 4."""
    from .test_ocp import THROWN

    ctrl = make_controller(newton_tolerance=tolerance)
    ctrl.reset(observation(np.r_[THROWN[:4], np.zeros(4)]), params.H_LOW)
    infos, actions = [], []
    for k in range(3):
        actions.append(ctrl.act(observation(THROWN, 0.03 * (k + 1)), params.H_LOW))
        infos.append(dict(ctrl.info))
    if tolerance is None:
        assert max(np.abs(a).max() for a in actions) == ctrl.config.u_max
        assert sum(i["fallback"] for i in infos) >= 1
        return
    assert [i["fallback"] for i in infos] == [0.0, 0.0, 0.0]
    assert infos[1]["refined"] == 1.0 and infos[1]["newton"] > tolerance
    assert max(np.abs(a).max() for a in actions) < 3.0  # V: the plan of the converged integration
    assert max(i["defect"] for i in infos) < 0.1


def test_the_ordinary_closed_loop_is_never_refined(controller: NmpcController) -> None:
    """Squats on the idealized model stay far below ``newton_tolerance``: the refinement leaves such
    runs exactly as they were before it existed."""
    from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig

    plant = IdealPlant(IdealPlantConfig())
    obs = plant.reset(params.SITTING)
    controller.reset(obs, params.H_HIGH)
    worst = 0.0
    for _ in range(300):
        obs = plant.step(controller.act(obs, params.H_HIGH))
        assert controller.info["refined"] == 0.0
        worst = max(worst, controller.info["newton"])
    assert worst < controller.config.newton_tolerance / 4  # type: ignore[operator]


def test_fallback_on_time_out(make_controller: Callable[..., NmpcController]) -> None:
    ctrl = make_controller(max_step_ms=1e-6)
    ctrl.reset(observation(SITTING), params.H_HIGH)
    expected = _expected_fallback(ctrl)
    plan = ctrl.rti.U.copy()
    u = ctrl.act(observation(SITTING), params.H_HIGH)
    assert np.array_equal(u, expected)
    assert ctrl.info["fallback"] == 1.0 and ctrl.info["timeout"] == 1.0
    shifted = plan.copy()
    shifted[:-1] += ctrl.rti.theta * (plan[1:] - plan[:-1])
    np.testing.assert_array_equal(ctrl.rti.U, shifted)


def test_warm_start_reduces_the_work(controller: NmpcController) -> None:
    """At step k+1 of a closed loop, the shifted plan needs a smaller step and fewer QP iterations."""
    from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig

    plant = IdealPlant(IdealPlantConfig())
    obs = plant.reset(params.SITTING)
    controller.reset(obs, params.H_HIGH)
    for _ in range(20):
        obs = plant.step(controller.act(obs, params.H_HIGH))
    warm_state = controller.snapshot()
    controller.act(obs, params.H_HIGH)
    warm = dict(controller.info)
    controller.restore(warm_state)
    controller.rti.initialize(obs.x)  # cold: every node at x0, holding voltages, no active set
    controller.act(obs, params.H_HIGH)
    cold = dict(controller.info)
    assert warm["step_norm"] < 0.2 * cold["step_norm"]
    assert warm["defect"] < 0.2 * cold["defect"]
    assert warm["qp_iter"] < cold["qp_iter"]


def test_deterministic_and_restorable(make_controller: Callable[..., NmpcController]) -> None:
    first, second = make_controller(), make_controller()
    xs = [SITTING + 0.01 * np.sin(np.arange(8) + k) for k in range(6)]
    for ctrl in (first, second):
        ctrl.reset(observation(xs[0]), params.H_HIGH)
    outs = [[c.act(observation(x), params.H_HIGH) for x in xs[:3]] for c in (first, second)]
    for a, b in zip(*outs, strict=True):
        assert np.array_equal(a, b)
    state = first.snapshot()
    expected = [first.act(observation(x), params.H_HIGH) for x in xs[3:]]
    second.restore(state)
    assert all(
        np.array_equal(second.act(observation(x), params.H_HIGH), e) for x, e in zip(xs[3:], expected, strict=True)
    )


def test_rate_of_control_change_bound(make_controller: Callable[..., NmpcController]) -> None:
    ctrl = make_controller(udot_max=10.0)
    ctrl.reset(observation(STANDING), params.H_LOW)
    previous = ctrl.rti.u_prev.copy()
    for _ in range(5):
        u = ctrl.act(observation(STANDING), params.H_LOW)
        assert np.all(np.abs(u - previous) <= 10.0 * ctrl.config.control_period + 1e-6)
        previous = u


def test_wrong_observation_shape_is_a_clear_error(controller: NmpcController) -> None:
    from mpmlctl.contracts import Observation
    from mpmlctl.errors import ActionError

    bad = Observation(q=np.zeros(3), qdot=np.zeros(4), temperature=25.0, time=0.0)
    with pytest.raises(ActionError, match="shape"):
        controller.act(bad, params.H_LOW)


TIMING = ("step_ms", "compiled_ms", "condense_ms", "qp_ms")


def test_act_batch_equals_acting_alone(make_controller: Callable[..., NmpcController]) -> None:
    """Five controllers of two configs, in different states, one fresh, one reset midway, one fed a NaN."""
    configs = [{}, {}, {}, {"row_margin": 0.4}, {"row_margin": 0.4}]
    alone = [make_controller(**c) for c in configs]
    batch = [make_controller(**c) for c in configs]
    starts = [SITTING, STANDING, SITTING + 0.02, STANDING - 0.01, SITTING]
    setpoints = [params.H_HIGH, params.H_LOW, params.H_HIGH, params.H_LOW, params.H_HIGH]
    for i in range(1, 5):  # controller 0 is never reset: its first act does it
        for ctrl in (alone[i], batch[i]):
            ctrl.reset(observation(starts[i]), setpoints[i])
    for step in range(6):
        xs = [x + 0.01 * np.sin(np.arange(8) + step + i) for i, x in enumerate(starts)]
        if step == 2:
            xs[1] = xs[1].copy()
            xs[1][5] = np.nan  # a fallback for controller 1
        if step == 3:
            for ctrl in (alone[2], batch[2]):
                ctrl.reset(observation(xs[2]), setpoints[2])
        obs = [observation(x) for x in xs]
        want = [c.act(o, h) for c, o, h in zip(alone, obs, setpoints, strict=True)]
        got = NmpcController.act_batch(batch, obs, setpoints)
        for a, b, w, g in zip(alone, batch, want, got, strict=True):
            assert np.array_equal(w, g)
            assert {k: v for k, v in a.info.items() if k not in TIMING} == {
                k: v for k, v in b.info.items() if k not in TIMING
            }
            sa, sb = a.snapshot(), b.snapshot()
            assert all(np.array_equal(sa[k], sb[k]) for k in sa)
        assert batch[1].info["fallback"] == (1.0 if step == 2 else 0.0)


def test_a_refined_row_of_a_batch_equals_acting_alone(make_controller: Callable[..., NmpcController]) -> None:
    """Two of three controllers are thrown (test_ocp.THROWN) and refined in one call; each gets what it gets alone."""
    from .test_ocp import THROWN

    rest = np.r_[THROWN[:4], np.zeros(4)]
    states = [STANDING, THROWN, THROWN + 0.01]
    alone = [make_controller() for _ in states]
    batch = [make_controller() for _ in states]
    for ctrl in (*alone, *batch):
        ctrl.reset(observation(rest), params.H_LOW)
    refined = 0.0
    for step in range(3):
        obs = [observation(x, 0.03 * step) for x in states]
        want = [c.act(o, params.H_LOW) for c, o in zip(alone, obs, strict=True)]
        got = NmpcController.act_batch(batch, obs, [params.H_LOW] * 3)
        for a, b, w, g in zip(alone, batch, want, got, strict=True):
            assert np.array_equal(w, g)
            assert {k: v for k, v in a.info.items() if k not in TIMING} == {
                k: v for k, v in b.info.items() if k not in TIMING
            }
        refined += batch[1].info["refined"] + batch[2].info["refined"]
    assert refined >= 2 and batch[0].info["refined"] == 0.0


def test_act_batch_checks_every_observation_first(controller: NmpcController) -> None:
    from mpmlctl.contracts import Observation
    from mpmlctl.errors import ActionError

    controller.reset(observation(STANDING), params.H_LOW)
    before = controller.snapshot()
    bad = Observation(q=np.zeros(3), qdot=np.zeros(4), temperature=25.0, time=0.0)
    with pytest.raises(ActionError, match="shape"):
        NmpcController.act_batch([controller, controller], [observation(STANDING), bad], [params.H_LOW] * 2)
    after = controller.snapshot()
    assert all(np.array_equal(before[k], after[k]) for k in before)
    with pytest.raises(ActionError, match="one observation and one h_ref per controller"):
        NmpcController.act_batch([controller], [observation(STANDING)], [])
    with pytest.raises(ActionError, match="same controller twice"):
        NmpcController.act_batch([controller, controller], [observation(STANDING)] * 2, [params.H_LOW] * 2)


def test_batch_chunks_are_powers_of_two() -> None:
    from mpmlctl_plugins.controllers.nmpc.codegen import chunks

    assert chunks(1) == [1]
    assert chunks(10) == [8, 2]
    assert chunks(7) == [4, 2, 1]
    assert chunks(130) == [64, 64, 2]


@pytest.mark.parametrize("size", [1, 2, 3, 10])
def test_act_batch_is_bit_identical_for_any_batch_size(
    make_controller: Callable[..., NmpcController], size: int
) -> None:
    """A batch of ``size`` (over chunk sizes 1, 2, 8 of the mapped call) against each controller alone."""
    starts = [SITTING, STANDING, SITTING + 0.03, STANDING - 0.02, SITTING - 0.02] * 2
    setpoints = [params.H_HIGH, params.H_LOW, params.H_HIGH, params.H_LOW, params.H_HIGH] * 2
    alone = [make_controller() for _ in range(size)]
    batch = [make_controller() for _ in range(size)]
    for i in range(size):
        for ctrl in (alone[i], batch[i]):
            ctrl.reset(observation(starts[i]), setpoints[i])
    rows_used = 0
    for step in range(5):
        obs = [observation(starts[i] + 0.01 * np.sin(np.arange(8) + step + i)) for i in range(size)]
        want = [c.act(o, setpoints[i]) for i, (c, o) in enumerate(zip(alone, obs, strict=True))]
        rows_used = max([rows_used] + [c.rti.qp.rows_used for c in alone])
        got = NmpcController.act_batch(batch, obs, setpoints[:size])
        for a, b, w, g in zip(alone, batch, want, got, strict=True):
            assert np.array_equal(w, g)
            sa, sb = a.snapshot(), b.snapshot()
            assert all(np.array_equal(sa[k], sb[k]) for k in sa)
            assert {k: v for k, v in a.info.items() if k not in TIMING} == {
                k: v for k, v in b.info.items() if k not in TIMING
            }
    assert rows_used > 0  # some QPs were solved with working rows, not only under simple bounds


def test_uncompiled_machinery_acts_like_the_compiled(make_controller: Callable[..., NmpcController]) -> None:
    """``compile = false`` (CasADi's VM, flat inputs reshaped to the function's) gives the compiled result."""
    compiled, vm = make_controller(), make_controller(compile=False)
    for ctrl in (compiled, vm):
        ctrl.reset(observation(SITTING), params.H_HIGH)
    for step in range(2):
        x = SITTING + 0.01 * np.sin(np.arange(8) + step)
        np.testing.assert_allclose(
            vm.act(observation(x), params.H_HIGH), compiled.act(observation(x), params.H_HIGH), atol=1e-9
        )
        assert vm.info["fallback"] == 0.0
