"""The checkpoint benchmark: one figure per history length, measured on real run folders."""

from __future__ import annotations

from mpmlctl.bench import BenchContext
from mpmlctl.benchmarks.checkpoints import HISTORIES, bench_checkpoint


def test_it_times_a_checkpoint_for_each_history_length() -> None:
    figures = bench_checkpoint(BenchContext(quick=True))
    assert [f.name for f in figures] == [f"checkpoint.save_ms.rows_{n}" for n in HISTORIES]
    assert all(f.unit == "ms" and f.value > 0 and f.n >= 3 for f in figures)
