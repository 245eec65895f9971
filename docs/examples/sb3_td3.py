"""Train a Stable-Baselines3 TD3 agent as the compensator in mpmlctl/Leo-v0, tested like the built-in learners.

    pip install -e '.[sb3]'
    python docs/examples/sb3_td3.py --profile coulomb-mpml --steps 200000 --minutes 35 --out runs/sb3-td3

Every ``--test-every`` steps the agent is tested greedily from both start poses (sitting, standing), as
``mpmlctl train`` tests CAL and MPML, and the two rows (the columns of a run's metrics.csv: squats,
L_u, L_l, falls, ...) are appended to OUT/metrics.csv. The agent acts in [-1, 1]; the compensation is
``--scale`` times that, in V (the environment's own bound is +-10.7745 V).
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

import mpmlctl.gym  # noqa: F401 (registers mpmlctl/Leo-v0)
from mpmlctl.training import METRIC_COLUMNS, POSES, metric_row


def compensator_env(profile: str, overrides: list[str], scale: float) -> gymnasium.Env[Any, Any]:
    env = gymnasium.make("mpmlctl/Leo-v0", profile=profile, overrides=overrides)
    agent_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float64)
    return gymnasium.wrappers.TransformAction(env, lambda a: scale * np.asarray(a, dtype=np.float64), agent_space)


def test_pair(model: TD3, env: gymnasium.Env[Any, Any], step: int, episode: int) -> list[dict[str, Any]]:
    """One greedy episode from each start pose; the rows training writes to metrics.csv."""
    rows = []
    for pose in POSES:
        obs, _ = env.reset(options={"pose": pose})
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                rows.append(metric_row(step, episode, info["episode_result"]))
                break
    return rows


class TestPairs(BaseCallback):
    """A greedy test pair every ``every`` steps; stops training after ``minutes`` of wall time."""

    def __init__(self, env: gymnasium.Env[Any, Any], every: int, minutes: float, out: Path) -> None:
        super().__init__()
        self.test_env, self.every, self.deadline = env, every, time.monotonic() + 60.0 * minutes
        self.out = out
        self.rows: list[dict[str, Any]] = []
        self.started = time.monotonic()

    def test(self) -> None:
        rows = test_pair(self.model, self.test_env, self.num_timesteps, self.model._episode_num)
        self.rows.extend(rows)
        with (self.out / "metrics.csv").open("w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
            writer.writeheader()
            writer.writerows(self.rows)
        minutes = (time.monotonic() - self.started) / 60.0
        squats = " ".join(f"{r['squats']:.1f}" for r in rows)
        print(f"step {self.num_timesteps}: squats {squats} (sitting, standing), {minutes:.1f} min", flush=True)

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            self.test()
        return time.monotonic() < self.deadline


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--profile", default="coulomb-mpml")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="a profile override")
    parser.add_argument("--steps", type=int, default=200_000, help="plant steps of training at most")
    parser.add_argument("--minutes", type=float, default=35.0, help="wall-time budget of the training")
    parser.add_argument("--test-every", type=int, default=10_000)
    parser.add_argument("--scale", type=float, default=1.0, help="V of compensation per unit of agent action")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/sb3-td3"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)

    env = compensator_env(args.profile, args.overrides, args.scale)
    test_env = compensator_env(args.profile, args.overrides, args.scale)
    model = TD3(
        "MlpPolicy",
        env,
        gamma=0.97,  # MPML's discount per 0.03 s step
        learning_starts=1_000,
        batch_size=256,
        action_noise=NormalActionNoise(np.zeros(4), np.full(4, 0.1)),
        policy_kwargs={"net_arch": [128, 128]},
        seed=args.seed,
        verbose=0,
    )
    pairs = TestPairs(test_env, args.test_every, args.minutes, args.out)
    model.learn(total_timesteps=args.steps, callback=pairs)
    if not pairs.rows or pairs.rows[-1]["step"] != model.num_timesteps:
        pairs.test()
    model.save(args.out / "td3")
    env.close()
    test_env.close()


if __name__ == "__main__":
    main()
