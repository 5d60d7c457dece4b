"""The safety-filter QP solved state by state with PIQP's dense interior-point solver.

PIQP is called directly, not through ``qpsolvers.solve_qp(..., solver="piqp")``: a `piqp.DenseSolver`
set up once per problem structure and then updated takes 55 µs per state where qpsolvers, which sets
up a solver on each call, takes 165 µs (2000 states, 2 controls, 3 rows and the box, this machine).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import piqp

from hocbf.errors import ConfigError
from hocbf.qp import Policy

from hocbf.relax import StandardQP

from ._numpy_qp import NumpyQP

#: tighter than PIQP's own defaults, which stop about 1e-6 off in ``u`` on near-degenerate
#: QPs (a constraint almost parallel to a box face)
DEFAULT_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-10,
    "eps_rel": 1e-11,
    "eps_duality_gap_abs": 1e-12,
    "eps_duality_gap_rel": 1e-13,
}


class PiqpQP(NumpyQP):
    """A `piqp.DenseSolver` per problem structure (``P``, sizes), set up once, then updated and solved.

    Args:
        **settings: PIQP settings (attributes of ``piqp.DenseSolver().settings``), e.g.
            ``max_iter=100``; they override `DEFAULT_SETTINGS`.
    """

    name = "piqp"
    advice = "raise its max_iter, loosen eps_abs/eps_rel, or use solver='daqp'"

    #: stage 1 of least-violation exactly: ``P = diag(0, I)`` in ``(u, s)`` (PIQP takes a semidefinite P;
    #: it does not converge on weight 1e8 with controls in newtons)
    least_violation_weight = math.inf
    #: PIQP may stall on a pure-violation QP: a heavy slack instead
    retry_weight = 1e4

    def __init__(self, policy: Policy = "least-violation", slack_weight: float = 1e6, **settings: Any) -> None:
        super().__init__(policy, slack_weight)
        known = {n for n in dir(piqp.DenseSolver().settings) if not n.startswith("_")}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ConfigError(f"unknown PIQP setting(s) {unknown}; PIQP has {sorted(known)}")
        self.settings = {**DEFAULT_SETTINGS, **settings}
        self._solvers: dict[tuple, piqp.DenseSolver] = {}

    def solve_all(self, qp: StandardQP) -> list[np.ndarray | None]:
        """`solve_qp` on each state, the scaling computed once for the batch."""
        S, data = _scaled(qp.q, qp.G, qp.h, qp.lb, qp.ub)
        key = (qp.P.tobytes(), qp.G.shape[1:])
        return [self._solve(key, qp.P, S[i], {name: v[i] for name, v in data.items()}) for i in range(len(qp.q))]

    def solve_qp(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray,
                 ub: np.ndarray) -> np.ndarray | None:
        """PIQP's ``x``, or None where it does not report the QP solved, on a scaled copy of the QP."""
        S, data = _scaled(q, G, h, lb, ub)
        return self._solve((P.tobytes(), G.shape), P, S, data)

    def _solve(self, key: tuple, P: np.ndarray, S: float, data: dict[str, np.ndarray]) -> np.ndarray | None:
        """``x = S y`` from the solver cached for ``key`` (P is fixed at set-up) on the scaled ``data``."""
        solver = self._solvers.get(key)
        if solver is None:
            solver = self._solvers[key] = piqp.DenseSolver()
            for name, value in self.settings.items():
                setattr(solver.settings, name, value)
            solver.setup(P=np.asfortranarray(P), **data)
        else:
            solver.update(**data)
        if solver.solve() != piqp.PIQP_SOLVED:
            return None
        return solver.result.x * S  # result.x is a view of the solver's memory: this is a copy


def _scaled(q: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray
            ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The QP (one state, or a batch on the leading axis) in ``x = S y``, the objective over ``S²``, with rows
    scaled to entries <= 1: ``S`` and PIQP's data. PIQP's absolute tolerances cannot be met on controls in
    newtons, nor on a row like a cubic chain's far from the obstacle (|h| ~ 1e7), where it then fails a
    feasible QP."""
    finite = lambda v: np.where(np.isfinite(v), np.abs(v), 0.0).max(-1, initial=0.0)  # noqa: E731
    S = np.maximum(np.maximum(1.0, finite(q)), np.maximum(finite(lb), finite(ub)))
    h = h / S[..., None]
    w = 1.0 / np.maximum(1.0, np.maximum(np.abs(G).max(-1, initial=0.0), np.abs(h)))
    G = G * w[..., None]
    G = np.ascontiguousarray(np.swapaxes(G, -1, -2)).swapaxes(-1, -2)  # each state's G Fortran-ordered
    return S, {"c": q / S[..., None], "G": G, "h_u": h * w, "x_l": lb / S[..., None], "x_u": ub / S[..., None]}
