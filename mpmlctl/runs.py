"""Run folders: what is needed to understand, resume and evaluate a training run.

    runs/<profile>/<date>-s<seed>/
        run.json           profile name, seed, command, package versions, status
        profile.toml       the resolved profile (overrides applied)
        metrics.csv        one row per greedy test episode
        episodes.csv       one row per learning episode (falls, violations, ...)
        checkpoints/<steps>/  state.npz + meta.json (sha256 of state.npz) + copies of both CSVs
        final/             the same layout, written once at the end

Nothing is pickled: arrays go to .npz (loaded with allow_pickle=False), everything else to JSON/CSV.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import platform
import shutil
import sys
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from mpmlctl.atomic import fsync_dir, write_bytes, write_text
from mpmlctl.contracts import State
from mpmlctl.errors import RunError
from mpmlctl.profiles import Profile, profile_from_dict, read_toml

FORMAT = 1
MIN_FREE_BYTES = 200 * 2**20
"""A 10^6-step run with its checkpoints stays well below this."""
KEEP_CHECKPOINTS = 2
PACKAGES = ("mpmlctl", "numpy", "casadi", "pybullet", "pydantic", "typer")


def package_versions() -> dict[str, str]:
    found = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = "not installed"
    return found


def check_writable(folder: Path) -> None:
    """Fail before training starts if ``folder`` cannot take a run (permissions or free space)."""
    probe_root = folder
    while not probe_root.exists():
        probe_root = probe_root.parent
    if not probe_root.is_dir() or not os.access(probe_root, os.W_OK | os.X_OK):
        raise RunError(f"output folder '{folder}' is not writable ('{probe_root}' refuses writes); choose --out DIR")
    free = shutil.disk_usage(probe_root).free
    if free < MIN_FREE_BYTES:
        raise RunError(
            f"output folder '{folder}' has {free / 2**20:.0f} MB free, a run needs {MIN_FREE_BYTES / 2**20:.0f} MB;"
            " free space or choose --out DIR"
        )


def rows_to_csv(rows: list[dict[str, Any]], columns: list[str]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def arrays_to_npz(arrays: State) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)  # type: ignore[arg-type]
    return buffer.getvalue()


def npz_to_arrays(data: bytes, where: str) -> State:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {key: np.array(npz[key]) for key in npz.files}
    except Exception as exc:  # numpy raises several kinds for damaged archives
        raise RunError(f"{where}: damaged array archive ({type(exc).__name__}: {exc})") from exc


@dataclass
class Checkpoint:
    """A consistent point of a run, always at an episode boundary."""

    steps: int
    episodes: int
    meta: dict[str, Any]
    arrays: State
    metrics: list[dict[str, Any]] = field(default_factory=list)
    episode_rows: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class RunFolder:
    path: Path

    @property
    def info_path(self) -> Path:
        return self.path / "run.json"

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    def info(self) -> dict[str, Any]:
        try:
            data = json.loads(self.info_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise RunError(
                f"'{self.path}' is not a run folder (no run.json); give a folder made by 'mpmlctl train'"
            ) from None
        except (OSError, json.JSONDecodeError) as exc:
            raise RunError(f"{self.info_path}: unreadable run description ({exc})") from exc
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise RunError(f"{self.info_path}: unknown run format; it was written by another version of mpmlctl")
        return data

    def profile(self) -> Profile:
        """The resolved profile the run was trained with."""
        path = self.path / "profile.toml"
        return profile_from_dict(read_toml(path), str(self.info()["profile"]), str(path))

    def update_info(self, **changes: Any) -> None:
        data = self.info()
        data.update(changes)
        write_text(self.info_path, json.dumps(data, indent=2))

    @classmethod
    def create(cls, path: Path, profile_toml: str, info: dict[str, Any]) -> RunFolder:
        """Create the folder whole (written under a temporary name, then renamed into place)."""
        if path.exists():
            raise RunError(f"run folder '{path}' already exists; use --resume {path} or another --out")
        path.parent.mkdir(parents=True, exist_ok=True)
        staging = path.parent / f".{path.name}.creating"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        (staging / "checkpoints").mkdir()
        write_text(staging / "profile.toml", profile_toml)
        write_text(staging / "run.json", json.dumps({"format": FORMAT, **info}, indent=2))
        os.rename(staging, path)
        fsync_dir(path.parent)
        return cls(path)

    def write_tables(
        self,
        metrics: list[dict[str, Any]],
        metric_columns: list[str],
        episodes: list[dict[str, Any]],
        episode_columns: list[str],
        folder: Path | None = None,
    ) -> None:
        target = folder or self.path
        write_text(target / "metrics.csv", rows_to_csv(metrics, metric_columns))
        write_text(target / "episodes.csv", rows_to_csv(episodes, episode_columns))

    def save_checkpoint(
        self, ckpt: Checkpoint, metric_columns: list[str], episode_columns: list[str], name: str | None = None
    ) -> Path:
        """Write a checkpoint folder atomically (staged, then renamed) and prune old ones."""
        name = name or f"{ckpt.steps:09d}"
        final = self.checkpoints / name if name != "final" else self.path / "final"
        staging = final.parent / f".{final.name}.staging"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        blob = arrays_to_npz(ckpt.arrays)
        write_bytes(staging / "state.npz", blob)
        self.write_tables(ckpt.metrics, metric_columns, ckpt.episode_rows, episode_columns, staging)
        meta = {
            **ckpt.meta,
            "format": FORMAT,
            "steps": ckpt.steps,
            "episodes": ckpt.episodes,
            "sha256": hashlib.sha256(blob).hexdigest(),
            "tables_sha256": {n: _sha(staging / n) for n in ("metrics.csv", "episodes.csv")},
        }
        write_text(staging / "meta.json", json.dumps(meta, indent=2))
        if final.exists():
            shutil.rmtree(final)
        os.rename(staging, final)
        fsync_dir(final.parent)
        if name != "final":
            for old in sorted(p for p in self.checkpoints.iterdir() if not p.name.startswith("."))[:-KEEP_CHECKPOINTS]:
                shutil.rmtree(old, ignore_errors=True)
        return final

    def checkpoint_folders(self) -> list[Path]:
        if not self.checkpoints.is_dir():
            return []
        return sorted(
            (p for p in self.checkpoints.iterdir() if p.is_dir() and not p.name.startswith(".")), reverse=True
        )

    def latest_checkpoint(self) -> Checkpoint | None:
        """The newest checkpoint; a damaged newest one is an error, never silently skipped."""
        folders = self.checkpoint_folders()
        return load_checkpoint(folders[0]) if folders else None


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_checkpoint(folder: Path) -> Checkpoint:
    """Read and verify a checkpoint folder (checksums of the arrays and tables)."""
    try:
        meta = json.loads((folder / "meta.json").read_text(encoding="utf-8"))
        blob = (folder / "state.npz").read_bytes()
    except FileNotFoundError as exc:
        raise RunError(f"checkpoint '{folder}' is incomplete (missing {Path(exc.filename).name})") from exc
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunError(f"checkpoint '{folder}': unreadable meta.json ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise RunError(f"checkpoint '{folder}': unknown format; it was written by another version of mpmlctl")
    if hashlib.sha256(blob).hexdigest() != meta.get("sha256"):
        raise RunError(f"checkpoint '{folder}': state.npz is corrupted or truncated (checksum mismatch)")
    for name, digest in meta.get("tables_sha256", {}).items():
        if not (folder / name).is_file() or _sha(folder / name) != digest:
            raise RunError(f"checkpoint '{folder}': {name} is corrupted or truncated (checksum mismatch)")
    return Checkpoint(
        steps=int(meta["steps"]),
        episodes=int(meta["episodes"]),
        meta=meta,
        arrays=npz_to_arrays(blob, str(folder / "state.npz")),
        metrics=read_csv(folder / "metrics.csv"),
        episode_rows=read_csv(folder / "episodes.csv"),
    )


def default_run_path(root: Path, profile: str, seed: int, when: datetime | None = None) -> Path:
    """``root/<profile>/<date>-s<seed>``; the runs of one batch share ``when``."""
    stamp = (when or datetime.now(UTC)).strftime("%Y%m%d-%H%M%S")
    return root / profile / f"{stamp}-s{seed}"


def write_progress(path: Path, steps: int, total: int) -> None:
    """Steps done so far, for a sweep's progress display (replaced whole; not fsynced: advisory only)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps({"steps": steps, "total": total}), encoding="utf-8")
    os.replace(tmp, path)


def read_progress(path: Path) -> int:
    try:
        return int(json.loads(path.read_text(encoding="utf-8"))["steps"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def command_line() -> list[str]:
    return ["mpmlctl", *sys.argv[1:]]
