"""The safety-filter QP solved state by state with DAQP's dual active-set solver."""
from __future__ import annotations

from typing import Any

import daqp
import numpy as np
import torch
from torch import Tensor

from hocbf.errors import ConfigError
from hocbf.qp import INFEASIBLE, OPTIMAL, Policy, QPBackend, QPProblem, QPResult

#: DAQP lets an inactive constraint be violated by up to ``primal_tol`` (1e-6 by default)
DEFAULT_SETTINGS: dict[str, Any] = {"primal_tol": 1e-9}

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

    def __init__(self, policy: Policy = "slack", slack_weight: float = 1e6, **settings: Any) -> None:
        super().__init__(policy, slack_weight)
        known = set(daqp.Model().settings)
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ConfigError(f"unknown DAQP setting(s) {unknown}; the settings are {sorted(known)}")
        self.settings = {**DEFAULT_SETTINGS, **settings}
        self._models: dict[Key, daqp.Model] = {}

    def solve(self, problem: QPProblem) -> QPResult:
        """``u: (B, m)``, ``status: (B,)``, ``slack: (B, q)``."""
        k, A, b = _array(problem.u_nom), _array(problem.A), _array(problem.b)
        (B, q, m), box = A.shape, problem.lb is not None or problem.ub is not None
        lb, ub = _bound(problem.lb, k, -np.inf), _bound(problem.ub, k, np.inf)
        # bounds: the box (DAQP's simple bounds on the first m variables), then b <= A u
        lower = np.concatenate([lb, b], 1) if box else b
        upper = np.concatenate([ub, np.full((B, q), np.inf)], 1) if box else np.full((B, q), np.inf)
        u, slack = np.empty((B, m)), np.zeros((B, q))
        status = np.full(B, OPTIMAL, dtype=np.int64)
        H = np.eye(m)
        for i in range(B):
            x, solved = self._solve_one(("hard", m, q, box), H, -k[i], A[i], upper[i], lower[i])
            u[i], status[i] = x, OPTIMAL if solved else INFEASIBLE
        bad = np.flatnonzero(status == INFEASIBLE)
        if bad.size:
            # the relaxed QP in x = [u, s] with A u + s >= b; s >= 0 holds at its optimum unasked
            H = np.diag(np.r_[np.ones(m), np.full(q, self.slack_weight)])
            A_relaxed = np.concatenate([A, np.broadcast_to(np.eye(q), (B, q, q))], 2)
            for i in bad:
                f = np.r_[-k[i], np.zeros(q)]
                x, _ = self._solve_one(("relaxed", m, q, box), H, f, A_relaxed[i], upper[i], lower[i])
                u[i], slack[i] = x[:m], np.maximum(x[m:], 0.0)
        like = problem.u_nom
        return QPResult(
            u=torch.from_numpy(u).to(like),
            status=torch.from_numpy(status).to(like.device),
            slack=torch.from_numpy(slack).to(like),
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
        if flag < 0:  # DAQP's presolve found the QP infeasible
            return np.full(f.shape, np.nan), False
        x, _, exitflag, _ = model.solve()
        return x, exitflag > 0


def _array(t: Tensor) -> np.ndarray:
    """``t`` as a float64 numpy array on the CPU."""
    return np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())


def _bound(bound: Tensor | None, like: np.ndarray, fill: float) -> np.ndarray:
    """The bound shaped like ``like: (B, m)``; ``fill`` (±inf) where none is given."""
    return np.full(like.shape, fill) if bound is None else np.broadcast_to(_array(bound), like.shape)
