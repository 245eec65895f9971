"""Benchmarks of the whole tool: training throughput and memory, evaluation, sweep scaling."""

from __future__ import annotations

import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mpmlctl.bench import BenchContext, Figure, benchmark
from mpmlctl.lockstep import run_alone
from mpmlctl.profiles import load_profile
from mpmlctl.runs import RunFolder
from mpmlctl.training import Trainer, build_loop

PROFILE = "sim-mpml"


def _mpmlctl(*args: str) -> float:
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "mpmlctl", *args], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    return time.perf_counter() - start


@benchmark("train")
def bench_train(ctx: BenchContext) -> list[Figure]:
    """sim-mpml end to end: NMPC, PyBullet with friction, ideal prediction, learner update, logging."""
    profile = load_profile(PROFILE)
    loop = build_loop(profile)
    with tempfile.TemporaryDirectory() as tmp:
        run = RunFolder.create(Path(tmp) / "run", profile.to_toml(), {"profile": PROFILE, "seed": 0})
        trainer = Trainer(profile, loop, run, seed=0, total_steps=10**9)
        samples = []
        for _ in range(ctx.repeats(20)):
            start = time.perf_counter()
            steps = run_alone(trainer.learning_episode()).steps
            trainer.save(trainer.checkpoint())
            samples.append((time.perf_counter() - start) / steps)
    loop.plant.close()
    figures = [Figure.rate(f"train.{PROFILE}.steps_per_s", samples, per_call=1.0)]

    steps = 3000 if ctx.quick else 30000
    with tempfile.TemporaryDirectory() as tmp:
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        _mpmlctl("train", "--profile", PROFILE, "--steps", str(steps), "--out", tmp)
        peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    peak = max(peak_kb, before) / 1024.0
    figures.append(Figure("train.peak_rss_mb", peak, f"MB ({steps} steps)", (peak,)))
    return figures


@benchmark("eval")
def bench_eval(ctx: BenchContext) -> list[Figure]:
    """``mpmlctl eval`` of 10 short sim-mpml runs (2 greedy test episodes each)."""
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(10):
            _mpmlctl(
                "train",
                "--profile",
                PROFILE,
                "--steps",
                "500",
                "--seed",
                str(seed),
                "--out",
                tmp,
                "--set",
                "training.test_every_episodes=1",
            )
        samples = [_mpmlctl("eval", tmp, "--json") for _ in range(1 if ctx.quick else 3)]
    return [Figure.seconds("eval.10runs_s", samples)]


@benchmark("sweep")
def bench_sweep(ctx: BenchContext) -> list[Figure]:
    """Cell throughput of 2 local jobs against 1 (the cells alone, not the summary), and Ray's overhead."""
    from mpmlctl.sweep import Sweep, run_local

    base = load_profile(PROFILE)
    steps, cells = (300, 4) if ctx.quick else (3000, 4)

    def timed(jobs: int, executor: str, folder: str) -> float:
        sweep = Sweep(Path(folder), base, {"learner.ou_sigma": ["0.005", "0.02"]}, seeds=cells // 2, steps=steps)
        sweep.prepare()
        start = time.perf_counter()
        if executor == "ray":
            from mpmlctl.sweep_ray import run_ray

            run_ray(sweep, None, jobs, retries=0)
        else:
            run_local(sweep, jobs, retries=0)
        return time.perf_counter() - start

    with tempfile.TemporaryDirectory() as tmp:
        one = timed(1, "local", f"{tmp}/one")
        two = timed(2, "local", f"{tmp}/two")
        figures = [
            Figure("sweep.speedup_2jobs", one / two, "x", (one / two,)),
            Figure("sweep.local_2jobs_s_per_cell", two / cells, f"s ({steps} steps)", (two / cells,)),
        ]
        try:
            import ray  # noqa: F401
        except ImportError:
            return figures
        on_ray = timed(2, "ray", f"{tmp}/ray")
    overhead = (on_ray - two) / cells
    figures.append(Figure("sweep.ray_overhead_s_per_cell", overhead, "s (2 workers, local cluster)", (overhead,)))
    return figures
