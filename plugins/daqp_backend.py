"""The safety-filter QP solved state by state with DAQP's dual active-set solver.

DAQP is called directly, not through ``qpsolvers.solve_qp(..., solver="daqp")``: a `daqp.Model` set up
once per problem structure and then updated takes 16 µs per state where qpsolvers, which builds the
problem anew on each call, takes 113 µs (2000 states, 2 controls, 3 rows and the box, this machine).
"""
from __future__ import annotations

from typing import Any

import daqp
import numpy as np

from hocbf.errors import ConfigError
from hocbf.qp import Policy

from hocbf.relax import StandardQP

from ._numpy_qp import NumpyQP

#: DAQP lets an inactive constraint be violated by up to ``primal_tol`` (1e-6 by default)
DEFAULT_SETTINGS: dict[str, Any] = {"primal_tol": 1e-9}


class DaqpQP(NumpyQP):
    """A `daqp.Model` per problem structure (``P`` and the sizes), set up once, then updated.

    Each solve starts from the previous state's active set. The bounds enter as DAQP's simple
    bounds, the rows as ``-h <= -G x <= inf``.

    Args:
        **settings: DAQP settings (keys of ``daqp.Model().settings``), e.g. ``iter_limit=100``;
            they override `DEFAULT_SETTINGS`.
    """

    name = "daqp"
    advice = "raise its iter_limit or use solver='piqp'"

    def __init__(self, policy: Policy = "least-violation", slack_weight: float = 1e6, **settings: Any) -> None:
        super().__init__(policy, slack_weight)
        known = set(daqp.Model().settings)
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ConfigError(f"unknown DAQP setting(s) {unknown}; DAQP has {sorted(known)}")
        self.settings = {**DEFAULT_SETTINGS, **settings}
        self._models: dict[tuple, daqp.Model] = {}

    def solve_all(self, qp: StandardQP) -> list[np.ndarray | None]:
        """`solve_qp` on each state, DAQP's bounds stacked once for the batch."""
        upper, lower = _stacked(qp.ub, np.full(qp.h.shape, np.inf)), _stacked(qp.lb, -qp.h)
        key, A = (qp.P.tobytes(), qp.G.shape[1:]), -qp.G
        return [self._solve(key, qp.P, qp.q[i], A[i], upper[i], lower[i]) for i in range(len(qp.q))]

    def solve_qp(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray,
                 ub: np.ndarray) -> np.ndarray | None:
        """DAQP's ``x``, or None where it reports no optimum."""
        return self._solve((P.tobytes(), G.shape), P, q, -G, _stacked(ub, np.full(h.shape, np.inf)), _stacked(lb, -h))

    def _solve(self, key: tuple, P: np.ndarray, q: np.ndarray, A: np.ndarray, upper: np.ndarray,
               lower: np.ndarray) -> np.ndarray | None:
        """From the model cached for ``key``: DAQP's bounds are first the simple bounds (all variables;
        ±inf where none), then the rows as ``−h <= A x = −G x <= inf`` (DAQP takes about half as long on
        ``b <= A u`` as on ``−A u <= −b``)."""
        model = self._models.get(key)
        if model is None:
            model = daqp.Model()
            model.settings = self.settings
            flag, _ = model.setup(P, q, A, upper, lower)
            if flag >= 0:  # a failed setup leaves no usable model
                self._models[key] = model
        else:
            flag = model.update(f=q, A=A, bupper=upper, blower=lower)
        if flag < 0:  # DAQP's presolve found the QP infeasible (a zero row with h < 0)
            return None
        x, _, exitflag, _ = model.solve()
        return x if exitflag > 0 else None


def _stacked(bound: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """DAQP's bounds ``(…, n + r)``: the variables', then the rows'."""
    return np.concatenate((bound, rows), -1)
