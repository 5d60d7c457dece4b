"""The base of the QP backends that call a numpy solver state by state: a backend implements only `solve_qp`."""
from __future__ import annotations

from abc import abstractmethod

import numpy as np
import torch

from hocbf.errors import SolverError
from hocbf.qp import OPTIMAL, RELAXED, QPBackend, QPProblem, QPResult
from hocbf.relax import StandardQP, hard, numpy_problem, relax


class NumpyQP(QPBackend):
    """Solves each state's hard QP (`hocbf.relax.hard`) and, where it has none, the relaxed one
    (`hocbf.relax.relax`) with `solve_qp`; the policies are `QPBackend`'s."""

    #: the weight of a second try where the pure-violation QP (``ρ = inf``) finds nothing (None: no second try)
    retry_weight: float | None = None
    #: what to suggest where a relaxed QP, which always has a solution, was not solved
    advice: str = "try another backend"
    differentiable = False  # numpy: the answer has no graph

    def solve(self, problem: QPProblem, slack_weight: float | None = None) -> QPResult:
        """``u: (B, m)``, ``status: (B,)``."""
        rho = slack_weight or self.slack_weight
        B, m = problem.batch, problem.control_dim
        data = numpy_problem(problem)  # built in numpy: no torch threads left spinning beside the solver
        u = np.empty((B, m))
        status = np.full(B, OPTIMAL, dtype=np.int64)
        for i, x in enumerate(self.solve_all(hard(data))):
            if x is None:
                status[i] = RELAXED
            else:
                u[i] = x
        bad = np.flatnonzero(status == RELAXED)
        if bad.size:
            relaxed, retry = relax(data, rho).take(bad), None
            for j, (i, x) in enumerate(zip(bad, self.solve_all(relaxed))):
                if x is None and np.isinf(rho) and self.retry_weight is not None:
                    retry = retry or relax(data, self.retry_weight).take(bad)
                    x = self.solve_qp(*retry.state(j))
                if x is None:
                    raise SolverError(f"{self.name} did not solve the relaxed QP of state {i}, which always has a "
                                      f"solution; {self.advice}")
                u[i] = x[:m]
        like = problem.u_nom
        return QPResult(u=torch.from_numpy(u).to(like), status=torch.from_numpy(status).to(like.device))

    def solve_all(self, qp: StandardQP) -> list[np.ndarray | None]:
        """`solve_qp` on each state of ``qp`` (a backend may override it to prepare the batch once)."""
        return [self.solve_qp(*qp.state(i)) for i in range(len(qp.q))]

    @abstractmethod
    def solve_qp(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray,
                 ub: np.ndarray) -> np.ndarray | None:
        """``argmin ½xᵀPx + qᵀx  s.t.  Gx <= h,  lb <= x <= ub`` (±inf bounds), or None where none is found."""
