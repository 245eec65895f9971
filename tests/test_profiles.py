"""Profile validation: finite numbers in every section and every plugin's Config; --set on the resolved profile."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import types
import typing
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel, Field

from mpmlctl import profiles
from mpmlctl.errors import ConfigError
from mpmlctl.profiles import known_profiles, load_profile, profile_from_dict, read_toml
from mpmlctl.registry import Group, available, load_plugin

BUILTIN = {"plants": ("ideal", "pybullet", "dynamixel"), "controllers": ("nmpc",), "learners": ("cal", "mpml", "dpg")}
SECTION = {"plants": "plant", "controllers": "controller", "learners": "learner"}


def refused(raw: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as caught:
        profile_from_dict(raw, "p", "p.toml")
    return str(caught.value)


def float_fields(model: type[BaseModel]) -> list[str]:
    def is_float(annotation: Any) -> bool:
        if annotation is float:
            return True
        origin = typing.get_origin(annotation)
        return origin in (typing.Union, types.UnionType) and float in typing.get_args(annotation)

    return [name for name, field in model.model_fields.items() if is_float(field.annotation)]


def builtin_float_settings() -> list[tuple[Group, str, str]]:
    cases = []
    for group, names in BUILTIN.items():
        for name in names:
            assert name in available(group)
            cases.extend((group, name, key) for key in float_fields(load_plugin(group, name).Config))
    return cases


@pytest.mark.parametrize(("group", "plugin", "key"), builtin_float_settings())
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_every_float_setting_of_every_builtin_plugin_must_be_finite(
    group: Group, plugin: str, key: str, value: float
) -> None:
    section = SECTION[group]
    raw: dict[str, Any] = {"plant": {"plugin": "ideal"}, section: {"plugin": plugin, key: value}}
    if group == "learners":
        raw["controller"] = {"plugin": "nmpc"}
    message = refused(raw)
    assert f"key '{section}.{key}': must be finite, found {value!r}" in message, message


class Gains(BaseModel):
    kp: float = 1.0


class ThirdPartyPlant:
    """Stands for a plugin from another distribution: its Config knows nothing of finiteness."""

    class Config(BaseModel):
        gains: Gains = Field(default_factory=Gains)
        weights: dict[str, float] = Field(default_factory=dict)
        limits: tuple[float, float] = (0.0, 1.0)


def test_nested_values_of_a_third_party_config_must_be_finite(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(profiles, "load_plugin", lambda group, name: ThirdPartyPlant)
    plant: dict[str, Any] = {"plugin": "third-party"}
    assert "key 'plant.gains.kp': must be finite, found nan" in refused({"plant": {**plant, "gains": {"kp": math.nan}}})
    assert "key 'plant.weights.hip': must be finite" in refused({"plant": {**plant, "weights": {"hip": math.inf}}})
    assert "key 'plant.limits.1': must be finite" in refused({"plant": {**plant, "limits": [0.0, math.inf]}})
    assert "key 'plant.limits.0': must be finite, found nan" in refused({"plant": {**plant, "limits": ["NaN", 1.0]}})


def test_a_bounded_setting_given_nan_says_must_be_finite() -> None:
    with pytest.raises(ConfigError, match=r"key 'controller.horizon_s' \(from --set\): must be finite, found nan$"):
        load_profile("sim-mpml", ["controller.horizon_s=nan"])
    with pytest.raises(ConfigError, match=r"key 'plant.shoulder_target' \(from --set\): must be finite, found nan$"):
        load_profile("real-leo", ["plant.shoulder_target=nan"])


@pytest.mark.parametrize("key", ["randomization_amplitude", "episode_duration", "h_high", "zdot_tolerance"])
def test_task_settings_must_be_finite(key: str) -> None:
    message = refused({"plant": {"plugin": "ideal"}, "task": {key: math.inf}})
    assert f"[task]: key 'task.{key}': must be finite, found inf" in message


@pytest.mark.parametrize(
    ("key", "value", "bound"),
    [
        ("randomization_amplitude", 0.6, "less than or equal to 0.5"),
        ("h_high", 0.5, "less than or equal to 0.4"),
        ("fall_pitch", 4.0, "less than or equal to 3.14"),
        ("episode_duration", 1e9, "less than or equal to 3600"),
        ("tolerance", 0.2, "less than or equal to 0.05"),
    ],
)
def test_task_settings_are_bounded(key: str, value: float, bound: str) -> None:
    assert bound in refused({"plant": {"plugin": "ideal"}, "task": {key: value}})


@pytest.mark.parametrize("value", ["0", "-1", "1.5", "true", "some", '"ALL"'])
def test_kept_checkpoints_are_a_count_or_all_and_a_bad_value_says_so(value: str) -> None:
    expected = "key 'training.keep_checkpoints' (from --set): expected a count of 1 or more, or \"all\", found"
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_profile("sim-mpml", [f"training.keep_checkpoints={value}"])
    assert load_profile("sim-mpml", ["training.keep_checkpoints=all"]).training.keep_checkpoints == "all"
    assert load_profile("sim-mpml", ["training.keep_checkpoints=5"]).training.keep_checkpoints == 5


def short_form_profiles() -> list[tuple[str, str]]:
    found = []
    for name, path in known_profiles().items():
        friction = read_toml(path)["plant"].get("friction")
        if isinstance(friction, str):
            found.append((name, friction))
    assert {kind for _, kind in found} == {"none", "coulomb", "thermal"}
    return found


@pytest.mark.parametrize(("name", "kind"), short_form_profiles())
def test_set_reaches_into_a_short_form_of_every_builtin_profile(name: str, kind: str) -> None:
    if kind == "none":
        friction = load_profile(name, ["plant.friction.kind=coulomb"]).resolved()["plant"]["friction"]
        assert friction == {"kind": "coulomb", "voltage": 0.2, "sharpness": 2000.0}
        return
    friction = load_profile(name, ["plant.friction.voltage=0.3"]).resolved()["plant"]["friction"]
    assert friction["kind"] == kind and friction["voltage"] == 0.3
    assert friction == {**load_profile(name).resolved()["plant"]["friction"], "voltage": 0.3}


def test_set_into_a_plain_value_is_still_refused() -> None:
    with pytest.raises(ConfigError, match=r"'steps' is a value, not a table"):
        load_profile("sim-mpml", ["training.steps.x=1"])


def test_show_keeps_none_values_when_asked() -> None:
    profile = load_profile("sim-thermal-mpml")
    data = profile.resolved(keep_none=True)
    assert data["controller"]["udot_max"] is None and data["controller"]["max_step_ms"] is None
    assert data["plant"]["friction"]["initial_temperature"] is None
    assert "udot_max" not in profile.resolved()["controller"]  # the TOML form leaves them out
    assert {"controller.udot_max", "controller.max_step_ms", "plant.friction.initial_temperature"} <= set(
        profile.unset_keys()
    )


BUILD_PACKAGE = """
import sys
from setuptools.dist import Distribution
dist = Distribution()
dist.parse_config_files()
dist.script_name = "setup.py"
dist.get_command_obj("build_py").build_lib = sys.argv[1]
dist.get_command_obj("egg_info").egg_base = sys.argv[1]  # leaves the checkout as it was
dist.run_command("build_py")
"""


def test_a_package_install_carries_every_built_in_profile(tmp_path: Path) -> None:
    """What a wheel (a non-editable install) holds: the packages as setuptools builds them."""
    pytest.importorskip("setuptools")
    root = Path(profiles.__file__).resolve().parents[1]
    build = subprocess.run(
        [sys.executable, "-c", BUILD_PACKAGE, str(tmp_path)], cwd=root, capture_output=True, text=True, timeout=120
    )
    assert build.returncode == 0, build.stderr
    shipped = {p.name for p in (tmp_path / "mpmlctl" / profiles.BUILTIN_DIR.name).glob("*.toml")}
    assert shipped == {p.name for p in profiles.BUILTIN_DIR.glob("*.toml")} and "sim-mpml.toml" in shipped
