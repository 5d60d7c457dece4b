"""Exact, batched solution of the one-constraint safety-filter QP, for any control dimension."""
from __future__ import annotations

import torch
from torch import Tensor

from hocbf.qp import OPTIMAL, RELAXED, QPBackend, QPProblem, QPResult

#: relative tolerance of the feasibility test ``max over the box of a·u >= b``
REL_TOL = 1e-12


class ClosedFormQP(QPBackend):
    """Solves ``min ½‖u − k‖²  s.t.  a·u >= b,  lb <= u <= ub`` exactly, batched in torch.

    The minimiser is ``u(λ) = clip(k + λa, lb, ub)`` for the smallest ``λ >= 0`` with
    ``φ(λ) = a·u(λ) = b`` (``λ = 0`` when ``φ(0) >= b``); ``φ`` is piecewise linear and
    non-decreasing, with a breakpoint wherever a component of ``k + λa`` meets a bound.
    Where the QP is infeasible, ``λ`` solves ``φ(λ) + λ/ρ = b`` under ``slack`` (the KKT condition
    of the relaxed QP, with slack ``s = λ/ρ``); ``least-violation`` is exact: the box corner that
    maximizes ``a·u`` on the nonzero ``a_i``, ``clip(k)`` on the others.
    """

    name = "closed-form"
    max_constraints = 1

    def solve(self, problem: QPProblem, slack_weight: float | None = None) -> QPResult:
        """``u: (B, m)``, ``status: (B,)``."""
        k, a, b, lb, ub = _data(problem)
        _, feasible = _best(a, b, lb, ub)
        inv_rho = (~feasible).to(k.dtype) / (slack_weight or self.slack_weight)
        lam = _multiplier(k, a, b, lb, ub, inv_rho)
        u = torch.minimum(torch.maximum(k + lam[:, None] * a, lb), ub)
        return QPResult(u=u, status=_status(feasible))

    def least_violation(self, problem: QPProblem) -> QPResult:
        """Exact: where ``max a·u < b`` on the box, the corner on the nonzero ``a_i`` and ``clip(k)`` elsewhere."""
        k, a, b, lb, ub = _data(problem)
        _, feasible = _best(a, b, lb, ub)
        lam = _multiplier(k, a, b, lb, ub, torch.zeros_like(b))
        u = torch.minimum(torch.maximum(k + lam[:, None] * a, lb), ub)
        corner = torch.where(a > 0, ub, lb)
        # a nonzero a_i with an infinite bound makes max a·u infinite: always feasible there
        u = torch.where(feasible[:, None] | (a == 0), u, corner)
        return QPResult(u=u, status=_status(feasible))


def _data(problem: QPProblem) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """``k, a: (B, m)``, ``b: (B,)``, ``lb, ub: (B, m)``."""
    k = problem.u_nom
    lb, ub = problem.bounds()
    return k, problem.A[:, 0, :].to(k), problem.b[:, 0].to(k), lb, ub


def _best(a: Tensor, b: Tensor, lb: Tensor, ub: Tensor) -> tuple[Tensor, Tensor]:
    """``max a·u`` over the box and whether it reaches ``b`` (to `REL_TOL`), both ``(B,)``."""
    # zeroing the bound (not the product) where a_i = 0 avoids 0·inf
    corner = torch.where(a > 0, ub, lb).masked_fill(a == 0, 0.0)
    best = (a * corner).sum(-1)
    return best, best >= b - REL_TOL * torch.maximum(b.abs(), best.abs()).clamp_min(1.0)


def _status(feasible: Tensor) -> Tensor:
    return torch.where(feasible, OPTIMAL, RELAXED).to(torch.int64)


def _multiplier(k: Tensor, a: Tensor, b: Tensor, lb: Tensor, ub: Tensor, inv_rho: Tensor) -> Tensor:
    """The smallest ``λ >= 0`` with ``g(λ) = a·clip(k + λa, lb, ub) + λ/ρ >= b``: ``(B,)``.

    ``1/ρ = inv_rho: (B,)`` is 0 for the hard QP; there, a ``b`` above the range of ``g``
    (only within the feasibility tolerance) gives the ``λ`` that saturates every component.
    """
    nonzero = a != 0
    safe_a = torch.where(nonzero, a, 1.0)
    # component i moves with slope a_i² for λ in [enter_i, leave_i]: from the bound behind
    # k + λa to the one ahead of it; never when a_i = 0
    enter = _crossing(torch.where(a > 0, lb, ub), k, safe_a, -torch.inf).masked_fill(~nonzero, torch.inf)
    leave = _crossing(torch.where(a > 0, ub, lb), k, safe_a, torch.inf).masked_fill(~nonzero, torch.inf)
    zero = torch.zeros_like(b)[:, None]
    t, _ = torch.sort(torch.cat([zero, enter.clamp_min(0.0), leave.clamp_min(0.0)], dim=1), dim=1)
    finite = torch.isfinite(t)
    t_safe = torch.where(finite, t, 0.0)  # (B, 2m+1)
    u = torch.minimum(torch.maximum(k[:, None] + t_safe[..., None] * a[:, None], lb[:, None]), ub[:, None])
    g = (a[:, None] * u).sum(-1) + inv_rho[:, None] * t_safe
    # cummax keeps g monotone under rounding, so {j : g_j < b} is a prefix
    g = torch.where(finite, g, torch.inf).cummax(dim=1).values
    moving = (enter[:, None] <= t_safe[..., None]) & (t_safe[..., None] < leave[:, None])
    slope = (moving * (a * a)[:, None]).sum(-1) + inv_rho[:, None]
    # λ lies in the segment that starts at the last breakpoint with g < b
    j = ((g < b[:, None]).sum(1, keepdim=True) - 1).clamp_min(0)
    t_j, g_j, slope_j = t_safe.gather(1, j)[:, 0], g.gather(1, j)[:, 0], slope.gather(1, j)[:, 0]
    step = torch.where(slope_j > 0, (b - g_j) / torch.where(slope_j > 0, slope_j, 1.0), 0.0)
    return (t_j + step).clamp_min(0.0)


def _crossing(bound: Tensor, k: Tensor, a: Tensor, fill: float) -> Tensor:
    """The ``λ`` at which ``k + λa`` meets ``bound``, ``(B, m)``; ``fill`` for an infinite bound.

    Dividing only finite gaps keeps the gradients finite.
    """
    finite = torch.isfinite(bound)
    return ((torch.where(finite, bound, 0.0) - k) / a).masked_fill(~finite, fill)
