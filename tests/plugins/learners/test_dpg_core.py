"""The COPDAC-Q core: mean-of-active-weights outputs and the three updates, checked by hand."""

from __future__ import annotations

import numpy as np
import pytest
from mpmlctl_plugins.learners.dpg_core import DpgCore, DpgCoreConfig
from mpmlctl_plugins.learners.tiles import TileCoding

from mpmlctl.errors import ActionError, RunError

WIDTHS = [0.28] * 4 + [10.0] * 4 + [10.0, 0.01]
LIMIT = 10.7745
ALPHA, BETA_V, BETA_A, GAMMA, LAMBDA = 0.01, 0.1, 0.01, 0.97, 0.65


def make_core(**changes: float | str) -> DpgCore:
    return DpgCore(DpgCoreConfig(**changes), TileCoding.standard(WIDTHS), 4, LIMIT)


def state(k: float) -> np.ndarray:
    """Inputs k = 0, 1, 2, ... are 1 rad apart in the ankle angle: they share no tile."""
    return np.array([0.3 + k, -1.2, 1.0, -0.2, 0.0, 0.0, 0.0, 0.0, 25.0, 0.28])


def test_defaults_are_the_papers() -> None:
    cfg = DpgCoreConfig()
    assert (cfg.alpha, cfg.beta_v, cfg.beta_a, cfg.gamma, cfg.trace_decay, cfg.tilings) == (
        ALPHA, BETA_V, BETA_A, GAMMA, LAMBDA, 16,
    )  # fmt: skip


def test_everything_starts_at_zero() -> None:
    v, q, mu = make_core().values(state(0))
    assert v == 0.0 and not q.any() and not mu.any()


def test_three_updates_by_hand() -> None:
    core = make_core()
    s, s_next = state(0), state(1)
    a1, a2 = np.array([0.2, -0.1, 0.05, 0.0]), np.array([-0.3, 0.4, 0.0, 0.1])
    r1, r2 = -0.5, -0.2

    # Step 1, all weights 0: delta = r1; actor unchanged (q = 0); w += alpha r1 a1; v += beta_v r1.
    assert core.update(s, a1, r1, s_next, a2, terminal=False) == pytest.approx(r1, abs=1e-15)
    v, q, mu = core.values(s)
    assert v == pytest.approx(BETA_V * r1, rel=1e-12)  # mean of 16 weights, each moved by the full step
    np.testing.assert_allclose(q, ALPHA * r1 * a1, rtol=1e-12)
    assert not mu.any()
    assert core.values(s_next)[0] == 0.0

    # Step 2 in the same state, action a2: delta = r2 + gamma Q(s', a2) - Q(s, a2) with Q(s', .) = 0.
    delta2 = r2 - (BETA_V * r1 + float(ALPHA * r1 * a1 @ a2))
    assert core.update(s, a2, r2, s_next, a1, terminal=False) == pytest.approx(delta2, rel=1e-12)
    v, q, mu = core.values(s)
    np.testing.assert_allclose(mu, BETA_A * ALPHA * r1 * a1, rtol=1e-12)  # actor moved by beta_a q(s)
    np.testing.assert_allclose(q, ALPHA * r1 * a1 + ALPHA * delta2 * a2, rtol=1e-12)
    # Replacing trace: e(s) is 1 again (an accumulating trace would be 1 + gamma lambda).
    assert v == pytest.approx(BETA_V * r1 + BETA_V * delta2, rel=1e-12)


def test_outputs_are_the_mean_of_the_active_weights() -> None:
    core = make_core()
    s = state(0)
    core.update(s, np.zeros(4), 1.0, s, np.zeros(4), terminal=True)  # every tile of s: v = beta_v
    nearby = s.copy()
    nearby[0] += 0.1  # shares some of the 16 tiles of s
    shared = len(set(core.coding.keys(core.coding.coordinates(s)).tolist())
                 & set(core.coding.keys(core.coding.coordinates(nearby)).tolist()))  # fmt: skip
    assert 0 < shared < 16
    assert core.values(nearby)[0] == pytest.approx(BETA_V * shared / 16, rel=1e-12)


def test_the_bootstrap_bracket_uses_the_next_behaviour_action_and_is_dropped_at_failure() -> None:
    a, a_next = np.array([0.1, 0.0, 0.0, 0.0]), np.array([0.0, 0.5, 0.0, 0.0])
    for terminal in (False, True):
        core = make_core()
        s, s_next = state(0), state(1)
        core.update(s_next, a, -1.0, s_next, a, terminal=True)  # give s' a value and an advantage
        core.update(s_next, a_next, -1.0, s_next, a, terminal=True)
        core.clear_traces()
        v_next, q_next, mu_next = core.values(s_next)
        assert v_next != 0.0 and q_next.any() and mu_next.any()
        bracket = v_next + float(q_next @ (a_next - mu_next))
        expected = -0.3 + (0.0 if terminal else GAMMA * bracket)  # Q(s, a) = 0
        assert core.update(s, a, -0.3, s_next, a_next, terminal) == pytest.approx(expected, rel=1e-12)
        assert core.values(s)[0] == pytest.approx(BETA_V * expected, rel=1e-12)


def test_a_greedy_bootstrap_takes_v_of_the_next_state_whatever_the_next_action() -> None:
    a, a_next = np.array([0.1, 0.0, 0.0, 0.0]), np.array([0.0, 0.5, 0.0, 0.0])
    core = make_core(bootstrap="greedy")
    s, s_next = state(0), state(1)
    core.update(s_next, a, -1.0, s_next, a, terminal=True)
    core.update(s_next, a_next, -1.0, s_next, a, terminal=True)
    core.clear_traces()
    v_next, q_next, mu_next = core.values(s_next)
    assert q_next @ (a_next - mu_next) != 0.0  # the behaviour bracket would differ
    assert core.update(s, a, -0.3, s_next, a_next, terminal=False) == pytest.approx(-0.3 + GAMMA * v_next, rel=1e-12)


def test_traces_decay_by_gamma_lambda_and_credit_earlier_states() -> None:
    core = make_core()
    zero = np.zeros(4)
    core.update(state(0), zero, 1.0, state(1), zero, terminal=False)  # delta 1 at s0
    core.update(state(1), zero, 2.0, state(2), zero, terminal=False)  # delta 2 at s1 (V(s2) = 0)
    assert core.values(state(0))[0] == pytest.approx(BETA_V * (1.0 + 2.0 * GAMMA * LAMBDA), rel=1e-12)
    assert core.values(state(1))[0] == pytest.approx(BETA_V * 2.0, rel=1e-12)
    snap = core.snapshot()
    assert sorted(snap["trace_values"].tolist()) == pytest.approx([GAMMA * LAMBDA] * 16 + [1.0] * 16)


def test_faded_traces_are_dropped() -> None:
    core = make_core(trace_cutoff=1e-4)
    zero = np.zeros(4)
    for k in range(30):
        core.update(state(k), zero, 0.0, state(k + 1), zero, terminal=False)
    decay = GAMMA * LAMBDA
    live = sum(decay**age >= 1e-4 for age in range(30))
    assert live == 20
    assert core.active_traces == 16 * live
    values = np.sort(core.snapshot()["trace_values"])[::-1]
    np.testing.assert_allclose(values[::16], decay ** np.arange(live), rtol=1e-12)


def test_cleared_traces_no_longer_credit_the_past() -> None:
    core = make_core()
    zero = np.zeros(4)
    core.update(state(0), zero, 1.0, state(1), zero, terminal=False)
    core.clear_traces()
    assert core.active_traces == 0
    core.update(state(1), zero, 2.0, state(2), zero, terminal=False)
    assert core.values(state(0))[0] == pytest.approx(BETA_V, rel=1e-12)


def test_actor_output_is_clipped_to_the_voltage_limit() -> None:
    core = make_core(beta_a=100.0, alpha=1.0)
    s, a = state(0), np.full(4, 5.0)
    for _ in range(3):  # the actor's step is 100 * q(s), hundreds of volts
        core.update(s, a, 10.0, s, a, terminal=True)
    mu = core.policy(s)
    assert np.all(np.abs(mu) <= LIMIT)
    np.testing.assert_allclose(np.abs(mu), LIMIT, rtol=1e-12)
    actor_weights = core.snapshot()["weights"][:, 5:]
    assert np.abs(actor_weights).max() == LIMIT  # the weights themselves are clipped: no wind-up


def test_non_finite_values_are_errors() -> None:
    core = make_core()
    zero = np.zeros(4)
    with pytest.raises(RunError, match="TD error is not finite"):
        core.update(state(0), zero, float("nan"), state(1), zero, terminal=False)
    bad = state(0)
    bad[5] = np.inf
    with pytest.raises(ActionError, match="not finite"):
        core.policy(bad)


def test_snapshot_restore_is_exact_and_validated() -> None:
    core = make_core()
    rng = np.random.default_rng(1)
    for k in range(20):
        core.update(state(k % 5), rng.normal(size=4), -1.0, state((k + 1) % 5), rng.normal(size=4), False)
    twin = make_core()
    twin.restore(core.snapshot())
    for k in range(5):
        assert twin.values(state(k))[0] == core.values(state(k))[0]
    a, b = rng.normal(size=4), rng.normal(size=4)
    delta = core.update(state(2), a, -0.5, state(3), b, False)
    assert twin.update(state(2), a, -0.5, state(3), b, False) == delta
    for name, value in core.snapshot().items():
        assert np.array_equal(twin.snapshot()[name], value), name

    snap = core.snapshot()
    with pytest.raises(RunError, match="lacks"):
        twin.restore({k: v for k, v in snap.items() if k != "weights"})
    with pytest.raises(RunError, match="expected integer \\(n, 11\\) and \\(n, 9\\)"):
        twin.restore({**snap, "weights": snap["weights"][:, :5]})
    with pytest.raises(RunError, match="tile widths"):
        twin.restore({**snap, "tile_widths": snap["tile_widths"] * 2})
    with pytest.raises(RunError, match="trace_slots"):
        twin.restore({**snap, "trace_slots": snap["trace_slots"] + 1e6})
    with pytest.raises(RunError, match="distinct slots"):
        twin.restore({**snap, "trace_slots": np.ones_like(snap["trace_slots"])})
    with pytest.raises(RunError, match="integer"):
        twin.restore({**snap, "tile_coords": snap["tile_coords"] + 0.5})


def test_a_policy_read_is_not_reused_once_the_weights_have_changed() -> None:
    """act() at s' and the next update() share one read of s'; a plant at rest (s' = s) must not see stale weights."""
    core, fresh = make_core(), make_core()
    s = state(0)
    a = np.array([0.2, -0.1, 0.05, 0.0])
    for k in range(3):
        mu = core.policy(s)  # the read the next update reuses at s' = s
        delta = core.update(s, a, -0.5, s, mu, terminal=False)
        fresh.update(s, a, -0.5, s, fresh.values(s)[2], terminal=False)  # never reads through policy()
        np.testing.assert_array_equal(core.policy(s), fresh.values(s)[2])
        assert delta != 0.0 and core.policy(s).any() == bool(k)  # the actor moves from the second update on
