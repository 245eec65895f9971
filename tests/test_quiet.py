"""No library banner in a command's output: pybullet's "build time" line is dropped, other stderr kept."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("args", [["show", "sim-mpml"], ["profiles"]])
def test_commands_print_no_pybullet_banner(args: list[str]) -> None:
    result = subprocess.run([sys.executable, "-m", "mpmlctl", *args], capture_output=True, text=True, check=True)
    assert "sim-mpml" in result.stdout
    assert "build time" not in result.stdout + result.stderr


def test_other_output_on_stderr_is_kept() -> None:
    code = (
        "import os; from mpmlctl.quiet import banners_dropped\n"
        "with banners_dropped():\n"
        "    os.write(2, b'pybullet build time: Jan  1 2025\\nreal warning\\n')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stderr == "real warning\n"
