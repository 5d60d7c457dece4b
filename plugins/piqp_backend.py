"""The safety-filter QP solved state by state with PIQP's dense interior-point solver."""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import piqp
import torch

from hocbf.errors import ConfigError, SolverError
from hocbf.qp import OPTIMAL, RELAXED, Policy, QPBackend, QPProblem, QPResult

from ._numpy_qp import as_array, bound_array

#: tighter than PIQP's own defaults, which stop about 1e-6 off in ``u`` on near-degenerate
#: QPs (a constraint almost parallel to a box face)
DEFAULT_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-10,
    "eps_rel": 1e-11,
    "eps_duality_gap_abs": 1e-12,
    "eps_duality_gap_rel": 1e-13,
}

#: a problem structure: (hard, relaxed with its ρ, or violation; m, q, with bounds)
Key = tuple[str, int, int, bool]


class PiqpQP(QPBackend):
    """A `piqp.DenseSolver` per problem structure, set up once, then updated and solved per state.

    Args:
        **settings: PIQP settings (attributes of ``piqp.DenseSolver().settings``), e.g.
            ``max_iter=100``; they override `DEFAULT_SETTINGS`.
    """

    name = "piqp"

    #: stage 1 of least-violation exactly: ``P = diag(0, I)`` in ``(u, s)`` (PIQP takes a semidefinite P;
    #: it does not converge on weight 1e8 with controls in newtons)
    least_violation_weight = math.inf

    def __init__(self, policy: Policy = "least-violation", slack_weight: float = 1e6, **settings: Any) -> None:
        super().__init__(policy, slack_weight)
        known = {n for n in dir(piqp.DenseSolver().settings) if not n.startswith("_")}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ConfigError(f"unknown PIQP setting(s) {unknown}; PIQP has {sorted(known)}")
        self.settings = {**DEFAULT_SETTINGS, **settings}
        self._solvers: dict[Key, piqp.DenseSolver] = {}

    def solve(self, problem: QPProblem, slack_weight: float | None = None) -> QPResult:
        """``u: (B, m)``, ``status: (B,)``."""
        rho = slack_weight or self.slack_weight
        k, A, b = as_array(problem.u_nom), as_array(problem.A), as_array(problem.b)
        (B, q, m), box = A.shape, problem.lb is not None or problem.ub is not None
        lb, ub = bound_array(problem.lb, k, -np.inf), bound_array(problem.ub, k, np.inf)
        # u in units of S (the QP is homogeneous in k, b, lb, ub): PIQP's absolute tolerances cannot be
        # met on controls in newtons
        finite = lambda v: np.where(np.isfinite(v), np.abs(v), 0.0).max(-1, initial=0.0)  # noqa: E731
        S = np.maximum.reduce([np.ones(B), finite(k), finite(lb), finite(ub)])[:, None]
        k, b, lb, ub = k / S, b / S, lb / S, ub / S
        # rows scaled to entries <= 1 (same feasible set): PIQP's absolute tolerances cannot be met on a
        # row like a cubic chain's far from the obstacle (|b| ~ 1e7), and it then fails a feasible QP
        w = 1.0 / np.maximum(1.0, np.maximum(np.abs(A).max(-1, initial=0.0), np.abs(b)))  # (B, q)
        A, b = A * w[..., None], b * w
        u = np.empty((B, m))
        status = np.full(B, OPTIMAL, dtype=np.int64)
        P, G = np.eye(m), _fortran(A)
        for i in range(B):
            bounds = {"x_l": lb[i], "x_u": ub[i]} if box else {}
            x, solved = self._solve_one(("hard", m, q, box), P, c=-k[i], G=G[i], h_l=b[i], **bounds)
            u[i], status[i] = x, OPTIMAL if solved else RELAXED
        for i in np.flatnonzero(status == RELAXED):
            x, solved = self._relaxed(k[i], A[i], b[i], w[i], lb[i], ub[i], rho)
            if not solved and math.isinf(rho):  # PIQP may stall on a pure-violation QP: a heavy slack instead
                x, solved = self._relaxed(k[i], A[i], b[i], w[i], lb[i], ub[i], 1e4)
            if not solved:
                raise SolverError(
                    f"PIQP did not solve the relaxed QP of state {i}, which always has a "
                    "solution; raise its max_iter, loosen eps_abs/eps_rel, or use solver='daqp'"
                )
            u[i] = x[:m]
        like = problem.u_nom
        return QPResult(
            u=torch.from_numpy(u * S).to(like),
            status=torch.from_numpy(status).to(like.device),
        )

    def _relaxed(self, k: np.ndarray, A: np.ndarray, b: np.ndarray, w: np.ndarray, lb: np.ndarray,
                 ub: np.ndarray, rho: float) -> tuple[np.ndarray, bool]:
        """One relaxed QP in ``x = [u, s]``: ``A u + s >= b``, ``s >= 0``, ``P = diag(1, ρ)``; ``ρ = inf``:
        ``P = diag(0, I)``, the pure violation (stage 1 of least-violation, exact)."""
        (q, m), pure = A.shape, math.isinf(rho)
        P = np.diag(np.r_[np.zeros(m), np.ones(q)]) if pure else np.diag(np.r_[np.ones(m), np.full(q, rho)])
        c = np.r_[np.zeros(m) if pure else -k, np.zeros(q)]
        G = np.asfortranarray(np.hstack([A, w[:, None] * np.eye(q)]))  # w (A u + s) >= w b
        x_l, x_u = np.r_[lb, np.zeros(q)], np.r_[ub, np.full(q, np.inf)]
        key = ("violation" if pure else f"relaxed {rho!r}", m, q, True)  # P is fixed at set-up
        return self._solve_one(key, P, c=c, G=G, h_l=b, x_l=x_l, x_u=x_u)

    def _solve_one(self, key: Key, P: np.ndarray, **data: np.ndarray) -> tuple[np.ndarray, bool]:
        """PIQP's ``x`` and whether it reports the QP solved, from the solver cached for ``key``."""
        solver = self._solvers.get(key)
        if solver is None:
            solver = self._solvers[key] = piqp.DenseSolver()
            for name, value in self.settings.items():
                setattr(solver.settings, name, value)
            solver.setup(P=P, **data)
        else:
            solver.update(**data)
        solved = solver.solve() == piqp.PIQP_SOLVED
        return solver.result.x.copy(), solved  # result.x is a view of the solver's memory



def _fortran(M: np.ndarray) -> np.ndarray:
    """``M: (B, r, n)`` laid out so that each ``M[i]`` is Fortran-ordered, as PIQP's dense API takes."""
    return np.ascontiguousarray(M.transpose(0, 2, 1)).transpose(0, 2, 1)
