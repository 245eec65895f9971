"""Plugin discovery through entry points.

Discovery is lazy: listing names reads package metadata only; a plugin module is imported when a
profile names it (or when ``mpmlctl plugins`` checks its status).
"""

from __future__ import annotations

import difflib
import functools
import inspect
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import TYPE_CHECKING, Any, Literal, get_args

from pydantic import BaseModel

from mpmlctl.contracts import Controller, Learner, Plant
from mpmlctl.errors import PluginError
from mpmlctl.quiet import banners_dropped

if TYPE_CHECKING:
    from mpmlctl.profiles import PluginSection, Profile

Group = Literal["plants", "controllers", "learners"]
Kind = Literal["plant", "controller", "learner"]
GROUPS: tuple[Group, ...] = get_args(Group)
PROTOCOLS: dict[Group, type] = {"plants": Plant, "controllers": Controller, "learners": Learner}
KIND: dict[Group, Kind] = {"plants": "plant", "controllers": "controller", "learners": "learner"}
GROUP: dict[Kind, Group] = {kind: group for group, kind in KIND.items()}


def entry_point_group(group: Group) -> str:
    return f"mpmlctl.{group}"


@dataclass(frozen=True)
class PluginStatus:
    group: Group
    name: str
    target: str
    distribution: str
    version: str
    problem: str | None

    @property
    def ok(self) -> bool:
        return self.problem is None


def available(group: Group) -> dict[str, EntryPoint]:
    """Entry points of ``group`` by name, without importing anything.

    Read once per process: a read scans every installed distribution (about 7 ms), and ``eval`` asks three
    times per run. A plugin installed while a process runs is seen by the next one.
    """
    return dict(_scan(entry_points, group))


@functools.cache
def _scan(source: Callable[..., Iterable[EntryPoint]], group: Group) -> tuple[tuple[str, EntryPoint], ...]:
    """Keyed by the ``entry_points`` function too, so that a test's replacement of it is read afresh."""
    return tuple((ep.name, ep) for ep in source(group=entry_point_group(group)))


def _models(annotation: object) -> Iterator[type[BaseModel]]:
    """The pydantic model classes inside a field annotation (through Optional, unions, Annotated, lists)."""
    if inspect.isclass(annotation) and issubclass(annotation, BaseModel):
        yield annotation
    for arg in get_args(annotation):
        yield from _models(arg)


def config_problems(config: type[BaseModel]) -> list[str]:
    """Models in ``config`` (itself and nested ones) that are not frozen with extra="forbid".

    The core refuses such a plugin rather than patching its Config: without ``extra="forbid"`` pydantic
    silently drops a misspelled profile key, and without ``frozen`` a plugin could change its settings
    after they were validated and recorded in the run.
    """
    problems, seen, todo = [], set(), [config]
    while todo:
        model = todo.pop()
        if model in seen:
            continue
        seen.add(model)
        settings = model.model_config
        lacking = [
            f"{key}={value!r}" for key, value in (("frozen", True), ("extra", "forbid")) if settings.get(key) != value
        ]
        if lacking:
            problems.append(
                f"its config model {model.__name__} must set model_config = ConfigDict(frozen=True, extra='forbid')"
                f" (lacks {', '.join(lacking)}), or a misspelled profile key would be silently ignored"
            )
        for field in model.model_fields.values():
            todo.extend(_models(field.annotation))
    return problems


def protocol_problems(cls: object, group: Group) -> list[str]:
    """What keeps ``cls`` from meeting the protocol of ``group`` (empty when it conforms)."""
    if not inspect.isclass(cls):
        return [f"is a {type(cls).__name__}, expected a class"]
    problems = []
    config = getattr(cls, "Config", None)
    if not (inspect.isclass(config) and issubclass(config, BaseModel)):
        problems.append("has no 'Config' pydantic model class attribute")
    else:
        problems.extend(config_problems(config))
    protocol = PROTOCOLS[group]
    for name, member in vars(protocol).items():
        if name.startswith("_") or name == "Config":
            continue
        if (callable(member) or isinstance(member, property)) and not hasattr(cls, name):
            problems.append(f"lacks method '{name}'")
    return problems


def _describe(ep: EntryPoint) -> tuple[str, str]:
    dist = ep.dist
    return (dist.name, dist.version) if dist is not None else ("?", "?")


def _identity(ep: EntryPoint, group: Group) -> str:
    dist, version = _describe(ep)
    return f"{KIND[group]} plugin '{ep.name}' (entry point {ep.value}, distribution {dist} {version})"


def identity(kind: Kind, name: str) -> str:
    """One line saying which plugin this is: kind, name, entry point, distribution and its version."""
    ep = available(GROUP[kind]).get(name)
    return _identity(ep, GROUP[kind]) if ep is not None else f"{kind} plugin '{name}' (not registered)"


def plugin_versions(profile: Profile) -> dict[str, str]:
    """Distribution -> version of every distribution providing one of ``profile``'s plugins (for run.json)."""
    versions = {}
    sections: dict[Group, PluginSection | None] = {
        "plants": profile.plant,
        "controllers": profile.controller,
        "learners": profile.learner,
    }
    for group, section in sections.items():
        ep = available(group).get(section.plugin) if section is not None else None
        if ep is not None and ep.dist is not None:
            versions[ep.dist.name] = ep.dist.version
    return versions


def _load(ep: EntryPoint, group: Group) -> type[Any]:
    where = _identity(ep, group)
    try:
        with banners_dropped():  # pybullet prints its "build time" when imported
            cls = ep.load()
    except Exception as exc:  # a broken third-party module may raise anything
        raise PluginError(f"{where} failed to import: {type(exc).__name__}: {exc}") from exc
    problems = protocol_problems(cls, group)
    if problems:
        raise PluginError(f"{where} does not meet the {PROTOCOLS[group].__name__} contract: {'; '.join(problems)}")
    return cls  # type: ignore[no-any-return]


def load_plugin(group: Group, name: str) -> type[Any]:
    """The plugin class registered as ``name`` in ``group``; a clear PluginError otherwise."""
    found = available(group)
    if name not in found:
        close = difflib.get_close_matches(name, found, n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
        known = ", ".join(sorted(found)) or "none"
        raise PluginError(f"unknown {KIND[group]} plugin '{name}'; {hint}known: {known} (see 'mpmlctl plugins')")
    return _load(found[name], group)


def statuses() -> list[PluginStatus]:
    """Every registered plugin with its status; a broken one never hides the others."""
    rows = []
    for group in GROUPS:
        for name, ep in sorted(available(group).items()):
            dist, version = _describe(ep)
            try:
                _load(ep, group)
                problem = None
            except PluginError as exc:
                problem = str(exc)
            rows.append(PluginStatus(group, name, ep.value, dist, version, problem))
    return rows
