"""docs/examples/discounted_return.py: the return of a saved greedy episode until its first setpoint switch."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "examples" / "discounted_return.py"
spec = importlib.util.spec_from_file_location("discounted_return", SCRIPT)
assert spec is not None and spec.loader is not None
discounted_return = importlib.util.module_from_spec(spec)
spec.loader.exec_module(discounted_return)


def saved(path: Path, steps: list[tuple[float, float]]) -> Path:
    """An episode as eval --save-trajectories writes it (only the columns read here): (h_ref, cost) per step."""
    path.write_text("time,h_ref,cost\n" + "".join(f"{0.03 * k},{h!r},{c!r}\n" for k, (h, c) in enumerate(steps)))
    return path


def test_the_return_ends_with_the_step_that_switched(tmp_path: Path) -> None:
    episode = saved(tmp_path / "sitting-0.csv", [(0.28, 1.0), (0.28, 2.0), (0.28, 4.0), (0.12, 8.0), (0.28, 16.0)])
    first = discounted_return.first_setpoint(episode)
    assert first == ([1.0, 2.0, 4.0], True)  # the third step switched: the fourth runs under the new h_ref
    assert discounted_return.discounted_return(first.costs, 0.5) == pytest.approx(-(1.0 + 0.5 * 2.0 + 0.25 * 4.0))
    assert discounted_return.discounted_return(first.costs, 0.0) == -1.0


def test_an_episode_that_never_switches_counts_whole(tmp_path: Path) -> None:
    first = discounted_return.first_setpoint(saved(tmp_path / "standing-0.csv", [(0.12, 1.0), (0.12, 3.0)]))
    assert first == ([1.0, 3.0], False)
    assert discounted_return.discounted_return(first.costs, 1.0) == -4.0


def test_an_empty_episode_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="no steps"):
        discounted_return.first_setpoint(saved(tmp_path / "sitting-0.csv", []))
