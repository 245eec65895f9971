"""Every --json output is strict JSON: a number that is not finite (no data) is null, never NaN."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.cli.app import print_json


def strict(text: str) -> Any:
    def reject(constant: str) -> None:
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=reject)


def json_commands(group: Any, prefix: str = "") -> set[str]:
    found = set()
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):  # a group (hw)
            found |= json_commands(cmd, f"{prefix}{name} ")
        elif any("--json" in p.opts for p in cmd.params):
            found.add(f"{prefix}{name}")
    return found


def test_print_json_writes_null_for_non_finite_numbers(capsys: pytest.CaptureFixture[str]) -> None:
    print_json({"a": float("nan"), "b": [float("inf"), -float("inf"), 1.5], "c": ({"d": float("nan")},)})
    assert strict(capsys.readouterr().out) == {"a": None, "b": [None, None, 1.5], "c": [{"d": None}]}


def test_the_commands_with_json_are_the_ones_tested_here() -> None:
    tested = {"profiles", "show", "plugins", "eval", "sweep", "bench", "hw scan"}  # bench: tests/test_bench.py
    assert json_commands(typer.main.get_group(app)) == tested  # hw scan: print_json, tested on the emulator


def test_a_sweep_summary_without_finished_cells_is_strict_json(tmp_path: Path, runner: CliRunner) -> None:
    manifest = {"format": 2, "base": {"learner": {"plugin": "mpml"}}, "axes": {}, "seeds": 1, "steps": 10,
                "cells": [{"profile": "p", "seed": 0, "overrides": []}]}  # fmt: skip
    (tmp_path / "sweep.json").write_text(json.dumps(manifest))
    result = runner.invoke(app, ["sweep", "--summary", str(tmp_path), "--json"])
    assert result.exit_code == 0, result.output
    (row,) = strict(result.stdout)
    assert row["seeds_done"] == 0 and row["falls"] is None and row["violations_ci95"] is None


@pytest.mark.parametrize(
    "args",
    [["profiles"], ["show", "sim-mpml"], ["plugins"], ["eval", "--profile", "ideal-nmpc", "--episodes", "1"]],
)
def test_command_output_is_strict_json(args: list[str], runner: CliRunner) -> None:
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    assert strict(result.stdout)
