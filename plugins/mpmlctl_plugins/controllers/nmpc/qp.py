"""Condensing of the multiple-shooting QP, for a batch of controllers at once, and its dense solve.

The linearised dynamics dx_{k+1} = A_k dx_k + B_k du_k + d_k with dx_0 = x0 - X_0 give every node as
dx_k = G_k du + c_k (G_k block lower-triangular). Substituting into the Gauss-Newton objective and the
softened path constraints leaves a dense QP in z = (du, s): N*4 control steps (V) and one slack per
node (1 slack unit = 1 rad, 1 rad/s or 0.01 m of violation, see ``ocp.CONSTRAINT_SCALE``).

    min 1/2 z^T H z + g^T z   s.t.  lba <= A z <= uba,  lbz <= z <= ubz

Each softened constraint c_j(x_k) in [lo_j, hi_j] becomes two rows, c/sigma + s_k >= lo/sigma and
c/sigma - s_k <= hi/sigma, so the QP is feasible for any measured state.

Every array of a ``Batch`` has a leading axis over the controllers, and every numpy operation on it
works slice by slice (elementwise, or ``matmul`` on stacks, which calls BLAS once per matrix), so a
controller's QP is bit-identical whatever batch it is condensed in (tested for batches of 1 to 10).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import daqp  # type: ignore[import-not-found, unused-ignore]
import numpy as np
import numpy.typing as npt

from mpmlctl.contracts import FloatArray
from mpmlctl_plugins.controllers.nmpc import ocp
from mpmlctl_plugins.controllers.nmpc.config import NmpcConfig

NX, NU, NR, NC = ocp.NX, ocp.NU, ocp.NR, ocp.NC
BoolArray = npt.NDArray[np.bool_]
INF = 1e30
"""DAQP's stand-in for an absent bound."""
TOLERANCE = 1e-7
"""A dropped row counts as violated beyond this (scaled units)."""


@dataclass
class Qp:
    """One controller's condensed QP, in the control steps du; the slacks and rows are implicit.

    ``H``, ``g``, ``lbz``, ``ubz`` (all C-contiguous, as DAQP needs) are the QP in du alone, which is
    the whole QP when no softened row is active. ``dense`` builds the full QP in z = (du, s).
    """

    condenser: Condenser
    H: FloatArray
    """(4N, 4N), including the Levenberg term."""
    g: FloatArray
    lbz: FloatArray
    ubz: FloatArray
    J: FloatArray
    """(N, 9, 1 + 4N): scaled constraint values at du = 0 (column 0) and their derivatives in du."""
    near: BoolArray
    """(2N*9,) the softened rows within ``row_margin`` of their bound at du = 0 (rows ordered node, side, j)."""
    any_near: bool
    udot_current: FloatArray | None
    """The control-rate rows' value at du = 0 (only with ``udot_max``)."""

    def dense(self) -> tuple[FloatArray, ...]:
        """The full QP in z: H, g, A, lba, uba, lbz, ubz."""
        c = self.condenser
        n, nd, n_z, soft = c.n, c.n_du, c.n_z, c.soft_rows
        H = np.zeros((n_z, n_z))
        H[:nd, :nd] = self.H
        H[nd:, nd:] = c.cfg.slack_l2 * np.eye(n)
        g = np.full(n_z, c.cfg.slack_l1)
        g[:nd] = self.g
        A = np.zeros((c.n_rows, n_z))
        A[:soft] = c.slack_columns
        rows = A[:soft].reshape(n, 2, NC, n_z)
        rows[:, 0, :, :nd] = rows[:, 1, :, :nd] = self.J[:, :, 1:]
        lba, uba = np.full(c.n_rows, -np.inf), np.full(c.n_rows, np.inf)
        lba[:soft].reshape(n, 2, NC)[:, 0] = c.lower - self.J[:, :, 0]
        uba[:soft].reshape(n, 2, NC)[:, 1] = c.upper - self.J[:, :, 0]
        if self.udot_current is not None:
            A[soft:, :nd] = c.diff
            lba[soft:] = -c.udot_limit - self.udot_current
            uba[soft:] = c.udot_limit - self.udot_current
        lbz, ubz = np.zeros(n_z), np.full(n_z, np.inf)
        lbz[:nd], ubz[:nd] = self.lbz, self.ubz
        return H, g, A, lba, uba, lbz, ubz


@dataclass
class Batch:
    """The condensed QPs of a batch of controllers (leading axis B) and what expands their solutions."""

    condenser: Condenser
    H: FloatArray
    g: FloatArray
    lbz: FloatArray
    ubz: FloatArray
    J: FloatArray
    near: BoolArray
    """(B, 2N*9)."""
    any_near: BoolArray
    udot_current: FloatArray | None
    nodes: FloatArray
    """(B, N+1, 8, 1 + 4N): dx_k = nodes[:, k] @ (1, du), the node-state steps."""
    finite: BoolArray
    """(B,): the QP data (H, g, constraint rows and values) is finite."""
    defect: FloatArray
    """(B,): max |F(X_k, U_k) - X_{k+1}| of the iterate (shooting gaps), rad or rad/s."""

    def qp(self, i: int) -> Qp:
        udot = None if self.udot_current is None else self.udot_current[i]
        return Qp(
            self.condenser,
            self.H[i],
            self.g[i],
            self.lbz[i],
            self.ubz[i],
            self.J[i],
            self.near[i],
            bool(self.any_near[i]),
            udot,
        )


class Condenser:
    """Builds the dense QPs of a batch from the stacked ``ocp.linearization`` outputs (numpy).

    The node steps are kept in homogeneous form: node k's rows [dx_k; 1; du_k] as a matrix times
    (1, du) (13 x (1 + 4N), the last five rows constant), so one product per interval with
    [A_k d_k B_k] gives node k+1. One product each then gives the residual and the constraint rows
    with their values at du = 0 in column 0, and one more, [r0 L]^T [r0 L], gives H and g together.
    """

    def __init__(self, cfg: NmpcConfig) -> None:
        n = cfg.intervals
        self.cfg = cfg
        self.n = n
        self.n_du = n * NU
        self.n_z = self.n_du + n
        self.soft_rows = 2 * n * NC
        self.udot_rows = self.n_du if cfg.udot_max is not None else 0
        self.n_rows = self.soft_rows + self.udot_rows
        lower, upper = ocp.constraint_bounds(cfg)
        self.lower, self.upper = lower / ocp.CONSTRAINT_SCALE, upper / ocp.CONSTRAINT_SCALE
        self.slack_columns = np.zeros((self.soft_rows, self.n_z))
        sides = self.slack_columns.reshape(n, 2, NC, self.n_z)
        for k in range(n):
            sides[k, 0, :, self.n_du + k] = 1.0  # c/sigma + s_k >= lo/sigma
            sides[k, 1, :, self.n_du + k] = -1.0  # c/sigma - s_k <= hi/sigma
        if self.udot_rows:
            self.diff = np.eye(self.n_du) - np.eye(self.n_du, k=-NU)
            limit = np.full(self.n_du, cfg.udot_max * cfg.interval_s)  # type: ignore[operator]
            limit[:NU] = cfg.udot_max * cfg.control_period  # type: ignore[operator]
            self.udot_limit = limit
        margin = cfg.row_margin
        self.sign = np.array([-1.0, 1.0])[:, None]
        """Row sides: a lower-side row bounds -value, an upper-side row +value (so both compare with >)."""
        self.near_bound = np.stack((-(self.lower + margin), self.upper - margin))
        self.violation_bound = np.stack((-(self.lower - TOLERANCE), self.upper + TOLERANCE))
        self._buffers: dict[int, _Buffers] = {}

    def _buffers_for(self, b: int) -> _Buffers:
        buffers = self._buffers.get(b)
        if buffers is None:
            buffers = self._buffers[b] = _Buffers(b, self.n)
        return buffers

    def condense(
        self, x0: FloatArray, X: FloatArray, U: FloatArray, u_prev: FloatArray, lin: list[FloatArray]
    ) -> Batch:
        """The QPs at the iterates X (B, N+1, 8), U (B, N, 4) for the measured states x0 (B, 8).

        ``lin`` are the stacked outputs of ``ocp.linearization`` (B, size). The result holds views of
        buffers reused by the next call with the same B.
        """
        b, n, nd = len(x0), self.n, self.n_du
        buffers = self._buffers_for(b)
        blocks = lin[0].reshape(b, n, NX + 1 + NU, NX)
        np.subtract(x0, X[:, 0], out=buffers.start)
        for S_k, node, following in zip(blocks.transpose(1, 0, 3, 2), buffers.nodes_in, buffers.nodes_out, strict=True):
            np.matmul(S_k, node, out=following)  # [A_k d_k B_k] [dx_k; 1; du_k]
        # Objective: weighted residuals [Rj_k r_k] [dx_k; 1]; column 0 is their value at du = 0.
        L = lin[1].reshape(b, n, NX + 1, NR).transpose(0, 1, 3, 2) @ buffers.affine
        Lf = L.reshape(b, n * NR, 1 + nd)
        Ldu = Lf[:, :, 1:]
        H = np.matmul(Ldu.transpose(0, 2, 1), Ldu, out=buffers.H)  # L'L: BLAS syrk, as both are one array
        buffers.H_diagonal += self.cfg.regularization
        g = np.matmul(Ldu.transpose(0, 2, 1), Lf[:, :, :1])[..., 0]
        # Softened path constraints at nodes 1..N (scaled), likewise; column 0 is their value at du = 0.
        J = lin[2].reshape(b, n, NX + 1, NC).transpose(0, 1, 3, 2) @ buffers.affine
        near = (J[:, :, None, :, 0] * self.sign > self.near_bound).reshape(b, self.soft_rows)
        udot_current = None
        if self.udot_rows:
            udot_current = U.reshape(b, nd) @ self.diff.T
            udot_current[:, :NU] -= u_prev
        U_flat = U.reshape(b, nd)
        return Batch(
            self,
            H,
            g,
            -self.cfg.u_max - U_flat,
            self.cfg.u_max - U_flat,
            J,
            near,
            near.any(axis=1),
            udot_current,
            buffers.nodes_x,
            np.isfinite(L.reshape(b, -1) @ buffers.ones_L + J.reshape(b, -1) @ buffers.ones_J),
            lin[3][:, 0],
        )


class _Buffers:
    """A condenser's arrays for one batch size, with the views its loop uses (made once)."""

    def __init__(self, b: int, n: int) -> None:
        nd = n * NU
        # Node k's rows [dx_k; 1; du_k] as a matrix times (1, du); the last five rows are constant.
        homogeneous = np.zeros((b, n + 1, NX + 1 + NU, 1 + nd))
        homogeneous[:, :, NX, 0] = 1.0
        for k in range(n):
            homogeneous[:, k, NX + 1 :, 1 + NU * k : 1 + NU * (k + 1)] = np.eye(NU)
        self.start = homogeneous[:, 0, :NX, 0]
        used = [1 + NU * (k + 1) for k in range(n)]  # c_{k+1} and the columns of du_0 .. du_k
        self.nodes_in = [homogeneous[:, k, :, : used[k]] for k in range(n)]
        self.nodes_out = [homogeneous[:, k + 1, :NX, : used[k]] for k in range(n)]
        self.nodes_x = homogeneous[:, :, :NX]
        self.affine = homogeneous[:, 1:, : NX + 1]
        """[dx_k; 1] of nodes 1..N."""
        self.H = np.zeros((b, nd, nd))
        self.H_diagonal = self.H.reshape(b, nd * nd)[:, :: nd + 1]
        # Sums with these are finite if and only if every entry is (short of overflow, which counts as not).
        self.ones_L = np.ones(n * NR * (1 + nd))
        self.ones_J = np.ones(n * NC * (1 + nd))


class QpResult(NamedTuple):
    z: FloatArray
    success: bool
    iterations: int


class QpSolver:
    """DAQP (dual active set, dense) on one controller's condensed QP, warm-started from its last multipliers.

    Called through its own numpy interface: CasADi's conic interface costs about 0.6 ms per call just
    to convert the 50 x 180 matrices from numpy (measured, docs/nmpc.md).

    Working rows: DAQP's per-call setup grows with the number of rows, and most of the 180 softened
    bound rows are far from active. A row enters the QP only if its constraint is within
    ``cfg.row_margin`` of its bound at du = 0 (``Qp.near``) or was active at the last solve; the
    solution is then checked against every row and the violated ones are added before solving again.
    The result is the solution of the full QP (a dropped row is inactive there, so the reduced
    problem's KKT point is the full one's). Likewise the slack of a node without a working row is
    left out: it only appears in its own penalty and s_k >= 0, so it is 0 at the solution. In closed
    loop almost every QP has no working row: DAQP then solves the 40 control steps under simple
    bounds, on ``Qp.H`` and ``Qp.g`` as they are (the full QP is never built).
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
        self.no_index = np.zeros(0, dtype=np.intp)
        self.sense = np.zeros(n_z + n_rows, dtype=np.int32)
        """Every constraint an inequality (DAQP reads it, does not write it)."""
        self._dual: FloatArray | None = None
        self._rows_active = False
        self.rows_used = 0

    @property
    def dual(self) -> FloatArray | None:
        """Multipliers of the last solve: n_z simple bounds, then all n_rows rows (zero when dropped)."""
        return self._dual

    @dual.setter
    def dual(self, value: FloatArray | None) -> None:
        self._dual = value
        self._rows_active = value is not None and bool(value[self.n_z :].any())

    def reset(self) -> None:
        """Forget the warm start (the next solve starts from an empty active set)."""
        self.dual = None

    def _select(self, qp: Qp) -> BoolArray | None:
        """The working rows, or None when there is none (the common case)."""
        if not (qp.any_near or self._rows_active or self.udot_rows):
            return None
        keep = np.ones(self.n_rows, dtype=bool)
        keep[: self.soft_rows] = qp.near
        if self.dual is not None:
            keep |= self.dual[self.n_z :] != 0.0  # rows active at the last solve stay in
        return keep

    def _reduced(
        self, dense: tuple[FloatArray, ...], rows: npt.NDArray[np.intp]
    ) -> tuple[npt.NDArray[np.intp], list[FloatArray]]:
        """The variables (every du, the slacks of nodes with a working row) and H, g, A, bounds."""
        H, g, A, lba, uba, lbz, ubz = dense
        with_row = np.zeros(self.n_z - self.n_du, dtype=bool)
        with_row[self.row_node[rows[rows < self.soft_rows]]] = True
        variables = np.concatenate((self.du_index, self.n_du + np.flatnonzero(with_row)))
        upper = np.clip(np.concatenate((ubz[variables], uba[rows])), -INF, INF)
        lower = np.clip(np.concatenate((lbz[variables], lba[rows])), -INF, INF)
        return variables, [H[np.ix_(variables, variables)], g[variables], A[np.ix_(rows, variables)], upper, lower]

    def _violated(self, qp: Qp, z1: FloatArray, slacks: bool) -> BoolArray:
        """Every row's violation beyond ``TOLERANCE`` (n_rows,) at z, given as z1 = (1, z).

        Without ``slacks`` every slack in z is 0 (the QP had no working row), so none is subtracted.
        """
        n, nd = self.cfg.intervals, self.n_du
        condenser = qp.condenser
        value = (qp.J.reshape(n * NC, 1 + nd) @ z1[: 1 + nd]).reshape(n, 1, NC)
        excess = value * condenser.sign
        if slacks:
            excess -= z1[1 + nd :, None, None]  # a slack relaxes both sides of its node's rows
        soft: BoolArray = (excess > condenser.violation_bound).reshape(self.soft_rows)
        if qp.udot_current is None:
            return soft
        rate = condenser.diff @ z1[1 : 1 + nd] + qp.udot_current
        return np.concatenate((soft, np.abs(rate) > condenser.udot_limit + TOLERANCE))

    def solve(self, qp: Qp) -> QpResult:
        n = self.n_z
        keep = self._select(qp)
        dense: tuple[FloatArray, ...] | None = None
        iterations = 0
        z1 = np.zeros(1 + n)  # (1, z): the homogeneous form ``Qp.J`` takes
        z1[0] = 1.0
        z = z1[1:]
        for _ in range(self.MAX_ROUNDS):
            if keep is None:  # control steps under (finite) simple bounds only
                variables: slice | npt.NDArray[np.intp] = slice(0, self.n_du)
                rows = self.no_index
                H, g, A, upper, lower = qp.H, qp.g, self.no_rows, qp.ubz, qp.lbz
            else:
                rows = np.flatnonzero(keep)
                dense = dense or qp.dense()
                variables, (H, g, A, upper, lower) = self._reduced(dense, rows)
            dual = None
            if self.cfg.qp_warm_start and self.dual is not None:
                dual = self.dual[variables]
                if keep is not None:
                    dual = np.concatenate((dual, self.dual[n + rows]))
            solution, _, exitflag, info = daqp.solve(
                H, g, A, upper, lower, self.sense[: upper.size], iter_limit=self.cfg.qp_max_iter, dual_start=dual
            )
            iterations += int(info["iterations"])
            z[variables] = solution
            if exitflag != 1 or not math.isfinite(solution.sum()):
                self.dual = None
                return QpResult(z, False, iterations)
            violated = self._violated(qp, z1, keep is not None)
            if keep is not None:
                violated &= ~keep
            if not violated.any():
                lam = info["lam"]
                full = np.zeros(n + self.n_rows)
                full[variables] = lam[: lam.size - rows.size]
                if rows.size:
                    full[n + rows] = lam[lam.size - rows.size :]
                self._dual = full  # (the setter's scan for active rows is only needed with rows)
                self._rows_active = bool(rows.size) and bool(full[n:].any())
                self.rows_used = int(rows.size)
                return QpResult(z, True, iterations)
            keep = violated if keep is None else keep | violated
        self.dual = None
        return QpResult(z, False, iterations)
