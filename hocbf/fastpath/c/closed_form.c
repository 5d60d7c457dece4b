/* The exact closed forms of the safety-filter QP (hocbf/fastpath/qp.py: C_SOURCE, after the prelude):
   one row with any m (ClosedFormQP's breakpoint search, line for line), and one control with any q. */
#define HOCBF_REL_TOL 1e-12
/* one constraint a.u >= b, any m: ClosedFormQP. rho > 0: the slack policy on the unit-normal row
   (weight rho/|a|^2 on the raw one); rho <= 0: least-violation (the box corner maximizing a.u) */
HOCBF_UNUSED static void hocbf_qp_row(int m, const double* k, const double* a_raw, double b_raw, const double* lb,
                         const double* ub, double rho, double* u, double* slack, double* status) {
    /* the row scaled by a power of two (exact) to max |a_i| in [0.5, 1): the same constraint, whose sums of
       squares neither overflow nor underflow and whose tolerances are in the units of u, at any scale */
    double amax = 0.0, a[m];
    for (int i = 0; i < m; ++i) amax = hocbf_max(amax, fabs(a_raw[i]));
    int e = 0;
    if (amax > 0 && isfinite(amax)) frexp(amax, &e);
    for (int i = 0; i < m; ++i) a[i] = ldexp(a_raw[i], -e);
    double b = ldexp(b_raw, -e);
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
        double viol = b_raw;
        for (int i = 0; i < m; ++i) {
            u[i] = a[i] > 0 ? ub[i] : a[i] < 0 ? lb[i] : hocbf_min(hocbf_max(k[i], lb[i]), ub[i]);
            viol -= a_raw[i] * u[i];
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
    double viol = b_raw;
    for (int i = 0; i < m; ++i) viol -= a_raw[i] * u[i];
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
HOCBF_UNUSED static void hocbf_qp_scalar(int q, double k, const double* a_raw, const double* b_raw, double lb, double ub,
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
