"""Plant throughput: control steps per second of the ideal (compiled RK4) and the PyBullet plant."""

from __future__ import annotations

from typing import Any

import numpy as np

from mpmlctl.bench import BenchContext, Figure, benchmark
from mpmlctl.leo import dynamics, params
from mpmlctl.registry import load_plugin


def _voltages(steps: int) -> np.ndarray:
    """Gravity-holding voltages at the standing pose plus +-2 V noise: motion like a squat, no runaway."""
    fall = dynamics.accelerations(params.STANDING, np.zeros(4), np.zeros(4))
    hold = -(dynamics.mass_matrix(params.STANDING) @ fall) / params.TORQUE_PER_VOLT
    rng = np.random.default_rng(0)
    return np.asarray(hold + rng.uniform(-2.0, 2.0, size=(steps, 4)))


def _plant_rate(ctx: BenchContext, plugin: str, friction: str, name: str, steps: int, repeats: int) -> Figure:
    cls: Any = load_plugin("plants", plugin)
    plant = cls(cls.Config.model_validate({"friction": friction}))
    voltages = _voltages(steps)

    def episode_chunk() -> None:
        plant.reset(params.STANDING)
        for u in voltages:
            plant.step(u)

    try:
        samples = ctx.repeat(episode_chunk, repeats=ctx.repeats(repeats))
    finally:
        plant.close()
    return Figure.rate(name, samples, per_call=steps)


@benchmark("plant.ideal")
def bench_ideal(ctx: BenchContext) -> list[Figure]:
    return [
        _plant_rate(ctx, "ideal", "none", "plant.ideal.steps_per_s", 500, 30),
        _plant_rate(ctx, "ideal", "coulomb", "plant.ideal.coulomb.steps_per_s", 500, 30),
        _plant_rate(ctx, "ideal", "thermal", "plant.ideal.thermal.steps_per_s", 500, 30),
    ]


@benchmark("plant.pybullet")
def bench_pybullet(ctx: BenchContext) -> list[Figure]:
    return [
        _plant_rate(ctx, "pybullet", "coulomb", "plant.pybullet.steps_per_s", 200, 20),
        _plant_rate(ctx, "pybullet", "none", "plant.pybullet.none.steps_per_s", 200, 20),
        _plant_rate(ctx, "pybullet", "thermal", "plant.pybullet.thermal.steps_per_s", 200, 20),
    ]


@benchmark("model.one_step")
def bench_one_step(ctx: BenchContext) -> list[Figure]:
    """The MPML prediction q_ideal(t+1): one compiled call of 25 RK4 substeps."""
    step = dynamics.one_step(None)
    x = np.concatenate([params.STANDING, np.zeros(4)])
    voltages = _voltages(1000)

    def calls() -> None:
        for u in voltages:
            step(x, u)

    samples = ctx.repeat(calls, repeats=ctx.repeats(30))
    return [Figure.rate("model.one_step.calls_per_s", samples, per_call=1000, unit="calls/s")]
