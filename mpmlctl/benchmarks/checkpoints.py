"""Checkpoint writes against the length of a run's history.

A checkpoint appends the rows since the one before to the run's CSVs, so its cost should not grow with
the rows already there. ``checkpoint.save_ms.rows_<n>`` times one checkpoint (30 new learning episodes,
a test pair and a learner state of MPML's size) of a run that already holds ``n`` learning-episode rows:
10^3 is a CAL or MPML run of 5 x10^5 steps, 4 x10^5 DPG's 10^7 steps.

``checkpoint.load_ms`` reads and verifies a whole checkpoint with a large learner state, and
``checkpoint.record_ms`` the same checkpoint's record alone (its tables, as ``mpmlctl eval`` shows a run).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from mpmlctl.bench import BenchContext, Figure, benchmark
from mpmlctl.profiles import load_profile
from mpmlctl.runs import Checkpoint, RunFolder, load_checkpoint
from mpmlctl.training import EPISODE_COLUMNS, METRIC_COLUMNS

HISTORIES = (1_000, 400_000)
NEW_EPISODES = 30
LEARNED_TILES = 240_000
"""Seed 0 of CAL at σ = 0.25 held 236,528 tiles after 3 x10^5 steps (its state.npz: 35 MB)."""


def _row(columns: list[str]) -> dict[str, Any]:
    return {name: 1.0 if name in ("cost", "L_u", "rmse") else 1 for name in columns}


def _new_run(folder: Path) -> RunFolder:
    profile = load_profile("coulomb-dpg")
    return RunFolder.create(folder, profile.to_toml(), {"profile": profile.name, "seed": 0})


def _save_ms(ctx: BenchContext, folder: Path, history: int) -> list[float]:
    run = _new_run(folder)
    episode_row, metric_row = _row(EPISODE_COLUMNS), _row(METRIC_COLUMNS)
    episodes = [episode_row] * history  # one shared row: the table's text, not its Python objects, is timed
    metrics = [metric_row] * (history // 15)
    arrays = {"learner.tile_coords": np.zeros((512, 11)), "learner.weights": np.ones((512, 9))}

    def save() -> None:
        episodes.extend([episode_row] * NEW_EPISODES)
        metrics.extend([metric_row] * 2)
        steps = 25 * len(episodes)
        ckpt = Checkpoint(steps, len(episodes), {"seed": 0}, arrays, metrics, episodes)
        run.save_checkpoint(ckpt, METRIC_COLUMNS, EPISODE_COLUMNS)

    try:
        return ctx.repeat(save, ctx.repeats(30))
    finally:
        run.unlock()


def _read_ms(ctx: BenchContext, folder: Path) -> tuple[list[float], list[float]]:
    """Seconds to load a checkpoint of ``LEARNED_TILES`` tiles whole, and to read its record alone."""
    run = _new_run(folder)
    rng = np.random.default_rng(0)  # random weights: an npz of zeros would be no measure of the reading
    arrays = {
        "learner.tile_coords": rng.integers(-50, 50, (LEARNED_TILES, 11)).astype(np.float64),
        "learner.weights": rng.standard_normal((LEARNED_TILES, 9)),
    }
    metrics, episodes = [_row(METRIC_COLUMNS)] * 40, [_row(EPISODE_COLUMNS)] * 600
    try:
        run.save_checkpoint(Checkpoint(300_000, 600, {"seed": 0}, arrays, metrics, episodes), METRIC_COLUMNS,
                            EPISODE_COLUMNS)  # fmt: skip
    finally:
        run.unlock()
    (saved,) = run.checkpoint_folders()
    whole = ctx.repeat(lambda: load_checkpoint(saved), ctx.repeats(30))
    record = ctx.repeat(lambda: load_checkpoint(saved, arrays=False), ctx.repeats(30))
    return whole, record


def _ms(name: str, seconds: list[float]) -> Figure:
    return Figure(name, float(np.median(seconds)) * 1e3, "ms", tuple(1e3 * s for s in seconds))


@benchmark("checkpoint")
def bench_checkpoint(ctx: BenchContext) -> list[Figure]:
    figures = []
    with tempfile.TemporaryDirectory() as tmp:
        for history in HISTORIES:
            figures.append(_ms(f"checkpoint.save_ms.rows_{history}", _save_ms(ctx, Path(tmp) / f"h{history}", history)))
        whole, record = _read_ms(ctx, Path(tmp) / "learned")
    return [*figures, _ms("checkpoint.load_ms", whole), _ms("checkpoint.record_ms", record)]
