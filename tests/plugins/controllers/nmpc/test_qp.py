"""The QP with working rows solves the full condensed QP."""

from __future__ import annotations

import numpy as np
from mpmlctl_plugins.controllers.nmpc import NmpcController
from mpmlctl_plugins.controllers.nmpc.qp import QpSolver

from mpmlctl.leo import params

from .conftest import observation


def _qp_near_the_knee_bound(controller: NmpcController) -> tuple[QpSolver, object]:
    x = np.r_[params.STANDING, np.zeros(4)]
    controller.reset(observation(x), params.H_LOW)
    x[1] = -0.03  # knee 1 cm below its upper bound ...
    x[5] = 3.0  # ... and moving towards it
    rti = controller.rti
    lin = rti.batched([rti.inputs(x, params.H_HIGH)])[0]
    return rti.qp, rti.condenser.condense(x, rti.X, rti.U, rti.u_prev, lin)


def test_working_rows_give_the_full_solution(controller: NmpcController) -> None:
    solver, qp = _qp_near_the_knee_bound(controller)
    full = QpSolver(controller.config.model_copy(update={"row_margin": 1e9}), solver.n_z, solver.n_rows)
    working = QpSolver(controller.config, solver.n_z, solver.n_rows)
    a, b = full.solve(qp), working.solve(qp)  # type: ignore[arg-type]
    assert a.success and b.success
    assert full.rows_used == solver.n_rows
    assert 0 < working.rows_used < solver.n_rows
    np.testing.assert_allclose(b.z, a.z, atol=1e-7)


def test_a_dropped_row_that_the_solution_violates_is_added(controller: NmpcController) -> None:
    solver, qp = _qp_near_the_knee_bound(controller)
    full = QpSolver(controller.config.model_copy(update={"row_margin": 1e9}), solver.n_z, solver.n_rows)
    none = QpSolver(controller.config.model_copy(update={"row_margin": 0.0}), solver.n_z, solver.n_rows)
    a, b = full.solve(qp), none.solve(qp)  # type: ignore[arg-type]
    assert b.success
    np.testing.assert_allclose(b.z, a.z, atol=1e-7)
