"""The QP with working rows solves the full condensed QP."""

from __future__ import annotations

import numpy as np
from mpmlctl_plugins.controllers.nmpc import NmpcController
from mpmlctl_plugins.controllers.nmpc.qp import Condenser, Qp, QpSolver
from mpmlctl_plugins.controllers.nmpc.rti import views

from mpmlctl.leo import params

from .conftest import observation


def _qp_near_the_knee_bound(controller: NmpcController, row_margin: float) -> tuple[QpSolver, Qp]:
    """A solver and the QP (working rows marked with ``row_margin``) at a state near the knee bound."""
    x = np.r_[params.STANDING, np.zeros(4)]
    controller.reset(observation(x), params.H_LOW)
    x[1] = -0.03  # knee 1 cm below its upper bound ...
    x[5] = 3.0  # ... and moving towards it
    rti = controller.rti
    cfg = controller.config.model_copy(update={"row_margin": row_margin})
    plans = rti.plan[None]
    X, U, u_prev = views(cfg, plans)
    lin = rti.batched([X, U, np.array([params.H_HIGH])])
    batch = Condenser(cfg).condense(x[None], X, U, u_prev, lin)
    return QpSolver(cfg, rti.condenser.n_z, rti.condenser.n_rows), batch.qp(0)


def test_working_rows_give_the_full_solution(controller: NmpcController) -> None:
    full, every_row = _qp_near_the_knee_bound(controller, 1e9)
    working, qp = _qp_near_the_knee_bound(controller, controller.config.row_margin)
    a, b = full.solve(every_row), working.solve(qp)
    assert a.success and b.success
    assert full.rows_used == full.n_rows
    assert 0 < working.rows_used < working.n_rows
    np.testing.assert_allclose(b.z, a.z, atol=1e-7)


def test_a_dropped_row_that_the_solution_violates_is_added(controller: NmpcController) -> None:
    full, every_row = _qp_near_the_knee_bound(controller, 1e9)
    none, qp = _qp_near_the_knee_bound(controller, 0.0)
    a, b = full.solve(every_row), none.solve(qp)
    assert b.success
    assert none.rows_used > 0
    np.testing.assert_allclose(b.z, a.z, atol=1e-7)
