"""The safety-filter QP solved state by state with DAQP's dual active-set solver."""
from __future__ import annotations

from typing import Any

import daqp
import numpy as np
import torch

from hocbf.errors import ConfigError, SolverError
from hocbf.qp import OPTIMAL, RELAXED, Policy, QPBackend, QPProblem, QPResult

from ._numpy_qp import as_array, bound_array

#: DAQP lets an inactive constraint be violated by up to ``primal_tol`` (1e-6 by default)
DEFAULT_SETTINGS: dict[str, Any] = {"primal_tol": 1e-9}

#: a problem structure: (hard or relaxed, m, q, with bounds)
Key = tuple[str, int, int, bool]


class DaqpQP(QPBackend):
    """A `daqp.Model` per problem structure, set up once, then updated and solved per state.

    Each solve starts from the previous state's active set. The box enters as DAQP's simple
    bounds, the constraints as rows ``b <= A u <= inf``.

    Args:
        **settings: DAQP settings (keys of ``daqp.Model().settings``), e.g. ``iter_limit=100``;
            they override `DEFAULT_SETTINGS`.
    """

    name = "daqp"

    def __init__(self, policy: Policy = "least-violation", slack_weight: float = 1e6, **settings: Any) -> None:
        super().__init__(policy, slack_weight)
        known = set(daqp.Model().settings)
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ConfigError(f"unknown DAQP setting(s) {unknown}; DAQP has {sorted(known)}")
        self.settings = {**DEFAULT_SETTINGS, **settings}
        self._models: dict[Key, daqp.Model] = {}

    def solve(self, problem: QPProblem, slack_weight: float | None = None) -> QPResult:
        """``u: (B, m)``, ``status: (B,)``."""
        rho = slack_weight or self.slack_weight
        k, A, b = as_array(problem.u_nom), as_array(problem.A), as_array(problem.b)
        (B, q, m), box = A.shape, problem.lb is not None or problem.ub is not None
        lb, ub = bound_array(problem.lb, k, -np.inf), bound_array(problem.ub, k, np.inf)
        free = np.full((B, q), np.inf)
        # DAQP's bounds: first the simple bounds (on the first variables), then the rows
        lower = np.concatenate([lb, b], 1) if box else b
        upper = np.concatenate([ub, free], 1) if box else free
        u = np.empty((B, m))
        status = np.full(B, OPTIMAL, dtype=np.int64)
        H = np.eye(m)
        for i in range(B):
            x, solved = self._solve_one(("hard", m, q, box), H, -k[i], A[i], upper[i], lower[i])
            u[i], status[i] = x, OPTIMAL if solved else RELAXED
        bad = np.flatnonzero(status == RELAXED)
        if bad.size:
            # the relaxed QP in x = [u, s]: the box and s >= 0 as simple bounds, then b <= A u + s
            n = bad.size
            H = np.diag(np.r_[np.ones(m), np.full(q, rho)])
            f = np.concatenate([-k[bad], np.zeros((n, q))], 1)
            A_relaxed = np.concatenate([A[bad], np.broadcast_to(np.eye(q), (n, q, q))], 2)
            lower = np.concatenate([lb[bad], np.zeros((n, q)), b[bad]], 1)
            upper = np.concatenate([ub[bad], free[bad], free[bad]], 1)
            for j, i in enumerate(bad):
                x, solved = self._solve_one(("relaxed", m, q, True), H, f[j], A_relaxed[j], upper[j], lower[j])
                if not solved:
                    raise SolverError(
                        f"DAQP did not solve the relaxed QP of state {i}, which always has a "
                        "solution; raise its iter_limit or use solver='piqp'"
                    )
                u[i] = x[:m]
        like = problem.u_nom
        return QPResult(
            u=torch.from_numpy(u).to(like),
            status=torch.from_numpy(status).to(like.device),
        )

    def _solve_one(
        self, key: Key, H: np.ndarray, f: np.ndarray, A: np.ndarray, upper: np.ndarray, lower: np.ndarray
    ) -> tuple[np.ndarray, bool]:
        """DAQP's ``x`` and whether it reports an optimum, from the model cached for ``key``."""
        model = self._models.get(key)
        if model is None:
            model = daqp.Model()
            model.settings = self.settings
            flag, _ = model.setup(H, f, A, upper, lower)
            if flag >= 0:  # a failed setup leaves no usable model
                self._models[key] = model
        else:
            flag = model.update(f=f, A=A, bupper=upper, blower=lower)
        if flag < 0:  # DAQP's presolve found the QP infeasible (a zero row with b > 0)
            return np.full(f.shape, np.nan), False
        x, _, exitflag, _ = model.solve()
        return x, exitflag > 0
