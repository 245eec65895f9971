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
    """Builds the dense QP from one ``ocp.linearization`` result (numpy, preallocated buffers).

    The node steps are kept in homogeneous form, Gc[k] = [[c_k, G_k], [1, 0]] (9 x (1 + 4N)), so that
    one product per interval with [A_k d_k] advances both (the B_k blocks are placed beforehand), and
    one batched product gives the residual and constraint rows with their values at du = 0.
    """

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
        self.sqrt_w = np.sqrt(weights)[:, None, None]
        self.inv_scale = (1.0 / ocp.CONSTRAINT_SCALE)[None, :, None]
        lower, upper = ocp.constraint_bounds(cfg)
        self.lower, self.upper = lower / ocp.CONSTRAINT_SCALE, upper / ocp.CONSTRAINT_SCALE
        self.Gc = np.zeros((n + 1, NX + 1, 1 + self.n_du))
        self.Gc[:, NX, 0] = 1.0
        self._B_blocks = self.Gc[1:, :NX, 1:].reshape(n, NX, n, NU)
        self._Ad = np.zeros((n, NX, NX + 1))
        self.gaps = self._Ad[:, :, NX]
        """Shooting gaps F(X_k, U_k) - X_{k+1} of the last condensed iterate (N, 8)."""
        self._k = np.arange(n)
        self.H = np.zeros((self.n_z, self.n_z))
        self.H[self.n_du :, self.n_du :] = cfg.slack_l2 * np.eye(n)
        self.reg = cfg.regularization * np.eye(self.n_du)
        self.g = np.zeros(self.n_z)
        self.g[self.n_du :] = cfg.slack_l1
        self.A = np.zeros((self.n_rows, self.n_z))
        self.lba = np.full(self.n_rows, -np.inf)
        self.uba = np.full(self.n_rows, np.inf)
        soft = 2 * n * NC
        rows = self.A[:soft].reshape(n, 2, NC, self.n_z)
        for k in range(n):
            rows[k, 0, :, self.n_du + k] = 1.0  # c/sigma + s_k >= lo/sigma
            rows[k, 1, :, self.n_du + k] = -1.0  # c/sigma - s_k <= hi/sigma
        self._rows = rows[..., : self.n_du]
        self._lba = self.lba[:soft].reshape(n, 2, NC)
        self._uba = self.uba[:soft].reshape(n, 2, NC)
        if self.udot_rows:
            diff = np.eye(self.n_du) - np.eye(self.n_du, k=-NU)
            self.diff = diff
            self.A[soft:, : self.n_du] = diff
            limit = np.full(self.n_du, cfg.udot_max * T)  # type: ignore[operator]
            limit[:NU] = cfg.udot_max * cfg.control_period  # type: ignore[operator]
            self.udot_limit = limit
        self.lbz = np.zeros(self.n_z)
        self.ubz = np.full(self.n_z, np.inf)

    def condense(
        self,
        x0: FloatArray,
        X: FloatArray,
        U: FloatArray,
        u_prev: FloatArray,
        lin: list[FloatArray],
    ) -> Qp:
        """The QP at the iterate (X (N+1, 8), U (N, 4)) for the measured state ``x0``."""
        n, nd = self.n, self.n_du
        S = lin[1].reshape(n, NX + NU, NX).transpose(0, 2, 1)  # (N, 8, 12): [A_k B_k]
        Rj = lin[3].reshape(n, NX, NR).transpose(0, 2, 1)
        Cj = lin[5].reshape(n, NX, NC).transpose(0, 2, 1)
        Ad = self._Ad  # [A_k d_k] with the shooting gap d_k = F(X_k, U_k) - X_{k+1}
        Ad[:, :, :NX] = S[:, :, :NX]
        np.subtract(lin[0].reshape(n, NX), X[1:], out=Ad[:, :, NX])
        self._B_blocks[self._k, :, self._k, :] = S[:, :, NX:]
        Gc = self.Gc
        Gc[0, :NX, 0] = x0 - X[0]
        for k in range(n):
            used = 1 + NU * k  # c_k and the nonzero columns of G_k
            np.matmul(Ad[k], Gc[k, :, :used], out=Gc[k + 1, :NX, :used])
        Gc = Gc[:, :NX]
        # Objective: residuals r_k + Rj_k (G_k du + c_k), weighted by sqrt(w_k); column 0 is at du = 0.
        L = (Rj @ Gc[1:]) * self.sqrt_w
        r0 = lin[2].reshape(n, NR) * self.sqrt_w[:, :, 0] + L[:, :, 0]
        Lf = L[:, :, 1:].reshape(n * NR, nd)
        np.matmul(Lf.T, Lf, out=self.H[:nd, :nd])
        self.H[:nd, :nd] += self.reg
        np.matmul(Lf.T, r0.ravel(), out=self.g[:nd])
        # Softened path constraints at nodes 1..N (scaled).
        J = (Cj @ Gc[1:]) * self.inv_scale
        value = lin[4].reshape(n, NC) * self.inv_scale[:, :, 0] + J[:, :, 0]
        self._rows[:, 0] = J[:, :, 1:]
        self._rows[:, 1] = J[:, :, 1:]
        np.subtract(self.lower, value, out=self._lba[:, 0])
        np.subtract(self.upper, value, out=self._uba[:, 1])
        if self.udot_rows:
            current = self.diff @ U.ravel()
            current[:NU] -= u_prev
            self.lba[2 * n * NC :] = -self.udot_limit - current
            self.uba[2 * n * NC :] = self.udot_limit - current
        u_max = self.cfg.u_max
        np.subtract(-u_max, U.ravel(), out=self.lbz[:nd])
        np.subtract(u_max, U.ravel(), out=self.ubz[:nd])
        return Qp(self.H, self.g, self.A, self.lba, self.uba, self.lbz, self.ubz, Gc[:, :, 1:], Gc[:, :, 0])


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
    row is inactive there, so the reduced problem's KKT point is the full one's). Likewise the slack
    of a node without a working row is left out: it only appears in its own penalty and s_k >= 0, so
    it is 0 at the solution. In closed loop almost every QP has no working row, and DAQP then solves
    40 variables under simple bounds (~10 us instead of ~45 us with 50 variables and 13 rows).
    """

    MAX_ROUNDS = 4

    def __init__(self, cfg: NmpcConfig, n_z: int, n_rows: int) -> None:
        self.cfg = cfg
        self.n_z = n_z
        self.n_rows = n_rows
        self.n_du = cfg.intervals * NU
        self.soft_rows = 2 * cfg.intervals * NC
        self.udot_rows = n_rows - self.soft_rows
        self.row_node = np.arange(self.soft_rows) // (2 * NC)
        """The node (and so the slack) of each softened row."""
        self.du_index = np.arange(self.n_du)
        self.no_rows = np.zeros((0, self.n_du))
        self.dual: FloatArray | None = None
        """Multipliers of the last solve: n_z simple bounds, then all n_rows rows (zero when dropped)."""
        self.rows_used = 0

    def reset(self) -> None:
        """Forget the warm start (the next solve starts from an empty active set)."""
        self.dual = None

    def _select(self, qp: Qp) -> npt.NDArray[np.bool_]:
        margin = self.cfg.row_margin
        soft = self.soft_rows
        keep = np.ones(self.n_rows, dtype=bool)
        keep[:soft] = (qp.lba[:soft] > -margin) | (qp.uba[:soft] < margin)
        if self.dual is not None:
            keep |= self.dual[self.n_z :] != 0.0  # rows active at the last solve stay in
        return keep

    def _reduced(self, qp: Qp, rows: npt.NDArray[np.intp]) -> tuple[slice | npt.NDArray[np.intp], list[FloatArray]]:
        """The QP's variables (every du, the slacks of nodes with a working row) and H, g, A, bounds."""
        if not rows.size:  # the common case: control steps under (finite) simple bounds only
            du = slice(0, self.n_du)
            return du, [np.ascontiguousarray(qp.H[du, du]), qp.g[du], self.no_rows, qp.ubz[du], qp.lbz[du]]
        soft = rows[rows < self.soft_rows]
        variables = np.r_[self.du_index, self.n_du + np.unique(self.row_node[soft])]
        upper = np.clip(np.concatenate((qp.ubz[variables], qp.uba[rows])), -INF, INF)
        lower = np.clip(np.concatenate((qp.lbz[variables], qp.lba[rows])), -INF, INF)
        H, A = qp.H[np.ix_(variables, variables)], qp.A[np.ix_(rows, variables)]
        return variables, [H, qp.g[variables], A, upper, lower]

    def solve(self, qp: Qp) -> QpResult:
        n = self.n_z
        keep = self._select(qp)
        iterations = 0
        z = np.zeros(n)
        for _ in range(self.MAX_ROUNDS):
            rows = np.flatnonzero(keep)
            variables, (H, g, A, upper, lower) = self._reduced(qp, rows)
            sense = np.zeros(upper.size, dtype=np.int32)
            dual = None
            if self.cfg.qp_warm_start and self.dual is not None:
                dual = np.concatenate((self.dual[variables], self.dual[n + rows]))
            solution, _, exitflag, info = daqp.solve(
                H, g, A, upper, lower, sense, iter_limit=self.cfg.qp_max_iter, dual_start=dual
            )
            iterations += int(info["iterations"])
            z[variables] = solution
            if exitflag != 1 or not np.isfinite(z.sum()):
                self.dual = None
                return QpResult(z, False, iterations)
            values = qp.A @ z
            violated: npt.NDArray[np.bool_] = ((values < qp.lba - 1e-7) | (values > qp.uba + 1e-7)) & ~keep
            if not violated.any():
                lam = np.asarray(info["lam"], dtype=float)
                full = np.zeros(n + self.n_rows)
                full[variables] = lam[: lam.size - rows.size]
                full[n + rows] = lam[lam.size - rows.size :]
                self.dual = full
                self.rows_used = int(rows.size)
                return QpResult(z, True, iterations)
            keep |= violated
        self.dual = None
        return QpResult(z, False, iterations)
