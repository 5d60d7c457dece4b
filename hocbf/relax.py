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
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .qp import QPProblem


@dataclass
class StandardQP:
    """``min ½xᵀPx + qᵀx  s.t.  Gx <= h,  lb <= x <= ub`` per state: ``P: (n, n)`` (one for the batch),
    ``q, lb, ub: (B, n)``, ``G: (B, r, n)``, ``h: (B, r)``; torch tensors (differentiable in the problem's
    data, on its device) or, after `numpy`, float64 numpy arrays."""

    P: Any
    q: Any
    G: Any
    h: Any
    lb: Any
    ub: Any

    def numpy(self) -> StandardQP:
        """The same QP as C-ordered float64 numpy arrays on the CPU."""
        return StandardQP(*(as_array(t) for t in (self.P, self.q, self.G, self.h, self.lb, self.ub)))

    def state(self, i: int) -> tuple[Any, ...]:
        """``(P, q, G, h, lb, ub)`` of state ``i``."""
        return self.P, self.q[i], self.G[i], self.h[i], self.lb[i], self.ub[i]


def as_array(t: Tensor) -> np.ndarray:
    """``t`` as a C-ordered float64 numpy array on the CPU."""
    return np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())


def hard(problem: QPProblem) -> StandardQP:
    """``min ½‖u − k‖²  s.t.  A u >= b``, the box: ``P = I``, ``q = −k``, ``G = −A``, ``h = −b``."""
    k = problem.u_nom
    lb, ub = problem.bounds()
    return StandardQP(torch.eye(k.shape[1], dtype=k.dtype, device=k.device), -k, -problem.A.to(k),
                      -problem.b.to(k), lb, ub)


def relax(problem: QPProblem, weight: float) -> StandardQP:
    """The relaxed QP in ``x = (u, s)``: ``min ½‖u − k‖² + ½ρ‖s‖²  s.t.  A u + s >= b``, ``s >= 0``, the box.

    ``weight = ρ``: the ``slack`` policy (and stage 1 of ``least-violation`` at ``ρ = 1/LV_EPS``);
    ``weight = inf``: the pure violation ``min ½‖s‖²`` (``P = diag(0, I)``, ``q = 0``), stage 1 exactly,
    for a solver that takes a semidefinite ``P``. The rows are used as given (`QPBackend.__call__`
    normalizes them first, so ``s`` is a distance in the units of ``u``).
    """
    k = problem.u_nom
    A, b = problem.A.to(k), problem.b.to(k)
    lb, ub = problem.bounds()
    (B, q, m), pure = A.shape, math.isinf(weight)
    like = {"dtype": k.dtype, "device": k.device}
    p = torch.cat([torch.zeros(m, **like), torch.ones(q, **like)] if pure else
                  [torch.ones(m, **like), torch.full((q,), float(weight), **like)])
    zeros = torch.zeros(B, q, **like)
    c = torch.cat([torch.zeros_like(k) if pure else -k, zeros], 1)
    G = -torch.cat([A, torch.eye(q, **like).expand(B, q, q)], 2)
    return StandardQP(torch.diag(p), c, G, -b, torch.cat([lb, zeros], 1), torch.cat([ub, zeros + torch.inf], 1))


def as_rows(qp: StandardQP) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """A torch `StandardQP` with a diagonal ``P > 0`` as ``min ½‖y − y₀‖²  s.t.  C y >= d`` in ``y = D x``
    (``D = √diag P``): ``C: (B, c, n)``, ``d: (B, c)`` (the rows, then the finite lower and upper bounds;
    ``±inf`` where a bound is missing in some states), ``y₀: (B, n)`` and ``D: (n,)``."""
    D = torch.diagonal(qp.P).sqrt()
    B, n = qp.q.shape
    scaled = torch.diag(1.0 / D).expand(B, n, n)
    C = torch.cat([-qp.G / D, scaled, -scaled], 1)
    d = torch.cat([-qp.h, qp.lb, -qp.ub], 1)
    keep = torch.isfinite(d).any(0) if B else torch.ones(d.shape[1], dtype=torch.bool, device=d.device)
    return C[:, keep], d[:, keep], -qp.q / D, D


def max_violation(x: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> float:
    """The largest violation of ``Gx <= h`` and of the bounds by ``x: (n,)``."""
    return float(np.max(np.concatenate([G @ x - h, lb - x, x - ub]), initial=0.0))
