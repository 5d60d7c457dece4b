"""The safety-filter QP in the standard form every numpy backend solves, hard and relaxed, built once.

A backend of `NumpyQP` (``plugins/_numpy_qp.py``) implements only ``solve_qp(P, q, G, h, lb, ub)`` for

    x* = argmin ½xᵀPx + qᵀx  s.t.  G x <= h,  lb <= x <= ub        (±inf where a bound is missing)

and gets both problems of `hocbf.qp` from here: `hard` (``x = u``) and `relax` (``x = (u, s)``, the
relaxed QP of the ``slack`` policy and of stage 1 of ``least-violation``). The least-violation driver
itself is `hocbf.qp.QPBackend.least_violation`, the same for every backend.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .qp import QPProblem


@dataclass
class StandardQP:
    """``min ½xᵀPx + qᵀx  s.t.  Gx <= h,  lb <= x <= ub`` per state: ``P: (n, n)`` (one for the batch),
    ``q, lb, ub: (B, n)``, ``G: (B, r, n)``, ``h: (B, r)``; float64 numpy arrays."""

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray

    def state(self, i: int) -> tuple[np.ndarray, ...]:
        """``(P, q, G, h, lb, ub)`` of state ``i``."""
        return self.P, self.q[i], self.G[i], self.h[i], self.lb[i], self.ub[i]


def as_array(t: Tensor) -> np.ndarray:
    """``t`` as a C-ordered float64 numpy array on the CPU."""
    return np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())


def hard(problem: QPProblem) -> StandardQP:
    """``min ½‖u − k‖²  s.t.  A u >= b``, the box: ``P = I``, ``q = −k``, ``G = −A``, ``h = −b``."""
    k, A, b = as_array(problem.u_nom), as_array(problem.A), as_array(problem.b)
    lb, ub = (as_array(v) for v in problem.bounds())
    return StandardQP(np.eye(k.shape[1]), -k, -A, -b, lb, ub)


def relax(problem: QPProblem, weight: float) -> StandardQP:
    """The relaxed QP in ``x = (u, s)``: ``min ½‖u − k‖² + ½ρ‖s‖²  s.t.  A u + s >= b``, ``s >= 0``, the box.

    ``weight = ρ``: the ``slack`` policy (and stage 1 of ``least-violation`` at ``ρ = 1/LV_EPS``);
    ``weight = inf``: the pure violation ``min ½‖s‖²`` (``P = diag(0, I)``, ``q = 0``), stage 1 exactly,
    for a solver that takes a semidefinite ``P``. The rows are used as given (`QPBackend.__call__`
    normalizes them first, so ``s`` is a distance in the units of ``u``).
    """
    k, A, b = as_array(problem.u_nom), as_array(problem.A), as_array(problem.b)
    lb, ub = (as_array(v) for v in problem.bounds())
    (B, q, m), pure = A.shape, math.isinf(weight)
    P = np.diag(np.r_[np.zeros(m), np.ones(q)] if pure else np.r_[np.ones(m), np.full(q, float(weight))])
    c = np.concatenate([np.zeros_like(k) if pure else -k, np.zeros((B, q))], 1)
    G = -np.concatenate([A, np.broadcast_to(np.eye(q), (B, q, q))], 2)
    return StandardQP(P, c, G, -b, np.concatenate([lb, np.zeros((B, q))], 1),
                      np.concatenate([ub, np.full((B, q), np.inf)], 1))


def max_violation(x: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> float:
    """The largest violation of ``Gx <= h`` and of the bounds by ``x: (n,)``."""
    return float(np.max(np.concatenate([G @ x - h, lb - x, x - ub]), initial=0.0))
