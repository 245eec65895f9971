"""The Ray executor of a sweep: each cell is a Ray task that runs ``mpmlctl train`` on a worker.

A task receives the cell's profile and, when resuming, its run folder as bytes; it trains in a
temporary folder on the worker and returns the finished run folder as bytes, which the driver writes
into the sweep folder. Nothing pickled crosses the wire but file contents and strings. A worker that
dies, or a training process that is killed, is retried by Ray up to ``retries`` times.
"""

from __future__ import annotations

import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from mpmlctl.atomic import write_bytes
from mpmlctl.errors import ConfigError
from mpmlctl.sweep import Cell, Counts, Monitor, Sweep, counts

Files = dict[str, bytes]


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'mpmlctl[ray]' (or pip install ray)") from None
    return ray


def folder_files(root: Path, folder: Path) -> Files:
    return {str(p.relative_to(root)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def train_cell(command_tail: list[str], files: Files, run_rel: str) -> Files:
    """Run on a Ray worker: restore ``files``, run ``mpmlctl train``, return the run folder's files."""
    import sys

    with tempfile.TemporaryDirectory(prefix="mpmlctl-cell-") as tmp:
        root = Path(tmp)
        for rel, data in files.items():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(data)
        command = [sys.executable, "-m", "mpmlctl", "train", *[a.replace("{root}", tmp) for a in command_tail]]
        result = subprocess.run(command, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            tail = (result.stderr.strip().splitlines() or [""])[-1]
            raise RuntimeError(f"mpmlctl train exited with {result.returncode}: {tail}")
        return folder_files(root, root / run_rel)


def run_ray(sweep: Sweep, address: str | None, jobs: int, retries: int, monitor: Monitor | None = None) -> Counts:
    ray = _import_ray()
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=True)(train_cell)
    placeholder = Path("{root}")
    futures: dict[Any, Cell] = {}
    failed: set[str] = set()
    try:
        for cell in (c for c in sweep.cells if not sweep.done(c)):
            run = sweep.run_dir(cell)
            files = folder_files(sweep.folder, sweep.profile_path(cell).parent)
            if sweep.started(cell):
                files.update(folder_files(sweep.folder, run))
            tail = sweep.command(cell, placeholder)[4:]
            futures[remote.remote(tail, files, str(run.relative_to(sweep.folder)))] = cell
            sweep.record(cell, "running")
        while futures:
            ready, _ = ray.wait(list(futures), num_returns=1, timeout=0.5)
            for ref in ready:
                cell = futures.pop(ref)
                try:
                    returned: Files = ray.get(ref)
                except Exception as exc:  # Ray wraps the task's exception after its retries
                    sweep.record(cell, "failed", str(exc).strip().splitlines()[-1][:300])
                    failed.add(cell.name)
                    continue
                for rel, data in returned.items():
                    target = sweep.folder / rel
                    target.parent.mkdir(parents=True, exist_ok=True)
                    write_bytes(target, data)
                sweep.record(cell, "done")
            if monitor is not None:
                monitor(counts(sweep, len(futures), failed))
            time.sleep(0.05)
    finally:
        ray.shutdown()
    return counts(sweep, 0, failed)
