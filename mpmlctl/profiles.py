"""Profiles: TOML files naming a plant, a nominal controller and a learner, with their settings.

A profile never executes code. Every section is validated by a frozen pydantic model that forbids
unknown keys; plugin sections are validated by the plugin's own ``Config``.
"""

from __future__ import annotations

import difflib
import os
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mpmlctl.errors import ConfigError
from mpmlctl.plugin_errors import plugin_call
from mpmlctl.registry import KIND, Group, load_plugin
from mpmlctl.task import TaskConfig

BUILTIN_DIR = Path(__file__).resolve().parent.parent / "profiles"
SECTIONS: dict[str, Group] = {"plant": "plants", "controller": "controllers", "learner": "learners"}
TOP_LEVEL = ("description", *SECTIONS, "task", "training")


class TrainingConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    steps: int = Field(1_000_000, gt=0, description="Learning steps (control steps of 0.03 s) in a run.")
    test_every_episodes: int = Field(
        30, gt=0, description="Learning episodes between test pairs (one greedy episode from each start pose)."
    )
    checkpoint_every_episodes: int = Field(
        30, gt=0, description="Learning episodes between checkpoints (a checkpoint is also written at the end)."
    )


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

    def resolved(self) -> dict[str, Any]:
        """The profile as plain data (TOML-able: no None values), overrides applied."""
        out: dict[str, Any] = {"description": self.description}
        for key in SECTIONS:
            section: PluginSection | None = getattr(self, key)
            if section is not None:
                out[key] = {"plugin": section.plugin, **section.config.model_dump(mode="json", exclude_none=True)}
        out["task"] = self.task.model_dump(mode="json", exclude_none=True)
        out["training"] = self.training.model_dump(mode="json", exclude_none=True)
        return out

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
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from exc
    except (OSError, UnicodeDecodeError) as exc:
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


def apply_overrides(raw: dict[str, Any], overrides: Sequence[str]) -> tuple[dict[str, Any], set[str]]:
    """Copy of ``raw`` with ``--set`` values in place, and the dotted keys that were set."""
    data: dict[str, Any] = _deep_copy(raw)
    keys = set()
    for text in overrides:
        path, value = parse_override(text)
        node = data
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"--set '{text}': '{part}' is a value, not a table")
            node = child
        node[path[-1]] = value
        keys.add(".".join(path))
    return data, keys


def _deep_copy(raw: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in raw.items()}


def _validation_message(where: str, exc: ValidationError, overridden: set[str], prefix: str) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    key = f"{prefix}.{loc}" if loc else prefix
    via = " (from --set)" if key in overridden else ""
    if err["type"] == "extra_forbidden":
        return f"{where}: unknown key '{key}'{via}; remove it or check the spelling ('mpmlctl show' lists the keys)"
    found = err.get("input")
    return f"{where}: key '{key}'{via}: {err['msg']}, found {found!r}"


def _plugin_section(where: str, key: str, raw: Any, overridden: set[str]) -> PluginSection:
    if not isinstance(raw, dict) or not isinstance(raw.get("plugin"), str):
        raise ConfigError(f"{where}: [{key}] needs a string key 'plugin', for example plugin = \"ideal\"")
    options = {k: v for k, v in raw.items() if k != "plugin"}
    cls = load_plugin(SECTIONS[key], raw["plugin"])
    try:
        config = cls.Config.model_validate(options)
    except ValidationError as exc:
        raise ConfigError(_validation_message(f"{where} [{key}] ({raw['plugin']})", exc, overridden, key)) from exc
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
        try:
            fields[key] = model.model_validate(raw.get(key, {}))
        except ValidationError as exc:
            raise ConfigError(_validation_message(f"{source} [{key}]", exc, overridden, key)) from exc
    if not isinstance(fields["description"], str):
        raise ConfigError(f"{source}: key 'description': expected a string, found {fields['description']!r}")
    return Profile(**fields)


def load_profile(name_or_path: str, overrides: Sequence[str] = ()) -> Profile:
    """Find, read, override and validate a profile."""
    path = locate(name_or_path)
    raw, overridden = apply_overrides(read_toml(path), overrides)
    return profile_from_dict(raw, path.stem, str(path), overridden)
