"""The learners' arithmetic is pinned bit for bit: golden digests of actions and snapshots.

The digests were recorded from the implementation before its per-step cost was cut (issue 11):
a faster act()/update() must give the same actions, weights, traces (values and order) and
collision count for the same inputs, because runs, checkpoints and the paper's figures depend on
them. A change in any bit of any step changes a digest. The streams below cover what a training
run does (exploration, revisited and new tiles, setpoint switches, a failure, resets, greedy acts,
live traces at the snapshot), plus a 12-bit key space (collisions and probe sequences) and learning
rates large enough to clip actor weights at the action limit.

The float arithmetic is numpy's on x86-64 (IEEE double, no fast-math), and its last bits depend on
the CPU numpy runs on: each stream has one digest per platform it was recorded on, an Intel CPU with
AVX-512 (2026-12-15) and an AMD EPYC with AVX2 only (2026-12-17; numpy 2.4.6 on both). A stream must
equal one of them; any change of the arithmetic changes every digest. A new platform that rounds
differently fails here, and its digests are then added, after the results have been checked on it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping

import numpy as np
import pytest
from mpmlctl_plugins.learners.base import TileDpgLearner
from mpmlctl_plugins.learners.cal import CalLearner
from mpmlctl_plugins.learners.dpg import DpgLearner
from mpmlctl_plugins.learners.dpg_core import DpgCore, DpgCoreConfig
from mpmlctl_plugins.learners.mpml import MpmlLearner
from mpmlctl_plugins.learners.tiles import TileCoding

from mpmlctl.contracts import Observation, Transition
from mpmlctl.leo import params

ZERO = np.zeros(4)
WIDTHS = [0.28] * 4 + [10.0] * 4 + [10.0, 0.01]


def digest(actions: Iterable[np.ndarray], arrays: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for a in actions:
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    for name, value in arrays.items():
        h.update(f"{name}:{value.dtype.str}:{value.shape}".encode())
        h.update(np.ascontiguousarray(value).tobytes())
    return h.hexdigest()[:16]


def path(rng: np.random.Generator, steps: int) -> list[Observation]:
    """A squat-like path with noise: revisits tiles and keeps touching new ones."""
    k = np.arange(steps)[:, None]
    phase = 0.04 * k + np.arange(4)
    q = params.STANDING + 0.35 * np.sin(phase) + 0.03 * rng.standard_normal((steps, 4))
    qdot = 3.0 * np.cos(phase) + 0.5 * rng.standard_normal((steps, 4))
    temperature = 25.0 + 8.0 * rng.random(steps)
    return [Observation(q=q[i], qdot=qdot[i], temperature=float(temperature[i]), time=0.03 * i) for i in range(steps)]


def run(learner: TileDpgLearner, seed: int) -> tuple[list[np.ndarray], dict[str, np.ndarray]]:
    """300 steps in three episodes (switches every 40 steps, a failure at step 110); snapshot mid-episode."""
    rng = np.random.default_rng(seed)
    observations = path(np.random.default_rng(seed + 1), 301)
    actions: list[np.ndarray] = []
    h_ref = params.H_LOW
    learner.reset()
    action = learner.act(observations[0], h_ref, ZERO, rng)
    for k in range(300):
        if k in (111, 200):  # a new episode after the failure, and one after a time-out
            learner.reset()
            h_ref = params.H_HIGH if k == 111 else params.H_LOW
            action = learner.act(observations[k], h_ref, ZERO, rng)
        obs, nxt = observations[k], observations[k + 1]
        next_h_ref = (params.H_HIGH if h_ref == params.H_LOW else params.H_LOW) if k % 40 == 39 else h_ref
        failed = k == 110
        next_action = ZERO if failed else learner.act(nxt, next_h_ref, ZERO, rng)
        cost = float(np.sum((action - 0.3) ** 2)) + 0.5 * abs(obs.q[0])
        mismatch = 0.02 * float(np.linalg.norm(action - np.array([0.4, -0.2, 0.1, 0.0]))) + 1e-3 * k
        learner.update(Transition(obs, h_ref, action, ZERO, nxt, next_h_ref, next_action, cost, mismatch, failed))
        if k % 25 == 0:
            actions.append(learner.act(observations[(7 * k) % 301], h_ref, ZERO, None))  # greedy: no noise drawn
        actions.append(next_action)
        action, h_ref = next_action, next_h_ref
    assert learner.core.active_traces > 0
    return actions, {**learner.snapshot(), **{f"policy.{k}": v for k, v in learner.policy_arrays().items()}}


CASES = {
    "mpml": (MpmlLearner, {"ou_sigma": 0.05}, ("0cc4ce8541293d34", "5fe79ba2bec8826b")),
    "mpml-fast-thermal": (
        MpmlLearner,
        {"ou_sigma": 0.05, "alpha": 0.5, "beta_a": 0.5, "use_temperature": True},
        ("483ccd9b68ad6cfb", "e280ada831a201b9"),
    ),
    "cal": (CalLearner, {"ou_sigma": 0.05}, ("9b0567666efa4b2d", "b5f03e5e6a176fb4")),
    "cal-g099-continuing": (
        CalLearner,
        {"ou_sigma": 0.02, "gamma": 0.99, "switch_ends_episode": False},
        ("5745be9e567b0255",),  # the same on both platforms
    ),
    "dpg": (DpgLearner, {"ou_sigma": 0.1, "failure_reward": -100.0}, ("c740d699b0f4bcf7", "d35dde548def9dcf")),
}


@pytest.mark.parametrize("case", CASES)
def test_learner_stream_is_bit_identical_to_the_recorded_one(case: str) -> None:
    cls, settings, expected = CASES[case]
    actions, arrays = run(cls(cls.Config(**settings)), seed=len(case))
    assert digest(actions, arrays) in expected


def test_core_with_collisions_and_clipped_actor_is_bit_identical_to_the_recorded_one() -> None:
    coding = TileCoding.standard(WIDTHS, key_bits=12)  # 4096 keys for thousands of tiles: many probe sequences
    core = DpgCore(DpgCoreConfig(alpha=2.0, beta_a=40.0, beta_v=0.5), coding, 4, 1.5)
    rng = np.random.default_rng(3)
    base = np.array([0.3, -1.2, 1.0, -0.2, 0.0, 0.0, 0.0, 0.0, 25.0, 0.28])
    scale = np.array([0.6] * 4 + [8.0] * 4 + [0.0, 0.0])
    x = base + scale * rng.uniform(-1, 1, 10)
    outputs = []
    for k in range(200):
        x_next = base + scale * rng.uniform(-1, 1, 10) if k % 3 else x + 0.01 * scale
        a, a_next = rng.uniform(-2, 2, 4), rng.uniform(-2, 2, 4)
        outputs.append(np.array([core.update(x, a, float(rng.normal()), x_next, a_next, terminal=k % 17 == 16)]))
        outputs.append(core.policy(x_next))
        if k % 50 == 49:
            core.clear_traces()
        x = x_next
    snapshot = core.snapshot()
    assert core.memory.collisions > 0 and np.abs(snapshot["weights"][:, 5:]).max() == 1.5
    assert digest(outputs, snapshot) in ("08c87f083f67f93e", "861b8c05ae0d2b5b")


def test_long_clipped_actor_is_bit_identical_to_the_recorded_one() -> None:
    # 2,500 updates that keep the actor at its limit: the clip runs and the largest actor weight is
    # measured again every 1,000 updates; recorded from the implementation before issue 11.
    core = DpgCore(DpgCoreConfig(beta_a=2.0, alpha=0.5), TileCoding.standard(WIDTHS), 4, 0.3)
    rng = np.random.default_rng(11)
    base = np.array([0.3, -1.2, 1.0, -0.2, 0.0, 0.0, 0.0, 0.0, 25.0, 0.28])
    swing = np.array([0.15, 0.1, 0.1, 0.1, 2.0, 2.0, 2.0, 2.0, 0.0, 0.0])
    errors = []
    x = base.copy()
    for k in range(2500):
        x_next = base + swing * np.sin(0.05 * k + np.arange(10))
        a, a_next = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 4)
        errors.append(np.array([core.update(x, a, float(rng.normal()), x_next, a_next, terminal=False)]))
        x = x_next
    snapshot = core.snapshot()
    assert (np.abs(snapshot["weights"][:, 5:]) == 0.3).sum() > 100
    assert digest(errors, snapshot) in ("b07666a68f37b826", "0feab7bf105d8f1c")
