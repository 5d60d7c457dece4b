"""Exact, batched solution of the safety-filter QP with a few constraints, by active-set enumeration."""
from __future__ import annotations

from functools import lru_cache
from itertools import combinations, product

import torch
from torch import Tensor

from hocbf.errors import ConfigError
from hocbf.qp import INFEASIBLE, OPTIMAL, QPBackend, QPProblem, QPResult

#: the most candidate active sets accepted (the relaxed QP has 3^m 2^q with a box)
MAX_CANDIDATES = 1 << 16
#: the most tensor entries one batched pass over the candidates may allocate
CHUNK_ENTRIES = 1 << 22


class ActiveSetQP(QPBackend):
    """Solves every candidate active set of every state at once; meant for ``m <= 3``, ``q <= 6``.

    A candidate puts each control component free, at ``lb`` or at ``ub`` and holds a set ``W``
    of constraint rows with equality. With ``F`` the free components and ``u₀`` equal to ``k``
    on them and to the bound elsewhere, its KKT system is
    ``(A_WF A_WFᵀ + I/ρ) λ = b_W − A_W u₀``, ``u_F = k_F + A_WFᵀ λ`` (``1/ρ = 0`` for the hard
    QP; ``s_W = λ/ρ`` for the relaxed one). The candidate that is primal and dual feasible is
    the unique KKT point; a hard QP without one is infeasible. Candidates whose rows are
    (nearly) linearly dependent are skipped: some independent subset has the same KKT point.
    """

    name = "active-set"

    def solve(self, problem: QPProblem) -> QPResult:
        """``u: (B, m)``, ``status: (B,)``, ``slack: (B, q)``."""
        k, A, b = problem.u_nom, problem.A.to(problem.u_nom), problem.b.to(problem.u_nom)
        (B, q, m), box = A.shape, problem.lb is not None or problem.ub is not None
        count = 3**m * 2**q if box else 2**q
        if count > MAX_CANDIDATES:
            raise ConfigError(
                f"QP backend 'active-set' would enumerate {count} active sets for m={m} controls and "
                f"q={q} constraints (at most {MAX_CANDIDATES}); use solver='daqp' or 'piqp'"
            )
        lb = _bound(problem.lb, k, -torch.inf)
        ub = _bound(problem.ub, k, torch.inf)
        u, slack, ok = _solve(k, A, b, lb, ub, _candidates(m, q, box, relaxed=False), 0.0)
        bad = torch.nonzero(~ok).flatten()
        if bad.numel():
            relaxed = _candidates(m, q, box, relaxed=True)
            u[bad], slack[bad], _ = _solve(k[bad], A[bad], b[bad], lb[bad], ub[bad], relaxed, 1.0 / self.slack_weight)
        status = torch.where(ok, OPTIMAL, INFEASIBLE).to(torch.int64)
        return QPResult(u=torch.minimum(torch.maximum(u, lb), ub), status=status, slack=slack)


def _bound(bound: Tensor | None, like: Tensor, fill: float) -> Tensor:
    """The bound as ``(B, m)``, ``fill`` (±inf) where none is given."""
    if bound is None:
        return torch.full_like(like, fill)
    return bound.to(like).expand_as(like)


@lru_cache(maxsize=64)
def _candidates(m: int, q: int, box: bool, relaxed: bool) -> tuple[Tensor, Tensor]:
    """The candidate active sets: ``rows: (C, r)`` (index ``q`` pads) and ``side: (C, m)`` (−1 lb, 0 free, +1 ub).

    The hard QP holds at most as many rows as free components (more are linearly dependent);
    the relaxed QP any number, as its rows ``[A_j, e_j]`` in ``(u, s)`` are independent.
    """
    r_max = q if relaxed else min(q, m)
    rows, sides = [], []
    for side in product((-1, 0, 1) if box else (0,), repeat=m):
        for r in range(r_max + 1 if relaxed else min(q, side.count(0)) + 1):
            for held in combinations(range(q), r):
                rows.append(held + (q,) * (r_max - r))
                sides.append(side)
    return torch.tensor(rows, dtype=torch.long).reshape(len(rows), r_max), torch.tensor(sides, dtype=torch.int8)


def _solve(
    k: Tensor, A: Tensor, b: Tensor, lb: Tensor, ub: Tensor, candidates: tuple[Tensor, Tensor], inv_rho: float
) -> tuple[Tensor, Tensor, Tensor]:
    """The KKT point per state, in chunks of states: ``u: (B, m)``, ``s: (B, q)``, ``found: (B,)``."""
    (C, r), (B, q, m) = candidates[0].shape, A.shape
    rows, side = (c.to(k.device) for c in candidates)
    chunk = max(1, CHUNK_ENTRIES // (C * (r * (r + m + 2) + 4 * m + 2 * q + 1)))
    parts = [
        _best(k[i : i + chunk], A[i : i + chunk], b[i : i + chunk], lb[i : i + chunk], ub[i : i + chunk], rows, side, inv_rho)
        for i in range(0, B, chunk)
    ]
    if not parts:
        return k.new_empty(0, m), k.new_empty(0, q), torch.ones(0, dtype=torch.bool, device=k.device)
    return tuple(torch.cat(p) for p in zip(*parts))  # type: ignore[return-value]


def _best(
    k: Tensor, A: Tensor, b: Tensor, lb: Tensor, ub: Tensor, rows: Tensor, side: Tensor, inv_rho: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Evaluate every candidate for every state and keep the KKT point: ``u: (B, m)``, ``s: (B, q)``, ``found: (B,)``."""
    (B, q, m), eps = A.shape, torch.finfo(k.dtype).eps
    free, at_lb, at_ub = side == 0, side == -1, side == 1  # (C, m)
    pad = rows == q  # (C, r)
    A_W = torch.cat([A, A.new_zeros(B, 1, m)], 1)[:, rows]  # (B, C, r, m); padding rows are 0
    b_W = torch.cat([b, b.new_zeros(B, 1)], 1)[:, rows]  # (B, C, r)
    bound = torch.where(at_lb, lb[:, None], torch.where(at_ub, ub[:, None], 0.0))  # (B, C, m)
    valid = torch.isfinite(bound).all(-1)  # a face at an infinite bound is none
    u0 = torch.where(free, k[:, None], torch.where(torch.isfinite(bound), bound, 0.0))
    A_WF = A_W * free[:, None, :]
    M = A_WF @ A_WF.mT + torch.diag_embed(pad.to(k) + inv_rho)
    lam, regular = _solve_spd(M, b_W - (A_W @ u0[..., None])[..., 0], max(1e-10, 100 * eps) if inv_rho == 0 else 0.0)
    valid &= regular
    v = k[:, None] + (A_W.mT @ lam[..., None])[..., 0]  # k + A_Wᵀλ: (B, C, m)
    u = torch.where(free, v, u0)
    s = inv_rho * torch.einsum("bcr,crq->bcq", lam, torch.nn.functional.one_hot(rows, q + 1)[..., :q].to(k))
    # the KKT residual: negative multipliers (of rows, then of box faces), then primal violations
    residual = torch.cat(
        [
            -lam,
            torch.where(at_ub, ub[:, None] - v, torch.where(at_lb, v - lb[:, None], 0.0)),
            b[:, None] - (A[:, None] @ u[..., None])[..., 0] - s,
            lb[:, None] - u,
            u - ub[:, None],
            torch.zeros_like(u[..., :1]),
        ],
        -1,
    ).amax(-1)
    scale = torch.cat([k, A.flatten(1), b, lb.nan_to_num(0.0, 0.0, 0.0), ub.nan_to_num(0.0, 0.0, 0.0)], 1)
    tol = max(1e-9, 64 * eps) * (1 + scale.abs().amax(1, keepdim=True))
    # the true KKT point has a residual at rounding level; a wrong candidate within tol has more
    residual = torch.where(valid, residual, torch.inf)
    best, pick = residual.min(1)
    at = torch.arange(B, device=k.device)
    return u[at, pick], s[at, pick], best <= tol[:, 0]


def _solve_spd(M: Tensor, rhs: Tensor, degenerate: float) -> tuple[Tensor, Tensor]:
    """Solve ``M x = rhs`` for positive semidefinite ``M: (..., r, r)`` by unpivoted elimination.

    Elementwise over the batch, much faster than LAPACK for tiny ``r``. Also returns whether
    every pivot exceeds ``degenerate`` times its diagonal entry ``(...)``: for a Gram matrix the
    pivot over the diagonal is sin² of the angle between a row and the span of the rows before it.
    """
    r = M.shape[-1]
    ok = torch.ones(M.shape[:-2], dtype=torch.bool, device=M.device)
    aug = [torch.cat([M[..., i, :], rhs[..., i, None]], -1) for i in range(r)]
    for j in range(r):
        pivot = aug[j][..., j]
        good = pivot > degenerate * M[..., j, j]
        ok &= good
        aug[j] = aug[j] / torch.where(good, pivot, 1.0)[..., None]
        for i in range(j + 1, r):
            aug[i] = aug[i] - aug[i][..., j, None] * aug[j]
    x: dict[int, Tensor] = {}
    for j in reversed(range(r)):
        x[j] = aug[j][..., r]
        for i in range(j + 1, r):
            x[j] = x[j] - aug[j][..., i] * x[i]
    return (torch.stack([x[j] for j in range(r)], -1) if r else rhs), ok
