/* The QP's adjoint on its active set (hocbf/fastpath/backward.py, qp_adjoint: the same arithmetic, one state).
   min ½‖u − k‖² s.t. C u >= d, C = [A; I; −I], d = [b; lb; −ub] (infinite faces dropped). W: the rows tight at u
   (|c·u − d| <= TIGHT·(|c|·|u| + |d|)) whose multiplier's correction λ|c| exceeds ACTIVE·(|u| + |k|), λ by
   least squares C_Wᵀλ = u − k. Then w = G⁻¹ C_W v, z = v − C_Wᵀw: ∂k = z, ∂b_W = w, ∂A_W = λ zᵀ − w uᵀ
   (G = C_W C_Wᵀ on the rows of W independent of those before them: of dependent rows the first one is kept). */
#define HOCBF_ADJ_MAXC (HOCBF_ADJ_MAXQ + 2 * HOCBF_ADJ_MAXM)

/* Keep the rows S[0..ns) of C (c × m, row-major) that are independent of the rows kept before them (a row with
   sin² <= HOCBF_ADJ_DEP of its own norm² outside their span is dropped), compacting S; L: the lower Cholesky
   factor of their Gram matrix (n × n, row-major, n = the count returned). */
static int hocbf_adj_select(int m, int ns, int* S, const double* C, double* L) {
    int n = 0;
    for (int a = 0; a < ns; ++a) {
        const double* ca = C + S[a] * m;
        double row[HOCBF_ADJ_MAXC], s = 0;
        for (int j = 0; j < m; ++j) s += ca[j] * ca[j];
        const double self = s;
        for (int p = 0; p < n; ++p) {
            double t = 0;
            for (int j = 0; j < m; ++j) t += ca[j] * C[S[p] * m + j];
            for (int r = 0; r < p; ++r) t -= row[r] * L[p * HOCBF_ADJ_MAXC + r];
            row[p] = t / L[p * HOCBF_ADJ_MAXC + p];
            s -= row[p] * row[p];
        }
        if (!(s > HOCBF_ADJ_DEP * self)) continue;
        for (int p = 0; p < n; ++p) L[n * HOCBF_ADJ_MAXC + p] = row[p];
        L[n * HOCBF_ADJ_MAXC + n] = sqrt(s);
        S[n++] = S[a];
    }
    return n;
}

/* y = (C_S C_Sᵀ)⁻¹ C_S x on the n rows S (L from hocbf_adj_select) */
static void hocbf_adj_solve(int m, int n, const int* S, const double* C, const double* L, const double* x, double* y) {
    for (int i = 0; i < n; ++i) {
        double t = 0;
        for (int j = 0; j < m; ++j) t += C[S[i] * m + j] * x[j];
        for (int p = 0; p < i; ++p) t -= L[i * HOCBF_ADJ_MAXC + p] * y[p];
        y[i] = t / L[i * HOCBF_ADJ_MAXC + i];
    }
    for (int i = n - 1; i >= 0; --i) {
        double t = y[i];
        for (int p = i + 1; p < n; ++p) t -= L[p * HOCBF_ADJ_MAXC + i] * y[p];
        y[i] = t / L[i * HOCBF_ADJ_MAXC + i];
    }
}

static void hocbf_qp_adjoint(int m, int q, const double* u, const double* k, const double* A, const double* b,
                             const double* lb, const double* ub, const double* v,
                             double* gk, double* gA, double* gb) {
    double C[HOCBF_ADJ_MAXC * HOCBF_ADJ_MAXM], d[HOCBF_ADJ_MAXC], step[HOCBF_ADJ_MAXM], lam[HOCBF_ADJ_MAXC];
    double w[HOCBF_ADJ_MAXC], norm[HOCBF_ADJ_MAXC];
    int S[HOCBF_ADJ_MAXC], source[HOCBF_ADJ_MAXC];
    int c = 0;
    for (int i = 0; i < q; ++i, ++c) {
        for (int j = 0; j < m; ++j) C[c * m + j] = A[i * m + j];
        d[c] = b[i], source[c] = i;
    }
    for (int j = 0; j < m; ++j) {
        for (int side = 0; side < 2; ++side) {
            const double face = side ? -ub[j] : lb[j];
            if (!isfinite(face)) continue;
            for (int p = 0; p < m; ++p) C[c * m + p] = p == j ? (side ? -1.0 : 1.0) : 0.0;
            d[c] = face, source[c] = -1, ++c;
        }
    }
    double scale = 0;
    for (int j = 0; j < m; ++j) {
        step[j] = u[j] - k[j];
        scale = fabs(u[j]) > scale ? fabs(u[j]) : scale;
    }
    double kmax = 0;
    for (int j = 0; j < m; ++j) kmax = fabs(k[j]) > kmax ? fabs(k[j]) : kmax;
    scale += kmax;
    int ns = 0;
    for (int i = 0; i < c; ++i) {
        double cu = 0, size = fabs(d[i]), nn = 0;
        for (int j = 0; j < m; ++j) {
            cu += C[i * m + j] * u[j];
            size += fabs(C[i * m + j]) * fabs(u[j]);
            nn += C[i * m + j] * C[i * m + j];
        }
        norm[i] = sqrt(nn);
        if (fabs(cu - d[i]) <= HOCBF_ADJ_TIGHT * size) S[ns++] = i;
    }
    double L[HOCBF_ADJ_MAXC * HOCBF_ADJ_MAXC];
    ns = hocbf_adj_select(m, ns, S, C, L);
    hocbf_adj_solve(m, ns, S, C, L, step, lam);
    int na = 0;
    for (int a = 0; a < ns; ++a)
        if (lam[a] * norm[S[a]] > HOCBF_ADJ_ACTIVE * scale) S[na++] = S[a];
    na = hocbf_adj_select(m, na, S, C, L);
    hocbf_adj_solve(m, na, S, C, L, step, lam);
    hocbf_adj_solve(m, na, S, C, L, v, w);
    for (int j = 0; j < m; ++j) {
        double t = v[j];
        for (int a = 0; a < na; ++a) t -= C[S[a] * m + j] * w[a];
        gk[j] = t;
    }
    for (int i = 0; i < q * m; ++i) gA[i] = 0;
    for (int i = 0; i < q; ++i) gb[i] = 0;
    for (int a = 0; a < na; ++a) {
        const int i = source[S[a]];
        if (i < 0) continue;
        gb[i] = w[a];
        for (int j = 0; j < m; ++j) gA[i * m + j] = lam[a] * gk[j] - w[a] * u[j];
    }
}
