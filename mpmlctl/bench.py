"""The frame of ``mpmlctl bench``: benchmarks register here and report named figures.

A benchmark is a function ``(BenchContext) -> list[Figure]``. Figures are medians over repetitions
(with percentiles kept), measured on wall-clock time in this process.
"""

from __future__ import annotations

import importlib
import pkgutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

Benchmark = Callable[["BenchContext"], list["Figure"]]
_REGISTRY: dict[str, Benchmark] = {}


def benchmark(group: str) -> Callable[[Benchmark], Benchmark]:
    """Register a benchmark under ``group`` (``--only`` selects by substring of the group)."""

    def register(fn: Benchmark) -> Benchmark:
        _REGISTRY[group] = fn
        return fn

    return register


@dataclass(frozen=True)
class Figure:
    """One reported number: a median over ``samples`` (the per-repetition values), or a single reading
    or a percentile (no samples) taken over ``count`` measurements."""

    name: str
    value: float
    unit: str
    samples: tuple[float, ...] = field(default=())
    count: int = 1

    @property
    def n(self) -> int:
        """How many measurements the value comes from."""
        return len(self.samples) or self.count

    @property
    def p10(self) -> float | None:
        """10th percentile of the samples; None when the value has no spread to show (fewer than 2 samples)."""
        return float(np.percentile(self.samples, 10)) if len(self.samples) > 1 else None

    @property
    def p90(self) -> float | None:
        return float(np.percentile(self.samples, 90)) if len(self.samples) > 1 else None

    @classmethod
    def rate(cls, name: str, seconds: list[float], per_call: float, unit: str = "steps/s") -> Figure:
        """Throughput: ``per_call`` items per call, from per-call wall times."""
        rates = tuple(per_call / s for s in seconds)
        return cls(name, float(np.median(rates)), unit, rates)

    @classmethod
    def ms(cls, prefix: str, seconds: list[float]) -> list[Figure]:
        """Latency figures ``<prefix>.median`` and ``<prefix>.p99`` in milliseconds."""
        values = tuple(1e3 * s for s in seconds)
        return [
            cls(f"{prefix}.median", float(np.median(values)), "ms", values),
            cls(f"{prefix}.p99", float(np.percentile(values, 99)), "ms", count=len(values)),
        ]

    @classmethod
    def seconds(cls, name: str, seconds: list[float]) -> Figure:
        return cls(name, float(np.median(seconds)), "s", tuple(seconds))


@dataclass
class BenchContext:
    """Options shared by all benchmarks. ``quick`` shrinks repetitions for a smoke run."""

    quick: bool = False

    def repeats(self, n: int) -> int:
        return max(3, n // 10) if self.quick else n

    @staticmethod
    def repeat(fn: Callable[[], object], repeats: int, warmup: int = 1) -> list[float]:
        """Wall-clock seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed calls."""
        for _ in range(warmup):
            fn()
        samples = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - start)
        return samples


def discover() -> dict[str, Benchmark]:
    """Import every module of ``mpmlctl.benchmarks`` so that their benchmarks register."""
    from mpmlctl import benchmarks

    for module in pkgutil.iter_modules(benchmarks.__path__):
        importlib.import_module(f"{benchmarks.__name__}.{module.name}")
    return dict(sorted(_REGISTRY.items()))


def run(only: str | None, ctx: BenchContext, on_start: Callable[[str], None] | None = None) -> list[Figure]:
    """Run the benchmarks whose group contains ``only`` (all when None)."""
    figures: list[Figure] = []
    for group, fn in discover().items():
        if only is not None and only not in group:
            continue
        if on_start is not None:
            on_start(group)
        figures.extend(fn(ctx))
    return figures
