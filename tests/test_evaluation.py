"""Evaluation helpers: when a run first did the task, where its runs are, and the trajectory files."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mpmlctl import atomic
from mpmlctl.episode import EpisodeResult
from mpmlctl.evaluation import ci95_half_width, runs_under, save_trajectories, steps_to_learn


def pair(step: int, sitting: int, standing: int) -> list[dict[str, Any]]:
    return [
        {"step": step, "pose": "sitting", "switches": sitting},
        {"step": step, "pose": "standing", "switches": standing},
    ]


def test_ci95_half_width_uses_the_t_quantile_of_the_sample_size() -> None:
    # t_0.975 with 1 and 4 degrees of freedom: 12.7062 and 2.7764 (any table of Student's t)
    assert ci95_half_width(np.array([0.0, 2.0])) == pytest.approx(12.7062, abs=1e-4)
    samples = np.array([1.0, 2.0, 3.0, 4.0, 5.0])  # standard deviation sqrt(2.5)
    assert ci95_half_width(samples) == pytest.approx(2.7764 * np.sqrt(2.5 / 5), abs=1e-4)


def test_the_first_pair_with_three_squats_in_both_episodes_counts() -> None:
    metrics = pair(1000, 6, 5) + pair(2000, 4, 7) + pair(3000, 6, 6) + pair(4000, 2, 2) + pair(5000, 8, 6)
    assert steps_to_learn(metrics) == 3000  # one episode short of 6 switches is not the task done
    assert steps_to_learn(pair(1000, 5, 9) + pair(2000, 0, 0)) is None
    assert steps_to_learn([]) is None
    assert steps_to_learn(pair(1000, 6, 6)[:1]) is None  # a lone first half of a pair is no pair


def test_a_run_still_being_created_is_not_listed(tmp_path: Path) -> None:
    """A sweep stages a new run in a dot folder, with its run.json, until it renames it into place."""
    staged = ("runs/a/.s1.x7k2.creating/run.json", "runs/a/s0/checkpoints/.000000040.staging/x")
    for rel in ("runs/a/s0/run.json", *staged):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("{}")
    assert runs_under(tmp_path / "runs") == [tmp_path / "runs" / "a" / "s0"]
    assert runs_under(tmp_path / "runs" / "a" / "s0" / "run.json") == []  # not a folder


def test_an_interrupted_trajectory_write_leaves_whole_files_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    episode = EpisodeResult(0, 2, 0, [], 0.0, 0.0, False, 0.0, 0.0, 0, 0, 0, 0, trajectory=[[0.5] * 3] * 2)
    replaced: list[str] = []
    real_replace = os.replace

    def replace_once(src: str, dst: str) -> None:
        if replaced:
            raise KeyboardInterrupt  # Ctrl-C while the second episode's file is written
        replaced.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", replace_once)
    with pytest.raises(KeyboardInterrupt):
        save_trajectories(tmp_path, "run", [episode, episode])
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["sitting-0.csv"]
    assert (tmp_path / "run" / "sitting-0.csv").read_text().count("\n") == 3
