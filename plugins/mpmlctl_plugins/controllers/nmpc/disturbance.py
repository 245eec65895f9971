"""An input disturbance in the NMPC's model, estimated online from the model's one-step prediction error.

The NMPC plans with its model under u + d(qdot), joint by joint (V):

    d_j = sum_f theta_fj phi_f(qdot_j),   phi: coulomb tanh(k qdot), viscous qdot, constant 1

After each control step the estimator compares the rates the model predicted under the current
theta with the measured ones and updates theta by recursive least squares with forgetting factor
lambda, linearised about the current estimate (the extended Kalman filter of a random-walk
parameter). Both the error and its sensitivity to theta are mapped to input voltages by the model's
G = d qdot_next / d u over the step, so the measurement is in volts and the constant feature is
decoupled joint by joint: e = G^-1 (qdot_measured - qdot_predicted), H = G^-1 d qdot_next / d theta.

- Offset-free NMPC (``mode = "observer"``, ``features = ["constant"]``, lambda < 1): the estimate follows
  every step and restarts with each episode. It is the observer of a random-walk input disturbance on
  the augmented state (x, d): x is measured, so its gain is the identity, and the gain of d converges
  to 1 - lambda, d <- d + (1 - lambda)(e - d).
- Learned-model NMPC (``mode = "learned"``, ``["coulomb", "viscous", "constant"]``, lambda = 1): a model
  of the mismatch fitted by least squares to the transitions of the learning episodes, kept across
  episodes and frozen in test episodes, as a learner's policy is; in the family of GP-MPC and l4acados.
"""

from __future__ import annotations

from typing import Literal

import casadi as ca
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from mpmlctl.contracts import FloatArray, State
from mpmlctl.leo import params
from mpmlctl.leo.friction import CASADI, NUMPY, Expr
from mpmlctl.leo.integrate import rk4_sensitivities
from mpmlctl_plugins.controllers.nmpc.codegen import NativeFunction, native

Feature = Literal["coulomb", "viscous", "constant"]
JOINTS = 4


class DisturbanceConfig(BaseModel):
    """The ``[controller.disturbance]`` section: what the NMPC estimates and adds to its model's input."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    features: tuple[Feature, ...] = Field(
        ("constant",), min_length=1, description="Features phi of each joint's disturbance, names (no repeats)."
    )
    sharpness: float = Field(20.0, gt=0.0, description="Slope k of the coulomb feature tanh(k qdot), s/rad.")
    forgetting: float = Field(0.9, gt=0.0, le=1.0, description="RLS forgetting factor lambda per control step, 1.")
    prior_variance: float = Field(
        1.0, gt=0.0, description="Initial covariance of each parameter (and its cap), V^2 per feature unit^2."
    )
    mode: Literal["observer", "learned"] = Field(
        "observer",
        description="'observer': updated at every step from the controller's own command, restarted at each"
        " episode (offset-free NMPC); 'learned': updated from the learning episodes' transitions only, kept"
        " across episodes and checkpointed, frozen in test episodes (learned-model NMPC), name.",
    )
    bound: float = Field(
        2.0, gt=0.0, description="|theta| <= bound for every parameter, V per feature unit (a safety cap)."
    )

    @field_validator("features")
    @classmethod
    def _distinct(cls, features: tuple[Feature, ...]) -> tuple[Feature, ...]:
        if len(set(features)) != len(features):
            raise ValueError(f"features must not repeat, got {list(features)}")
        return features

    @property
    def n_params(self) -> int:
        return len(self.features) * JOINTS


def feature_values(cfg: DisturbanceConfig, qdot: Expr) -> list[Expr]:
    """phi_f(qdot) of every feature (numpy arrays or CasADi symbols, elementwise)."""
    ops = CASADI if isinstance(qdot, ca.SX | ca.MX) else NUMPY
    values = {"coulomb": ops.tanh(cfg.sharpness * qdot), "viscous": qdot, "constant": 1.0 + 0.0 * qdot}
    return [values[f] for f in cfg.features]


def disturbed_rhs(rhs: ca.Function, cfg: DisturbanceConfig) -> ca.Function:
    """``rhs(x, u, p) = rhs(x, u + d(qdot; p))`` with p = theta (features x joints, flattened feature-major)."""
    x = ca.SX.sym("x", rhs.size1_in(0))
    u = ca.SX.sym("u", JOINTS)
    p = ca.SX.sym("p", cfg.n_params)
    qdot = x[JOINTS : 2 * JOINTS]
    d = sum(
        (p[JOINTS * f : JOINTS * (f + 1)] * phi for f, phi in enumerate(feature_values(cfg, qdot))),
        start=ca.SX.zeros(JOINTS),
    )
    return ca.Function("leo_rhs_disturbed", [x, u, p], [rhs(x, u + d)], ["x", "u", "p"], ["xdot"])


def step_sensitivities(rhs: ca.Function, period: float, compile: bool) -> NativeFunction:
    """``(x, u, p) -> (x_next, d x_next / d u, d x_next / d p)`` of one control step of ``rhs(x, u, p)``.

    RK4 in the plant's 25 substeps, u and p held over the step (they enter it as one constant input).
    """
    nx, nu, n_p = rhs.size1_in(0), rhs.size1_in(1), rhs.size1_in(2)
    xs, held_in = ca.SX.sym("x", nx), ca.SX.sym("w", nu + n_p)
    held = ca.Function("held", [xs, held_in], [rhs(xs, held_in[:nu], held_in[nu:])])
    x, u, p = ca.MX.sym("x", nx), ca.MX.sym("u", nu), ca.MX.sym("p", n_p)
    x_next, sens = rk4_sensitivities(held, period, params.SUBSTEPS, wrt_state=False)(x, ca.vertcat(u, p))
    outputs = [x_next, sens[:, :nu], sens[:, nu:]]
    return native(ca.Function("step_sensitivities", [x, u, p], outputs), compile)[0]


class DisturbanceEstimator:
    """theta and its covariance; ``observe`` takes one control step of the plant.

    ``rhs`` is the model ``rhs(x, u, p)`` the NMPC plans with (``disturbed_rhs``), ``period`` its control
    period, s.
    """

    def __init__(self, cfg: DisturbanceConfig, rhs: ca.Function, period: float, compile: bool = True) -> None:
        self.cfg = cfg
        self._model = step_sensitivities(rhs, period, compile)
        self.theta = np.zeros((len(cfg.features), JOINTS))
        self.covariance = np.zeros((cfg.n_params, cfg.n_params))
        self.clear()

    def clear(self) -> None:
        """Forget everything: theta 0, covariance at its prior."""
        self.theta[:] = 0.0
        self.covariance[:] = self.cfg.prior_variance * np.eye(self.cfg.n_params)

    @property
    def params(self) -> FloatArray:
        """theta flattened feature-major: the NMPC model's parameter p."""
        return self.theta.ravel()

    def observe(self, x: FloatArray, u: FloatArray, x_next: FloatArray) -> None:
        """One update from the plant's step x --u--> x_next (8 states, 4 V applied). Skips non-finite data."""
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u)) and np.all(np.isfinite(x_next))):
            return
        predicted, du, dp = self._model(x, u, self.params)
        rates = slice(JOINTS, 2 * JOINTS)
        G = du.reshape(len(x), JOINTS, order="F")[rates]
        H = dp.reshape(len(x), self.cfg.n_params, order="F")[rates]
        try:
            with np.errstate(all="ignore"):
                mapped = np.asarray(np.linalg.solve(G, np.c_[x_next[rates] - predicted[rates], H]), dtype=float)
        except np.linalg.LinAlgError:
            return
        if np.all(np.isfinite(mapped)):
            self.update(mapped[:, 1:], mapped[:, 0])

    def update(self, H: FloatArray, e: FloatArray) -> None:
        """RLS with forgetting: the innovation e (4,) V, its sensitivity H (4, parameters) V per unit."""
        lam, P = self.cfg.forgetting, self.covariance
        PHt = P @ H.T
        gain = np.linalg.solve(lam * np.eye(JOINTS) + H @ PHt, PHt.T).T
        self.theta += (gain @ e).reshape(self.theta.shape)
        np.clip(self.theta, -self.cfg.bound, self.cfg.bound, out=self.theta)
        P -= gain @ PHt.T
        P /= lam
        # Forgetting inflates P along unexcited directions (a joint at rest): cap it at the prior.
        cap = self.cfg.prior_variance * self.cfg.n_params
        trace = float(np.trace(P))
        if trace > cap:
            P *= cap / trace

    def snapshot(self) -> State:
        return {"theta": self.theta.copy(), "covariance": self.covariance.copy()}

    def restore(self, state: State) -> None:
        theta = np.asarray(state["theta"], dtype=float)
        covariance = np.asarray(state["covariance"], dtype=float)
        if theta.shape != self.theta.shape or covariance.shape != self.covariance.shape:
            raise ValueError(
                f"disturbance state of shape {theta.shape} / {covariance.shape} does not fit features "
                f"{list(self.cfg.features)}; the checkpoint belongs to another controller configuration"
            )
        self.theta[:], self.covariance[:] = theta, covariance
