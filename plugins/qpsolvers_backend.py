"""The safety-filter QP solved state by state through `qpsolvers`, with any solver it wraps."""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import qpsolvers
import torch
from torch import Tensor

from hocbf.errors import ConfigError, SolverError
from hocbf.qp import OPTIMAL, RELAXED, Policy, QPBackend, QPProblem, QPResult

from ._numpy_qp import as_array

#: a returned solution that violates a constraint or the box by more than this is not one
VIOLATION_TOL = 1e-7


class QpsolversQP(QPBackend):
    """Calls ``qpsolvers.solve_qp`` once per state (and once more per infeasible state).

    Args:
        solver: one of ``qpsolvers.available_solvers``.
        **solver_options: passed to the solver, e.g. ``eps_abs=1e-10`` for PIQP.
    """

    name = "qpsolvers"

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

    def solve(self, problem: QPProblem, slack_weight: float | None = None) -> QPResult:
        """``u: (B, m)``, ``status: (B,)``."""
        rho = slack_weight or self.slack_weight
        k, A, b = as_array(problem.u_nom), as_array(problem.A), as_array(problem.b)
        lb, ub = _bound(problem.lb, k), _bound(problem.ub, k)
        B, q, m = A.shape
        u = np.empty((B, m))
        status = np.full(B, OPTIMAL, dtype=np.int64)
        for i in range(B):
            lb_i, ub_i = _row(lb, i), _row(ub, i)
            x = self._solve_qp(np.eye(m), -k[i], -A[i], -b[i], lb_i, ub_i)
            if x is None or _violation(x, A[i], b[i], lb_i, ub_i) > VIOLATION_TOL:
                status[i] = RELAXED
            else:
                u[i] = x
        # the relaxed QP in x = [u, s]: A u + s >= b, s >= 0; the box goes into G too, so that
        # no solver sees an infinite bound
        pure = math.isinf(rho)  # stage 1 of least-violation: P = diag(0, I)
        P = np.diag(np.r_[np.full(m, 0.0 if pure else 1.0), np.full(q, 1.0 if pure else rho)])
        for i in np.flatnonzero(status == RELAXED):
            G, h = [-np.hstack([A[i], np.eye(q)]), -np.eye(q, m + q, m)], [-b[i], np.zeros(q)]
            for bound, sign in ((_row(lb, i), -1.0), (_row(ub, i), 1.0)):
                if bound is not None:
                    finite = np.isfinite(bound)
                    G.append(sign * np.eye(m, m + q)[finite])
                    h.append(sign * bound[finite])
            x = self._solve_qp(P, np.r_[0.0 * k[i] if pure else -k[i], np.zeros(q)], np.vstack(G), np.concatenate(h))
            if x is None:
                raise SolverError(
                    f"qpsolvers' {self.solver!r} found no solution of the relaxed QP of state {i}, "
                    "which always has one; try another solver or other solver_options"
                )
            u[i] = x[:m]
        like = problem.u_nom
        return QPResult(
            u=torch.from_numpy(u).to(like),
            status=torch.from_numpy(status).to(like.device),
        )

    def _solve_qp(
        self,
        P: np.ndarray,
        q: np.ndarray,
        G: np.ndarray,
        h: np.ndarray,
        lb: np.ndarray | None = None,
        ub: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """``argmin ½xᵀPx + qᵀx  s.t.  Gx <= h,  lb <= x <= ub``, or None where none is found."""
        return qpsolvers.solve_qp(P, q, G, h, lb=lb, ub=ub, solver=self.solver, **self.solver_options)


def _bound(bound: Tensor | None, like: np.ndarray) -> np.ndarray | None:
    """The bound shaped like ``like: (B, m)``, or None."""
    return None if bound is None else np.broadcast_to(as_array(bound), like.shape)


def _row(bound: np.ndarray | None, i: int) -> np.ndarray | None:
    """Row ``i`` of the bound, or None."""
    return None if bound is None else bound[i]


def _violation(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray | None, ub: np.ndarray | None
) -> float:
    """The largest violation of ``A x >= b`` and of the box by ``x: (m,)``."""
    gaps = [b - A @ x]
    if lb is not None:
        gaps.append(lb - x)
    if ub is not None:
        gaps.append(x - ub)
    return float(np.max(np.concatenate(gaps), initial=0.0))
