"""Profiles: TOML files naming a plant, a nominal controller and a learner, with their settings.

A profile never executes code. Every section is validated by a frozen pydantic model that forbids
unknown keys; plugin sections are validated by the plugin's own ``Config``. Every float, in any
section, must be finite. ``--set`` overrides apply to the resolved profile (short forms expanded).
"""

from __future__ import annotations

import difflib
import math
import os
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from mpmlctl.errors import ConfigError
from mpmlctl.plugin_errors import plugin_call
from mpmlctl.registry import KIND, Group, load_plugin
from mpmlctl.task import TaskConfig

BUILTIN_DIR = Path(__file__).resolve().parent / "builtin_profiles"
SECTIONS: dict[str, Group] = {"plant": "plants", "controller": "controllers", "learner": "learners"}
TOP_LEVEL = ("description", *SECTIONS, "task", "training")
M = TypeVar("M", bound=BaseModel)


KEEP_CHECKPOINTS = 2
"""Numbered checkpoints a run keeps unless its profile says otherwise (the newest)."""


class TrainingConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    steps: int = Field(1_000_000, gt=0, description="Learning steps (control steps of 0.03 s) in a run.")
    test_every_episodes: int = Field(
        30, gt=0, description="Learning episodes between test pairs (one greedy episode from each start pose)."
    )
    checkpoint_every_episodes: int = Field(
        30,
        gt=0,
        description="Learning episodes between checkpoints (a checkpoint is also written at the end); a"
        " checkpoint slower than 0.1 s is written less often, at most 5 % of the training time.",
    )
    keep_checkpoints: int | Literal["all"] = Field(
        KEEP_CHECKPOINTS,
        description="Checkpoints kept in a run's checkpoints/ folder, the newest; \"all\" keeps the policy's"
        " history for later study (each is the size of the learner's state, up to tens of MB).",
    )

    @field_validator("keep_checkpoints", mode="before")
    @classmethod
    def _count_or_all(cls, value: object) -> object:
        if value == "all" or (type(value) is int and value >= 1):
            return value
        raise ValueError('expected a count of 1 or more, or "all"')


class PluginSection(BaseModel):
    """A profile section naming a plugin and holding its validated configuration."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    plugin: str = Field(description="Entry-point name of the plugin.")
    config: BaseModel = Field(description="The plugin's own Config, validated.")

    def build(self, group: Group) -> Any:
        cls = load_plugin(group, self.plugin)
        with plugin_call(KIND[group], self.plugin, "__init__"):
            return cls(self.config)


class Profile(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(description="Profile name (the file's stem).")
    source: str = Field(description="Path the profile was read from.")
    description: str = Field("", description="One line saying what the profile is for.")
    plant: PluginSection
    controller: PluginSection | None = None
    learner: PluginSection | None = None
    task: TaskConfig = Field(default_factory=TaskConfig)
    training: TrainingConfig = Field(default_factory=TrainingConfig)

    def resolved(self, keep_none: bool = False) -> dict[str, Any]:
        """The profile as plain data, overrides applied; TOML-able (no None values) unless ``keep_none``."""
        exclude_none = not keep_none
        out: dict[str, Any] = {"description": self.description}
        for key in SECTIONS:
            section: PluginSection | None = getattr(self, key)
            if section is not None:
                out[key] = {
                    "plugin": section.plugin,
                    **section.config.model_dump(mode="json", exclude_none=exclude_none),
                }
        out["task"] = self.task.model_dump(mode="json", exclude_none=exclude_none)
        out["training"] = self.training.model_dump(mode="json", exclude_none=exclude_none)
        return out

    def unset_keys(self) -> list[str]:
        """Dotted keys of the fields whose value is None (off, or not given): TOML has no way to write them."""

        def walk(data: Mapping[str, Any], prefix: str) -> list[str]:
            keys: list[str] = []
            for key, value in data.items():
                if value is None:
                    keys.append(f"{prefix}{key}")
                elif isinstance(value, Mapping):
                    keys.extend(walk(value, f"{prefix}{key}."))
            return keys

        return walk(self.resolved(keep_none=True), "")

    def to_toml(self) -> str:
        return tomli_w.dumps(self.resolved())


def search_path() -> list[Path]:
    """Folders searched for profile names: $MPMLCTL_PROFILE_PATH, ./profiles, then the built-in ones."""
    extra = [Path(p) for p in os.environ.get("MPMLCTL_PROFILE_PATH", "").split(os.pathsep) if p]
    dirs = [*extra, Path.cwd() / "profiles", BUILTIN_DIR]
    unique: list[Path] = []
    for d in dirs:
        if d.is_dir() and d.resolve() not in [u.resolve() for u in unique]:
            unique.append(d)
    return unique


def known_profiles() -> dict[str, Path]:
    """Profile name -> file, the first folder on the search path winning."""
    found: dict[str, Path] = {}
    for folder in search_path():
        for path in sorted(folder.glob("*.toml")):
            found.setdefault(path.stem, path)
    return found


def locate(name_or_path: str) -> Path:
    if name_or_path.endswith(".toml") or os.sep in name_or_path:
        path = Path(name_or_path)
        if path.is_dir():
            raise ConfigError(f"profile file '{path}' is a folder; give a profile name or a .toml file")
        if not path.is_file():
            raise ConfigError(f"profile file '{path}' does not exist; give a profile name or an existing .toml path")
        return path
    known = known_profiles()
    if name_or_path not in known:
        close = difflib.get_close_matches(name_or_path, known, n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
        raise ConfigError(f"unknown profile '{name_or_path}'; {hint}run 'mpmlctl profiles' to list them")
    return known[name_or_path]


def read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8-sig"))  # -sig: the byte-order mark Notepad writes
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}); save the profile as UTF-8") from exc
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read profile: {exc}") from exc


def parse_override(text: str) -> tuple[list[str], Any]:
    """``section.key=value`` -> (["section", "key"], value); the value is read as TOML, else as a string."""
    key, sep, raw = text.partition("=")
    path = [part.strip() for part in key.split(".")]
    if not sep or len(path) < 2 or not all(path):
        raise ConfigError(f"--set '{text}': expected section.key=value, for example --set training.steps=2000")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def apply_overrides(
    raw: dict[str, Any],
    overrides: Sequence[str],
    resolve: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> tuple[dict[str, Any], set[str]]:
    """Copy of ``raw`` with ``--set`` values in place, and the dotted keys that were set.

    ``resolve`` (the data -> the resolved profile as plain data) expands a short form that an override
    reaches into, such as ``friction = "coulomb"`` for ``--set plant.friction.voltage=0.3``.
    """
    data: dict[str, Any] = _deep_copy(raw)
    keys = set()
    for text in overrides:
        path, value = parse_override(text)
        node = data
        for depth, part in enumerate(path[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict) and resolve is not None:
                child = _lookup(resolve(data), path[: depth + 1])
                if isinstance(child, dict):
                    node[part] = child = _deep_copy(child)
            if not isinstance(child, dict):
                raise ConfigError(f"--set '{text}': '{part}' is a value, not a table")
            node = child
        node[path[-1]] = value
        keys.add(".".join(path))
    return data, keys


def _lookup(data: Mapping[str, Any], path: Sequence[str]) -> Any:
    for part in path:
        if not isinstance(data, Mapping) or part not in data:
            return None
        data = data[part]
    return data


def _deep_copy(raw: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in raw.items()}


def _is_non_finite(value: Any) -> bool:
    """A float (or a string read as one, as pydantic does) that is NaN or infinite."""
    if isinstance(value, bool) or not isinstance(value, float | int | str):
        return False
    try:
        return not math.isfinite(float(value))
    except (ValueError, OverflowError):  # not a number, or an int too large for a float (a range error)
        return False


def _first_non_finite(value: Any, key: str) -> tuple[str, float] | None:
    """(dotted key, value) of the first NaN or infinity in a validated value: models, mappings, sequences."""
    if isinstance(value, float):
        return None if math.isfinite(value) else (key, value)
    if isinstance(value, BaseModel):
        children: list[tuple[str, Any]] = [(name, getattr(value, name)) for name in type(value).model_fields]
    elif isinstance(value, Mapping):
        children = [(str(k), v) for k, v in value.items()]
    elif isinstance(value, list | tuple):
        children = [(str(i), v) for i, v in enumerate(value)]
    else:
        return None
    for name, child in children:
        found = _first_non_finite(child, f"{key}.{name}")
        if found is not None:
            return found
    return None


def _from_set(key: str, overridden: set[str]) -> str:
    parts = key.split(".")
    set_here = any(".".join(parts[:n]) in overridden for n in range(1, len(parts) + 1))
    return " (from --set)" if set_here else ""


def _input_path(data: Any, loc: Sequence[int | str]) -> list[str]:
    """The parts of an error's location that are keys of the input: drops the tags pydantic adds for the
    members of a union (``failure_reward.float``, ``friction.coulomb.voltage``)."""
    path = []
    for part in loc:
        in_mapping = isinstance(data, Mapping) and part in data
        in_sequence = isinstance(data, list | tuple) and isinstance(part, int) and 0 <= part < len(data)
        if in_mapping or in_sequence:
            data = data[part]
            path.append(str(part))
    return path


def _validation_message(where: str, exc: ValidationError, overridden: set[str], prefix: str, data: Any) -> str:
    err = exc.errors()[0]
    parts = [str(p) for p in err["loc"]] if err["type"] == "missing" else _input_path(data, err["loc"])
    key = ".".join([prefix, *parts])
    via = _from_set(key, overridden)
    if err["type"] == "extra_forbidden":
        return f"{where}: unknown key '{key}'{via}; remove it or check the spelling ('mpmlctl show' lists the keys)"
    found = err.get("input")
    if _is_non_finite(found):
        problem = "must be finite"
    else:  # a validator's own words, without pydantic's "Value error, " in front
        problem = str(err["ctx"]["error"]) if err["type"] == "value_error" else err["msg"]
    return f"{where}: key '{key}'{via}: {problem}, found {found!r}"


def _validated(model: type[M], data: Any, where: str, prefix: str, overridden: set[str]) -> M:
    """``data`` validated by ``model``, every float in it finite (for any plugin's Config); else ConfigError.

    Floats are checked before validation (a NaN fails range checks and validators with other words) and
    after it (a string such as "inf" becomes a float).
    """
    found = _first_non_finite(data, prefix)
    if found is None:
        try:
            validated = model.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(_validation_message(where, exc, overridden, prefix, data)) from exc
        found = _first_non_finite(validated, prefix)
        if found is None:
            return validated
    key, value = found
    raise ConfigError(f"{where}: key '{key}'{_from_set(key, overridden)}: must be finite, found {value!r}")


def _plugin_section(where: str, key: str, raw: Any, overridden: set[str]) -> PluginSection:
    if not isinstance(raw, dict) or not isinstance(raw.get("plugin"), str):
        raise ConfigError(f"{where}: [{key}] needs a string key 'plugin', for example plugin = \"ideal\"")
    options = {k: v for k, v in raw.items() if k != "plugin"}
    cls = load_plugin(SECTIONS[key], raw["plugin"])
    config = _validated(cls.Config, options, f"{where} [{key}] ({raw['plugin']})", key, overridden)
    return PluginSection(plugin=raw["plugin"], config=config)


def profile_from_dict(raw: Mapping[str, Any], name: str, source: str, overridden: set[str] | None = None) -> Profile:
    overridden = overridden or set()
    unknown = [k for k in raw if k not in TOP_LEVEL]
    if unknown:
        close = difflib.get_close_matches(unknown[0], TOP_LEVEL, n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
        raise ConfigError(f"{source}: unknown key '{unknown[0]}'; {hint}expected one of {', '.join(TOP_LEVEL)}")
    if "plant" not in raw:
        raise ConfigError(f'{source}: missing [plant] section; add one, for example [plant] plugin = "ideal"')
    fields: dict[str, Any] = {"name": name, "source": source, "description": raw.get("description", "")}
    for key in SECTIONS:
        if key in raw:
            fields[key] = _plugin_section(source, key, raw[key], overridden)
    for key, model in (("task", TaskConfig), ("training", TrainingConfig)):
        fields[key] = _validated(model, raw.get(key, {}), f"{source} [{key}]", key, overridden)
    if not isinstance(fields["description"], str):
        raise ConfigError(f"{source}: key 'description': expected a string, found {fields['description']!r}")
    return Profile(**fields)


def load_profile(name_or_path: str, overrides: Sequence[str] = ()) -> Profile:
    """Find, read, override and validate a profile."""
    path = locate(name_or_path)

    def resolve(data: dict[str, Any]) -> dict[str, Any]:
        return profile_from_dict(data, path.stem, str(path)).resolved()

    raw, overridden = apply_overrides(read_toml(path), overrides, resolve)
    return profile_from_dict(raw, path.stem, str(path), overridden)


def learns(profile: Profile) -> bool:
    """Training the profile learns something: it has a learner, or its controller's Config ``learns``."""
    controller = profile.controller
    return profile.learner is not None or (controller is not None and bool(getattr(controller.config, "learns", False)))
