"""Benchmarks of the whole tool: training throughput and memory, evaluation, sweep scaling."""

from __future__ import annotations

import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mpmlctl.bench import BenchContext, Figure, benchmark
from mpmlctl.lockstep import drive, run_alone
from mpmlctl.profiles import Profile, load_profile
from mpmlctl.runs import RunFolder
from mpmlctl.training import Trainer, build_loop

PROFILE = "sim-mpml"
BATCH = 10
"""Runs in the batch figures."""


def _mpmlctl(*args: str) -> float:
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "mpmlctl", *args], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    return time.perf_counter() - start


def _trainer(profile: Profile, folder: Path, seed: int, total_steps: int) -> Trainer:
    run = RunFolder.create(folder / f"s{seed}", profile.to_toml(), {"profile": profile.name, "seed": seed})
    return Trainer(profile, build_loop(profile), run, seed=seed, total_steps=total_steps)


def _single_rate(ctx: BenchContext, name: str) -> Figure:
    """Steps/s of one run, per learning episode including its checkpoint write (median over episodes)."""
    profile = load_profile(name)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = _trainer(profile, Path(tmp), 0, 10**9)
        samples = []
        try:
            for _ in range(ctx.repeats(20)):
                start = time.perf_counter()
                steps = run_alone(trainer.learning_episode()).steps
                trainer.save(trainer.checkpoint())
                samples.append((time.perf_counter() - start) / steps)
        finally:
            trainer.loop.plant.close()
    return Figure.rate(f"train.{name}.steps_per_s", samples, per_call=1.0)


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _batch_rate(ctx: BenchContext, name: str, runs: int = BATCH) -> Figure:
    """Learning steps per CPU-second of ``runs`` seeds stepped in lock step: as ``_single_rate``, a round
    of learning episodes and a checkpoint write per run (median over rounds).

    Dividing by the process's CPU time, not the wall time, gives the rate per core whatever the number of
    cores the process used (BLAS threads included).
    """
    profile = load_profile(name)
    samples = []
    with tempfile.TemporaryDirectory() as tmp:
        trainers = [_trainer(profile, Path(tmp), seed, 10**9) for seed in range(runs)]
        try:
            for _ in range(ctx.repeats(10)):
                start = _cpu_seconds()
                results = drive([trainer.learning_episode() for trainer in trainers])
                for trainer in trainers:
                    trainer.save(trainer.checkpoint())
                steps = 0
                for result in results:
                    if isinstance(result, Exception):
                        raise RuntimeError(f"bench: a run of the {name} batch failed: {result}")
                    steps += result.steps
                samples.append((_cpu_seconds() - start) / steps)
        finally:
            for trainer in trainers:
                trainer.loop.plant.close()
    return Figure.rate(f"train.batch.{name}.steps_per_s_per_core", samples, per_call=1.0, unit="steps/s/core")


_PEAK_RSS = """
import os, sys
quiet = [(os.POSIX_SPAWN_OPEN, fd, os.devnull, os.O_WRONLY, 0) for fd in (1, 2)]
pid = os.posix_spawn(sys.executable, [sys.executable, *sys.argv[1:]], os.environ, file_actions=quiet)
_, status, usage = os.wait4(pid, 0)
print(os.waitstatus_to_exitcode(status), usage.ru_maxrss)
"""


def peak_rss_mb(argv: list[str]) -> float:
    """Peak resident memory of ``python ARGV``, MB; raises if it fails.

    Measured from a small intermediate process: a child's high-water mark starts at the resident size
    of the process that started it (Linux records the old memory's peak at exec, and posix_spawn's
    vfork shares the parent's memory until then), which for this benchmark process is several
    hundred MB.
    """
    out = subprocess.run([sys.executable, "-c", _PEAK_RSS, *argv], capture_output=True, text=True, check=True)
    code, peak_kb = (int(v) for v in out.stdout.split())
    if code != 0:
        raise RuntimeError(f"bench: 'python {' '.join(argv)}' exited with {code}")
    return peak_kb / 1024.0


def _peak_rss_mb(*args: str) -> float:
    """Peak resident memory of one ``mpmlctl`` process, MB."""
    with tempfile.TemporaryDirectory() as tmp:
        return peak_rss_mb(["-m", "mpmlctl", *args, "--out", tmp])


@benchmark("train")
def bench_train(ctx: BenchContext) -> list[Figure]:
    """End to end: NMPC, plant, ideal prediction, learner act and update, logging and checkpoints."""
    figures = [_single_rate(ctx, name) for name in (PROFILE, "coulomb-mpml")]
    figures += [_batch_rate(ctx, name) for name in (PROFILE, "coulomb-mpml")]
    steps = 3000 if ctx.quick else 30000
    peak = _peak_rss_mb("train", "--profile", PROFILE, "--steps", str(steps))
    figures.append(Figure("train.peak_rss_mb", peak, f"MB ({steps} steps)", (peak,)))
    batch_steps = 300 if ctx.quick else 3000
    peak = _peak_rss_mb("train", "--profile", "coulomb-mpml", "--seeds", f"0-{BATCH - 1}", "--steps", str(batch_steps))
    figures.append(Figure("train.batch.peak_rss_mb", peak, f"MB ({BATCH} runs x {batch_steps} steps)", (peak,)))
    return figures


@benchmark("eval")
def bench_eval(ctx: BenchContext) -> list[Figure]:
    """``mpmlctl eval`` of 10 short sim-mpml runs: from their records, and re-running their 2 greedy episodes."""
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
        repeats = 1 if ctx.quick else 3
        recorded = [_mpmlctl("eval", tmp, "--json") for _ in range(repeats)]
        rerun = [_mpmlctl("eval", tmp, "--rerun", "--json") for _ in range(repeats)]
    return [Figure.seconds("eval.10runs_s", recorded), Figure.seconds("eval.10runs_rerun_s", rerun)]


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
