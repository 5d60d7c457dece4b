"""The safety-filter QP solved state by state through `qpsolvers`, with any solver it wraps."""
from __future__ import annotations

from typing import Any

import numpy as np
import qpsolvers

from hocbf.errors import ConfigError
from hocbf.qp import Policy
from hocbf.relax import max_violation

from ._numpy_qp import NumpyQP

#: a returned solution that violates a constraint or the box by more than this is not one
VIOLATION_TOL = 1e-7


class QpsolversQP(NumpyQP):
    """Calls ``qpsolvers.solve_qp`` once per state (and once more per infeasible state).

    Args:
        solver: one of ``qpsolvers.available_solvers``.
        **solver_options: passed to the solver, e.g. ``eps_abs=1e-10`` for PIQP.
    """

    name = "qpsolvers"
    advice = "try another solver or other solver_options"

    def __init__(
        self,
        solver: str = "piqp",
        policy: Policy = "least-violation",
        slack_weight: float = 1e6,
        **solver_options: Any,
    ) -> None:
        super().__init__(policy, slack_weight)
        if solver not in qpsolvers.available_solvers:
            raise ConfigError(
                f"qpsolvers has no solver {solver!r} installed; the installed ones are "
                f"{sorted(qpsolvers.available_solvers)}"
            )
        self.solver = solver
        self.solver_options = solver_options

    def solve_qp(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray,
                 ub: np.ndarray) -> np.ndarray | None:
        """``qpsolvers.solve_qp``'s ``x``, or None where it finds none or its ``x`` misses a constraint.

        Bounds that are all finite go as ``lb``/``ub``; otherwise the finite ones go into ``G``, so that
        no solver sees an infinite bound.
        """
        if np.isfinite(lb).all() and np.isfinite(ub).all():
            x = qpsolvers.solve_qp(P, q, G, h, lb=lb, ub=ub, solver=self.solver, **self.solver_options)
        else:
            n = len(q)
            low, high = np.isfinite(lb), np.isfinite(ub)
            Gb = np.vstack([G, -np.eye(n)[low], np.eye(n)[high]])
            hb = np.concatenate([h, -lb[low], ub[high]])
            x = qpsolvers.solve_qp(P, q, Gb, hb, solver=self.solver, **self.solver_options)
        if x is None or max_violation(x, G, h, lb, ub) > VIOLATION_TOL:
            return None
        return x
