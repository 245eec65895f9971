"""The checkpoint benchmark: one figure per history length, and a large checkpoint read whole and as a record."""

from __future__ import annotations

from mpmlctl.bench import BenchContext
from mpmlctl.benchmarks.checkpoints import HISTORIES, bench_checkpoint


def test_it_times_a_checkpoint_for_each_history_length_and_the_two_reads() -> None:
    figures = bench_checkpoint(BenchContext(quick=True))
    saves = [f"checkpoint.save_ms.rows_{n}" for n in HISTORIES]
    assert [f.name for f in figures] == [*saves, "checkpoint.load_ms", "checkpoint.record_ms"]
    assert all(f.unit == "ms" and f.value > 0 and f.n >= 3 for f in figures)
