"""Run folders: what is needed to understand, resume and evaluate a training run.

    runs/<profile>/<date>-s<seed>/
        run.json           profile name, seed, steps, command, package versions, status, sha256 of
                           profile.toml, and a sha256 of its own other fields
        run.lock           flock()ed by the one process training the run; holds its PID
        profile.toml       the resolved profile (overrides applied)
        metrics.csv        one row per greedy test episode
        episodes.csv       one row per learning episode (falls, violations, ...)
        checkpoints/<steps>/  state.npz + meta.json (the RNG state, the counters, the profile's sha256,
                              the rows, bytes and sha256 of the part of both CSVs it covers, and a
                              sha256 of all of these)
        final/             state.npz, copies of both CSVs and meta.json (their sha256), written once
                           at the end

The two CSVs only grow: a checkpoint appends the rows since the one before and records the prefix it
covers, so saving costs the new rows, not the whole history (DPG's 25-step episodes make 4 x10^5 rows
in 10^7 steps). A resume reads that prefix, checks it and writes the CSVs anew from it.

Nothing is pickled: arrays go to .npz (loaded with allow_pickle=False), everything else to JSON/CSV.
Everything a resume reads is covered by a checksum.
"""

from __future__ import annotations

import csv
import errno
import fcntl
import hashlib
import io
import json
import os
import platform
import shutil
import sys
import tempfile
import tomllib
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from mpmlctl import atomic
from mpmlctl.contracts import State
from mpmlctl.errors import HardwareError, MpmlError, RunError
from mpmlctl.profiles import KEEP_CHECKPOINTS, Profile, profile_from_dict

FORMAT = 2
"""2: checksums of run.json, profile.toml and checkpoint metadata, and the run lock."""
CHECKPOINT_FORMAT = 3
"""3: a checkpoint records the prefix of the run's CSVs it covers (2: it held copies; still read)."""
CHECKPOINT_FORMATS = (2, 3)
TABLES = ("metrics.csv", "episodes.csv")
LOCK_FILE = "run.lock"
DISK_FULL = frozenset({errno.ENOSPC, errno.EDQUOT})
MIN_FREE_BYTES = 200 * 2**20
"""A 10^6-step run with its checkpoints stays well below this."""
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
    try:  # a real write: permission bits say nothing for root, nor for /proc or a read-only mount
        os.rmdir(tempfile.mkdtemp(prefix=".mpmlctl-probe.", dir=probe_root))
    except OSError as exc:
        raise RunError(
            f"output folder '{folder}' is not writable: it cannot be created or written there ('{probe_root}'"
            f" refuses it: {exc.strerror}); choose --out DIR"
        ) from None
    free = shutil.disk_usage(probe_root).free
    if free < MIN_FREE_BYTES:
        raise RunError(
            f"output folder '{folder}' has {free / 2**20:.0f} MB free, a run needs {MIN_FREE_BYTES / 2**20:.0f} MB;"
            " free space or choose --out DIR"
        )


def disk_full(exc: BaseException) -> TypeGuard[OSError]:
    return isinstance(exc, OSError) and exc.errno in DISK_FULL


def _json_sha(data: dict[str, Any]) -> str:
    """sha256 of a JSON object in one canonical spelling (what is read back is what was written)."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _with_sha(data: dict[str, Any], key: str) -> dict[str, Any]:
    body = {k: v for k, v in data.items() if k != key}
    return {**body, key: _json_sha(body)}


def _sha_matches(data: dict[str, Any], key: str) -> bool:
    return data.get(key) == _json_sha({k: v for k, v in data.items() if k != key})


def _lock(path: Path, *, create: bool) -> int | None:
    """An exclusive flock on ``path``: its descriptor, or None when another process holds it.

    The kernel drops the lock when the process dies, however it dies, so a stale lock cannot exist.
    """
    fd = os.open(path, os.O_RDWR | (os.O_CREAT if create else 0), 0o666 & ~atomic.UMASK)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    except BaseException:
        os.close(fd)
        raise
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def _remove_abandoned_creations(parent: Path) -> None:
    """Staging folders of run creations whose process died (their lock is free)."""
    for staging in parent.glob(".*.creating"):
        try:
            fd = _lock(staging / LOCK_FILE, create=False)
        except OSError:
            continue  # not yet locked by its creator, or already gone
        if fd is not None:
            shutil.rmtree(staging, ignore_errors=True)
            os.close(fd)


def rows_to_csv(rows: list[dict[str, Any]], columns: list[str], header: bool = True) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    if header:
        writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


@dataclass
class TableLog:
    """One of a run's CSVs, kept in step with the rows of the checkpoints: appended to, or written anew
    when what is on disk is not known to be a prefix of them (a fresh or resumed run, a failed write)."""

    path: Path
    columns: list[str]
    rows: int = -1
    """Rows on disk; -1: unknown, the next write replaces the file."""
    size: int = 0
    digest: Any = None
    """hashlib sha256 of the file's bytes so far."""

    def write(self, rows: list[dict[str, Any]]) -> dict[str, Any]:
        """Bring the file to ``rows`` and return the prefix it now holds: rows, bytes and sha256."""
        try:
            if 0 <= self.rows <= len(rows) and _size(self.path) == self.size:
                data = rows_to_csv(rows[self.rows :], self.columns, header=False).encode("utf-8")
                atomic.append_bytes(self.path, data)
                self.digest.update(data)
                self.size += len(data)
            else:
                data = rows_to_csv(rows, self.columns).encode("utf-8")
                atomic.write_bytes(self.path, data)
                self.digest, self.size = hashlib.sha256(data), len(data)
            self.rows = len(rows)
        except BaseException:
            self.rows = -1  # part of it may be on disk
            raise
        return {"rows": self.rows, "bytes": self.size, "sha256": self.digest.hexdigest()}


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except FileNotFoundError:
        return -1


def read_prefix(path: Path, record: dict[str, Any], where: str) -> list[dict[str, str]]:
    """The rows of the prefix of ``path`` that a checkpoint recorded, checked against its sha256."""
    try:
        size = int(record["bytes"])
        with path.open("rb") as handle:
            data = handle.read(size)
    except FileNotFoundError:
        raise RunError(f"{where}: the run's {path.name} is missing") from None
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise RunError(f"{where}: unreadable {path.name} ({exc})") from exc
    if len(data) != size or hashlib.sha256(data).hexdigest() != record.get("sha256"):
        raise RunError(f"{where}: the run's {path.name} is corrupted or truncated (checksum mismatch)")
    rows = list(csv.DictReader(io.StringIO(data.decode("utf-8"), newline="")))
    if len(rows) != record.get("rows"):
        raise RunError(f"{where}: the run's {path.name} holds {len(rows)} rows where it recorded {record.get('rows')}")
    return rows


def read_csv(path: Path) -> list[dict[str, str]]:
    """The file's complete rows: a last line without its line end is a row still being appended, or
    one whose append a kill cut short (a resume rewrites it), and is left out."""
    with path.open(newline="", encoding="utf-8") as handle:
        text = handle.read()
    return list(csv.DictReader(io.StringIO(text[: text.rfind("\n") + 1], newline="")))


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
    lock_fd: int | None = field(default=None, repr=False)
    created_parents: list[Path] = field(default_factory=list, repr=False)
    """Folders above the run that creating it made, deepest first: removed with a run of no value."""
    tables: dict[str, TableLog] = field(default_factory=dict, repr=False)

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
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RunError(f"{self.info_path}: unreadable run description ({exc}); start a new run") from exc
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise RunError(
                f"{self.info_path}: unknown run format; it was written by another version of mpmlctl, which can"
                " resume and evaluate it"
            )
        if not _sha_matches(data, "sha256"):
            raise RunError(f"{self.info_path} was changed or damaged (checksum mismatch); start a new run")
        for key, kind in (("profile", str), ("seed", int), ("profile_sha256", str)):
            if not isinstance(data.get(key), kind):
                raise RunError(f"{self.info_path} lacks '{key}'; it was not written by 'mpmlctl train'")
        return data

    def profile(self) -> Profile:
        """The resolved profile the run was trained with, exactly as it was written."""
        info = self.info()
        path = self.path / "profile.toml"
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise RunError(f"{path}: cannot read the run's profile ({exc.strerror}); start a new run") from None
        if hashlib.sha256(data).hexdigest() != info["profile_sha256"]:
            raise RunError(
                f"{path} differs from the profile the run was started with (checksum mismatch); put the original"
                " back, or start a new run with the changed profile"
            )
        return profile_from_dict(tomllib.loads(data.decode("utf-8")), info["profile"], str(path))

    def update_info(self, **changes: Any) -> None:
        atomic.write_text(self.info_path, json.dumps(_with_sha({**self.info(), **changes}, "sha256"), indent=2))

    @classmethod
    def create(cls, path: Path, profile_toml: str, info: dict[str, Any]) -> RunFolder:
        """Create the folder whole (staged under a temporary name, then renamed) and locked for this process."""
        if path.exists():
            raise RunError(f"run folder '{path}' already exists; use --resume {path} or another --out")
        created = [p for p in (path.parent, *path.parent.parents) if not p.exists()]
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_abandoned_creations(path.parent)
        staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".creating", dir=path.parent))
        run = cls(staging, created_parents=created)
        try:
            run.lock_fd = _lock(staging / LOCK_FILE, create=True)
            (staging / "checkpoints").mkdir()
            atomic.write_text(staging / "profile.toml", profile_toml)
            digest = hashlib.sha256(profile_toml.encode()).hexdigest()
            info = _with_sha({"format": FORMAT, **info, "profile_sha256": digest}, "sha256")
            atomic.write_text(staging / "run.json", json.dumps(info, indent=2))
            try:
                os.rename(staging, path)  # the lock's descriptor follows the folder
            except OSError:
                raise RunError(f"run folder '{path}' already exists; use --resume {path} or another --out") from None
            run.path = path
            atomic.fsync_dir(path.parent)
        except BaseException:
            run.discard()
            raise
        return run

    @classmethod
    def open_for_training(cls, path: Path) -> RunFolder:
        """The run at ``path``, locked for this process, without what an earlier process left half-written."""
        run = cls(path)
        run.info()  # a run folder, before anything is written into it
        try:
            run.lock_fd = _lock(path / LOCK_FILE, create=True)
        except OSError as exc:
            raise RunError(f"run folder '{path}' cannot be written ({exc.strerror}); check its permissions") from None
        if run.lock_fd is None:
            holder = (path / LOCK_FILE).read_text(encoding="utf-8", errors="replace").strip() or "unknown"
            raise RunError(
                f"run folder '{path}' is being trained by another process (PID {holder});"
                " wait for it to end or stop it, then resume"
            )
        run.remove_leftovers()
        return run

    def unlock(self) -> None:
        if self.lock_fd is not None:
            os.close(self.lock_fd)
            self.lock_fd = None

    def remove_leftovers(self) -> None:
        """Temporary files and staging folders of writes that a killed process never finished."""
        for folder in (self.path, self.checkpoints):
            for leftover in folder.glob(".*"):
                if leftover.name.endswith(".tmp") and leftover.is_file():
                    leftover.unlink(missing_ok=True)
                elif leftover.name.endswith(".staging") and leftover.is_dir():
                    shutil.rmtree(leftover, ignore_errors=True)

    def holds_results(self) -> bool:
        """Whether anything learned is in the folder (a checkpoint or metrics): then it is never deleted."""
        names = ("final", "metrics.csv", "episodes.csv")
        return bool(self.checkpoint_folders()) or any((self.path / n).exists() for n in names)

    def discard(self) -> None:
        """Remove a run that holds nothing of value, and the folders made only for it."""
        self.unlock()
        shutil.rmtree(self.path, ignore_errors=True)
        for parent in self.created_parents:
            try:
                parent.rmdir()
            except OSError:
                break  # something else lives there now

    def stopped(self, exc: MpmlError | OSError, *, fresh: bool) -> MpmlError:
        """Record why training stopped mid-run; the error to show, saying what to do next.

        ``fresh``: the run was created by this process (a resumed run is never removed).
        """
        full = disk_full(exc)
        cause = f"no space left on device (writing '{exc.filename}')" if disk_full(exc) else str(exc)
        error = RunError if full or not isinstance(exc, MpmlError) else type(exc)
        if fresh and not full and not self.holds_results():
            self.discard()
            return error(f"{cause}; nothing was saved yet, so the run folder was removed")
        status = "stopped: disk full" if full else "stopped"
        try:
            self.update_info(status=status, error=cause)
            unrecorded = ""
        except (OSError, MpmlError) as problem:
            unrecorded = f"; its status could not be recorded ({problem})"
        steps = self.last_checkpoint_steps()
        kept = f"checkpoint at step {steps}" if steps is not None else "no checkpoint yet: a resume starts at step 0"
        resume = f"mpmlctl train --resume {self.path}"
        if full:
            return error(f"{cause}; the run is kept ({kept}){unrecorded}; free space, then resume with: {resume}")
        if isinstance(exc, HardwareError):
            return error(f"{cause}; the run is kept, resume with: {resume} ({kept}){unrecorded}")
        # a simulation replays the same steps bit for bit: resumed as it is, it stops here again
        return error(
            f"{cause}; the run is kept ({kept}){unrecorded}, but a resume replays the same steps:"
            f" fix the cause first, then resume with: {resume}"
        )

    def write_tables(
        self,
        metrics: list[dict[str, Any]],
        metric_columns: list[str],
        episodes: list[dict[str, Any]],
        episode_columns: list[str],
    ) -> dict[str, dict[str, Any]]:
        """Bring the run's CSVs to these rows (appending where they hold a prefix); the prefix records."""
        records = {}
        for name, rows, columns in zip(TABLES, (metrics, episodes), (metric_columns, episode_columns), strict=True):
            log = self.tables.get(name)
            if log is None or log.columns != columns:
                log = self.tables[name] = TableLog(self.path / name, columns)
            records[name] = log.write(rows)
        return records

    def save_checkpoint(
        self,
        ckpt: Checkpoint,
        metric_columns: list[str],
        episode_columns: list[str],
        name: str | None = None,
        keep: int | None = KEEP_CHECKPOINTS,
    ) -> Path:
        """Write a checkpoint folder atomically (staged, then renamed) and prune all but the newest ``keep``
        (None: keep all).

        A numbered checkpoint first appends the new rows to the run's CSVs and records the prefix it
        covers; ``final`` holds copies of both, so that it can be read on its own.
        """
        name = name or f"{ckpt.steps:09d}"
        final = self.checkpoints / name if name != "final" else self.path / "final"
        staging = final.parent / f".{final.name}.staging"
        shutil.rmtree(staging, ignore_errors=True)
        try:
            tables: dict[str, Any] = {}
            if name != "final":
                tables["tables"] = self.write_tables(ckpt.metrics, metric_columns, ckpt.episode_rows, episode_columns)
            staging.mkdir(parents=True)
            blob = arrays_to_npz(ckpt.arrays)
            atomic.write_bytes(staging / "state.npz", blob)
            if name == "final":
                copies = (rows_to_csv(ckpt.metrics, metric_columns), rows_to_csv(ckpt.episode_rows, episode_columns))
                tables["tables_sha256"] = {}
                for table, text in zip(TABLES, copies, strict=True):
                    data = text.encode("utf-8")
                    atomic.write_bytes(staging / table, data)
                    tables["tables_sha256"][table] = hashlib.sha256(data).hexdigest()
            meta = {
                **ckpt.meta,
                "format": CHECKPOINT_FORMAT,
                "steps": ckpt.steps,
                "episodes": ckpt.episodes,
                "profile_sha256": self.info()["profile_sha256"],
                "sha256": hashlib.sha256(blob).hexdigest(),
                **tables,
            }
            atomic.write_text(staging / "meta.json", json.dumps(_with_sha(meta, "meta_sha256"), indent=2))
            if final.exists():
                shutil.rmtree(final)
            os.rename(staging, final)
            atomic.fsync_dir(final.parent)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)  # gives back the space a full disk needs
            raise
        if name != "final" and keep is not None:
            for old in sorted(p for p in self.checkpoints.iterdir() if not p.name.startswith("."))[:-keep]:
                shutil.rmtree(old, ignore_errors=True)
        return final

    def checkpoint_folders(self) -> list[Path]:
        if not self.checkpoints.is_dir():
            return []
        return sorted(
            (p for p in self.checkpoints.iterdir() if p.is_dir() and not p.name.startswith(".")), reverse=True
        )

    def last_checkpoint_steps(self) -> int | None:
        folders = [p for p in self.checkpoint_folders() if p.name.isdigit()]
        return int(folders[0].name) if folders else None

    def latest_checkpoint(self, *, arrays: bool = True) -> Checkpoint | None:
        """The newest checkpoint; a damaged newest one is an error, never silently skipped. ``arrays``:
        as in ``load_checkpoint``."""
        folders = self.checkpoint_folders()
        if not folders:
            return None
        try:
            ckpt = load_checkpoint(folders[0], arrays=arrays)
        except RunError as exc:
            older = f"the checkpoint at step {int(folders[1].name)}" if len(folders) > 1 else "step 0"
            raise RunError(f"{exc}; move that folder out of the run to resume from {older}") from None
        if ckpt.meta.get("profile_sha256") != self.info()["profile_sha256"]:
            raise RunError(
                f"checkpoint '{folders[0]}' was written under another profile.toml than the one of its run;"
                " it does not belong to this run"
            )
        return ckpt


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_checkpoint(folder: Path, *, arrays: bool = True) -> Checkpoint:
    """Read and verify a checkpoint folder (checksums of its metadata, arrays and tables).

    ``arrays`` False leaves state.npz unread (``arrays`` empty): the run's record (its tables) is all
    that is wanted, and the learner's weights are tens of MB."""
    try:
        meta = json.loads((folder / "meta.json").read_text(encoding="utf-8"))
        blob = (folder / "state.npz").read_bytes() if arrays else None
    except FileNotFoundError as exc:
        raise RunError(f"checkpoint '{folder}' is incomplete (missing {Path(exc.filename).name})") from exc
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunError(f"checkpoint '{folder}': unreadable meta.json ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") not in CHECKPOINT_FORMATS:
        raise RunError(f"checkpoint '{folder}': unknown format; it was written by another version of mpmlctl")
    if not _sha_matches(meta, "meta_sha256"):
        raise RunError(f"checkpoint '{folder}': meta.json was changed or damaged (checksum mismatch)")
    if blob is not None and hashlib.sha256(blob).hexdigest() != meta.get("sha256"):
        raise RunError(f"checkpoint '{folder}': state.npz is corrupted or truncated (checksum mismatch)")
    prefixes = meta.get("tables")
    if isinstance(prefixes, dict):  # the run's own CSVs, two levels up: <run>/checkpoints/<steps>
        metrics, episodes = (
            read_prefix(folder.parent.parent / n, prefixes.get(n, {}), f"checkpoint '{folder}'") for n in TABLES
        )
    else:
        for name, digest in meta.get("tables_sha256", {}).items():
            if not (folder / name).is_file() or _sha(folder / name) != digest:
                raise RunError(f"checkpoint '{folder}': {name} is corrupted or truncated (checksum mismatch)")
        metrics, episodes = read_csv(folder / TABLES[0]), read_csv(folder / TABLES[1])
    return Checkpoint(
        steps=int(meta["steps"]),
        episodes=int(meta["episodes"]),
        meta=meta,
        arrays=npz_to_arrays(blob, str(folder / "state.npz")) if blob is not None else {},
        metrics=metrics,
        episode_rows=episodes,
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
