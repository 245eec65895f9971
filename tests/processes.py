"""A command-line run in its own process, handed back while it is still running (for kill tests)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path


def checkpoints_on_disk(out: Path) -> int:
    """Checkpoints written under ``out`` so far. A run folder is renamed into place while this looks
    (from ``.NAME.creating``): a folder that vanishes mid-walk counts as not there yet."""
    try:
        return len(list(out.rglob("checkpoints/0*/meta.json")))
    except FileNotFoundError:
        return 0


def start_with_checkpoints(args: list[str], out: Path, checkpoints: int = 1) -> subprocess.Popen[str]:
    """``mpmlctl ARGS --out OUT`` in its own process, returned (still running) once ``checkpoints`` are on disk."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "mpmlctl", *args, "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if checkpoints_on_disk(out) >= checkpoints:
            return proc
        time.sleep(0.005)
    raise AssertionError(f"the run ended or stalled before its checkpoints: {proc.communicate()[1]}")
