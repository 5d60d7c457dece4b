"""The one independent reference for the safety-filter QP: quadprog (a dual active-set solver, the test extra).

    min ½‖u − k‖²  s.t.  A u >= b,  lb <= u <= ub

`solve` gives quadprog's minimiser of one QP (or None where quadprog finds it infeasible), `solve_batch` the same
for a batch, `least_violations` the row-normalized violations of the least-violation relaxation, `slack_solve`
the ``slack`` policy's minimiser, and
`box_margin` how far one row is from infeasible on the box (exact, no solver). The tests and the benchmarks'
exactness checks (``benchmarks/problems.py``) import it from here.
"""
from __future__ import annotations

import numpy as np
import quadprog


def solve(k: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray | None:
    """``u: (m,)`` = ``argmin ½‖u − k‖² s.t. A u >= b, lb <= u <= ub`` (``A: (q, m)``), or None when infeasible."""
    m = len(k)
    C = np.vstack([A, np.eye(m), -np.eye(m)]).T
    try:
        return quadprog.solve_qp(np.eye(m), np.asarray(k, dtype=np.float64), C, np.concatenate([b, lb, -ub]), 0)[0]
    except ValueError:  # "constraints are inconsistent, no solution"
        return None


def solve_batch(k: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray,
                ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`solve` per state: ``u: (B, m)`` (0 where infeasible) and which states quadprog solved ``(B,)``;
    ``k: (B, m)``, ``A: (B, q, m)``, ``b: (B, q)``, ``lb, ub: (m,)`` or ``(B, m)``."""
    B, _, m = A.shape
    lb, ub = np.broadcast_to(lb, (B, m)), np.broadcast_to(ub, (B, m))
    u, ok = np.zeros((B, m)), np.zeros(B, dtype=bool)
    for i in range(B):
        ref = solve(k[i], A[i], b[i], lb[i], ub[i])
        if ref is not None:
            u[i], ok[i] = ref, True
    return u, ok


def least_violations(k: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                     eps: float = 1e-6) -> np.ndarray:
    """``(q,)``: the row-normalized violations of quadprog's ``min ½‖s‖² + ½ε‖u − k‖²`` over ``(u, s)`` with
    ``A_n u + s >= b_n``, ``s >= 0`` and the box (ε = 1e-6: quadprog needs ``P > 0``)."""
    m, q = len(k), len(b)
    norm = np.linalg.norm(A, axis=1)
    norm[norm == 0] = 1.0
    An, bn = A / norm[:, None], b / norm
    P = np.diag(np.r_[np.full(m, eps), np.ones(q)])
    rows = [np.hstack([An, np.eye(q)]), np.eye(q, m + q, m), np.eye(m, m + q), -np.eye(m, m + q)]
    x = quadprog.solve_qp(P, np.r_[eps * np.asarray(k, dtype=np.float64), np.zeros(q)], np.vstack(rows).T,
                          np.concatenate([bn, np.zeros(q), lb, -ub]), 0)[0]
    return np.maximum(bn - An @ x[:m], 0.0)


def slack_solve(k: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                rho: float) -> np.ndarray:
    """``u: (m,)`` of the ``slack`` policy's QP: ``min ½‖u − k‖² + ½ρ‖s‖²`` over ``(u, s)`` with row-normalized
    ``A_n u + s >= b_n``, ``s >= 0`` and the box."""
    m, q = len(k), len(b)
    norm = np.linalg.norm(A, axis=1)
    norm[norm == 0] = 1.0
    An, bn = A / norm[:, None], b / norm
    P = np.diag(np.r_[np.ones(m), np.full(q, rho)])
    rows = [np.hstack([An, np.eye(q)]), np.eye(q, m + q, m), np.eye(m, m + q), -np.eye(m, m + q)]
    x = quadprog.solve_qp(P, np.r_[np.asarray(k, dtype=np.float64), np.zeros(q)], np.vstack(rows).T,
                          np.concatenate([bn, np.zeros(q), lb, -ub]), 0)[0]
    return x[:m]


def box_margin(a: np.ndarray, b: float, lb: np.ndarray, ub: np.ndarray) -> float:
    """``max over the box of a·u − b`` for one row ``a: (m,)``: >= 0 feasible, < 0 infeasible (exact)."""
    return float(np.maximum(a * lb, a * ub).sum() - b)
