"""Benchmarks of mpmlctl; each module registers with ``mpmlctl.bench.benchmark``."""
