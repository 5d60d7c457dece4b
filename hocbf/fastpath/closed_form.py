"""The safety-filter QP solved exactly in a few scalar operations, in C and in Python.

Two structures have a closed form: one constraint with any ``m`` (the breakpoint search of
`ClosedFormQP`, ported line for line), and one control with any ``q`` (an interval, or, when the
interval is empty, on the unit-normal rows, the 1-D relaxed QP ``min ½(u−k)² + ½ρ Σ max(0, b_i − a_i u)²``
on the box, whose derivative is piecewise linear). Both solve the problem of `hocbf.qp` with its
policies: ``rho > 0`` is ``slack`` (dimensionless ρ on unit-normal rows, as `QPBackend`), ``rho <= 0``
is ``least-violation`` (exact: the box corner maximizing ``a·u`` for one row; the unique minimiser of
the summed squared violations on the box for one control). ``status`` is 1.0 (RELAXED) where the hard
QP is infeasible, ``slack`` the violation ``max(0, b − A u)`` of each row (0 where feasible).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

from .cbuild import c_source

#: relative tolerance of the feasibility tests, as `ClosedFormQP`
REL_TOL = 1e-12


def fusable(m: int, q: int) -> bool:
    """Whether the fast path has a closed form for ``m`` controls and ``q`` constraints."""
    return q == 1 or m == 1


#: ``hocbf_qp_row`` and ``hocbf_qp_scalar`` (``hocbf/fastpath/c/closed_form.c``), after `scalar.C_PRELUDE`;
#: the rollout's bookkeeping (``hocbf_record``, ``hocbf_commit``, ``hocbf_box_goal``) is in that file too
C_SOURCE = c_source("closed_form.c")


def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


def solve_row(k: Sequence[float], a: Sequence[float], b: float, lb: Sequence[float], ub: Sequence[float],
              rho: float) -> tuple[list[float], float, list[float]]:
    """One constraint, any ``m``: ``(u, status, slack)`` as `ClosedFormQP` (Python floats); ``rho <= 0``: least-violation.

    The row is first scaled by a power of two (exact) to ``max |a_i|`` in [0.5, 1), as ``hocbf_qp_row``: the
    same constraint, whose sums of squares neither overflow nor underflow, at any scale of ``(a, b)``."""
    m, a_raw, b_raw = len(k), a, b
    amax = max((abs(v) for v in a_raw), default=0.0)
    e = math.frexp(amax)[1] if 0 < amax < math.inf else 0
    a, b = [math.ldexp(v, -e) for v in a_raw], math.ldexp(b_raw, -e)
    best = 0.0
    for i in range(m):
        corner = 0.0 if a[i] == 0 else (ub[i] if a[i] > 0 else lb[i])
        best += a[i] * corner
    feasible = best >= b - REL_TOL * max(abs(b), abs(best), 1.0)
    norm2 = sum(v * v for v in a) or 1.0
    if not feasible and rho <= 0:
        u = [ub[i] if a[i] > 0 else lb[i] if a[i] < 0 else _clip(k[i], lb[i], ub[i]) for i in range(m)]
        return u, 1.0, [max(b_raw - sum(a_raw[i] * u[i] for i in range(m)), 0.0)]
    inv_rho = 0.0 if feasible else norm2 / rho
    enter, leave = [math.inf] * m, [math.inf] * m
    for i in range(m):
        if a[i] != 0:
            tl, tu = (lb[i] - k[i]) / a[i], (ub[i] - k[i]) / a[i]
            enter[i], leave[i] = min(tl, tu), max(tl, tu)
    ts = sorted([0.0, *(max(e, 0.0) for e in enter), *(max(v, 0.0) for v in leave)])
    g, running, below = [], -math.inf, 0
    for j, tj in enumerate(ts):
        finite = math.isfinite(tj)
        ts[j] = tj if finite else 0.0
        gj = sum(a[i] * _clip(k[i] + ts[j] * a[i], lb[i], ub[i]) for i in range(m)) + inv_rho * ts[j]
        running = max(running, gj if finite else math.inf)
        g.append(running)
        below += running < b
    j = max(below - 1, 0)
    slope = inv_rho + sum(a[i] * a[i] for i in range(m) if enter[i] <= ts[j] < leave[i])
    lam = max(ts[j] + ((b - g[j]) / slope if slope > 0 else 0.0), 0.0)
    u = [_clip(k[i] + lam * a[i], lb[i], ub[i]) for i in range(m)]
    viol = 0.0 if feasible else max(b_raw - sum(a_raw[i] * u[i] for i in range(m)), 0.0)
    return u, 0.0 if feasible else 1.0, [viol]


def solve_scalar(k: float, a_raw: Sequence[float], b_raw: Sequence[float], lb: float, ub: float,
                 rho: float) -> tuple[list[float], float, list[float]]:
    """One control, any ``q``: ``(u, status, slack)`` as ``hocbf_qp_scalar`` (``rho <= 0``: least-violation)."""
    q, lo, hi, ok = len(a_raw), lb, ub, True
    for i in range(q):
        if a_raw[i] > 0:
            lo = max(lo, b_raw[i] / a_raw[i])
        elif a_raw[i] < 0:
            hi = min(hi, b_raw[i] / a_raw[i])
        elif b_raw[i] > REL_TOL * max(abs(b_raw[i]), 1.0):
            ok = False

    def result(u: float) -> tuple[list[float], float, list[float]]:
        return [u], 0.0 if ok_all else 1.0, [0.0 if ok_all else max(b_raw[i] - a_raw[i] * u, 0.0) for i in range(q)]

    if (ok or rho <= 0) and lo <= hi + REL_TOL * max(abs(lo), abs(hi), 1.0):
        ok_all = ok
        return result(_clip(k, lo, hi))
    ok_all = False
    norm = [abs(v) if v != 0 else 1.0 for v in a_raw]
    a = [a_raw[i] / norm[i] for i in range(q)]
    b = [b_raw[i] / norm[i] for i in range(q)]
    w_k, w = (1.0, rho) if rho > 0 else (0.0, 1.0)

    def slope(u: float) -> float:
        return w_k * (u - k) - sum(w * a[i] * (b[i] - a[i] * u) for i in range(q) if b[i] - a[i] * u > 0)

    p = sorted(b[i] / a[i] for i in range(q) if a[i] != 0)
    seg = 0
    while seg < len(p) and slope(p[seg]) < 0:
        seg += 1
    left = p[seg - 1] if seg > 0 else -math.inf
    right = p[seg] if seg < len(p) else math.inf
    if math.isfinite(left) and math.isfinite(right):
        probe = 0.5 * (left + right)
    else:
        probe = left + 1.0 if math.isfinite(left) else right - 1.0 if math.isfinite(right) else 0.0
    num, den = w_k * k, w_k
    for i in range(q):
        if a[i] != 0 and a[i] * probe < b[i]:
            num += w * a[i] * b[i]
            den += w * a[i] * a[i]
    root = _clip(num / den, left, right) if den > 0 else right if math.isfinite(right) else left
    return result(_clip(root, lb, ub))
