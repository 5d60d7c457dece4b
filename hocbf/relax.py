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

    def take(self, index: Any) -> StandardQP:
        """The states ``index`` of the batch (``P`` is shared)."""
        return StandardQP(self.P, self.q[index], self.G[index], self.h[index], self.lb[index], self.ub[index])

    def state(self, i: int) -> tuple[Any, ...]:
        """``(P, q, G, h, lb, ub)`` of state ``i``."""
        return self.P, self.q[i], self.G[i], self.h[i], self.lb[i], self.ub[i]


def as_array(t: Tensor) -> np.ndarray:
    """``t`` as a C-ordered float64 numpy array on the CPU."""
    return np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())


def _ops(like: Any) -> tuple[Any, Any, Any, Any]:
    """``cat, eye, zeros, full`` for torch tensors or numpy arrays (the numpy backends build their QPs in
    numpy: a torch op on CPU threads leaves them spinning, which halves a state-by-state solver's speed)."""
    if isinstance(like, np.ndarray):
        return (lambda ts, axis: np.concatenate(ts, axis)), (lambda n: np.eye(n)), (lambda *shape: np.zeros(shape)), (
            lambda shape, v: np.full(shape, v))
    kw = {"dtype": like.dtype, "device": like.device}
    return (lambda ts, axis: torch.cat(ts, axis)), (lambda n: torch.eye(n, **kw)), (
        lambda *shape: torch.zeros(*shape, **kw)), (lambda shape, v: torch.full(shape, v, **kw))


def hard(problem: QPProblem) -> StandardQP:
    """``min ½‖u − k‖²  s.t.  A u >= b``, the box: ``P = I``, ``q = −k``, ``G = −A``, ``h = −b``.

    In torch, or in numpy where the problem's tensors are numpy arrays (`numpy_problem`)."""
    k = problem.u_nom
    lb, ub = _bounds(problem)
    _, eye, _, _ = _ops(k)
    return StandardQP(eye(k.shape[1]), -k, -problem.A, -problem.b, lb, ub)


def relax(problem: QPProblem, weight: float) -> StandardQP:
    """The relaxed QP in ``x = (u, s)``: ``min ½‖u − k‖² + ½ρ‖s‖²  s.t.  A u + s >= b``, ``s >= 0``, the box.

    ``weight = ρ``: the ``slack`` policy (and stage 1 of ``least-violation`` at ``ρ = 1/LV_EPS``);
    ``weight = inf``: the pure violation ``min ½‖s‖²`` (``P = diag(0, I)``, ``q = 0``), stage 1 exactly,
    for a solver that takes a semidefinite ``P``. The rows are used as given (`QPBackend.__call__`
    normalizes them first, so ``s`` is a distance in the units of ``u``). In torch (differentiable, on the
    problem's device), or in numpy where the problem's tensors are numpy arrays (`numpy_problem`).
    """
    k, A, b = problem.u_nom, problem.A, problem.b
    lb, ub = _bounds(problem)
    cat, eye, zeros, full = _ops(k)
    (B, q, m), pure = A.shape, math.isinf(weight)
    P = eye(m + q)
    P[:m, :m] *= 0.0 if pure else 1.0
    P[m:, m:] *= 1.0 if pure else float(weight)
    none = zeros(B, q)
    c = cat([zeros(*k.shape) if pure else -k, none], 1)
    G = -cat([A, eye(q)[None].repeat(B, 0) if isinstance(A, np.ndarray) else eye(q).expand(B, q, q)], 2)
    return StandardQP(P, c, G, -b, cat([lb, none], 1), cat([ub, full((B, q), math.inf)], 1))


def _bounds(problem: QPProblem) -> tuple[Any, Any]:
    """`QPProblem.bounds`, also for numpy arrays."""
    k = problem.u_nom
    if not isinstance(k, np.ndarray):
        return problem.bounds()
    return tuple(np.full_like(k, fill) if v is None else np.ascontiguousarray(np.broadcast_to(v, k.shape))
                 for v, fill in ((problem.lb, -np.inf), (problem.ub, np.inf)))


def numpy_problem(problem: QPProblem) -> QPProblem:
    """The problem with float64 numpy arrays on the CPU in place of its tensors (for `hard`, `relax`)."""
    return QPProblem(*(None if t is None else as_array(t) for t in (problem.u_nom, problem.A, problem.b,
                                                                     problem.lb, problem.ub)))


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
