"""Checkpoint writes against the length of a run's history.

A checkpoint appends the rows since the one before to the run's CSVs, so its cost should not grow with
the rows already there. ``checkpoint.save_ms.rows_<n>`` times one checkpoint (30 new learning episodes,
a test pair and a learner state of MPML's size) of a run that already holds ``n`` learning-episode rows:
10^3 is a CAL or MPML run of 5 x10^5 steps, 4 x10^5 DPG's 10^7 steps.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from mpmlctl.bench import BenchContext, Figure, benchmark
from mpmlctl.profiles import load_profile
from mpmlctl.runs import Checkpoint, RunFolder
from mpmlctl.training import EPISODE_COLUMNS, METRIC_COLUMNS

HISTORIES = (1_000, 400_000)
NEW_EPISODES = 30


def _row(columns: list[str]) -> dict[str, Any]:
    return {name: 1.0 if name in ("cost", "L_u", "rmse") else 1 for name in columns}


def _save_ms(ctx: BenchContext, folder: Path, history: int) -> list[float]:
    profile = load_profile("coulomb-dpg")
    run = RunFolder.create(folder, profile.to_toml(), {"profile": profile.name, "seed": 0})
    episode_row, metric_row = _row(EPISODE_COLUMNS), _row(METRIC_COLUMNS)
    episodes = [episode_row] * history  # one shared row: the table's text, not its Python objects, is timed
    metrics = [metric_row] * (history // 15)
    arrays = {"learner.tile_coords": np.zeros((512, 11)), "learner.weights": np.ones((512, 9))}

    def save() -> None:
        episodes.extend([episode_row] * NEW_EPISODES)
        metrics.extend([metric_row] * 2)
        steps = 25 * len(episodes)
        ckpt = Checkpoint(steps, len(episodes), {"profile": profile.name, "seed": 0}, arrays, metrics, episodes)
        run.save_checkpoint(ckpt, METRIC_COLUMNS, EPISODE_COLUMNS)

    try:
        return ctx.repeat(save, ctx.repeats(30))
    finally:
        run.unlock()


@benchmark("checkpoint")
def bench_checkpoint(ctx: BenchContext) -> list[Figure]:
    figures = []
    with tempfile.TemporaryDirectory() as tmp:
        for history in HISTORIES:
            seconds = _save_ms(ctx, Path(tmp) / f"h{history}", history)
            figures.append(
                Figure(
                    f"checkpoint.save_ms.rows_{history}",
                    float(np.median(seconds)) * 1e3,
                    "ms",
                    tuple(1e3 * s for s in seconds),
                )
            )
    return figures
