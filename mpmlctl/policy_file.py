"""Portable policy files: the greedy actor of a run, its profile snapshot and a checksum.

A policy file is a NumPy ``.npz`` archive (never pickled; read with ``allow_pickle=False``):

| entry | content |
|---|---|
| ``meta`` | uint8 bytes of a JSON object: schema version, source run, learner plugin, sha256 of the rest |
| ``profile`` | uint8 bytes of the resolved profile (TOML) |
| ``policy.<name>`` | the learner's ``policy_arrays()``: tile-coding configuration and touched actor weights |

``docs/export.md`` shows a numpy-only loader for the robot's computer.
"""

from __future__ import annotations

import hashlib
import io
import json
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from mpmlctl.atomic import write_bytes
from mpmlctl.errors import RunError
from mpmlctl.profiles import Profile, profile_from_dict

SCHEMA = 1
POLICY_PREFIX = "policy."
Arrays = dict[str, npt.NDArray[Any]]


def _digest(arrays: Arrays, profile_toml: bytes) -> str:
    h = hashlib.sha256(profile_toml)
    for key in sorted(arrays):
        value = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(value.dtype).encode() + str(value.shape).encode())
        h.update(value.tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class Policy:
    profile: Profile
    arrays: Arrays
    meta: dict[str, Any]


def write_policy(path: Path, profile: Profile, arrays: Arrays, source: str) -> int:
    """Write a policy file atomically; returns its size in bytes."""
    toml = profile.to_toml().encode()
    learner = profile.learner.plugin if profile.learner else None
    meta = {
        "schema": SCHEMA,
        "source": source,
        "profile": profile.name,
        "learner": learner,
        "sha256": _digest(arrays, toml),
    }
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
        profile=np.frombuffer(toml, dtype=np.uint8),
        **{POLICY_PREFIX + k: v for k, v in arrays.items()},  # type: ignore[arg-type]
    )
    data = buffer.getvalue()
    write_bytes(path, data)
    return len(data)


ZIP_MAGIC = b"PK\x03\x04"
"""Every .npz archive starts with a zip local file header."""


def _not_a_policy(path: Path) -> RunError:
    hint = f"; to evaluate a profile, use --profile {path}" if path.suffix == ".toml" else ""
    return RunError(f"'{path}' is not a policy file (policy files are .npz archives written by 'mpmlctl export'){hint}")


def read_policy(path: Path) -> Policy:
    """Read and verify a policy file; any damage is a RunError, nothing is half-loaded."""
    try:
        with path.open("rb") as handle:
            if handle.read(len(ZIP_MAGIC)) != ZIP_MAGIC:
                raise _not_a_policy(path)
        with np.load(path, allow_pickle=False) as npz:
            entries = {k: np.array(npz[k]) for k in npz.files}
    except FileNotFoundError:
        raise RunError(f"policy file '{path}' does not exist") from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        # numpy's words for an object array invite loading it with pickle: never repeat them
        detail = "it holds object arrays, which are never loaded" if "pickle" in str(exc) else str(exc)
        raise RunError(f"'{path}' is not a readable policy file (truncated or corrupted: {detail})") from exc
    try:
        meta = json.loads(entries.pop("meta").tobytes())
        toml = entries.pop("profile").tobytes()
    except (KeyError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunError(f"'{path}' is not a policy file of mpmlctl (no valid meta/profile entries)") from exc
    if not isinstance(meta, dict) or not isinstance(meta.get("schema"), int):
        raise RunError(f"'{path}': policy meta has no schema version")
    if meta["schema"] > SCHEMA:
        raise RunError(
            f"'{path}' has policy schema {meta['schema']}, newer than this mpmlctl reads ({SCHEMA}); upgrade mpmlctl"
        )
    arrays = {k[len(POLICY_PREFIX) :]: v for k, v in entries.items() if k.startswith(POLICY_PREFIX)}
    if _digest(arrays, toml) != meta.get("sha256"):
        raise RunError(f"'{path}': checksum mismatch; the policy file is corrupted")
    try:
        raw = tomllib.loads(toml.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise RunError(f"'{path}': its embedded profile is not UTF-8 TOML ({exc}); export the run again") from None
    profile = profile_from_dict(raw, str(meta.get("profile", path.stem)), f"{path} (profile snapshot)")
    return Policy(profile, arrays, meta)


def install_policy(learner: Any, policy: Policy) -> None:
    """Give ``learner`` the exported actor for greedy use (the learner checks the layout)."""
    load = getattr(learner, "load_policy", None)
    if load is None:
        raise RunError(f"learner plugin {type(learner).__name__} cannot load exported policies")
    try:
        load(policy.arrays)
    except (ValueError, KeyError) as exc:
        raise RunError(f"policy does not fit the learner: {exc}") from exc
