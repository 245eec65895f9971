"""What happened inside one learning episode of a run: its seed is trained again up to that episode,
which is then recorded step by step (a run folder keeps each episode's totals, not its trajectory).

Training is deterministic: the same profile and seed give the same episodes, alone or in a lock-step
batch. The replay follows the run's own record: each learning episode ends where the run's
``episodes.csv`` says it ended (an extended run cut one at its old step count), a test pair comes
after the episodes its ``metrics.csv`` has one after, and every episode's totals must equal the row
the run recorded. It then lists the steps of the chosen episode at which a constraint of the NMPC
was violated (a joint past its bound, the centre of mass off the foot) and by how much. With
``--trajectory FILE`` it also writes the episode's trajectory as CSV (the columns of
``mpmlctl.episode.TRAJECTORY_COLUMNS``).

    python docs/examples/replay_episode.py sweeps/fig4-low/runs/coulomb-mpml-cal-sigma0.1/s8 --episode 224
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import track

from mpmlctl.episode import TRAJECTORY_COLUMNS, EpisodeResult
from mpmlctl.leo.params import JOINTS
from mpmlctl.lockstep import run_alone
from mpmlctl.profiles import load_profile
from mpmlctl.runs import RunFolder, read_csv
from mpmlctl.task import constraint_excess
from mpmlctl.training import Trainer, build_loop

TOTALS = ("steps", "switches", "falls", "failures", "violations", "fallbacks")


def replay(run: Path, episode: int) -> EpisodeResult:
    """Learning episode ``episode`` (from 1) of ``run``, recorded, after the episodes before it were
    replayed and checked against the run's record."""
    rows = {int(r["episode"]): r for r in read_csv(run / "episodes.csv")}
    if episode not in rows:
        raise SystemExit(f"error: {run} has no learning episode {episode} (it has 1 to {max(rows, default=0)})")
    tested = {int(r["episode"]) for r in read_csv(run / "metrics.csv")}
    profile = load_profile(str(run / "profile.toml"))
    seed = int(json.loads((run / "run.json").read_text())["seed"])
    loop = build_loop(profile)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            folder = RunFolder.create(Path(tmp) / "replay", profile.to_toml(), {"profile": profile.name, "seed": seed})
            trainer = Trainer(profile, loop, folder, seed=seed, total_steps=0)
            for number in track(range(1, episode), description=f"replaying seed {seed} to episode {episode}"):
                trainer.total_steps = trainer.steps + int(rows[number]["steps"])  # where the run's episode ended
                check(number, run_alone(trainer.learning_episode()), rows[number])
                if number in tested:
                    run_alone(trainer.test_pair())
            limit = int(rows[episode]["steps"])
            steps = loop.episode_steps(trainer.rng, rng=trainer.rng, learn=True, max_steps=limit, record=True)
            result = run_alone(steps)
    finally:
        loop.plant.close()  # also when a replayed episode differs from the record
    check(episode, result, rows[episode])
    return result


def check(episode: int, result: EpisodeResult, row: dict[str, str]) -> None:
    """The replayed totals must be the recorded ones, else the replay shows another run."""
    replayed: dict[str, Any] = {name: getattr(result, name) for name in TOTALS} | {"cost": result.cost}
    recorded: dict[str, Any] = {name: int(row[name]) for name in TOTALS} | {"cost": float(row["cost"])}
    if replayed != recorded:
        raise SystemExit(
            f"error: the replay differs from the run's record at episode {episode}: {replayed} against {recorded}"
        )


def violated_steps(trajectory: np.ndarray) -> list[tuple[int, float, dict[str, float]]]:
    """(step, time s, the constraints exceeded and by how much) at each step with a violation."""
    angles = [TRAJECTORY_COLUMNS.index(f"q_{j}") for j in JOINTS]
    out = []
    for k, row in enumerate(trajectory):
        excess = {name: e for name, e in constraint_excess(row[angles]).items() if e > 0.0}
        if excess:
            out.append((k, float(row[0]), excess))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder (with episodes.csv, profile.toml, run.json)")
    parser.add_argument("--episode", type=int, required=True, help="the learning episode, from 1")
    parser.add_argument("--trajectory", type=Path, help="write the episode's trajectory here (CSV)")
    args = parser.parse_args(argv)
    result = replay(args.run, args.episode)
    trajectory = np.array(result.trajectory)
    print(f"episode {args.episode} replayed: {result.steps} steps, the run's totals exactly (and every earlier one's)")
    steps = violated_steps(trajectory)
    print(f"{len(steps)} steps with a violated constraint")
    for name in ("ankle", "knee", "hip", "com_x"):
        over = [(k, t, e[name]) for k, t, e in steps if name in e]
        if over:
            worst = max(over, key=lambda v: v[2])
            unit = "m" if name == "com_x" else "rad"
            print(
                f"  {name}: {len(over)} steps, {over[0][1]:.2f}-{over[-1][1]:.2f} s,"
                f" at most {worst[2]:.4f} {unit} beyond its bound (at {worst[1]:.2f} s)"
            )
    if args.trajectory is not None:
        with args.trajectory.open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(TRAJECTORY_COLUMNS)
            writer.writerows(trajectory.tolist())


if __name__ == "__main__":
    main(sys.argv[1:])
