"""Export and evaluation of policy files: exact round trip, and every kind of bad file refused."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from mpmlctl.cli import app
from mpmlctl.policy_file import POLICY_PREFIX, _digest
from mpmlctl.profiles import PluginSection


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory, fast_learner_toml: str) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("export")
    profile = root / "fast.toml"
    profile.write_text(fast_learner_toml)
    runner = CliRunner()
    result = runner.invoke(app, ["train", "-p", str(profile), "--steps", "900", "--seed", "5", "--out", str(root)])
    assert result.exit_code == 0, result.output
    (run,) = (root / "fast").iterdir()
    policy = root / "fast.policy"
    result = runner.invoke(app, ["export", str(run), "-o", str(policy)])
    assert result.exit_code == 0, result.output
    return run, policy


def episodes(runner: CliRunner, target: Path, *args: str, drop: tuple[str, ...] = ()) -> list[dict[str, object]]:
    result = runner.invoke(app, ["eval", str(target), "--json", "--jobs", "1", *args])
    assert result.exit_code == 0, result.output
    rows: list[dict[str, object]] = json.loads(result.stdout)["episodes"]
    return [{k: v for k, v in r.items() if k not in ("source", *drop)} for r in rows]


def test_policy_file_reproduces_the_runs_own_test_episodes(trained: tuple[Path, Path], runner: CliRunner) -> None:
    run, policy = trained
    from_policy = episodes(runner, policy)
    assert from_policy == episodes(runner, run, "--rerun")
    unrecorded = ("recorded", "switch_times")  # metrics.csv has no switch times
    assert episodes(runner, policy, drop=unrecorded) == episodes(runner, run, drop=unrecorded)
    last = [line.split(",") for line in (run / "metrics.csv").read_text().splitlines()[-2:]]
    header = (run / "metrics.csv").read_text().splitlines()[0].split(",")
    for row, ep in zip(last, from_policy, strict=True):
        recorded = dict(zip(header, row, strict=True))
        assert int(recorded["switches"]) == ep["switches"]
        cost = recorded["L_u"] or recorded["L_l"]
        assert float(cost) == ep["cost_to_switch"]
        assert float(recorded["rmse"]) == ep["rmse"]


def test_policy_file_is_npz_without_pickle(trained: tuple[Path, Path]) -> None:
    _, policy = trained
    with np.load(policy, allow_pickle=False) as npz:
        assert {"meta", "profile"} <= set(npz.files)
        assert any(name.startswith(POLICY_PREFIX) for name in npz.files)


def test_numpy_only_loader_runs_without_the_training_stack(trained: tuple[Path, Path]) -> None:
    _, policy = trained
    loader = Path(__file__).resolve().parents[1] / "plugins" / "mpmlctl_plugins" / "learners"
    code = f"""
import sys, types, numpy as np
sys.modules['mpmlctl_plugins'] = types.ModuleType('mpmlctl_plugins'); sys.modules['mpmlctl_plugins'].__path__ = []
sys.modules['mpmlctl_plugins.learners'] = types.ModuleType('mpmlctl_plugins.learners')
sys.modules['mpmlctl_plugins.learners'].__path__ = [{str(loader)!r}]
from mpmlctl_plugins.learners.policy import GreedyPolicy
npz = np.load({str(policy)!r}, allow_pickle=False)
policy = GreedyPolicy({{k[7:]: npz[k] for k in npz.files if k.startswith('policy.')}})
u = policy(policy.input(np.array([0.46, -1.19, 1.03, -0.19]), np.zeros(4), 25.0, 0.28))
assert u.shape == (4,) and np.all(np.isfinite(u))
assert not any(m.startswith(('mpmlctl.', 'casadi', 'pybullet', 'pydantic')) for m in sys.modules), sorted(sys.modules)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr


def rewrite(
    policy: Path,
    target: Path,
    change: Callable[[dict[str, np.ndarray], dict[str, object]], None],
    fix_checksum: bool = True,
    profile: bytes | None = None,
) -> Path:
    with np.load(policy, allow_pickle=False) as npz:
        entries = {k: np.array(npz[k]) for k in npz.files}
    meta = json.loads(entries.pop("meta").tobytes())
    arrays = {k[len(POLICY_PREFIX) :]: v for k, v in entries.items() if k.startswith(POLICY_PREFIX)}
    change(arrays, meta)
    toml = entries["profile"].tobytes() if profile is None else profile
    if fix_checksum:
        meta["sha256"] = _digest(arrays, toml)
    buffer = io.BytesIO()
    np.savez(
        buffer,
        meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
        profile=np.frombuffer(toml, np.uint8),
        **{POLICY_PREFIX + k: v for k, v in arrays.items()},
    )
    target.write_bytes(buffer.getvalue())
    return target


def refused(runner: CliRunner, target: Path, *fragments: str) -> str:
    result = runner.invoke(app, ["eval", str(target), "--jobs", "1"])
    assert result.exit_code == 2, result.output
    line = result.stderr.strip()
    assert len(line.splitlines()) == 1 and "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in line, line
    return line


def test_truncated_policy(trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner) -> None:
    _, policy = trained
    cut = tmp_path / "cut.policy"
    cut.write_bytes(policy.read_bytes()[:-200])
    refused(runner, cut, "truncated or corrupted")


def test_corrupted_weights_fail_the_checksum(trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner) -> None:
    def flip(arrays: dict[str, np.ndarray], meta: dict[str, object]) -> None:
        arrays["actor_weights"] = arrays["actor_weights"] + 1e-9

    refused(runner, rewrite(trained[1], tmp_path / "bad.policy", flip, fix_checksum=False), "checksum mismatch")


def test_newer_schema(trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner) -> None:
    def newer(arrays: dict[str, np.ndarray], meta: dict[str, object]) -> None:
        meta["schema"] = 99

    refused(runner, rewrite(trained[1], tmp_path / "new.policy", newer), "schema 99", "upgrade mpmlctl")


def test_other_observation_layout(trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner) -> None:
    def wider(arrays: dict[str, np.ndarray], meta: dict[str, object]) -> None:
        arrays["tile_widths"] = arrays["tile_widths"] * 2

    refused(runner, rewrite(trained[1], tmp_path / "layout.policy", wider), "another observation layout", "tile_widths")


def test_run_without_a_test_episode(
    tmp_path: Path, runner: CliRunner, write_profile: Callable[[str, str], Path], fast_learner_toml: str
) -> None:
    profile = write_profile("slow", fast_learner_toml.replace("test_every_episodes = 2", "test_every_episodes = 1000"))
    result = runner.invoke(app, ["train", "-p", str(profile), "--steps", "2000", "--out", str(tmp_path / "r")])
    assert result.exit_code == 0
    (run,) = (tmp_path / "r" / "slow").iterdir()
    for folder in [run / "final", *(run / "checkpoints").iterdir()]:  # as if killed before the first test pair
        import shutil

        shutil.rmtree(folder)
    refused(runner, run, "no test episode yet", "train them longer, or resume them")


def test_neither_run_nor_policy(tmp_path: Path, runner: CliRunner) -> None:
    refused(runner, tmp_path, "neither a run folder", "nor a policy file")


@pytest.mark.parametrize("name", ["notes.txt", "profile.toml", "empty.policy"])
def test_a_file_that_is_no_policy_never_mentions_unpickling(tmp_path: Path, runner: CliRunner, name: str) -> None:
    text = tmp_path / name
    text.write_text("" if name == "empty.policy" else 'description = "hello"\n')
    line = refused(runner, text, "is not a policy file", "written by 'mpmlctl export'")
    assert "pickle" not in line.lower()
    assert ("--profile" in line) == name.endswith(".toml")


def no_change(arrays: dict[str, np.ndarray], meta: dict[str, object]) -> None:
    pass


def test_embedded_profile_that_is_not_toml(trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner) -> None:
    bad = rewrite(trained[1], tmp_path / "toml.policy", no_change, profile=b"[plant\nplugin = ")
    refused(runner, bad, "embedded profile is not UTF-8 TOML")


def test_embedded_profile_that_is_not_utf8(trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner) -> None:
    bad = rewrite(trained[1], tmp_path / "utf8.policy", no_change, profile=b'description = "\xff\xfe"\n')
    refused(runner, bad, "embedded profile is not UTF-8 TOML")


def test_object_arrays_are_never_loaded(tmp_path: Path, runner: CliRunner) -> None:
    target = tmp_path / "objects.policy"
    buffer = io.BytesIO()
    np.savez(buffer, meta=np.array([{"a": 1}], dtype=object))  # a pickled entry inside a real .npz
    target.write_bytes(buffer.getvalue())
    line = refused(runner, target, "object arrays, which are never loaded")
    assert "allow_pickle" not in line and "unsafe" not in line


# -- export --------------------------------------------------------------------------------------------------------


def export_refused(runner: CliRunner, run: Path, output: Path, *fragments: str) -> None:
    result = runner.invoke(app, ["export", str(run), "-o", str(output)])
    assert result.exit_code == 2, result.output
    line = result.stderr.strip()
    assert len(line.splitlines()) == 1 and "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in line, line


def test_export_creates_missing_parent_folders(trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner) -> None:
    target = tmp_path / "missing" / "dir" / "x.policy"
    result = runner.invoke(app, ["export", str(trained[0]), "-o", str(target)])
    assert result.exit_code == 0, result.output
    assert target.read_bytes() == trained[1].read_bytes()


def test_export_into_an_existing_folder(trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner) -> None:
    export_refused(runner, trained[0], tmp_path, "is a folder", "give a file name", ".policy")


def test_export_where_nothing_can_be_written(trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner) -> None:
    export_refused(runner, trained[0], Path("/proc/x/y.policy"), "/proc/x", "cannot create")
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    export_refused(runner, trained[0], a_file / "y.policy", "is a file, not a folder")


def test_export_over_a_policy_file_replaces_it_and_over_any_other_file_keeps_it(
    trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner
) -> None:
    old = tmp_path / "old.policy"
    old.write_bytes(trained[1].read_bytes()[:100])  # a cut export: not a policy file any more
    notes, metrics = tmp_path / "notes.txt", trained[0] / "metrics.csv"
    notes.write_text("keep me")
    kept = {path: path.read_bytes() for path in (old, notes, metrics)}
    for path in kept:
        export_refused(runner, trained[0], path, f"-o '{path}' exists and is not a readable policy file; it is kept")
    assert {path: path.read_bytes() for path in kept} == kept
    again = tmp_path / "again.policy"
    again.write_bytes(trained[1].read_bytes())
    assert runner.invoke(app, ["export", str(trained[0]), "-o", str(again)]).exit_code == 0


def test_export_builds_no_plant(
    trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner, monkeypatch: pytest.MonkeyPatch
) -> None:
    original = PluginSection.build

    def build(self: PluginSection, group: Any) -> Any:
        assert group != "plants", "export built a plant: on a real-leo run that opens the robot's port"
        return original(self, group)

    monkeypatch.setattr(PluginSection, "build", build)
    result = runner.invoke(app, ["export", str(trained[0]), "-o", str(tmp_path / "x.policy")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "x.policy").read_bytes() == trained[1].read_bytes()


def test_export_of_an_unfinished_run_says_so(trained: tuple[Path, Path], tmp_path: Path, runner: CliRunner) -> None:
    """A run still training (or stopped) exports its newest checkpoint, and the user is told which."""
    import shutil

    from mpmlctl.runs import RunFolder

    run = tmp_path / trained[0].name
    shutil.copytree(trained[0], run)
    shutil.rmtree(run / "final")  # and its last numbered checkpoint: as if killed before the end
    shutil.rmtree(RunFolder(run).checkpoint_folders()[0])
    newest = RunFolder(run).latest_checkpoint()
    assert newest is not None and newest.steps < 900
    result = runner.invoke(app, ["export", str(run), "-o", str(tmp_path / "x.policy")])
    assert result.exit_code == 0, result.output
    flat = " ".join(result.stdout.split())
    assert f"the run has not finished: this is its newest checkpoint, at {newest.steps:,} learning steps" in flat
    done = runner.invoke(app, ["export", str(trained[0]), "-o", str(tmp_path / "y.policy")])
    assert "not finished" not in done.stdout
