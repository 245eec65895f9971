"""NMPC benchmark: closed-loop step time, cold and warm build, and the speed-up over plain sqpmethod.

- ``nmpc.step_ms``: ``act`` (feedback + preparation) over >= 1000 closed-loop steps on the ideal plant.
- ``nmpc.part_us.*``: the same steps split into the compiled linearisation, the numpy condensing
  (with the expansion of the QP solution), the QP (working rows and DAQP) and the Python around them
  (medians per ``act``, from the controller's ``info`` timings, which start once the observations are
  checked; ``step_parts`` returns them for a breakdown).
- ``nmpc.batch10.step_ms_per_controller``: ten controllers in lock-step through ``act_batch`` (one
  mapped compiled call and one vectorised condensing per step, the QPs one by one), wall time per
  step divided by ten.
- ``nmpc.build_s.cold`` / ``.warm``: a fresh process building the controller with an empty / a filled
  compile cache (imports included, interpreter start-up excluded).
- ``nmpc.speedup_vs_plain_sqp``: the same problem (same integrator, objective, bounds) through CasADi's
  ``nlpsol("sqpmethod")`` with its default exact Hessian, one iteration per call (``max_iter`` 1),
  uncompiled, warm-started; median time per call divided by the NMPC's median step time. Context:
  ``nmpc.plain_sqp_lbfgs_ms`` (limited-memory Hessian, no second derivatives) and
  ``nmpc.plain_sqp_rk4_ms`` (exact Hessian, RK4 with 10 steps per interval).
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from mpmlctl.bench import BenchContext, Figure, benchmark
from mpmlctl.leo import params
from mpmlctl.registry import load_plugin

_BUILD = """
import time
start = time.perf_counter()
from mpmlctl.registry import load_plugin
cls = load_plugin("controllers", "nmpc")
cls(cls.Config())
print(time.perf_counter() - start)
"""


def _build_seconds(cache: str) -> float:
    env = {**os.environ, "MPMLCTL_CACHE_DIR": cache}
    out = subprocess.run([sys.executable, "-c", _BUILD], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


PARTS = ("compiled", "condense", "qp")
"""The ``info`` timings (``<part>_ms``) of one NMPC act; the rest of ``step_ms`` is Python."""


def step_parts(infos: list[dict[str, float]]) -> dict[str, float]:
    """Median microseconds per act in each part, and ``python`` (the rest), from the acts' ``info``."""
    medians = {part: 1e3 * float(np.median([i[f"{part}_ms"] for i in infos])) for part in PARTS}
    rest = [i["step_ms"] - sum(i[f"{part}_ms"] for part in PARTS) for i in infos]
    return {**medians, "python": 1e3 * float(np.median(rest))}


def _closed_loop(ctx: BenchContext) -> tuple[list[float], list[tuple[np.ndarray, float]], list[dict[str, float]]]:
    """Seconds per ``act`` over alternating episodes from both start poses; the visited (x, h_ref); infos."""
    nmpc: Any = load_plugin("controllers", "nmpc")
    plant_cls: Any = load_plugin("plants", "ideal")
    controller = nmpc(nmpc.Config())
    plant = plant_cls(plant_cls.Config())
    from mpmlctl.task import TaskConfig, next_setpoint

    task = TaskConfig()
    episodes = 1 if ctx.quick else 3
    samples: list[float] = []
    visited: list[tuple[np.ndarray, float]] = []
    infos: list[dict[str, float]] = []
    for episode in range(episodes):
        pose = episode % 2
        obs = plant.reset(params.START_POSES[pose])
        h_ref = params.START_SETPOINTS[pose]
        controller.reset(obs, h_ref)
        for _ in range(500):
            start = time.perf_counter()
            u = controller.act(obs, h_ref)
            samples.append(time.perf_counter() - start)
            visited.append((obs.x, h_ref))
            infos.append(dict(controller.info))
            obs = plant.step(u)
            h_ref = next_setpoint(obs.q, obs.qdot, h_ref, task)
    return samples, visited, infos


def _lock_step(ctx: BenchContext, runs: int = 10) -> list[float]:
    """Seconds per controller of one ``act_batch`` step of ``runs`` closed loops (alternating poses)."""
    nmpc: Any = load_plugin("controllers", "nmpc")
    plant_cls: Any = load_plugin("plants", "ideal")
    from mpmlctl.task import TaskConfig, next_setpoint

    task = TaskConfig()
    controllers = [nmpc(nmpc.Config()) for _ in range(runs)]
    plants = [plant_cls(plant_cls.Config()) for _ in range(runs)]
    obs = [p.reset(params.START_POSES[i % 2]) for i, p in enumerate(plants)]
    h_ref = [params.START_SETPOINTS[i % 2] for i in range(runs)]
    for c, o, h in zip(controllers, obs, h_ref, strict=True):
        c.reset(o, h)
    samples = []
    for _ in range(50 if ctx.quick else 300):
        start = time.perf_counter()
        u = nmpc.act_batch(controllers, obs, h_ref)
        samples.append((time.perf_counter() - start) / runs)
        obs = [p.step(ui) for p, ui in zip(plants, u, strict=True)]
        h_ref = [next_setpoint(o.q, o.qdot, h, task) for o, h in zip(obs, h_ref, strict=True)]
    return samples


def _plain_sqp_seconds(
    visited: list[tuple[np.ndarray, float]],
    calls: int,
    hessian: str = "exact",
    config: dict[str, Any] | None = None,
) -> list[float]:
    """One sqpmethod iteration per call on the same multiple-shooting NLP, uncompiled."""
    nmpc: Any = load_plugin("controllers", "nmpc")
    # The reference NLP is built by the plugin itself (module found through its entry point).
    baseline = importlib.import_module(f"{nmpc.__module__}.baseline")
    solver = baseline.plain_sqp(nmpc.Config(**(config or {})), visited[0][0], hessian=hessian)
    samples = []
    for x, h_ref in visited[:calls]:
        start = time.perf_counter()
        solver.step(x, h_ref)
        samples.append(time.perf_counter() - start)
    return samples


@benchmark("nmpc")
def bench_nmpc(ctx: BenchContext) -> list[Figure]:
    with tempfile.TemporaryDirectory() as cache:
        cold = _build_seconds(cache)
        warm = [_build_seconds(cache) for _ in range(1 if ctx.quick else 3)]
    steps, visited, infos = _closed_loop(ctx)
    parts = step_parts(infos)
    batch = _lock_step(ctx)
    calls = 5 if ctx.quick else 15
    plain = _plain_sqp_seconds(visited, calls)
    plain_lbfgs = _plain_sqp_seconds(visited, calls, hessian="limited-memory")
    plain_rk4 = _plain_sqp_seconds(visited, calls, config={"integrator": "rk4", "integrator_steps": 10})
    speedup = float(np.median(plain) / np.median(steps))
    return [
        *Figure.ms("nmpc.step_ms", steps),
        *[Figure(f"nmpc.part_us.{name}", us, "us", (us,)) for name, us in parts.items()],
        *Figure.ms("nmpc.batch10.step_ms_per_controller", batch),
        Figure("nmpc.build_s.cold", cold, "s", (cold,)),
        Figure.seconds("nmpc.build_s.warm", warm),
        *Figure.ms("nmpc.plain_sqp_ms", plain),
        *Figure.ms("nmpc.plain_sqp_lbfgs_ms", plain_lbfgs),
        *Figure.ms("nmpc.plain_sqp_rk4_ms", plain_rk4),
        Figure("nmpc.speedup_vs_plain_sqp", speedup, "x", (speedup,)),
    ]
