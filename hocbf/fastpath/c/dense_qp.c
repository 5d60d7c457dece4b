/* The exact dense QP (hocbf/fastpath/dense_qp.py, which documents it): Goldfarb-Idnani dual active set and a
   primal-dual active set for least-violation's stage 1. C99, no malloc, no globals, needs <math.h> and
   <stdint.h>. dense_qp.py writes the constants shared with Python before it: HOCBF_QP_MAXM, HOCBF_QP_MAXQ, the
   policy codes HOCBF_QP_LEAST_VIOLATION, HOCBF_QP_SLACK, HOCBF_QP_RAISE, and hocbf.qp's HOCBF_QP_LV_EPS and
   HOCBF_QP_REFINE. */
#define HOCBF_QP_MAXN (HOCBF_QP_MAXM + HOCBF_QP_MAXQ)
#define HOCBF_QP_MAXC (HOCBF_QP_MAXQ + 2 * HOCBF_QP_MAXN)
/* a violation below tol * scale counts as none; a row whose normal leaves less than sin = 1e-9 of
   itself outside the span of the active rows counts as dependent on them */
#define HOCBF_QP_TOL 1e-12
#define HOCBF_QP_DEP 1e-18

/* fmax and fmin with their NaN rule (a NaN argument loses to a number), inlined: libm's are calls through
   the PLT, 18% of a 20-row QP's time. Written as a select on the first argument's NaN so that gcc emits
   maxsd/minsd and a blend, not a branch: `(b > a || a != a) ? b : a` cost 20% more on a 26-row QP */
static inline double hocbf_fmax(double a, double b) { double c = b > a ? b : a; return a != a ? b : c; }
static inline double hocbf_fmin(double a, double b) { double c = b < a ? b : a; return a != a ? b : c; }

/* the part h = Qᵀc of c in the span of the orthonormal rows Q[0..na) and the rest z (twice, for
   orthogonality to rounding) */
static void hocbf_gi_project(int n, int na, double Q[][HOCBF_QP_MAXN], const double *c, double *h, double *z) {
    for (int i = 0; i < n; ++i) z[i] = c[i];
    for (int a = 0; a < na; ++a) h[a] = 0.0;
    for (int pass = 0; pass < 2; ++pass)
        for (int a = 0; a < na; ++a) {
            double g = 0.0;
            for (int i = 0; i < n; ++i) g += Q[a][i] * z[i];
            h[a] += g;
            for (int i = 0; i < n; ++i) z[i] -= g * Q[a][i];
        }
}

/* append the normal c (with its projection h, z) to the QR factors of the active rows */
static void hocbf_gi_append(int n, int na, double Q[][HOCBF_QP_MAXN], double R[][HOCBF_QP_MAXN],
                            const double *h, const double *z) {
    double zz = 0.0;
    for (int i = 0; i < n; ++i) zz += z[i] * z[i];
    double nz = sqrt(zz);
    for (int i = 0; i < n; ++i) Q[na][i] = z[i] / nz;
    for (int a = 0; a < na; ++a) R[a][na] = h[a];
    R[na][na] = nz;
}

/* min ½‖x − x0‖² s.t. C x >= d (nc rows of length n, row-major). Returns 0 optimal, 2 infeasible,
   3 iteration limit. ``W0[0..n0)``: rows to start active (a warm start, as equalities): taken where
   their multipliers are >= 0 (the dual method's invariant), else it starts cold. */
static int hocbf_gi(int n, int nc, const double *C, const double *d, const double *x0, double *x,
                    const int *W0, int n0) {
    double Q[HOCBF_QP_MAXN][HOCBF_QP_MAXN], R[HOCBF_QP_MAXN][HOCBF_QP_MAXN];
    double lam[HOCBF_QP_MAXN], h[HOCBF_QP_MAXN], z[HOCBF_QP_MAXN], r[HOCBF_QP_MAXN], norm[HOCBF_QP_MAXC];
    double inv[HOCBF_QP_MAXC];  /* 1 / norm, 0 for a zero row: the scans multiply */
    int W[HOCBF_QP_MAXN], in[HOCBF_QP_MAXC], na = 0;
    double scale = 1.0;
    for (int i = 0; i < n; ++i) { x[i] = x0[i]; scale = hocbf_fmax(scale, fabs(x0[i])); }
    for (int j = 0; j < nc; ++j) {
        double s = 0.0;
        for (int i = 0; i < n; ++i) s += C[j * n + i] * C[j * n + i];
        norm[j] = sqrt(s);
        inv[j] = norm[j] > 0 ? 1.0 / norm[j] : 0.0;
        in[j] = 0;
        scale = hocbf_fmax(scale, fabs(d[j]) * inv[j]);
    }
    double tol = HOCBF_QP_TOL * scale;
    for (int j = 0; j < nc; ++j)
        if (norm[j] == 0 && d[j] > tol) return 2;  /* 0 >= d > 0 */
    /* a warm start: up to 3 tries; a row whose multiplier is < 0 goes last (a dependent row before it can
       then take its place), and out on its second time */
    int order[HOCBF_QP_MAXN + HOCBF_QP_MAXC], moved[HOCBF_QP_MAXC], no = 0;
    for (int w = 0; w < n0; ++w) { order[no++] = W0[w]; moved[W0[w]] = 0; }
    for (int attempt = 0; attempt < 3 && no; ++attempt) {
        for (int w = 0; w < no; ++w) {
            const double *cp = C + order[w] * n;
            if (norm[order[w]] == 0 || na == n) continue;
            hocbf_gi_project(n, na, Q, cp, h, z);
            double zz = 0.0;
            for (int i = 0; i < n; ++i) zz += z[i] * z[i];
            if (zz <= HOCBF_QP_DEP * norm[order[w]] * norm[order[w]]) continue;  /* dependent on those before */
            hocbf_gi_append(n, na, Q, R, h, z);
            W[na] = order[w]; in[order[w]] = 1; ++na;
        }
        /* x = x0 + Qᵀy on the rows W (Rᵀy = d_W − C_W x0), λ = R⁻¹y */
        for (int a = 0; a < na; ++a) {
            double v = d[W[a]];
            for (int i = 0; i < n; ++i) v -= C[W[a] * n + i] * x0[i];
            for (int e = 0; e < a; ++e) v -= R[e][a] * r[e];
            r[a] = v / R[a][a];
        }
        int ok = 1;
        for (int a = na - 1; a >= 0; --a) {
            double v = r[a];
            for (int e = a + 1; e < na; ++e) v -= R[a][e] * lam[e];
            lam[a] = v / R[a][a];
            if (lam[a] < -tol) ok = 0;
        }
        if (ok) {
            for (int a = 0; a < na; ++a) {
                lam[a] = hocbf_fmax(lam[a], 0.0);
                for (int i = 0; i < n; ++i) x[i] += r[a] * Q[a][i];
            }
            break;
        }
        int keep = 0, late[HOCBF_QP_MAXN], nl = 0;
        for (int a = 0; a < na; ++a) {
            in[W[a]] = 0;
            if (lam[a] < -tol && !moved[W[a]]++) late[nl++] = W[a];
        }
        for (int w = 0; w < no; ++w) {
            int j = order[w], neg = 0;
            for (int a = 0; a < na; ++a) neg |= W[a] == j && lam[a] < -tol;
            if (!neg) order[keep++] = j;
        }
        for (int l = 0; l < nl; ++l) order[keep++] = late[l];
        no = keep;
        na = 0;
    }
    int limit = 8 * (n + nc) + 16;
    for (int it = 0; it < limit;) {
        int p = -1;
        double worst = -tol, sv[HOCBF_QP_MAXC];
        /* the normalized slacks first, a loop without a branch (a zero row's is 0 or NaN: never picked) */
        for (int j = 0; j < nc; ++j) {
            double s = -d[j];
            for (int i = 0; i < n; ++i) s += C[j * n + i] * x[i];
            sv[j] = s * inv[j];
        }
        for (int j = 0; j < nc; ++j)
            if (!in[j] && sv[j] < worst) { worst = sv[j]; p = j; }
        if (p < 0) return 0;
        const double *cp = C + p * n;
        double lp = 0.0;
        for (;;) {
            if (++it > limit) return 3;
            hocbf_gi_project(n, na, Q, cp, h, z);
            for (int a = na - 1; a >= 0; --a) {  /* r = R⁻¹ h: the dual step direction */
                double v = h[a];
                for (int c = a + 1; c < na; ++c) v -= R[a][c] * r[c];
                r[a] = v / R[a][a];
            }
            double zz = 0.0, sp = -d[p];
            for (int i = 0; i < n; ++i) { zz += z[i] * z[i]; sp += cp[i] * x[i]; }
            double t2 = zz > HOCBF_QP_DEP * norm[p] * norm[p] ? -sp / zz : INFINITY;
            if (t2 < 0) t2 = 0.0;
            double t1 = INFINITY;
            int l = -1;
            for (int a = 0; a < na; ++a)
                if (r[a] > 0 && lam[a] / r[a] < t1) { t1 = lam[a] / r[a]; l = a; }
            if (!isfinite(t1) && !isfinite(t2)) return 2;
            double t = hocbf_fmin(t1, t2);
            if (isfinite(t2))
                for (int i = 0; i < n; ++i) x[i] += t * z[i];
            for (int a = 0; a < na; ++a) lam[a] -= t * r[a];
            lp += t;
            if (t2 <= t1) {  /* full step: p joins the active set */
                hocbf_gi_append(n, na, Q, R, h, z);
                W[na] = p; lam[na] = lp; in[p] = 1; ++na;
                break;
            }
            /* partial step: row W[l] leaves; refactor the rest */
            in[W[l]] = 0;
            for (int a = l; a < na - 1; ++a) { W[a] = W[a + 1]; lam[a] = lam[a + 1]; }
            --na;
            for (int a = 0; a < na; ++a) {
                hocbf_gi_project(n, a, Q, C + W[a] * n, h, z);
                hocbf_gi_append(n, a, Q, R, h, z);
            }
        }
    }
    return 3;
}

/* the hard QP in u (n = m): the rows, then the finite faces of the box; ``V, bs`` (or 0): the rows
   and box faces to start active (stage 1's violated rows and bounds, for stage 2).
   Presolve (as QP solvers do with singleton rows): a row with one nonzero entry, a_i u_i >= b, is a bound on
   u_i; those rows tighten the box and leave the active-set iteration (joint and input limits, a box barrier
   on a fully actuated point: often every row). Where the tightened box is empty, every row stays a row and
   Goldfarb–Idnani proves the infeasibility as before. */
static int hocbf_dense_hard(int m, int q, const double *k, const double *A, const double *b,
                            const double *lb, const double *ub, double *u, const int *V, const signed char *bs) {
    double C[(HOCBF_QP_MAXQ + 2 * HOCBF_QP_MAXM) * HOCBF_QP_MAXM], d[HOCBF_QP_MAXQ + 2 * HOCBF_QP_MAXM];
    double lo[HOCBF_QP_MAXM], hi[HOCBF_QP_MAXM];
    int W0[HOCBF_QP_MAXQ + 2 * HOCBF_QP_MAXM], n0 = 0, nc = 0, single[HOCBF_QP_MAXQ], row[HOCBF_QP_MAXQ];
    W0[0] = 0;  /* gcc cannot see that n0 guards W0 */
    for (int i = 0; i < m; ++i) { lo[i] = lb[i]; hi[i] = ub[i]; }
    for (int j = 0; j < q; ++j) {
        int nz = 0, at = 0;
        for (int i = 0; i < m; ++i)
            if (A[j * m + i] != 0) { ++nz; at = i; }
        single[j] = -1;
        if (nz != 1) continue;
        double a = A[j * m + at], bound = b[j] / a;
        if (!isfinite(bound)) continue;  /* NaN b, or a tiny a: left to the iteration */
        single[j] = at;
        if (a > 0) lo[at] = hocbf_fmax(lo[at], bound);
        else hi[at] = hocbf_fmin(hi[at], bound);
    }
    int empty = 0;
    for (int i = 0; i < m; ++i) empty |= !(lo[i] <= hi[i]);
    for (int j = 0; j < q; ++j) {
        if (single[j] >= 0 && !empty) continue;
        for (int i = 0; i < m; ++i) C[nc * m + i] = A[j * m + i];
        d[nc] = b[j];
        row[j] = nc++;
    }
    const double *L = empty ? lb : lo, *U = empty ? ub : hi;
    if (nc == 0 && !empty) {  /* a box alone: the minimiser is k clamped to it */
        for (int i = 0; i < m; ++i) u[i] = hocbf_fmin(hocbf_fmax(k[i], L[i]), U[i]);
        return 0;
    }
    for (int i = 0; i < m; ++i) {  /* the bounds start first: a row parallel to one is then skipped as dependent */
        if (isfinite(L[i])) {
            if (bs && bs[i] < 0) W0[n0++] = nc;
            for (int c = 0; c < m; ++c) C[nc * m + c] = c == i;
            d[nc++] = L[i];
        }
        if (isfinite(U[i])) {
            if (bs && bs[i] > 0) W0[n0++] = nc;
            for (int c = 0; c < m; ++c) C[nc * m + c] = -(c == i);
            d[nc++] = -U[i];
        }
    }
    for (int j = 0; j < q && V; ++j)
        if (V[j] && (single[j] < 0 || empty)) W0[n0++] = row[j];
    return hocbf_gi(m, nc, C, d, k, u, W0, n0);
}

/* min ½‖u − k‖² + ½w‖s‖² s.t. A_n u + s >= b_n, s >= 0, box, in x = (u, √w s); s out */
static int hocbf_dense_slack(int m, int q, const double *k, const double *An, const double *bn,
                             const double *lb, const double *ub, double w, double *u, double *s) {
    enum { N = HOCBF_QP_MAXN, NC = HOCBF_QP_MAXC };
    double C[NC * N], d[NC], x0[N], x[N];
    int n = m + q, nc = 0;
    double iw = 1.0 / sqrt(w);
    for (int j = 0; j < q; ++j, ++nc) {
        for (int i = 0; i < n; ++i) C[nc * n + i] = i < m ? An[j * m + i] : (i - m == j ? iw : 0.0);
        d[nc] = bn[j];
    }
    for (int j = 0; j < q; ++j, ++nc) {
        for (int i = 0; i < n; ++i) C[nc * n + i] = i == m + j;
        d[nc] = 0.0;
    }
    for (int i = 0; i < m; ++i) {
        if (isfinite(lb[i])) { for (int c = 0; c < n; ++c) C[nc * n + c] = c == i; d[nc++] = lb[i]; }
        if (isfinite(ub[i])) { for (int c = 0; c < n; ++c) C[nc * n + c] = -(c == i); d[nc++] = -ub[i]; }
    }
    for (int i = 0; i < n; ++i) x0[i] = i < m ? k[i] : 0.0;
    int status = hocbf_gi(n, nc, C, d, x0, x, 0, 0);
    for (int i = 0; i < m; ++i) u[i] = x[i];
    for (int j = 0; j < q; ++j) s[j] = hocbf_fmax(x[m + j] * iw, 0.0);
    return status;
}

/* min F(u) = ½‖(bn − An u)₊‖² + ½ε‖u − c‖² over the box (the slack QP with s = (bn − An u)₊ eliminated):
   a primal-dual active-set (semismooth Newton) iteration on the violated rows V and the bound sets bs
   (−1 at lb, +1 at ub, 0 free), each step a Cholesky solve of the free block of Σ_V aᵀa + εI (m × m).
   F is strictly convex and C¹, so a point that passes the KKT check at the end is its minimiser.
   ``warm``: start from ``u, bs`` as given (the previous solve's). Returns 0, or 3 where it did not
   converge or the check failed (the caller then solves the slack QP by Goldfarb–Idnani). */
static int hocbf_dense_pdas(int m, int q, const double *An, const double *bn, const double *lb, const double *ub,
                            const double *c, double eps, double *u, signed char *bs, int *V, int warm) {
    double g[HOCBF_QP_MAXM], H[HOCBF_QP_MAXM][HOCBF_QP_MAXM], rhs[HOCBF_QP_MAXM];
    double L[HOCBF_QP_MAXM][HOCBF_QP_MAXM], y[HOCBF_QP_MAXM];
    int F[HOCBF_QP_MAXM];
    double scale = 1.0;
    for (int i = 0; i < m; ++i) scale = hocbf_fmax(scale, fabs(c[i]));
    for (int j = 0; j < q; ++j) scale = hocbf_fmax(scale, fabs(bn[j]));
    double tol = HOCBF_QP_TOL * scale, tie = 1e-3 * tol;
    if (!warm)
        for (int i = 0; i < m; ++i) { u[i] = hocbf_fmin(hocbf_fmax(c[i], lb[i]), ub[i]); bs[i] = 0; }
    for (int j = 0; j < q; ++j) {
        double v = bn[j];
        for (int i = 0; i < m; ++i) v -= An[j * m + i] * u[i];
        V[j] = v > 0;
    }
    uint64_t seen[8];  /* hashes of the last sets */
    for (int it = 0; it < 4 * (m + q) + 8; ++it) {
        for (int a = 0; a < m; ++a) {
            for (int e = 0; e < m; ++e) H[a][e] = a == e ? eps : 0.0;
            rhs[a] = eps * c[a];
        }
        for (int j = 0; j < q; ++j) {
            if (!V[j]) continue;
            const double *aj = An + j * m;
            for (int a = 0; a < m; ++a) {
                rhs[a] += aj[a] * bn[j];
                for (int e = 0; e < m; ++e) H[a][e] += aj[a] * aj[e];
            }
        }
        int nf = 0;
        for (int i = 0; i < m; ++i) {
            if (bs[i]) u[i] = bs[i] < 0 ? lb[i] : ub[i];
            else F[nf++] = i;
        }
        for (int a = 0; a < nf; ++a) {  /* the free block: H_FF u_F = rhs_F − H_FX u_X, by Cholesky */
            double v = rhs[F[a]];
            for (int i = 0; i < m; ++i) if (bs[i]) v -= H[F[a]][i] * u[i];
            y[a] = v;
            for (int e = 0; e <= a; ++e) {
                double w = H[F[a]][F[e]];
                for (int f = 0; f < e; ++f) w -= L[a][f] * L[e][f];
                if (e < a) L[a][e] = w / L[e][e];
                else if (w > 0) L[a][a] = sqrt(w);
                else return 3;
            }
        }
        for (int a = 0; a < nf; ++a) {
            for (int f = 0; f < a; ++f) y[a] -= L[a][f] * y[f];
            y[a] /= L[a][a];
        }
        for (int a = nf - 1; a >= 0; --a) {
            for (int f = a + 1; f < nf; ++f) y[a] -= L[f][a] * y[f];
            y[a] /= L[a][a];
            u[F[a]] = y[a];
        }
        int changed = 0;
        for (int a = 0; a < nf; ++a) {
            int i = F[a];
            if (u[i] < lb[i]) { u[i] = lb[i]; bs[i] = -1; changed = 1; }
            else if (u[i] > ub[i]) { u[i] = ub[i]; bs[i] = 1; changed = 1; }
        }
        for (int i = 0; i < m; ++i) g[i] = eps * (u[i] - c[i]);  /* the gradient of F at u, its true V */
        for (int j = 0; j < q; ++j) {
            double v = bn[j];
            for (int i = 0; i < m; ++i) v -= An[j * m + i] * u[i];
            /* a row within rounding of its kink keeps its side (else the iteration can cycle there);
               its term in g is below tol either way */
            if ((V[j] && v < -tie) || (!V[j] && v > tie)) { V[j] = !V[j]; changed = 1; }
            if (v > 0)
                for (int i = 0; i < m; ++i) g[i] -= An[j * m + i] * v;
        }
        for (int i = 0; i < m; ++i)
            if ((bs[i] < 0 && g[i] < -tol) || (bs[i] > 0 && g[i] > tol)) { bs[i] = 0; changed = 1; }
        if (!changed) {
            for (int i = 0; i < m; ++i)
                if (!bs[i] && fabs(g[i]) > tol) return 3;
            return 0;
        }
        /* a cycle: the sets (V, bs) of an iteration met again; the caller's Goldfarb–Idnani then decides at once,
           instead of after 4 (m + q) + 8 iterations (the 8% of a 26-row problem's relaxed states that cycle) */
        uint64_t key = 1469598103934665603u;
        for (int j = 0; j < q; ++j) key = (key ^ (uint64_t)(V[j] + 1)) * 1099511628211u;
        for (int i = 0; i < m; ++i) key = (key ^ (uint64_t)(bs[i] + 2)) * 1099511628211u;
        for (int s = 0; s < 8 && s < it; ++s)
            if (seen[s] == key) return 3;
        seen[it % 8] = key;
    }
    return 3;
}

/* stage 1 of least-violation (``eps`` = ε, ``refine`` proximal steps) or the slack policy (ε = 1/ρ, none):
   ``u`` the minimiser of F with centre ``k``, then of F with centre the previous ``u``; PDAS first,
   Goldfarb–Idnani on the slack QP where PDAS does not converge */
static int hocbf_dense_stage1(int m, int q, const double *k, const double *An, const double *bn,
                              const double *lb, const double *ub, double eps, int refine, double *u,
                              int *V, signed char *bs, int *warm) {
    double s[HOCBF_QP_MAXQ], c[HOCBF_QP_MAXM];
    int pdas = hocbf_dense_pdas(m, q, An, bn, lb, ub, k, eps, u, bs, V, 0);
    for (int step = 0; step < refine && pdas == 0; ++step) {
        for (int i = 0; i < m; ++i) c[i] = u[i];
        pdas = hocbf_dense_pdas(m, q, An, bn, lb, ub, c, eps, u, bs, V, 1);
    }
    *warm = pdas == 0;
    if (pdas == 0) return 0;
    int status = hocbf_dense_slack(m, q, k, An, bn, lb, ub, 1.0 / eps, u, s);
    for (int step = 0; step < refine && status == 0; ++step) {
        for (int i = 0; i < m; ++i) c[i] = u[i];
        status = hocbf_dense_slack(m, q, c, An, bn, lb, ub, 1.0 / eps, u, s);
    }
    return status;
}

/* whether one row alone cannot hold in the box, clearly (max over the box of a·u below b by more than
   1e-9 of the row's scale): a certificate of infeasibility that spares the hard QP (else it decides).
   ``wide``: whether some row's largest entry lies outside [1e-100, 1e100] (`hocbf_dense_scale` then scales
   them), found in the same pass over the rows */
static int hocbf_box_infeasible(int m, int q, const double *A, const double *b, const double *lb, const double *ub,
                                int *wide) {
    int infeasible = 0, out = 0;
    for (int j = 0; j < q; ++j) {
        double best = 0.0, size = fabs(b[j]), amax = 0.0;
        for (int i = 0; i < m; ++i) {
            /* max(a·lb, a·ub) without a branch on the sign of a (unpredictable); 0 for a = 0 (0·inf is NaN) */
            double a = A[j * m + i], hi = a * ub[i], lo = a * lb[i], v = hi > lo ? hi : lo;
            v = (a > 0 || a < 0) ? v : 0.0;
            best += v;
            size += fabs(v);
            amax = fabs(a) > amax ? fabs(a) : amax;  /* a NaN entry is passed over, as hocbf_fmax does */
        }
        infeasible |= isfinite(best) && b[j] - best > 1e-9 * (1.0 + size);
        out |= amax > 0 && isfinite(amax) && (amax < 1e-100 || amax > 1e100);
    }
    *wide = out;
    return infeasible;
}

/* whether some row's largest entry lies outside [1e-100, 1e100]; if so, every row into As, bs, those rows scaled
   by a power of two (exact) to [0.5, 1): the same constraints, whose sums of squares neither overflow nor
   underflow. Otherwise nothing is written (the caller keeps A, b: no copy on the common path) */
static int hocbf_dense_scale(int m, int q, const double *A, const double *b, double *As, double *bs) {
    int e[HOCBF_QP_MAXQ], any = 0;
    for (int j = 0; j < q; ++j) {
        double amax = 0.0;
        for (int i = 0; i < m; ++i) amax = hocbf_fmax(amax, fabs(A[j * m + i]));
        e[j] = 0;
        if (amax > 0 && isfinite(amax) && (amax < 1e-100 || amax > 1e100)) { frexp(amax, &e[j]); any = 1; }
    }
    if (!any) return 0;
    for (int j = 0; j < q; ++j) {
        for (int i = 0; i < m; ++i) As[j * m + i] = e[j] ? ldexp(A[j * m + i], -e[j]) : A[j * m + i];
        bs[j] = e[j] ? ldexp(b[j], -e[j]) : b[j];
    }
    return 1;
}

__attribute__((unused)) static int hocbf_dense_qp(int m, int q, const double *k, const double *A_raw,
                          const double *b_raw, const double *lb, const double *ub, int policy, double rho,
                          double *u, double *viol) {
    double An[HOCBF_QP_MAXQ * HOCBF_QP_MAXM], bn[HOCBF_QP_MAXQ], norm[HOCBF_QP_MAXQ];
    double A_scaled[HOCBF_QP_MAXQ * HOCBF_QP_MAXM], b_scaled[HOCBF_QP_MAXQ];
    int V[HOCBF_QP_MAXQ], warm;
    signed char bs[HOCBF_QP_MAXM];
    int wide, infeasible = hocbf_box_infeasible(m, q, A_raw, b_raw, lb, ub, &wide);
    const int scaled = wide && hocbf_dense_scale(m, q, A_raw, b_raw, A_scaled, b_scaled);
    const double *A = scaled ? A_scaled : A_raw, *b = scaled ? b_scaled : b_raw;
    if (scaled) infeasible = hocbf_box_infeasible(m, q, A, b, lb, ub, &wide);
    int status = infeasible ? 2 : hocbf_dense_hard(m, q, k, A, b, lb, ub, u, 0, 0);
    if (status == 2) {
        for (int j = 0; j < q; ++j) {  /* rows of unit normal; a zero row keeps its b */
            double v = 0.0;
            for (int i = 0; i < m; ++i) v += A[j * m + i] * A[j * m + i];
            norm[j] = v > 0 ? sqrt(v) : 1.0;
            for (int i = 0; i < m; ++i) An[j * m + i] = A[j * m + i] / norm[j];
            bn[j] = b[j] / norm[j];
        }
        if (policy == HOCBF_QP_SLACK) {
            status = hocbf_dense_stage1(m, q, k, An, bn, lb, ub, 1.0 / rho, 0, u, V, bs, &warm);
        } else {
            double ue[HOCBF_QP_MAXM];
            /* with proximal steps ue <- argmin ½‖u − ue‖² + ½/ε‖s‖², as `QPBackend.least_violation`: each
               shrinks stage 1's O(ε) error in the violations by about ε */
            status = hocbf_dense_stage1(m, q, k, An, bn, lb, ub, HOCBF_QP_LV_EPS, HOCBF_QP_REFINE, ue, V, bs, &warm);
            if (status == 0) {  /* stage 2: the violations of stage 1 held fixed (GI's tolerance absorbs rounding) */
                for (int j = 0; j < q; ++j) {
                    double an = 0.0;
                    for (int i = 0; i < m; ++i) an += An[j * m + i] * ue[i];
                    bn[j] = hocbf_fmin(bn[j], an);
                }
                if (hocbf_dense_hard(m, q, k, An, bn, lb, ub, u, warm ? V : 0, warm ? bs : 0) != 0)
                    for (int i = 0; i < m; ++i) u[i] = ue[i];
            }
        }
        if (status == 0) status = policy == HOCBF_QP_RAISE ? 2 : 1;
    }
    for (int i = 0; i < m; ++i) u[i] = hocbf_fmin(hocbf_fmax(u[i], lb[i]), ub[i]);  /* the box to rounding */
    for (int j = 0; j < q; ++j) {
        double v = b_raw[j];
        for (int i = 0; i < m; ++i) v -= A_raw[j * m + i] * u[i];
        viol[j] = status == 0 ? 0.0 : hocbf_fmax(v, 0.0);
    }
    return status;
}
