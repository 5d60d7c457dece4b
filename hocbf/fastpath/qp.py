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

#: relative tolerance of the feasibility tests, as `ClosedFormQP`
REL_TOL = 1e-12


def fusable(m: int, q: int) -> bool:
    """Whether the fast path has a closed form for ``m`` controls and ``q`` constraints."""
    return q == 1 or m == 1


C_SOURCE = r"""
#define HOCBF_REL_TOL 1e-12
/* one constraint a.u >= b, any m: ClosedFormQP. rho > 0: the slack policy on the unit-normal row
   (weight rho/|a|^2 on the raw one); rho <= 0: least-violation (the box corner maximizing a.u) */
static void hocbf_qp_row(int m, const double* k, const double* a, double b, const double* lb,
                         const double* ub, double rho, double* u, double* slack, double* status) {
    double best = 0.0;
    for (int i = 0; i < m; ++i) {
        double corner = a[i] > 0 ? ub[i] : lb[i];
        if (a[i] == 0) corner = 0.0;
        best += a[i] * corner;
    }
    double scale = hocbf_max(hocbf_max(fabs(b), fabs(best)), 1.0);
    int feasible = best >= b - HOCBF_REL_TOL * scale;
    double norm2 = 0.0;
    for (int i = 0; i < m; ++i) norm2 += a[i] * a[i];
    if (norm2 == 0) norm2 = 1.0;
    if (!feasible && rho <= 0) {  /* least-violation: exact */
        double viol = b;
        for (int i = 0; i < m; ++i) {
            u[i] = a[i] > 0 ? ub[i] : a[i] < 0 ? lb[i] : hocbf_min(hocbf_max(k[i], lb[i]), ub[i]);
            viol -= a[i] * u[i];
        }
        slack[0] = hocbf_max(viol, 0.0);
        *status = 1.0;
        return;
    }
    double inv_rho = feasible ? 0.0 : norm2 / rho;
    double enter[m], leave[m], t[2 * m + 1], g[2 * m + 1];
    for (int i = 0; i < m; ++i) {
        int nz = a[i] != 0;
        double sa = nz ? a[i] : 1.0;
        double tl = (lb[i] - k[i]) / sa, tu = (ub[i] - k[i]) / sa;
        enter[i] = nz ? hocbf_min(tl, tu) : INFINITY;
        leave[i] = nz ? hocbf_max(tl, tu) : INFINITY;
    }
    int n = 2 * m + 1;
    t[0] = 0.0;
    for (int i = 0; i < m; ++i) { t[1 + i] = hocbf_max(enter[i], 0.0); t[1 + m + i] = hocbf_max(leave[i], 0.0); }
    for (int i = 1; i < n; ++i) {  /* insertion sort */
        double v = t[i]; int j = i - 1;
        while (j >= 0 && t[j] > v) { t[j + 1] = t[j]; --j; }
        t[j + 1] = v;
    }
    int below = 0;
    double running = -INFINITY;
    for (int j = 0; j < n; ++j) {
        int finite = isfinite(t[j]);
        double ts = finite ? t[j] : 0.0, gj = 0.0;
        for (int i = 0; i < m; ++i) {
            double ui = hocbf_min(hocbf_max(k[i] + ts * a[i], lb[i]), ub[i]);
            gj += a[i] * ui;
        }
        gj += inv_rho * ts;
        if (!finite) gj = INFINITY;
        running = hocbf_max(running, gj);
        g[j] = running;
        t[j] = ts;
        if (g[j] < b) ++below;
    }
    int j = below - 1 < 0 ? 0 : below - 1;
    double slope = inv_rho;
    for (int i = 0; i < m; ++i)
        if (enter[i] <= t[j] && t[j] < leave[i]) slope += a[i] * a[i];
    double step = slope > 0 ? (b - g[j]) / slope : 0.0;
    double lam = hocbf_max(t[j] + step, 0.0);
    for (int i = 0; i < m; ++i) u[i] = hocbf_min(hocbf_max(k[i] + lam * a[i], lb[i]), ub[i]);
    double viol = b;
    for (int i = 0; i < m; ++i) viol -= a[i] * u[i];
    slack[0] = feasible ? 0.0 : hocbf_max(viol, 0.0);
    *status = feasible ? 0.0 : 1.0;
}

/* derivative of the relaxed 1-D objective at u: w_k (u - k) - rho sum a_i (b_i - a_i u)_+ */
static double hocbf_dslack(int q, double w_k, double k, const double* a, const double* b, double rho, double u) {
    double d = w_k * (u - k);
    for (int i = 0; i < q; ++i) { double v = b[i] - a[i] * u; if (v > 0) d -= rho * a[i] * v; }
    return d;
}

/* one control, q constraints a_i u >= b_i; where infeasible, on the unit-normal rows: rho > 0 the
   slack policy, rho <= 0 least-violation (min sum of squared violations on the box; unique in 1-D) */
static void hocbf_qp_scalar(int q, double k, const double* a_raw, const double* b_raw, double lb, double ub,
                            double rho, double* u, double* slack, double* status) {
    double lo = lb, hi = ub;
    int ok = 1;
    for (int i = 0; i < q; ++i) {
        if (a_raw[i] > 0) lo = hocbf_max(lo, b_raw[i] / a_raw[i]);
        else if (a_raw[i] < 0) hi = hocbf_min(hi, b_raw[i] / a_raw[i]);
        else if (b_raw[i] > HOCBF_REL_TOL * hocbf_max(fabs(b_raw[i]), 1.0)) ok = 0;
    }
    if ((ok || rho <= 0) && lo <= hi + HOCBF_REL_TOL * hocbf_max(hocbf_max(fabs(lo), fabs(hi)), 1.0)) {
        /* feasible, or (least-violation) infeasible only through a zero row, which u cannot change */
        *u = hocbf_min(hocbf_max(k, lo), hi);
        for (int i = 0; i < q; ++i) slack[i] = ok ? 0.0 : hocbf_max(b_raw[i] - a_raw[i] * (*u), 0.0);
        *status = ok ? 0.0 : 1.0;
        return;
    }
    double a[q], b[q], p[q];
    for (int i = 0; i < q; ++i) {  /* unit-normal rows: a = +-1 (a zero row stays, it moves nothing) */
        double na = a_raw[i] != 0 ? fabs(a_raw[i]) : 1.0;
        a[i] = a_raw[i] / na; b[i] = b_raw[i] / na;
    }
    double w_k = rho > 0 ? 1.0 : 0.0, w = rho > 0 ? rho : 1.0;
    int n = 0;
    for (int i = 0; i < q; ++i)
        if (a[i] != 0) {
            double v = b[i] / a[i]; int j = n - 1;
            while (j >= 0 && p[j] > v) { p[j + 1] = p[j]; --j; }
            p[j + 1] = v; ++n;
        }
    int seg = 0;  /* the root of the increasing derivative lies in (p[seg-1], p[seg]] */
    while (seg < n && hocbf_dslack(q, w_k, k, a, b, w, p[seg]) < 0) ++seg;
    double left = seg > 0 ? p[seg - 1] : -INFINITY, right = seg < n ? p[seg] : INFINITY;
    double probe = isfinite(left) && isfinite(right) ? 0.5 * (left + right)
                 : isfinite(left) ? left + 1.0 : isfinite(right) ? right - 1.0 : 0.0;
    double num = w_k * k, den = w_k;
    for (int i = 0; i < q; ++i)
        if (a[i] != 0 && a[i] * probe < b[i]) { num += w * a[i] * b[i]; den += w * a[i] * a[i]; }
    /* den = 0: the derivative is 0 on the segment (no violated row), any point of it is a minimiser */
    double root = den > 0 ? hocbf_min(hocbf_max(num / den, left), right) : isfinite(right) ? right : left;
    *u = hocbf_min(hocbf_max(root, lb), ub);
    for (int i = 0; i < q; ++i) slack[i] = hocbf_max(b_raw[i] - a_raw[i] * (*u), 0.0);
    *status = 1.0;
}

/* a rollout's bookkeeping, as `simulate` does it: h and min h of the active states */
void hocbf_record(int64_t B, int64_t q, const double* out, int64_t W, int64_t off_h, const uint8_t* active,
                  double* hs, int64_t hs_stride, double* min_h) {
    for (int64_t i = 0; i < B; ++i) {
        const double* h = out + i * W + off_h;
        double lo = INFINITY;
        for (int64_t j = 0; j < q; ++j) { hs[i * hs_stride + j] = h[j]; lo = j ? hocbf_min(lo, h[j]) : h[j]; }
        if (active[i]) min_h[i] = hocbf_min(min_h[i], lo);
    }
}

/* the step taken: x, u, counters of the active states; returns the first non-finite x_next (-1: none) */
int64_t hocbf_commit(int64_t B, int64_t n, int64_t m, const double* out, int64_t W, int64_t off_u,
                     int64_t off_status, int64_t off_x, const uint8_t* active, double* x, double* xs,
                     int64_t xs_stride, double* us, int64_t us_stride, int64_t* n_steps, int64_t* infeasible) {
    for (int64_t i = 0; i < B; ++i)
        for (int64_t j = 0; j < n; ++j)
            if (!isfinite(out[i * W + off_x + j])) return i;
    for (int64_t i = 0; i < B; ++i) {
        const double* o = out + i * W;
        if (active[i]) {
            for (int64_t j = 0; j < n; ++j) x[i * n + j] = o[off_x + j];
            for (int64_t j = 0; j < m; ++j) us[i * us_stride + j] = o[off_u + j];
            n_steps[i] += 1;
            infeasible[i] += o[off_status] == 1.0;
        }
        for (int64_t j = 0; j < n; ++j) xs[i * xs_stride + j] = x[i * n + j];
    }
    return -1;
}

/* BoxGoal: reached |= inside & active; with stop, active &= ~reached; returns how many stay active */
int64_t hocbf_box_goal(int64_t B, int64_t n, const double* x, int64_t d, const int64_t* pos, const double* center,
                       const double* half, uint8_t* active, uint8_t* reached, int64_t stop) {
    int64_t count = 0;
    for (int64_t i = 0; i < B; ++i) {
        int inside = 1;
        for (int64_t j = 0; j < d; ++j) inside &= fabs(x[i * n + pos[j]] - center[j]) <= half[j];
        reached[i] = reached[i] || (inside && active[i]);
        if (stop && reached[i]) active[i] = 0;
        count += active[i];
    }
    return count;
}
"""


def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


def solve_row(k: Sequence[float], a: Sequence[float], b: float, lb: Sequence[float], ub: Sequence[float],
              rho: float) -> tuple[list[float], float, list[float]]:
    """One constraint, any ``m``: ``(u, status, slack)`` as `ClosedFormQP` (Python floats); ``rho <= 0``: least-violation."""
    m = len(k)
    best = 0.0
    for i in range(m):
        corner = 0.0 if a[i] == 0 else (ub[i] if a[i] > 0 else lb[i])
        best += a[i] * corner
    feasible = best >= b - REL_TOL * max(abs(b), abs(best), 1.0)
    norm2 = sum(v * v for v in a) or 1.0
    if not feasible and rho <= 0:
        u = [ub[i] if a[i] > 0 else lb[i] if a[i] < 0 else _clip(k[i], lb[i], ub[i]) for i in range(m)]
        return u, 1.0, [max(b - sum(a[i] * u[i] for i in range(m)), 0.0)]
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
    viol = 0.0 if feasible else max(b - sum(a[i] * u[i] for i in range(m)), 0.0)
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
