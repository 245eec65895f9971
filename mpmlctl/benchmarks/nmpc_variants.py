"""The NMPC variants beyond the paper: compute per control step on the paper's realistic model.

- ``nmpc_variants.<profile>.step_us``: the controller's work per control step, in closed loop on the
  profile's plant: ``act``, plus ``update`` for a controller that learns (learning episodes). Medians
  over alternating episodes from both start poses, all profiles in one process.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from mpmlctl.bench import BenchContext, Figure, benchmark
from mpmlctl.contracts import FloatArray, Observation, Transition
from mpmlctl.profiles import load_profile
from mpmlctl.training import build_loop

PROFILES = ("coulomb-nmpc", "coulomb-oracle", "coulomb-offset-free", "coulomb-model-rls")


class _Timed:
    """A controller whose ``act`` and ``update`` are timed (s); everything else is the controller's."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.act_s: list[float] = []
        self.update_s: list[float] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def act(self, obs: Observation, h_ref: float) -> FloatArray:
        start = time.perf_counter()
        u: FloatArray = self.inner.act(obs, h_ref)
        self.act_s.append(time.perf_counter() - start)
        return u

    def update(self, transition: Transition) -> None:
        start = time.perf_counter()
        self.inner.update(transition)
        self.update_s.append(time.perf_counter() - start)


def _step_seconds(profile_name: str, episodes: int) -> list[float]:
    loop = build_loop(load_profile(profile_name))
    timed = _Timed(loop.controller)
    loop.controller = timed  # type: ignore[assignment]
    learns = bool(getattr(timed.inner, "learns", False))
    rng = np.random.default_rng(0)
    try:
        for episode in range(episodes):
            loop.episode(episode % 2, rng=rng if learns else None, learn=learns)
    finally:
        loop.plant.close()
    update = float(np.median(timed.update_s)) if timed.update_s else 0.0
    return [s + update for s in timed.act_s]


@benchmark("nmpc-variants")
def bench_nmpc_variants(ctx: BenchContext) -> list[Figure]:
    episodes = 2 if ctx.quick else 6
    figures = []
    for name in PROFILES:
        us = [1e6 * s for s in _step_seconds(name, episodes)]
        figures.append(Figure(f"nmpc_variants.{name}.step_us", float(np.median(us)), "us", tuple(us)))
    return figures
