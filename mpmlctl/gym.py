"""``mpmlctl/Leo-v0``: the closed loop of a profile as a Gymnasium environment, with the agent in the learner's seat.

The environment drives the core's own episode generator (``Loop.episode_steps``): it makes the plant
steps and nominal actions the loop asks for, answers the loop's request for a learner action with the
agent's action, and turns the loop's ``StepReport`` into observation, reward, termination and info. The
observation, the action bound and the reward are those of the profile's learner (``SignalLearner``),
which never acts or learns itself here. ``docs/gym.md`` has the tables.

Gymnasium 1.x has no plugin entry points any more; importing this module registers the id::

    import gymnasium
    env = gymnasium.make("mpmlctl.gym:mpmlctl/Leo-v0", profile="sim-mpml")  # imports this module first
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from mpmlctl.contracts import FloatArray, SignalLearner
from mpmlctl.episode import EpisodeSteps, StepReport
from mpmlctl.errors import ActionError, ConfigError
from mpmlctl.leo import params
from mpmlctl.lockstep import Call, make_call
from mpmlctl.plugin_errors import joint_vector_problem
from mpmlctl.profiles import load_profile
from mpmlctl.training import build_loop

ENV_ID = "mpmlctl/Leo-v0"
RESET_OPTIONS = ("pose",)


class InvalidActionError(ActionError, gymnasium.error.InvalidAction):
    """An action that is not 4 finite voltages; nothing reached the plant."""


class LeoEnv(gymnasium.Env[FloatArray, FloatArray]):
    """Leo squatting under a profile's plant and nominal controller; the action is the learner's compensation (V).

    ``profile`` is a profile name or a .toml path; ``overrides`` are ``--set`` values such as
    ``"plant.friction.voltage=0.3"``. ``loop`` is the core's closed loop the environment steps.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (Gymnasium's class attribute)

    def __init__(self, profile: str = "sim-mpml", overrides: Sequence[str] = (), render_mode: None = None) -> None:
        if render_mode is not None:
            raise gymnasium.error.UnsupportedMode(f"mpmlctl/Leo-v0 renders nothing; got render_mode={render_mode!r}")
        self.profile = load_profile(profile, overrides)
        self.loop = build_loop(self.profile)
        learner = self.loop.learner
        if not isinstance(learner, SignalLearner):
            self.loop.plant.close()
            raise ConfigError(f"profile '{self.profile.name}': {self._no_signal()}")
        self._learner: SignalLearner = learner
        config = self.loop.task.config
        limit = learner.action_limit
        self.action_space = spaces.Box(-limit, limit, shape=(params.N_JOINTS,), dtype=np.float64)
        low, high = learner.state_bounds(config.h_low, config.h_high)
        self.observation_space = spaces.Box(low, high, dtype=np.float64)
        self._episode: EpisodeSteps | None = None
        self._ask: Call | None = None
        """The loop's pending request for a learner action: (obs, h_ref, u_nominal, rng)."""

    # --- the Gymnasium API ---------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        """A new episode; its start pose drawn with ``np_random`` as training draws it, or ``options={"pose": 0|1}``."""
        super().reset(seed=seed)
        start = self._start(options or {})
        self._end_episode()
        self._episode = self.loop.episode_steps(start, rng=None, learn=False)
        self._resume(None)
        if self._ask is None:
            raise RuntimeError("the episode loop ended before its first action")
        obs, h_ref, u_nominal = self._ask.args[:3]
        pose = 0 if h_ref == self.loop.task.config.h_high else 1
        return self._learner.state_input(obs, h_ref), {"pose": pose, "h_ref": h_ref, "u_nominal": u_nominal.copy()}

    def step(self, action: FloatArray) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        if self._ask is None:
            raise gymnasium.error.ResetNeeded("mpmlctl/Leo-v0: the episode has ended (or not begun); call reset()")
        report = self._resume(self._checked(action))
        if report is None:
            raise RuntimeError("the episode loop made a step without reporting it")
        t, outcome = report.transition, report.outcome
        reward = float(self._learner.reward(t))
        info: dict[str, Any] = {
            "time": t.next_obs.time,
            "h_ref": t.next_h_ref,
            "cost": outcome.cost,
            "mismatch": t.mismatch,
            "switched": outcome.switched,
            "fell": outcome.fell,
            "violation": outcome.violation,
            "switches": report.so_far.switches,
            "violations": report.so_far.violations,
            "fallbacks": report.so_far.fallbacks,
        }
        if outcome.done:
            if self._ask is not None:  # after its last step the loop still asks; that action is never applied
                self._resume(np.zeros(params.N_JOINTS))
            info["episode_result"] = report.so_far
        elif self._ask is not None:
            info["u_nominal"] = self._ask.args[2].copy()
        return self._learner.state_input(t.next_obs, t.next_h_ref), reward, outcome.failed, outcome.timeout, info

    def close(self) -> None:
        """End the episode and close the plant (on hardware: torque off). Idempotent."""
        self._end_episode()
        self.loop.plant.close()

    def _no_signal(self) -> str:
        if self.profile.learner is None:
            return (
                "no [learner] section, and the environment takes its observation, action bound and reward from the"
                ' learner; add one, for example overrides=["learner.plugin=mpml"]'
            )
        return (
            f"learner '{self.profile.learner.plugin}' lacks state_input, state_bounds, action_limit or reward"
            " (mpmlctl.contracts.SignalLearner), which give the environment its observation, action bound and"
            " reward; use cal, mpml or dpg"
        )

    # --- driving the loop ----------------------------------------------------------------------

    def _resume(self, value: Any) -> StepReport | None:
        """Send ``value`` to the loop and make its calls until it asks for a learner action (``_ask``) or
        ends; return the last step it reported on the way."""
        episode, self._ask = self._episode, None
        if episode is None:
            raise RuntimeError("no episode to resume")
        report = None
        try:
            item = episode.send(value)
            while True:
                if isinstance(item, StepReport):
                    report = item
                    item = episode.send(None)
                elif item.target is self._learner and item.method == "act":
                    self._ask = item
                    return report
                else:
                    item = episode.send(make_call(item))
        except StopIteration:
            self._episode = None
        return report

    def _end_episode(self) -> None:
        if self._episode is not None:
            self._episode.close()
        self._episode, self._ask = None, None

    def _start(self, options: Mapping[str, Any]) -> int | np.random.Generator:
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"reset: unknown option {unknown[0]!r}; the only option is 'pose' (0 sitting, 1 standing)")
        pose = options.get("pose")
        if pose is None:
            return self.np_random
        if isinstance(pose, bool) or pose not in (0, 1):
            raise ValueError(f"reset: options['pose'] must be 0 (sitting) or 1 (standing), got {pose!r}")
        return int(pose)

    def _checked(self, action: Any) -> FloatArray:
        """``action`` as float64 within the action space, clipped to it as the learners clip their own."""
        try:
            a = np.array(action, dtype=np.float64)  # a copy: the loop keeps it, the caller may reuse theirs
        except (TypeError, ValueError) as exc:
            raise InvalidActionError(f"mpmlctl/Leo-v0: the action must be 4 voltages (V), got {action!r}") from exc
        problem = joint_vector_problem(a)
        if problem is not None:
            raise InvalidActionError(f"mpmlctl/Leo-v0: the action is {problem}; nothing was applied")
        limit = self._learner.action_limit
        return np.minimum(np.maximum(a, -limit), limit)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="mpmlctl.gym:LeoEnv")
