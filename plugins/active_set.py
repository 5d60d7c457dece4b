"""Exact, batched solution of the safety-filter QP with a few constraints, by active-set enumeration."""
from __future__ import annotations

from functools import lru_cache
from itertools import combinations, product

import torch
from torch import Tensor
from torch.nn.functional import one_hot

from hocbf.errors import ConfigError
from hocbf.qp import INFEASIBLE, OPTIMAL, QPBackend, QPProblem, QPResult

#: the most candidate active sets accepted (the relaxed QP has 3^m 2^q of them with a box)
MAX_CANDIDATES = 1 << 16
#: about the most tensor entries one batched pass over the candidates allocates
CHUNK_ENTRIES = 1 << 22

#: candidate active sets of one size: held rows ``(C, r)``, faces ``(C, m)`` (−1 lb, 0 free, +1 ub)
Group = tuple[Tensor, Tensor]


class ActiveSetQP(QPBackend):
    """Solves every candidate active set of every state at once; meant for ``m <= 3``, ``q <= 6``.

    A candidate puts each control component free, at ``lb`` or at ``ub`` and holds a set ``W``
    of constraint rows with equality. With ``F`` the free components and ``u₀`` equal to ``k``
    on them and to the bound elsewhere, its KKT system is
    ``(A_WF A_WFᵀ + I/ρ) λ = b_W − A_W u₀``, ``u_F = k_F + A_WFᵀλ`` (``1/ρ = 0`` in the hard
    QP; ``s_W = λ/ρ`` in the relaxed one). The candidate that is primal and dual feasible is
    the unique KKT point; a hard QP without one is infeasible. Candidates whose rows are
    (nearly) linearly dependent are skipped: an independent subset has the same KKT point.
    The result is differentiable in torch (for a fixed active set).
    """

    name = "active-set"

    def solve(self, problem: QPProblem) -> QPResult:
        """``u: (B, m)``, ``status: (B,)``, ``slack: (B, q)``."""
        k = problem.u_nom
        A, b = problem.A.to(k), problem.b.to(k)
        (_, q, m), box = A.shape, problem.lb is not None or problem.ub is not None
        count = 3**m * 2**q if box else 2**q
        if count > MAX_CANDIDATES:
            raise ConfigError(
                f"QP backend 'active-set' would enumerate {count} active sets for m={m} controls "
                f"and q={q} constraints (at most {MAX_CANDIDATES}); use solver='daqp' or 'piqp'"
            )
        lb, ub = _bound(problem.lb, k, -torch.inf), _bound(problem.ub, k, torch.inf)
        u, slack, ok = _solve(k, A, b, lb, ub, _candidates(m, q, box, False, k.device), 0.0)
        bad = torch.nonzero(~ok).flatten()
        if bad.numel():
            # in float64 whatever the dtype: with ρ = 1e6, the relaxed KKT systems are too
            # ill-conditioned for float32
            data = [t[bad].double() for t in (k, A, b, lb, ub)]
            groups = _candidates(m, q, box, True, k.device)
            u_bad, s_bad, _ = _solve(*data, groups, 1.0 / self.slack_weight)
            u[bad], slack[bad] = u_bad.to(k), s_bad.to(k)
        status = torch.where(ok, OPTIMAL, INFEASIBLE).to(torch.int64)
        return QPResult(u=torch.minimum(torch.maximum(u, lb), ub), status=status, slack=slack)


def _bound(bound: Tensor | None, like: Tensor, fill: float) -> Tensor:
    """The bound as ``(B, m)``, ``fill`` (±inf) where none is given."""
    if bound is None:
        return torch.full_like(like, fill)
    return bound.to(like).expand_as(like)


@lru_cache(maxsize=64)
def _candidates(m: int, q: int, box: bool, relaxed: bool, device: torch.device) -> tuple[Group, ...]:
    """The candidate active sets, grouped by the number of held rows, fewest first.

    The hard QP holds at most as many rows as there are free components (more are linearly
    dependent); the relaxed QP any number: its rows ``[A_j, e_j]`` in ``(u, s)`` are independent.
    """
    groups: dict[int, tuple[list[tuple[int, ...]], list[tuple[int, ...]]]] = {}
    for side in product((-1, 0, 1) if box else (0,), repeat=m):
        for r in range(q + 1 if relaxed else min(q, side.count(0)) + 1):
            rows, sides = groups.setdefault(r, ([], []))
            for held in combinations(range(q), r):
                rows.append(held)
                sides.append(side)
    return tuple(
        (
            torch.tensor(rows, dtype=torch.long, device=device).reshape(len(rows), r),
            torch.tensor(sides, dtype=torch.int8, device=device),
        )
        for r, (rows, sides) in sorted(groups.items())
    )


def _solve(
    k: Tensor, A: Tensor, b: Tensor, lb: Tensor, ub: Tensor, groups: tuple[Group, ...], inv_rho: float
) -> tuple[Tensor, Tensor, Tensor]:
    """The KKT point per state: ``u: (B, m)``, ``s: (B, q)``, ``found: (B,)``.

    A state leaves once a candidate meets the KKT conditions to ``tol``: the true KKT point
    meets them to rounding, a wrong candidate not.
    """
    (B, q, m), eps = A.shape, torch.finfo(k.dtype).eps
    finite = [t.nan_to_num(0.0, 0.0, 0.0) for t in (lb, ub)]
    tol = max(1e-9, 64 * eps) * (1 + torch.cat([k, A.flatten(1), b, *finite], 1).abs().amax(1))
    u, s = k.new_zeros(B, m), k.new_zeros(B, q)
    best = torch.full_like(tol, torch.inf)
    todo = torch.arange(B, device=k.device)
    for rows, side in groups:
        C, r = rows.shape
        chunk = max(1, CHUNK_ENTRIES // (C * (r * (2 * m + 2 * r + 1) + 6 * m + 2 * q)))
        for at in todo.split(chunk):
            u_c, s_c, residual = _best(k[at], A[at], b[at], lb[at], ub[at], rows, side, inv_rho)
            better = residual < best[at]
            u[at] = torch.where(better[:, None], u_c, u[at])
            s[at] = torch.where(better[:, None], s_c, s[at])
            best[at] = torch.minimum(residual, best[at])
        todo = todo[best[todo] > tol[todo]]
    return u, s, best <= tol


def _best(
    k: Tensor, A: Tensor, b: Tensor, lb: Tensor, ub: Tensor, rows: Tensor, side: Tensor, inv_rho: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Per state, the candidate of least KKT residual: ``u: (B, m)``, ``s: (B, q)``, ``(B,)``."""
    (B, q, m), r = A.shape, rows.shape[1]
    free, at_lb, at_ub = side == 0, side == -1, side == 1  # (C, m)
    held = one_hot(rows, q).to(k)  # (C, r, q)
    A_W = held @ A[:, None]  # (B, C, r, m)
    b_W = (held @ b[:, None, :, None])[..., 0]  # (B, C, r)
    bound = torch.where(at_lb, lb[:, None], torch.where(at_ub, ub[:, None], 0.0))  # (B, C, m)
    valid = torch.isfinite(bound).all(-1)  # no face at an infinite bound
    u0 = torch.where(free, k[:, None], bound.nan_to_num(0.0, 0.0, 0.0))
    A_WF = A_W * free[:, None, :]
    M = A_WF @ A_WF.mT + inv_rho * torch.eye(r, dtype=k.dtype, device=k.device)
    degenerate = max(1e-10, 100 * torch.finfo(k.dtype).eps) if inv_rho == 0 else 0.0

    def control(lam: Tensor) -> tuple[Tensor, Tensor]:
        """``u`` of the candidate and ``k + A_Wᵀλ``, both ``(B, C, m)``."""
        v = k[:, None] + (A_W.mT @ lam[..., None])[..., 0]
        return torch.where(free, v, u0), v

    # from λ = 0, then one step of iterative refinement: M squares the condition of A_WF
    lam = torch.zeros_like(b_W)
    for _ in range(2):
        u, _ = control(lam)
        step, regular = _solve_spd(M, b_W - (A_W @ u[..., None])[..., 0] - inv_rho * lam, degenerate)
        lam = lam + step
    valid &= regular
    u, v = control(lam)
    s = inv_rho * (lam[..., None, :] @ held)[..., 0, :]  # (B, C, q)
    # the KKT residual: negative multipliers (of rows, then of box faces), then violations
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
    best, pick = torch.where(valid, residual, torch.inf).min(1)
    at = torch.arange(B, device=k.device)
    return u[at, pick], s[at, pick], best


def _solve_spd(M: Tensor, rhs: Tensor, degenerate: float) -> tuple[Tensor, Tensor]:
    """Solve ``M x = rhs`` for positive semidefinite ``M: (..., r, r)`` by unpivoted elimination.

    Elementwise over the batch, much faster than LAPACK for tiny ``r``. Also returns whether
    every pivot exceeds ``degenerate`` times its diagonal entry ``(...)``: for a Gram matrix,
    that ratio is sin² of the angle between a row and the span of the rows before it.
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
