"""An exact dense QP in C (Goldfarb–Idnani dual active set), for the fused multi-row fast path.

``DENSE_QP_C`` is C source text (C99, no malloc, no globals, needs ``<math.h>``) that defines

    static int hocbf_dense_qp(int m, int q, const double *k, const double *A, const double *b,
                              const double *lb, const double *ub, int policy, double rho,
                              double *u, double *viol);

for ``min ½‖u − k‖²  s.t.  A u >= b,  lb <= u <= ub`` with ``m <= HOCBF_QP_MAXM = 8`` controls and
``q <= HOCBF_QP_MAXQ = 16`` rows. ``A`` is ``(q, m)`` row-major, ``b: (q,)``, ``k, lb, ub: (m,)``
(``±INFINITY`` for a missing bound; ``lb <= ub`` is assumed). It writes ``u: (m,)`` and the violation of
each row ``viol: (q,) = max(0, b − A u)`` (in the units of ``b``; 0 where OPTIMAL) and returns the status of `hocbf.qp`:

- ``0`` OPTIMAL: the hard QP is feasible and ``u`` is its minimiser.
- ``1`` RELAXED: the hard QP is infeasible; ``u`` follows ``policy``:
  ``HOCBF_QP_LEAST_VIOLATION (0)``: first the least row-normalized violation within the box
  (stage 1: ``min ½‖s‖²`` over ``(u, s)`` with ``A_n u + s >= b_n``, ``s >= 0``, the box, where
  ``A_n, b_n`` are the rows divided by ``‖a_i‖``, so units cancel), then the ``u`` nearest ``k`` at
  that violation (stage 2). Stage 1 is solved as the strictly convex ``min ½‖s‖² + ½ε‖u − k‖²``,
  ``ε = HOCBF_QP_LV_EPS = 1e-8`` (dimensionless), refined by ``HOCBF_QP_REFINE = 1`` proximal step
  (as `hocbf.qp.QPBackend.least_violation`, which takes 2; one already leaves an O(ε²) error, so the
  violations are the least ones to rounding), then
  stage 2 exactly with the violations it found.
  ``HOCBF_QP_SLACK (1)``: ``min ½‖u − k‖² + ½ρ‖s‖²`` with ``A_n u + s >= b_n``, ``s >= 0``, the box:
  ``s`` is in the units of ``u`` (a row-normalized distance), so ``ρ = rho`` is dimensionless (on the raw
  rows it is the weight ``ρ/‖a_i‖²``).
- ``2`` INFEASIBLE: the hard QP is infeasible and ``policy == HOCBF_QP_RAISE (2)``; ``u`` and ``viol``
  are still the least-violation ones, for the error message.
- ``3`` (``FAILED``): the iteration limit was hit (not seen on any test problem; a caller should raise).

The box is hard under every policy. A row with ``a = 0`` is satisfied or violated whatever ``u``;
parallel and duplicate rows are handled by the active set (a row whose normal lies in the span of the
active ones is never added). Infeasibility is proved, not guessed: the dual step is unbounded.

`build_batch` compiles it with `hocbf.fastpath.cbuild` together with
``int64_t hocbf_dense_qp_batch(int64_t B, int m, int q, k, A, b, lb, ub, int policy, double rho, u, viol,
int64_t *status)`` (arrays of ``B`` problems, C-contiguous), which loops over the states in C, and
`solve` calls that from numpy.
"""
from __future__ import annotations

import ctypes
from functools import lru_cache

import numpy as np

from . import cbuild

MAXM, MAXQ = 8, 16
LEAST_VIOLATION, SLACK, RAISE = 0, 1, 2
POLICY_CODES = {"least-violation": LEAST_VIOLATION, "slack": SLACK, "raise": RAISE}
FAILED = 3

DENSE_QP_C = r"""
#define HOCBF_QP_MAXM 8
#define HOCBF_QP_MAXQ 16
#define HOCBF_QP_MAXN (HOCBF_QP_MAXM + HOCBF_QP_MAXQ)
#define HOCBF_QP_MAXC (HOCBF_QP_MAXQ + 2 * HOCBF_QP_MAXN)
#define HOCBF_QP_LEAST_VIOLATION 0
#define HOCBF_QP_SLACK 1
#define HOCBF_QP_RAISE 2
#define HOCBF_QP_LV_EPS 1e-8
#define HOCBF_QP_REFINE 1
/* a violation below tol * scale counts as none; a row whose normal leaves less than sin = 1e-9 of
   itself outside the span of the active rows counts as dependent on them */
#define HOCBF_QP_TOL 1e-12
#define HOCBF_QP_DEP 1e-18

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
   3 iteration limit. */
static int hocbf_gi(int n, int nc, const double *C, const double *d, const double *x0, double *x) {
    double Q[HOCBF_QP_MAXN][HOCBF_QP_MAXN], R[HOCBF_QP_MAXN][HOCBF_QP_MAXN];
    double lam[HOCBF_QP_MAXN], h[HOCBF_QP_MAXN], z[HOCBF_QP_MAXN], r[HOCBF_QP_MAXN], norm[HOCBF_QP_MAXC];
    int W[HOCBF_QP_MAXN], in[HOCBF_QP_MAXC], na = 0;
    double scale = 1.0;
    for (int i = 0; i < n; ++i) { x[i] = x0[i]; scale = fmax(scale, fabs(x0[i])); }
    for (int j = 0; j < nc; ++j) {
        double s = 0.0;
        for (int i = 0; i < n; ++i) s += C[j * n + i] * C[j * n + i];
        norm[j] = sqrt(s);
        in[j] = 0;
        if (norm[j] > 0) scale = fmax(scale, fabs(d[j]) / norm[j]);
    }
    double tol = HOCBF_QP_TOL * scale;
    for (int j = 0; j < nc; ++j)
        if (norm[j] == 0 && d[j] > tol) return 2;  /* 0 >= d > 0 */
    int limit = 8 * (n + nc) + 16;
    for (int it = 0; it < limit;) {
        int p = -1;
        double worst = -tol;
        for (int j = 0; j < nc; ++j) {
            if (in[j] || norm[j] == 0) continue;
            double s = -d[j];
            for (int i = 0; i < n; ++i) s += C[j * n + i] * x[i];
            s /= norm[j];
            if (s < worst) { worst = s; p = j; }
        }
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
            double t = fmin(t1, t2);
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

/* the hard QP in u (n = m): the rows, then the finite faces of the box */
static int hocbf_dense_hard(int m, int q, const double *k, const double *A, const double *b,
                            const double *lb, const double *ub, double *u) {
    double C[(HOCBF_QP_MAXQ + 2 * HOCBF_QP_MAXM) * HOCBF_QP_MAXM], d[HOCBF_QP_MAXQ + 2 * HOCBF_QP_MAXM];
    int nc = 0;
    for (int j = 0; j < q; ++j, ++nc) {
        for (int i = 0; i < m; ++i) C[nc * m + i] = A[j * m + i];
        d[nc] = b[j];
    }
    for (int i = 0; i < m; ++i) {
        if (isfinite(lb[i])) { for (int c = 0; c < m; ++c) C[nc * m + c] = c == i; d[nc++] = lb[i]; }
        if (isfinite(ub[i])) { for (int c = 0; c < m; ++c) C[nc * m + c] = -(c == i); d[nc++] = -ub[i]; }
    }
    return hocbf_gi(m, nc, C, d, k, u);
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
    int status = hocbf_gi(n, nc, C, d, x0, x);
    for (int i = 0; i < m; ++i) u[i] = x[i];
    for (int j = 0; j < q; ++j) s[j] = fmax(x[m + j] * iw, 0.0);
    return status;
}

static int hocbf_dense_qp(int m, int q, const double *k, const double *A, const double *b,
                          const double *lb, const double *ub, int policy, double rho,
                          double *u, double *viol) {
    double An[HOCBF_QP_MAXQ * HOCBF_QP_MAXM], bn[HOCBF_QP_MAXQ], norm[HOCBF_QP_MAXQ], s[HOCBF_QP_MAXQ];
    int status = hocbf_dense_hard(m, q, k, A, b, lb, ub, u);
    if (status == 2) {
        for (int j = 0; j < q; ++j) {  /* rows of unit normal; a zero row keeps its b */
            double v = 0.0;
            for (int i = 0; i < m; ++i) v += A[j * m + i] * A[j * m + i];
            norm[j] = v > 0 ? sqrt(v) : 1.0;
            for (int i = 0; i < m; ++i) An[j * m + i] = A[j * m + i] / norm[j];
            bn[j] = b[j] / norm[j];
        }
        if (policy == HOCBF_QP_SLACK) {
            status = hocbf_dense_slack(m, q, k, An, bn, lb, ub, rho, u, s);
        } else {
            double ue[HOCBF_QP_MAXM];
            status = hocbf_dense_slack(m, q, k, An, bn, lb, ub, 1.0 / HOCBF_QP_LV_EPS, ue, s);
            /* proximal steps ue <- argmin ½‖u − ue‖² + ½/ε‖s‖², as `QPBackend.least_violation`: each
               shrinks stage 1's O(ε) error in the violations by about ε */
            for (int step = 0; step < HOCBF_QP_REFINE && status == 0; ++step) {
                double u1[HOCBF_QP_MAXM];
                for (int i = 0; i < m; ++i) u1[i] = ue[i];
                status = hocbf_dense_slack(m, q, u1, An, bn, lb, ub, 1.0 / HOCBF_QP_LV_EPS, ue, s);
            }
            if (status == 0) {  /* stage 2: the violations of stage 1 held fixed (GI's tolerance absorbs rounding) */
                for (int j = 0; j < q; ++j) {
                    double an = 0.0;
                    for (int i = 0; i < m; ++i) an += An[j * m + i] * ue[i];
                    bn[j] = fmin(bn[j], an);
                }
                if (hocbf_dense_hard(m, q, k, An, bn, lb, ub, u) != 0)
                    for (int i = 0; i < m; ++i) u[i] = ue[i];
            }
        }
        if (status == 0) status = policy == HOCBF_QP_RAISE ? 2 : 1;
    }
    for (int i = 0; i < m; ++i) u[i] = fmin(fmax(u[i], lb[i]), ub[i]);  /* the box to rounding */
    for (int j = 0; j < q; ++j) {
        double v = b[j];
        for (int i = 0; i < m; ++i) v -= A[j * m + i] * u[i];
        viol[j] = status == 0 ? 0.0 : fmax(v, 0.0);
    }
    return status;
}
"""

BATCH_C = r"""
#include <math.h>
#include <stdint.h>
""" + DENSE_QP_C + r"""
int64_t hocbf_dense_qp_batch(int64_t B, int m, int q, const double *k, const double *A, const double *b,
                             const double *lb, const double *ub, int policy, double rho,
                             double *u, double *viol, int64_t *status) {
    int64_t failed = -1;
    for (int64_t i = 0; i < B; ++i) {
        status[i] = hocbf_dense_qp(m, q, k + i * m, A + i * q * m, b + i * q, lb + i * m, ub + i * m,
                                   policy, rho, u + i * m, viol + i * q);
        if (status[i] == 3 && failed < 0) failed = i;
    }
    return failed;
}
"""


@lru_cache(maxsize=1)
def build_batch() -> ctypes.CDLL:
    """The compiled ``hocbf_dense_qp_batch`` (cached on disk by `cbuild.build`)."""
    lib = cbuild.build(BATCH_C)
    ptr = ctypes.c_void_p
    lib.hocbf_dense_qp_batch.restype = ctypes.c_int64
    lib.hocbf_dense_qp_batch.argtypes = [ctypes.c_int64, ctypes.c_int, ctypes.c_int, ptr, ptr, ptr, ptr, ptr,
                                         ctypes.c_int, ctypes.c_double, ptr, ptr, ptr]
    return lib


def solve(k: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray,
          policy: str = "least-violation", rho: float = 1e6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``u: (B, m)``, ``status: (B,)`` and ``viol: (B, q)`` for ``k, lb, ub: (B, m)``, ``A: (B, q, m)``, ``b: (B, q)``."""
    B, q, m = A.shape
    if m > MAXM or q > MAXQ:
        raise ValueError(f"the dense QP takes m <= {MAXM} controls and q <= {MAXQ} rows, got m={m}, q={q}")
    if policy not in POLICY_CODES:
        raise ValueError(f"dense QP policy {policy!r} is not one of {tuple(POLICY_CODES)}")
    data = [np.ascontiguousarray(np.broadcast_to(a, s), dtype=np.float64)
            for a, s in ((k, (B, m)), (A, (B, q, m)), (b, (B, q)), (lb, (B, m)), (ub, (B, m)))]
    u, viol, status = np.empty((B, m)), np.empty((B, q)), np.empty(B, dtype=np.int64)
    failed = build_batch().hocbf_dense_qp_batch(B, m, q, *(a.ctypes.data for a in data), POLICY_CODES[policy],
                                                float(rho), u.ctypes.data, viol.ctypes.data, status.ctypes.data)
    if failed >= 0:
        raise RuntimeError(f"the dense QP hit its iteration limit on state {failed}")
    return u, status, viol
