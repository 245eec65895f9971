"""The example third-party learner: installed from a copy as its own distribution, checked, trained,
resumed, exported and evaluated from its exported file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from example_install import install_example

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "examples" / "mpmlctl-example-learner"
SHORT = ["--set", "task.episode_duration=0.6"]
"""20 control steps per episode: a few seconds per run with the NMPC."""


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    return install_example(EXAMPLE.name, tmp_path_factory)


def mpmlctl(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        [sys.executable, "-m", "mpmlctl", *args], env=env, capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr
    return result


def train(env: dict[str, str], out: Path, *args: str) -> Path:
    mpmlctl(env, "train", "--profile", str(EXAMPLE / "ideal-linear.toml"), *SHORT, "--out", str(out), *args)
    (run,) = (out / "ideal-linear").iterdir()
    return run


def greedy_rows(env: dict[str, str], source: Path) -> list[dict[str, object]]:
    """The greedy episodes of a run or a policy file, played again on the plant (not read from a record)."""
    rerun = ["--rerun"] if source.is_dir() else []
    rows: list[dict[str, object]] = json.loads(mpmlctl(env, "eval", str(source), *rerun, "--json").stdout)["episodes"]
    return [{k: v for k, v in row.items() if k != "source"} for row in rows]


def test_listed_and_passes_the_conformance_check(installed: dict[str, str]) -> None:
    rows = {(r["group"], r["name"]): r for r in json.loads(mpmlctl(installed, "plugins", "--json").stdout)}
    linear = rows[("learners", "linear")]
    assert linear["distribution"] == "mpmlctl-example-learner" and linear["status"] == "ok"
    assert "passes the conformance checks" in mpmlctl(installed, "plugins", "--check", "linear").stdout


def test_resumed_run_ends_where_an_uninterrupted_one_does(installed: dict[str, str], tmp_path: Path) -> None:
    straight = train(installed, tmp_path / "straight", "--steps", "80")
    resumed = train(installed, tmp_path / "resumed", "--steps", "40")
    mpmlctl(installed, "train", "--resume", str(resumed), "--steps", "80")
    assert greedy_rows(installed, resumed) == greedy_rows(installed, straight)


def test_exported_policy_evaluates_like_the_run(installed: dict[str, str], tmp_path: Path) -> None:
    run = train(installed, tmp_path / "runs", "--steps", "40")
    policy = tmp_path / "linear.policy"
    mpmlctl(installed, "export", str(run), "-o", str(policy))
    assert greedy_rows(installed, policy) == greedy_rows(installed, run)
    with np.load(policy, allow_pickle=False) as npz:
        assert sorted(k for k in npz.files if k.startswith("policy.")) == ["policy.actor", "policy.format"]


def test_the_numpy_only_tile_loader_refuses_it_by_name(installed: dict[str, str], tmp_path: Path) -> None:
    from mpmlctl_plugins.learners.policy import GreedyPolicy

    run = train(installed, tmp_path / "runs", "--steps", "20")
    policy = tmp_path / "linear.policy"
    mpmlctl(installed, "export", str(run), "-o", str(policy))
    with np.load(policy, allow_pickle=False) as npz:
        arrays = {k[len("policy.") :]: npz[k] for k in npz.files if k.startswith("policy.")}
    with pytest.raises(ValueError, match="this policy is not tile-coded; load it with its plugin"):
        GreedyPolicy(arrays)
