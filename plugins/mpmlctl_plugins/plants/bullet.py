"""Leo in PyBullet: the URDF generated from ``mpmlctl.leo.params``, foot fixed, motors as joint torques.

Bullet integrates with its own semi-implicit Euler at 1.2 ms, 25 substeps per 0.03 s control step
in one ``stepSimulation`` call (``numSubSteps = 25``). The voltage motor model and friction are
recomputed before every substep by a compiled PyBullet plugin (``bullet_motors.py``) in Bullet's
pre-tick callback (TORQUE_CONTROL), with the default velocity motors, link damping and joint damping
switched off.

Semi-implicit Euler is the leapfrog (Stormer-Verlet) scheme with Bullet's rates living half a
substep behind its angles. Read that way, the angles become second-order accurate when
(1) velocity-dependent torques (back-EMF, Coriolis) use the rates at the angles' time,
    v + (v - v_prev) / 2 (Bullet's own Coriolis torque is swapped via two inverse-dynamics calls);
(2) the first substep after a reset is a half kick (motor torque averaged with the gravity torque);
(3) the first substep after a zero-order-hold jump averages the old and new voltage's torque;
(4) the reported rates are synchronised as in (1).
The friction's tanh (slope 2000 s/rad, far beyond any explicit stability limit at 1.2 ms) is
evaluated at Bullet's own rates: extrapolating them amplifies the stick-phase chatter.
Without these corrections Bullet's first-order error against the RK4 model reaches 4e-3 rad in 0.3 s
under random voltages; with them it is a few 1e-4 rad. Bullet's built-in joint damping and PD
plugin cannot carry (1): see ``docs/model.md``.
"""

from __future__ import annotations

import contextlib
import ctypes
from pathlib import Path
from typing import ClassVar

import numpy as np
import pybullet as pb
from pydantic import BaseModel, Field

from mpmlctl.contracts import FloatArray, Observation, State
from mpmlctl.errors import RunError
from mpmlctl.leo import params, urdf
from mpmlctl.leo.actuation import validate_action, validate_pose
from mpmlctl_plugins.plants.bullet_motors import POSTFIX, MotorState, build_plugin
from mpmlctl_plugins.plants.ideal import IdealPlantConfig


class BulletPlantConfig(IdealPlantConfig):
    """The ``[plant]`` section for ``plugin = "pybullet"``: the ideal plant's settings and a GUI switch."""

    gui: bool = Field(False, description="Open the PyBullet GUI (needs a display) instead of DIRECT mode.")


class BulletPlant:
    """PyBullet simulation of Leo with the voltage motor model applied as joint torques."""

    Config: ClassVar[type[BaseModel]] = BulletPlantConfig

    def __init__(self, config: BulletPlantConfig) -> None:
        self.config = config
        self.dt = params.CONTROL_PERIOD
        self.realtime = False
        self.teleports = True
        self._thermal = config.friction.n_states == 4
        plugin = build_plugin(config.friction)
        self._client = pb.connect(pb.GUI if config.gui else pb.DIRECT)
        if self._client < 0:
            raise RunError("pybullet: could not connect (GUI needs a display; set gui = false)")
        self._closed = False
        cid = self._client
        pb.setGravity(0.0, 0.0, -params.GRAVITY, physicsClientId=cid)
        pb.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSubSteps=params.SUBSTEPS, physicsClientId=cid)
        self._body = pb.loadURDF(
            str(urdf.urdf_path()),
            basePosition=urdf.BASE_POSITION,
            useFixedBase=True,
            flags=pb.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=cid,
        )
        self._joints = list(range(pb.getNumJoints(self._body, physicsClientId=cid)))
        if len(self._joints) != 4:
            raise RunError(f"pybullet: the generated URDF has {len(self._joints)} joints, expected 4")
        for link in [-1, *self._joints]:
            pb.changeDynamics(
                self._body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0, physicsClientId=cid
            )
        pb.setJointMotorControlArray(
            self._body, self._joints, pb.VELOCITY_CONTROL, forces=[0.0] * 4, physicsClientId=cid
        )
        if config.gui:  # frame the 0.4 m robot instead of the default 5 m view of the origin
            pb.resetDebugVisualizerCamera(0.8, 0.0, -10.0, [0.04, 0.0, 0.2], physicsClientId=cid)
        self._motors = self._attach_motors(plugin)
        self._time = 0.0
        self.reset(params.SITTING)

    def _attach_motors(self, plugin: Path) -> MotorState:
        """Load the motor plugin into this client and hand it the state it shares with the plant."""
        cid = self._client
        motors = MotorState(body=self._body, h=params.SUBSTEP)
        info = [pb.getJointInfo(self._body, j, physicsClientId=cid) for j in self._joints]
        motors.angle_index[:] = [i[3] for i in info]
        motors.rate_index[:] = [i[4] for i in info]
        friction = self.config.friction
        motors.temperature[:] = friction.initial_state() if self._thermal else [params.AMBIENT_TEMPERATURE] * 4
        plugin_id = pb.loadPlugin(str(plugin), POSTFIX, physicsClientId=cid)
        if plugin_id < 0:
            raise RunError(f"pybullet: could not load the motor plugin {plugin} (built for another pybullet?)")
        pb.executePluginCommand(plugin_id, str(ctypes.addressof(motors)), physicsClientId=cid)
        return motors

    @property
    def body(self) -> int:
        """PyBullet body id of the robot (for tests and the GUI)."""
        return int(self._body)

    @property
    def client(self) -> int:
        """PyBullet physics client id."""
        return int(self._client)

    def _observation(self) -> Observation:
        states = pb.getJointStates(self._body, self._joints, physicsClientId=self._client)
        q = np.array([s[0] for s in states])
        rates = np.array([s[1] for s in states])
        if not self._motors.first:  # synchronise with the angles: half a substep ahead
            rates += 0.5 * (rates - np.array(self._motors.rate_prev))
        return Observation(q=q, qdot=rates, temperature=float(self._motors.temperature[1]), time=self._time)

    def reset(self, q: FloatArray) -> Observation:
        self._check_open()
        pose = validate_pose(q)
        for j in self._joints:
            pb.resetJointState(self._body, j, float(pose[j]), 0.0, physicsClientId=self._client)
        self._motors.rest_torque[:] = pb.calculateInverseDynamics(
            self._body, pose.tolist(), [0.0] * 4, [0.0] * 4, physicsClientId=self._client
        )
        self._motors.first = 1
        self._time = 0.0
        return self._observation()

    def step(self, u: FloatArray) -> Observation:
        self._check_open()
        volts = validate_action(u, self.config.voltage_limit).tolist()
        motors = self._motors
        motors.volts[:] = volts
        motors.tick = 0
        pb.stepSimulation(physicsClientId=self._client)
        if motors.error:
            raise RunError(f"pybullet: the motor plugin failed (error {motors.error}); create a new plant")
        motors.volts_prev[:] = volts
        self._time += self.dt
        return self._observation()

    def snapshot(self) -> State:
        """Motor temperatures (degC), which survive episode resets."""
        return {"temperature": np.array(self._motors.temperature[:], dtype=float)}

    def restore(self, state: State) -> None:
        temperature = np.asarray(state.get("temperature", np.empty(0)), dtype=float)
        if temperature.shape != (4,) or not np.all(np.isfinite(temperature)):
            raise RunError(f"pybullet plant: snapshot needs 'temperature' of 4 finite values, got {temperature!r}")
        if self._thermal:
            self._motors.temperature[:] = temperature.tolist()

    def _check_open(self) -> None:
        if self._closed:
            raise RunError("pybullet plant is closed; create a new plant")

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            pb.disconnect(physicsClientId=self._client)

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # at interpreter shutdown pybullet may be gone already
            self.close()
