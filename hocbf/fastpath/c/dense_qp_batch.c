/* hocbf_dense_qp over B problems, C-contiguous (hocbf/fastpath/dense_qp.py: solve, which compiles it after
   dense_qp.c); returns the first state whose QP hit the iteration limit, or -1 */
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
