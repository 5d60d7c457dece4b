"""Exact, batched solution of the safety-filter QP by a dual active set (Goldfarb–Idnani) in torch."""
from __future__ import annotations

import torch
from torch import Tensor

from hocbf.errors import SolverError
from hocbf.qp import OPTIMAL, RELAXED, QPBackend, QPProblem, QPResult
from hocbf.relax import as_rows, relax

#: a violation below this, relative to the problem's scale, counts as none
TOL = 1e-12
#: a row with less than sin² = DEP of itself outside the span of the active rows is dependent on them
DEP = 1e-14


class ActiveSetQP(QPBackend):
    """The Goldfarb–Idnani dual active set, vectorized across states with masks.

    ``min ½‖x − x₀‖² s.t. C x >= d`` (rows, then box faces, as rows of ``C``): from ``x = x₀``, add
    the most violated row ``p``; step along ``z`` (``c_p`` projected off the active rows) while the
    multipliers ``λ − t r`` (``r = G_W⁻¹ N_Wᵀ c_p``) stay >= 0, dropping a row whose multiplier
    reaches 0; a step unbounded in both is a proof of infeasibility. Every state of the batch takes
    one step per pass; the active set found is then solved once more with autograd, so the result
    is differentiable (for a fixed active set). The relaxed QP of ``slack`` (and stage 1 of
    ``least-violation``) is the same algorithm on `hocbf.relax.relax`'s QP in ``(u, √ρ s)``
    (`hocbf.relax.as_rows`). Works on any device.
    """

    name = "active-set"

    def solve(self, problem: QPProblem, slack_weight: float | None = None) -> QPResult:
        """``u: (B, m)``, ``status: (B,)``; a float32 (or half) problem is solved in float64 and ``u`` cast back:
        the search's tolerances (`TOL`, `DEP`) and stage 1's weight 1/ε = 1e8 need float64's digits (in float32
        the Gram matrices of dependent rows are singular: ``lu_factor`` failed on every infeasible state)."""
        dtype = problem.u_nom.dtype
        if dtype != torch.float64 and dtype.is_floating_point and problem.u_nom.device.type != "mps":
            wide = lambda t: None if t is None else t.to(torch.float64)  # noqa: E731
            result = self.solve(QPProblem(*(wide(t) for t in (problem.u_nom, problem.A, problem.b, problem.lb,
                                                               problem.ub))), slack_weight)
            return QPResult(u=result.u.to(dtype), status=result.status)
        k = problem.u_nom
        A, b = problem.A.to(k), problem.b.to(k)
        (B, q, m) = A.shape
        lb, ub = problem.bounds()
        box = (lb, ub)
        pinned = lb == ub  # (B, m): u_j = lb_j is fixed; its two box rows are one equality the search cannot hold
        if bool(pinned.any()):
            fixed = torch.where(pinned, lb, 0.0)
            k = torch.where(pinned, lb, k)
            b = b - (A * fixed[:, None, :]).sum(-1)  # the rows on the free inputs, with the fixed ones moved over
            A = torch.where(pinned[:, None, :], 0.0, A)
            lb, ub = torch.where(pinned, -torch.inf, lb), torch.where(pinned, torch.inf, ub)
        eye = torch.eye(m, dtype=k.dtype, device=k.device).expand(B, m, m)
        C = torch.cat([A, eye, -eye], 1)
        d = torch.cat([b, lb, -ub], 1)
        valid = torch.isfinite(d)
        u, ok = _dual_active_set(C, d, k, valid)
        bad = torch.nonzero(~ok).flatten()
        if bad.numel():
            relaxed_qp = relax(QPProblem(k[bad], A[bad], b[bad], lb[bad], ub[bad]), slack_weight or self.slack_weight)
            C_r, d_r, y0, D = as_rows(relaxed_qp)
            y, relaxed = _dual_active_set(C_r, d_r, y0, torch.isfinite(d_r))
            if not bool(relaxed.all()):
                raise SolverError("active-set found no solution of a relaxed QP, which always has one; "
                                  "check the box (lb <= ub) or use solver='daqp'")
            u = u.clone()
            u[bad] = (y / D)[:, :m]
        status = torch.where(ok, OPTIMAL, RELAXED).to(torch.int64)
        return QPResult(u=torch.minimum(torch.maximum(u, box[0]), box[1]), status=status)


def _dual_active_set(C: Tensor, d: Tensor, x0: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """``argmin ½‖x − x₀‖² s.t. C x >= d`` on the ``valid: (B, c)`` rows: ``x: (B, n)``, ``feasible: (B,)``."""
    with torch.no_grad():
        active, feasible = _search(C.detach(), d.detach(), x0.detach(), valid)
    # the KKT system of the active set found, with autograd: x = x₀ + N_Wᵀλ, G_W λ = d_W − N_W x₀
    x, lam = _kkt(C, d, x0, active, x0)
    x, _ = _kkt(C, d, x0, active, x, lam)  # one step of iterative refinement
    return x, feasible


def _kkt(C: Tensor, d: Tensor, x0: Tensor, active: Tensor, x: Tensor, lam: Tensor | None = None
         ) -> tuple[Tensor, Tensor]:
    """From ``x``, the point and multipliers of the equality-constrained QP on ``active: (B, c)``."""
    Cw = C * active[..., None]
    G = Cw @ Cw.mT + torch.diag_embed((~active).to(C))
    res = torch.where(active, d.nan_to_num(0.0, 0.0, 0.0) - (C @ x[..., None])[..., 0], 0.0)
    step = torch.linalg.solve(G, res[..., None])[..., 0]
    lam = step if lam is None else lam + step
    return x + (Cw.mT @ step[..., None])[..., 0], lam


def _search(C: Tensor, d: Tensor, x0: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """The active set ``(B, c)`` of the optimum and feasibility ``(B,)``; every state steps each pass."""
    (B, nc, n), dev = C.shape, C.device
    norm = torch.linalg.vector_norm(C, dim=-1)  # (B, c)
    d = torch.where(valid, d, 0.0)
    unit = norm > 0
    safe_norm = torch.where(unit, norm, 1.0)
    scale = torch.cat([x0.abs(), torch.where(unit, d.abs() / safe_norm, 0.0)], 1).amax(1)
    tol = TOL * (1 + scale)
    # a zero row 0 >= d > 0 is infeasible whatever x
    feasible = ~(valid & ~unit & (d > tol[:, None])).any(1)
    candidate = valid & unit
    x, active = x0.clone(), torch.zeros(B, nc, dtype=torch.bool, device=dev)
    lam, lp = torch.zeros(B, nc, dtype=C.dtype, device=dev), torch.zeros(B, dtype=C.dtype, device=dev)
    p = torch.full((B,), -1, dtype=torch.long, device=dev)
    run = feasible.clone()
    Gram, rows = C @ C.mT, torch.arange(B, device=dev)
    out_active, out_feasible, idx = active.clone(), feasible.clone(), rows
    for _ in range(8 * (n + nc) + 16):
        # states without a row to add pick the most violated one, or are done
        s = ((C * x[:, None]).sum(-1) - d) / safe_norm
        worst, j = torch.where(candidate & ~active, s, torch.inf).min(1)
        new = run & (p < 0)
        p = torch.where(new & (worst < -tol), j, p)
        lp = torch.where(new, 0.0, lp)
        run &= p >= 0
        count = int(run.sum())
        if 2 * count <= len(run):  # keep only the states still stepping: the tail is short
            out_active[idx], out_feasible[idx] = active, feasible
            if not count:
                return out_active, out_feasible
            keep = torch.nonzero(run).flatten()
            C, d, x, active, lam, lp, p, run, feasible, norm, unit, safe_norm, tol, candidate, Gram, idx = (
                t[keep] for t in (C, d, x, active, lam, lp, p, run, feasible, norm, unit, safe_norm, tol,
                                  candidate, Gram, idx))
            rows = torch.arange(len(keep), device=dev)
        pi = p.clamp_min(0)
        cp = C[rows, pi]  # (B, n)
        act = active & run[:, None]
        G = torch.where(act[:, :, None] & act[:, None, :], Gram, 0.0) + torch.diag_embed((~act).to(C))
        LU = torch.linalg.lu_factor(G)
        r = torch.linalg.lu_solve(*LU, torch.where(act, (C * cp[:, None]).sum(-1), 0.0)[..., None])[..., 0]
        z = cp - (C * r[..., None]).sum(1)
        r = r + torch.linalg.lu_solve(*LU, torch.where(act, (C * z[:, None]).sum(-1), 0.0)[..., None])[..., 0]
        z = cp - (C * r[..., None]).sum(1)
        zz = (z * z).sum(1)
        sp = (cp * x).sum(1) - d[rows, pi]
        primal = zz > DEP * norm[rows, pi] ** 2
        t2 = torch.where(primal, (-sp / torch.where(primal, zz, 1.0)).clamp_min(0.0), torch.inf)
        ratio = torch.where(act & (r > 0), lam / torch.where(r > 0, r, 1.0), torch.inf)
        t1, l = ratio.min(1)
        dead = run & ~torch.isfinite(t1) & ~torch.isfinite(t2)
        feasible &= ~dead
        run &= ~dead
        t = torch.where(run, torch.minimum(t1, t2), 0.0)
        x = x + torch.where(primal, t, 0.0)[:, None] * z
        lam = torch.where(act, lam - t[:, None] * r, lam)
        lp = lp + t
        full = run & (t2 <= t1)
        partial = run & ~full
        # full step: p joins with multiplier lp; partial: row l leaves (its multiplier is 0 now)
        join = full[:, None] & (torch.arange(nc, device=dev) == pi[:, None])
        leave = partial[:, None] & (torch.arange(nc, device=dev) == l[:, None])
        active = (active | join) & ~leave
        lam = torch.where(join, lp[:, None], torch.where(leave, 0.0, lam))
        p = torch.where(full, -1, p)
    raise SolverError("active-set hit its iteration limit; use solver='daqp'")
