"""Configuration of the NMPC controller (FACTS section 4 defaults)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from mpmlctl.contracts import FloatArray
from mpmlctl.leo import params
from mpmlctl.leo.friction import NoFriction, StatelessFriction
from mpmlctl_plugins.controllers.nmpc.disturbance import DisturbanceConfig


def _four(values: FloatArray) -> tuple[float, float, float, float]:
    return (float(values[0]), float(values[1]), float(values[2]), float(values[3]))


class Weights(BaseModel):
    """Least-squares residual weights: r = [w_h (h - h_ref), w_c (x_c - x_sc), w_p (pitch - 0.3), w_r qdot]."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    height: float = Field(50.0, ge=0.0, description="Per metre of root-height error, 1/m.")
    com: float = Field(100.0, ge=0.0, description="Per metre of CoM x error from x_sc = 0.0405 m, 1/m.")
    pitch: float = Field(50.0, ge=0.0, description="Per radian of torso-pitch error from 0.30 rad, 1/rad.")
    rate: float = Field(3.0, ge=0.0, description="Per rad/s of each of the four joint rates, s/rad.")


class NmpcConfig(BaseModel):
    """The ``[controller]`` section for ``plugin = "nmpc"``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    horizon_s: float = Field(1.0, gt=0.0, le=5.0, description="Prediction horizon, s.")
    intervals: int = Field(10, ge=1, le=50, description="Multiple-shooting intervals over the horizon, 1.")
    integrator: Literal["radau", "rk4"] = Field(
        "radau",
        description="Per-interval integrator: 'radau' (2-stage Radau IIA, L-stable, order 3) or 'rk4' "
        "(explicit; needs steps <= ~10 ms on this stiff model), name.",
    )
    integrator_steps: int = Field(
        2, ge=1, le=50, description="Integrator steps per shooting interval (rk4 needs >= 10 at 0.1 s), 1."
    )
    newton_iterations: int = Field(
        3, ge=1, le=20, description="Simplified Newton iterations per Radau step (ignored by rk4), 1."
    )
    newton_tolerance: float | None = Field(
        2.0,
        gt=0.0,
        description="Radau only: when an interval's last simplified-Newton correction (times the step) exceeds "
        "this, the iterate is linearised again with 4x the integrator steps and one more Newton iteration "
        "(None = never), rad/s.",
    )
    init_iterations: int = Field(10, ge=0, le=200, description="RTI iterations at episode start (reset), 1.")
    control_period: float = Field(
        params.CONTROL_PERIOD, gt=0.0, description="Time between two act() calls, used by the shift, s."
    )
    shift: Literal["interpolate", "none"] = Field(
        "interpolate",
        description="Warm start between steps: move the plan forward by control_period along the grid "
        "(linear interpolation between nodes) or keep it as is, name.",
    )
    u_max: float = Field(params.NMPC_VOLTAGE_LIMIT, gt=0.0, description="Control bound |u| <= u_max, V.")
    udot_max: float | None = Field(
        None, gt=0.0, description="Optional bound on the control rate |du/dt|, V/s (paper: 10; None = off)."
    )
    rate_max: float = Field(params.RATE_LIMIT, gt=0.0, description="Joint-rate bound |qdot| <= rate_max, rad/s.")
    q_lower: tuple[float, float, float, float] = Field(
        _four(params.Q_LOWER), description="Lower joint-angle bounds (ankle, knee, hip, arm), rad."
    )
    q_upper: tuple[float, float, float, float] = Field(
        _four(params.Q_UPPER), description="Upper joint-angle bounds (ankle, knee, hip, arm), rad."
    )
    weights: Weights = Field(default_factory=Weights, description="Residual weights (units per field).")
    slack_l1: float = Field(
        1000.0, gt=0.0, description="Linear penalty on a state-bound slack (exact penalty), per unit of slack, 1."
    )
    slack_l2: float = Field(100.0, gt=0.0, description="Quadratic penalty on a state-bound slack, 1.")
    regularization: float = Field(1e-6, ge=0.0, description="Levenberg term on the control step du (not on u), 1/V^2.")
    qp_warm_start: bool = Field(True, description="Start DAQP from the previous step's multipliers (active set), flag.")
    row_margin: float = Field(
        0.5,
        ge=0.0,
        description="A softened bound row enters the QP when within this of its bound at du = 0 (others "
        "are checked after the solve and added if violated), slack units (rad, rad/s, 0.01 m).",
    )
    qp_max_iter: int = Field(200, ge=1, description="QP solver iteration limit, 1.")
    max_step_ms: float | None = Field(
        None,
        gt=0.0,
        description="Time-out of one act() call, ms: a slower step is discarded and the shifted previous "
        "plan is used (None = off, which keeps closed loops deterministic).",
    )
    compile: bool = Field(True, description="Generate and compile C for the linearisation (else CasADi VM).")
    model_friction: StatelessFriction = Field(
        default_factory=NoFriction,
        description="Friction law of the NMPC's own model: 'none' (the idealized model) or a coulomb model "
        "(the friction-aware 'oracle' NMPC when it matches the plant's), model.",
    )
    disturbance: DisturbanceConfig | None = Field(
        None,
        description="An input disturbance d(qdot) in the model, estimated online from the one-step prediction "
        "error: offset-free NMPC or learned-model NMPC (None = off), section.",
    )

    @model_validator(mode="after")
    def _check(self) -> NmpcConfig:
        for lo, hi in zip(self.q_lower, self.q_upper, strict=True):
            if not lo < hi:
                raise ValueError(f"q_lower must be below q_upper joint by joint, got {self.q_lower} / {self.q_upper}")
        if self.control_period > self.horizon_s / self.intervals:
            raise ValueError(
                f"control_period ({self.control_period} s) must not exceed the interval "
                f"({self.horizon_s / self.intervals} s); raise intervals or lower control_period"
            )
        return self

    @property
    def learns(self) -> bool:
        """The controller keeps learning across episodes (its model): it can be trained without a learner."""
        return self.disturbance is not None and self.disturbance.mode == "learned"

    @property
    def variant(self) -> str:
        """What sets this NMPC apart from the paper's, for tables ("" for the paper's)."""
        parts = []
        if self.model_friction.kind != "none":
            parts.append(f"{self.model_friction.voltage:g} V friction model")
        if self.disturbance is not None:
            parts.append("learned model" if self.learns else "offset-free")
        return ", ".join(parts)

    @property
    def refined(self) -> NmpcConfig:
        """The integrator that ``newton_tolerance`` falls back to: 4x the steps, one more Newton iteration."""
        return self.model_copy(
            update={"integrator_steps": 4 * self.integrator_steps, "newton_iterations": self.newton_iterations + 1}
        )

    @property
    def interval_s(self) -> float:
        """Length of one shooting interval, s."""
        return self.horizon_s / self.intervals
