"""`mpmlctl profiles`, `show` and `plugins`, and the one-line errors for bad profiles."""

from __future__ import annotations

import json
import sys
import tomllib
import types
from collections.abc import Callable
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

import pytest
from mpmlctl_plugins.learners.dpg import DpgLearner
from typer.testing import CliRunner

from mpmlctl import registry
from mpmlctl.cli import app
from mpmlctl.contracts import State

WriteProfile = Callable[[str, str], Path]
IDEAL = '[plant]\nplugin = "ideal"\n'


def fails_with(runner: CliRunner, args: list[str], *fragments: str) -> str:
    result = runner.invoke(app, args)
    assert result.exit_code == 2, (result.exit_code, result.output)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def test_profiles_lists_builtin_profiles_as_json(runner: CliRunner) -> None:
    result = runner.invoke(app, ["profiles", "--json"])
    assert result.exit_code == 0, result.output
    rows = {row["name"]: row for row in json.loads(result.stdout)}
    assert rows["ideal-nmpc"]["plant"] == "ideal"
    assert rows["ideal-nmpc"]["controller"] == "nmpc"
    assert rows["ideal-nmpc"]["learner"] == "-"


def test_show_applies_overrides(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("p", IDEAL)
    result = runner.invoke(app, ["show", str(path), "--set", "training.steps=1234", "--json"])
    assert result.exit_code == 0, result.output
    shown = json.loads(result.stdout)
    assert shown["training"]["steps"] == 1234
    assert shown["plant"]["plugin"] == "ideal"


def test_plugins_lists_builtins_with_distribution(runner: CliRunner) -> None:
    result = runner.invoke(app, ["plugins", "--json"])
    assert result.exit_code == 0, result.output
    rows = {(r["group"], r["name"]): r for r in json.loads(result.stdout)}
    assert rows[("plants", "ideal")]["distribution"] == "mpmlctl"
    assert rows[("plants", "ideal")]["status"] == "ok"


def test_unknown_profile_name_suggests_the_closest(runner: CliRunner) -> None:
    fails_with(runner, ["show", "ideal-nmcp"], "unknown profile 'ideal-nmcp'", "did you mean 'ideal-nmpc'")


def test_missing_profile_path(runner: CliRunner, tmp_path: Path) -> None:
    fails_with(runner, ["show", str(tmp_path / "nope.toml")], "does not exist")
    (tmp_path / "folder.toml").mkdir()
    fails_with(runner, ["show", str(tmp_path / "folder.toml")], "is a folder; give a profile name or a .toml file")


def test_toml_syntax_error_names_the_line(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("bad", '[plant]\nplugin = "ideal"\nfriction = \n')
    fails_with(runner, ["show", str(path)], str(path), "TOML syntax error", "line 3")


def test_profile_with_a_byte_order_mark_is_read(runner: CliRunner, tmp_path: Path) -> None:
    path = tmp_path / "notepad.toml"
    path.write_bytes(b"\xef\xbb\xbf" + IDEAL.encode())
    result = runner.invoke(app, ["show", str(path)])
    assert result.exit_code == 0, result.output
    assert 'plugin = "ideal"' in result.stdout


def test_profile_not_utf8_is_named(runner: CliRunner, tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(IDEAL.encode() + b'description = "caf\xe9"\n')
    fails_with(runner, ["show", str(path)], str(path), "not UTF-8 text", "save the profile as UTF-8")


def test_unknown_key(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("bad", IDEAL + "[training]\nstepz = 3\n")
    fails_with(runner, ["show", str(path)], "unknown key 'training.stepz'")


def test_unknown_top_level_section(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("bad", IDEAL + "[trainig]\nsteps = 3\n")
    fails_with(runner, ["show", str(path)], "unknown key 'trainig'", "did you mean 'training'")


def test_wrong_type_and_range(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("bad", IDEAL + '[training]\nsteps = "many"\n')
    fails_with(runner, ["show", str(path)], "key 'training.steps'", "found 'many'")
    path = write_profile("bad2", IDEAL + "[training]\nsteps = -5\n")
    fails_with(runner, ["show", str(path)], "key 'training.steps'", "greater than 0", "found -5")


def test_set_on_a_missing_key(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("p", IDEAL)
    fails_with(runner, ["show", str(path), "--set", "training.nope=1"], "unknown key 'training.nope' (from --set)")


def test_set_needs_section_and_key(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("p", IDEAL)
    fails_with(runner, ["show", str(path), "--set", "steps"], "expected section.key=value")


def test_unknown_plugin_name(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("p", '[plant]\nplugin = "idael"\n')
    fails_with(runner, ["show", str(path)], "unknown plant plugin 'idael'", "did you mean 'ideal'")


def test_plugin_config_rejects_the_section(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("p", IDEAL + "dt_fudge = 2\n")
    fails_with(runner, ["show", str(path)], "(ideal)", "unknown key 'plant.dt_fudge'")


@pytest.fixture
def broken_plugin(monkeypatch: pytest.MonkeyPatch) -> None:
    real = registry.entry_points

    def fake(group: str) -> list[EntryPoint]:
        extra = EntryPoint("broken", "mpmlctl_no_such_module:Plant", group)
        return [*real(group=group), extra] if group == "mpmlctl.plants" else list(real(group=group))

    monkeypatch.setattr(registry, "entry_points", fake)


@pytest.mark.usefixtures("broken_plugin")
def test_plugin_that_fails_to_import(runner: CliRunner, write_profile: WriteProfile) -> None:
    path = write_profile("p", '[plant]\nplugin = "broken"\n')
    fails_with(
        runner,
        ["show", str(path)],
        "plant plugin 'broken'",
        "mpmlctl_no_such_module:Plant",
        "failed to import",
        "ModuleNotFoundError",
    )


@pytest.mark.usefixtures("broken_plugin")
def test_broken_plugin_does_not_hide_the_others(runner: CliRunner) -> None:
    result = runner.invoke(app, ["plugins", "--json"])
    assert result.exit_code == 0
    rows = {r["name"]: r for r in json.loads(result.stdout)}
    assert rows["broken"]["status"] == "broken"
    assert rows["ideal"]["status"] == "ok"
    strict = runner.invoke(app, ["plugins", "--strict"])
    assert strict.exit_code == 2


class ResumeBreakingLearner(DpgLearner):
    """Ignores its checkpoint: a resumed run would start from scratch."""

    def restore(self, state: State) -> None:
        pass


@pytest.fixture
def forgetful_plugin(monkeypatch: pytest.MonkeyPatch) -> None:
    module = types.ModuleType("fake_forgetful_plugin")
    module.ResumeBreakingLearner = ResumeBreakingLearner  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, module.__name__, module)

    def fake(group: str) -> list[EntryPoint]:
        extra = EntryPoint("forgetful", "fake_forgetful_plugin:ResumeBreakingLearner", group)
        return [*entry_points(group=group), extra] if group == "mpmlctl.learners" else list(entry_points(group=group))

    monkeypatch.setattr(registry, "entry_points", fake)


def test_plugins_check_passes_a_conforming_plugin(runner: CliRunner) -> None:
    result = runner.invoke(app, ["plugins", "--check", "dpg"])
    assert result.exit_code == 0, result.output
    assert "learner plugin 'dpg' (entry point mpmlctl_plugins.learners.dpg:DpgLearner" in result.stdout
    assert "passes the conformance checks" in result.stdout


@pytest.mark.usefixtures("forgetful_plugin")
def test_plugins_check_fails_a_plugin_that_breaks_a_resume(runner: CliRunner) -> None:
    fails_with(
        runner,
        ["plugins", "--check", "forgetful"],
        "learner plugin 'forgetful' (entry point fake_forgetful_plugin:ResumeBreakingLearner",
        "fails the conformance check",
        "a fresh instance restored from snapshot() diverges",
    )


def test_plugins_check_of_an_unknown_name(runner: CliRunner) -> None:
    fails_with(runner, ["plugins", "--check", "mmpl"], "no plugin named 'mmpl'", "did you mean 'mpml'")


def test_show_prints_every_field_even_those_that_are_none(runner: CliRunner) -> None:
    shown = json.loads(runner.invoke(app, ["show", "sim-thermal-mpml", "--json"]).stdout)
    assert shown["controller"]["udot_max"] is None and shown["controller"]["max_step_ms"] is None
    assert shown["plant"]["friction"]["initial_temperature"] is None
    result = runner.invoke(app, ["show", "sim-thermal-mpml"])
    assert result.exit_code == 0, result.output
    text = result.stdout.split("\n", 1)[1]  # after the title line: the profile as TOML
    for key in ("controller.udot_max", "controller.max_step_ms", "plant.friction.initial_temperature"):
        assert f"# {key} = none" in text
    assert tomllib.loads(text)["controller"]["plugin"] == "nmpc"  # still a valid profile


def test_show_applies_a_set_inside_a_short_form(runner: CliRunner) -> None:
    result = runner.invoke(app, ["show", "sim-mpml", "--set", "plant.friction.voltage=0.3", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["plant"]["friction"] == {"kind": "coulomb", "voltage": 0.3, "sharpness": 2000.0}


def test_a_non_finite_setting_is_one_line(runner: CliRunner) -> None:
    fails_with(runner, ["show", "sim-mpml", "--set", "controller.horizon_s=nan"], "must be finite, found nan")
