"""The example third-party plugin: installed as its own distribution, listed, and usable from a profile."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from example_install import install_example

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "examples" / "mpmlctl-example-plugin"


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else b"" for p in folder.rglob("*")}


@pytest.fixture(scope="module")
def source_before() -> dict[str, bytes]:
    return tree(EXAMPLE)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory, source_before: dict[str, bytes]) -> dict[str, str]:
    return install_example(EXAMPLE.name, tmp_path_factory)


def mpmlctl(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "mpmlctl", *args], env=env, capture_output=True, text=True, check=False
    )


def test_listed_with_its_own_distribution(installed: dict[str, str]) -> None:
    result = mpmlctl(installed, "plugins", "--json")
    assert result.returncode == 0, result.stderr
    rows = {(r["group"], r["name"]): r for r in json.loads(result.stdout)}
    pd = rows[("controllers", "pd")]
    assert pd["distribution"] == "mpmlctl-example-plugin" and pd["status"] == "ok"


def test_usable_from_a_profile(installed: dict[str, str]) -> None:
    result = mpmlctl(installed, "eval", "--profile", str(EXAMPLE / "ideal-pd.toml"), "--json")
    assert result.returncode == 0, result.stderr
    (row,) = json.loads(result.stdout)["rows"]
    assert row["method"] == "PD" and row["model"] == "idealized"
    assert row["falls"] == 0


def test_passes_the_conformance_check(installed: dict[str, str]) -> None:
    code = (
        "from mpmlctl.conformance import check_controller; from mpmlctl.registry import load_plugin; "
        "check_controller(load_plugin('controllers', 'pd'))"
    )
    result = subprocess.run([sys.executable, "-c", code], env=installed, capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr


def test_installing_leaves_the_source_tree_unchanged(
    installed: dict[str, str], source_before: dict[str, bytes]
) -> None:
    assert tree(EXAMPLE) == source_before
