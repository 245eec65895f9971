"""Plugin discovery: config rules enforced at load, a plugin's identity, the versions a run records,
and failures of plugin code reported in one line naming the plugin (fake plugins via entry points)."""

from __future__ import annotations

import sys
import types
from collections.abc import Callable
from importlib.metadata import EntryPoint, entry_points, version
from pathlib import Path
from typing import ClassVar

import pytest
from mpmlctl_plugins.learners.dpg import DpgLearner
from mpmlctl_plugins.plants.ideal import IdealPlant, IdealPlantConfig
from pydantic import BaseModel, ConfigDict, Field
from typer.testing import CliRunner

from mpmlctl import registry
from mpmlctl.cli import app
from mpmlctl.errors import PluginError
from mpmlctl.profiles import load_profile
from mpmlctl.registry import config_problems, identity, plugin_versions

WriteProfile = Callable[[str, str], Path]
MODULE = "fake_mpmlctl_plugins"


class SloppyConfig(BaseModel):
    """No frozen, no extra="forbid": pydantic would drop a misspelled key."""

    sigma: float = Field(0.1, description="Exploration noise, V.")


class SloppyLearner(DpgLearner):
    Config: ClassVar[type[BaseModel]] = SloppyConfig  # type: ignore[assignment]


class ExplodingPlant(IdealPlant):
    def __init__(self, config: IdealPlantConfig) -> None:
        raise RuntimeError("servo bus on fire\n  (second line)")


@pytest.fixture
def fake_plugins(monkeypatch: pytest.MonkeyPatch) -> None:
    module = types.ModuleType(MODULE)
    module.SloppyLearner = SloppyLearner  # type: ignore[attr-defined]
    module.ExplodingPlant = ExplodingPlant  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, MODULE, module)
    extra = {
        "mpmlctl.learners": [EntryPoint("sloppy", f"{MODULE}:SloppyLearner", "mpmlctl.learners")],
        "mpmlctl.plants": [EntryPoint("exploding", f"{MODULE}:ExplodingPlant", "mpmlctl.plants")],
    }

    def fake(group: str) -> list[EntryPoint]:
        return [*entry_points(group=group), *extra.get(group, [])]

    monkeypatch.setattr(registry, "entry_points", fake)


def one_error_line(runner: CliRunner, args: list[str]) -> str:
    result = runner.invoke(app, args)
    assert result.exit_code == 2, (result.exit_code, result.output)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    return lines[0]


@pytest.mark.usefixtures("fake_plugins")
def test_config_without_forbid_is_refused_naming_the_plugin(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("p", '[plant]\nplugin = "ideal"\n[learner]\nplugin = "sloppy"\nsigmaa = 0.5\n')
    line = one_error_line(runner, ["show", str(path)])
    assert "learner plugin 'sloppy'" in line and f"{MODULE}:SloppyLearner" in line
    assert "SloppyConfig must set model_config = ConfigDict(frozen=True, extra='forbid')" in line


@pytest.mark.usefixtures("fake_plugins")
def test_refused_plugin_is_listed_as_broken(runner: CliRunner) -> None:
    result = runner.invoke(app, ["plugins", "--json"])
    assert result.exit_code == 0, result.output
    assert '"problem": "learner plugin \'sloppy\'' in result.stdout


def test_nested_models_must_forbid_extra_keys_too() -> None:
    class Inner(BaseModel):
        model_config = ConfigDict(frozen=True)
        width: float = 1.0

    class Outer(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        inner: list[Inner] | None = None

    (problem,) = config_problems(Outer)
    assert "Inner" in problem and "extra='forbid'" in problem


def test_builtin_configs_follow_the_rules() -> None:
    for group in registry.GROUPS:
        for name in registry.available(group):
            assert config_problems(registry.load_plugin(group, name).Config) == [], name


def test_identity_names_entry_point_distribution_and_version() -> None:
    assert identity("plant", "ideal") == (
        f"plant plugin 'ideal' (entry point mpmlctl_plugins.plants.ideal:IdealPlant, distribution mpmlctl"
        f" {version('mpmlctl')})"
    )
    assert identity("learner", "nope") == "learner plugin 'nope' (not registered)"


def test_plugin_versions_of_a_profile(fast_profile: Path) -> None:
    assert plugin_versions(load_profile(str(fast_profile))) == {"mpmlctl": version("mpmlctl")}


@pytest.mark.usefixtures("fake_plugins")
def test_failing_init_is_one_line_naming_the_plugin(write_profile: WriteProfile) -> None:
    profile = load_profile(str(write_profile("p", '[plant]\nplugin = "exploding"\n')))
    with pytest.raises(PluginError) as caught:
        profile.plant.build("plants")
    message = str(caught.value)
    assert message == (
        f"plant plugin 'exploding' (entry point {MODULE}:ExplodingPlant, distribution ? ?) raised RuntimeError"
        " in __init__: servo bus on fire (second line)"
    )
    assert isinstance(caught.value.__cause__, RuntimeError)


@pytest.mark.usefixtures("fake_plugins")
def test_failing_init_through_the_cli(
    runner: CliRunner, write_profile: WriteProfile, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = write_profile("p", '[plant]\nplugin = "exploding"\n')
    line = one_error_line(runner, ["eval", "--profile", str(path)])
    assert line.startswith("error: plant plugin 'exploding'") and "raised RuntimeError in __init__" in line
    monkeypatch.setenv("MPMLCTL_DEBUG", "1")  # --debug: the original traceback
    result = runner.invoke(app, ["eval", "--profile", str(path)])
    assert isinstance(result.exception, PluginError) and isinstance(result.exception.__cause__, RuntimeError)
