"""The ``mpmlctl`` command line."""

from mpmlctl.cli import bench, evaluate, hardware, info, plot, sweep, train  # noqa: F401  (registers commands)
from mpmlctl.cli.app import app, main

__all__ = ["app", "main"]
