"""Atomic file writes: a temporary file in the same folder, fsync, then rename over the target.

Writes in progress have names starting with a dot; ``visible_files`` lists what they leave alone."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


def fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def visible_files(root: Path) -> Iterator[Path]:
    """The files under ``root`` that no write is staging: dot names are skipped and dot folders not entered.

    Another process may rename and prune folders meanwhile: one that vanishes mid-walk is left out
    (``os.walk`` ignores it, where ``Path.rglob`` raises).
    """
    for folder, subfolders, files in os.walk(root):
        subfolders[:] = [name for name in subfolders if not name.startswith(".")]
        yield from (Path(folder, name) for name in files if not name.startswith("."))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


UMASK = _umask()
"""Read once at import: files get the permissions an ordinary open() would give them."""


def write_bytes(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` so that a reader (or a crash) sees the old file or the new one, never half."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            os.fchmod(fd, 0o666 & ~UMASK)
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)  # also gives back the space a full disk needs
            raise
        fsync_dir(path.parent)
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise OSError(exc.errno, exc.strerror, str(path)) from exc  # a write on a descriptor names no file


def append_bytes(path: Path, data: bytes) -> None:
    """Append ``data`` to ``path`` and fsync it (a crash can leave part of it: callers record the length)."""
    try:
        with path.open("ab") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise OSError(exc.errno, exc.strerror, str(path)) from exc


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))
