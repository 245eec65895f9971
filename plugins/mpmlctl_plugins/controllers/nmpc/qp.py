"""Condensing of the multiple-shooting QP and its dense solve.

The linearised dynamics dx_{k+1} = A_k dx_k + B_k du_k + d_k with dx_0 = x0 - X_0 give every node as
dx_k = G_k du + c_k (G_k block lower-triangular). Substituting into the Gauss-Newton objective and the
softened path constraints leaves a dense QP in z = (du, s): N*4 control steps (V) and one slack per
node (1 slack unit = 1 rad, 1 rad/s or 0.01 m of violation, see ``ocp.CONSTRAINT_SCALE``).

    min 1/2 z^T H z + g^T z   s.t.  lba <= A z <= uba,  lbz <= z <= ubz

Each softened constraint c_j(x_k) in [lo_j, hi_j] becomes two rows, c/sigma + s_k >= lo/sigma and
c/sigma - s_k <= hi/sigma, so the QP is feasible for any measured state.
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp  # type: ignore[import-not-found, unused-ignore]
import numpy as np
import numpy.typing as npt

from mpmlctl.contracts import FloatArray
from mpmlctl_plugins.controllers.nmpc import ocp
from mpmlctl_plugins.controllers.nmpc.config import NmpcConfig

NX, NU, NR, NC = ocp.NX, ocp.NU, ocp.NR, ocp.NC


@dataclass
class Qp:
    """One condensed QP and what is needed to expand its solution to the node states."""

    H: FloatArray
    g: FloatArray
    A: FloatArray
    lba: FloatArray
    uba: FloatArray
    lbz: FloatArray
    ubz: FloatArray
    G: FloatArray
    """(N+1, 8, 4N): node-state sensitivity to du."""
    c: FloatArray
    """(N+1, 8): node-state step at du = 0."""


class Condenser:
    """Builds the dense QP from one ``ocp.linearization`` result (numpy, preallocated buffers)."""

    def __init__(self, cfg: NmpcConfig) -> None:
        n = cfg.intervals
        self.cfg = cfg
        self.n = n
        self.n_du = n * NU
        self.n_z = self.n_du + n
        self.udot_rows = self.n_du if cfg.udot_max is not None else 0
        self.n_rows = 2 * n * NC + self.udot_rows
        T = cfg.interval_s
        weights = np.full(n, T)
        weights[-1] = T / 2  # trapezoid over nodes 1..N; node 0 is fixed and adds a constant
        self.sqrt_w = np.sqrt(weights)
        self.inv_scale = 1.0 / ocp.CONSTRAINT_SCALE
        lower, upper = ocp.constraint_bounds(cfg)
        self.lower, self.upper = lower, upper
        self.G = np.zeros((n + 1, NX, self.n_du))
        self.c = np.zeros((n + 1, NX))
        self.H = np.zeros((self.n_z, self.n_z))
        self.H[self.n_du :, self.n_du :] = cfg.slack_l2 * np.eye(n)
        self.reg = cfg.regularization * np.eye(self.n_du)
        self.g = np.zeros(self.n_z)
        self.g[self.n_du :] = cfg.slack_l1
        self.A = np.zeros((self.n_rows, self.n_z))
        self.lba = np.full(self.n_rows, -np.inf)
        self.uba = np.full(self.n_rows, np.inf)
        for k in range(n):
            lo, hi = self._rows(k)
            self.A[lo, self.n_du + k] = 1.0
            self.A[hi, self.n_du + k] = -1.0
        if self.udot_rows:
            diff = np.eye(self.n_du) - np.eye(self.n_du, k=-NU)
            self.diff = diff
            self.A[2 * n * NC :, : self.n_du] = diff
            limit = np.full(self.n_du, cfg.udot_max * T)  # type: ignore[operator]
            limit[:NU] = cfg.udot_max * cfg.control_period  # type: ignore[operator]
            self.udot_limit = limit
        self.lbz = np.zeros(self.n_z)
        self.ubz = np.full(self.n_z, np.inf)

    def _rows(self, k: int) -> tuple[slice, slice]:
        base = 2 * NC * k
        return slice(base, base + NC), slice(base + NC, base + 2 * NC)

    def condense(
        self,
        x0: FloatArray,
        X: FloatArray,
        U: FloatArray,
        u_prev: FloatArray,
        lin: list[FloatArray],
    ) -> Qp:
        """The QP at the iterate (X (N+1, 8), U (N, 4)) for the measured state ``x0``."""
        n, G, c = self.n, self.G, self.c
        Xn = lin[0].reshape(n, NX)
        S = lin[1].reshape(n, NX + NU, NX).transpose(0, 2, 1)  # (N, 8, 12): [A_k B_k]
        R = lin[2].reshape(n, NR)
        Rj = lin[3].reshape(n, NX, NR).transpose(0, 2, 1)
        Cv = lin[4].reshape(n, NC)
        Cj = lin[5].reshape(n, NX, NC).transpose(0, 2, 1)
        defect = Xn - X[1:]
        c[0] = x0 - X[0]
        for k in range(n):
            Ak = S[k, :, :NX]
            cols = NU * k
            if cols:
                np.matmul(Ak, G[k, :, :cols], out=G[k + 1, :, :cols])
            G[k + 1, :, cols : cols + NU] = S[k, :, NX:]
            c[k + 1] = Ak @ c[k] + defect[k]
        # Objective: residuals r_k + C_k (G_k du + c_k), weighted by sqrt(w_k).
        L = (Rj @ G[1:]) * self.sqrt_w[:, None, None]
        r0 = (R + np.einsum("kij,kj->ki", Rj, c[1:])) * self.sqrt_w[:, None]
        Lf = L.reshape(n * NR, self.n_du)
        nd = self.n_du
        self.H[:nd, :nd] = Lf.T @ Lf + self.reg
        self.g[:nd] = Lf.T @ r0.ravel()
        # Softened path constraints at nodes 1..N.
        JG = (Cj @ G[1:]) * self.inv_scale[None, :, None]
        value = Cv + np.einsum("kij,kj->ki", Cj, c[1:])
        rows = self.A[: 2 * n * NC, :nd].reshape(n, 2, NC, nd)
        rows[:, 0] = JG
        rows[:, 1] = JG
        lba = self.lba[: 2 * n * NC].reshape(n, 2, NC)
        uba = self.uba[: 2 * n * NC].reshape(n, 2, NC)
        lba[:, 0] = (self.lower - value) * self.inv_scale
        uba[:, 1] = (self.upper - value) * self.inv_scale
        if self.udot_rows:
            current = self.diff @ U.ravel()
            current[:NU] -= u_prev
            self.lba[2 * n * NC :] = -self.udot_limit - current
            self.uba[2 * n * NC :] = self.udot_limit - current
        u_max = self.cfg.u_max
        self.lbz[:nd] = -u_max - U.ravel()
        self.ubz[:nd] = u_max - U.ravel()
        return Qp(self.H, self.g, self.A, self.lba, self.uba, self.lbz, self.ubz, G, c)


@dataclass(frozen=True)
class QpResult:
    z: FloatArray
    success: bool
    iterations: int


INF = 1e30
"""DAQP's stand-in for an absent bound."""


class QpSolver:
    """DAQP (dual active set, dense) on the condensed QP, warm-started from the last multipliers.

    Called through its own numpy interface: CasADi's conic interface costs about 0.6 ms per call just
    to convert the 50 x 180 matrices from numpy (measured, docs/nmpc.md).

    Working rows: DAQP's per-call setup grows with the number of rows, and most of the 180 softened
    bound rows are far from active. A row enters the QP only if its constraint is within
    ``cfg.row_margin`` of its bound at du = 0; the solution is then checked against every row and the
    violated ones are added before solving again. The result is the solution of the full QP (a dropped
    row is inactive there, so the reduced problem's KKT point is the full one's).
    """

    MAX_ROUNDS = 4

    def __init__(self, cfg: NmpcConfig, n_z: int, n_rows: int) -> None:
        self.cfg = cfg
        self.n_z = n_z
        self.n_rows = n_rows
        self.udot_rows = n_rows - 2 * cfg.intervals * NC
        self.dual: FloatArray | None = None
        """Multipliers of the last solve: n_z simple bounds, then all n_rows rows (zero when dropped)."""
        self.rows_used = 0

    def reset(self) -> None:
        """Forget the warm start (the next solve starts from an empty active set)."""
        self.dual = None

    def _select(self, qp: Qp) -> npt.NDArray[np.bool_]:
        margin = self.cfg.row_margin
        soft = 2 * self.cfg.intervals * NC
        near = (qp.lba[:soft] > -margin) | (qp.uba[:soft] < margin)
        keep = np.concatenate([near, np.ones(self.udot_rows, dtype=bool)])
        if self.dual is not None:
            keep |= self.dual[self.n_z :] != 0.0  # rows active at the last solve stay in
        return keep

    def solve(self, qp: Qp) -> QpResult:
        n = self.n_z
        keep = self._select(qp)
        upper_z = np.clip(qp.ubz, -INF, INF)
        lower_z = np.clip(qp.lbz, -INF, INF)
        iterations = 0
        for _ in range(self.MAX_ROUNDS):
            rows = np.flatnonzero(keep)
            upper = np.concatenate([upper_z, np.clip(qp.uba[rows], -INF, INF)])
            lower = np.concatenate([lower_z, np.clip(qp.lba[rows], -INF, INF)])
            sense = np.zeros(n + rows.size, dtype=np.int32)
            dual = None
            if self.cfg.qp_warm_start and self.dual is not None:
                dual = np.concatenate([self.dual[:n], self.dual[n + rows]])
            z, _, exitflag, info = daqp.solve(
                qp.H, qp.g, qp.A[rows], upper, lower, sense, iter_limit=self.cfg.qp_max_iter, dual_start=dual
            )
            iterations += int(info["iterations"])
            z = np.asarray(z, dtype=float)
            if exitflag != 1 or not np.all(np.isfinite(z)):
                self.dual = None
                return QpResult(z, False, iterations)
            values = qp.A @ z
            violated: npt.NDArray[np.bool_] = ((values < qp.lba - 1e-7) | (values > qp.uba + 1e-7)) & ~keep
            if not violated.any():
                lam = np.asarray(info["lam"], dtype=float)
                full = np.zeros(n + self.n_rows)
                full[:n] = lam[:n]
                full[n + rows] = lam[n:]
                self.dual = full
                self.rows_used = int(rows.size)
                return QpResult(z, True, iterations)
            keep |= violated
        self.dual = None
        return QpResult(z, False, iterations)
