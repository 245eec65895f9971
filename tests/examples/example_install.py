"""Installing an example distribution of docs/examples the way a third party would, into a temporary target."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "docs" / "examples"


def install_example(name: str, factory: pytest.TempPathFactory) -> dict[str, str]:
    """pip-install example ``name`` from a copy (pip builds in the source tree; docs/ stays clean) and return
    an environment in which ``python -m mpmlctl`` finds it through its entry points."""
    source = shutil.copytree(EXAMPLES / name, factory.mktemp("source") / name)
    target = factory.mktemp("site")
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target), str(source)],
        check=True,
        capture_output=True,
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(target), env.get("PYTHONPATH", "")])
    return env
