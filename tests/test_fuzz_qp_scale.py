"""Fuzzing the QP's scale: a row ``(a_j, b_j)`` scaled by any ``S > 0`` over the whole range of doubles (1e-300 to
1e300) is the same constraint, so every backend, torch and generated C, gives the status and ``u`` it gives unscaled
(issue 21, quietly wrong 2: rows whose squared norm overflowed or underflowed were dropped with status OPTIMAL)."""
from __future__ import annotations

import ctypes

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from reference_qp import least_violations, solve

import hocbf
from hocbf.fastpath import cbuild, dense_qp
from hocbf.fastpath import closed_form as fused
from hocbf.fastpath.program import C_PRELUDE
from hocbf.qp import OPTIMAL, QPProblem, row_norms

FUZZ = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=100)
num = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False).filter(lambda v: v == 0 or abs(v) >= 1e-3)
#: one scale per row: 10**e over the range of doubles, the extremes weighted
scales = st.one_of(st.integers(-300, 300), st.sampled_from([-300, -250, -200, -160, -154, 154, 160, 200, 250, 300]))
CLEAR = 1e-7
TORCH = ["closed-form", "active-set", "daqp", "piqp"]
C = ["c-row", "c-scalar", "c-dense", "py-row", "py-scalar"]

_WRAP = r"""
void row_batch(int64_t B, int m, const double* k, const double* a, const double* b, const double* lb,
               const double* ub, double rho, double* u, double* slack, double* status) {
    for (int64_t i = 0; i < B; ++i)
        hocbf_qp_row(m, k + i * m, a + i * m, b[i], lb + i * m, ub + i * m, rho, u + i * m, slack + i, status + i);
}
void scalar_batch(int64_t B, int q, const double* k, const double* a, const double* b, const double* lb,
                  const double* ub, double rho, double* u, double* slack, double* status) {
    for (int64_t i = 0; i < B; ++i)
        hocbf_qp_scalar(q, k[i], a + i * q, b + i * q, lb[i], ub[i], rho, u + i, slack + i * q, status + i);
}
"""
_LIB: list = []


def _lib():
    if not _LIB:
        lib = cbuild.build("\n".join([C_PRELUDE, fused.C_SOURCE, _WRAP]))
        for f in (lib.row_batch, lib.scalar_batch):
            f.argtypes = [ctypes.c_int64, ctypes.c_int] + [ctypes.c_void_p] * 5 + [ctypes.c_double] + [ctypes.c_void_p] * 3
        _LIB.append(lib)
    return _LIB[0]


@st.composite
def problems(draw):
    """``m <= 2`` controls, 1-3 rows, a box, some beyond it; and a scale exponent per row."""
    m, q = draw(st.integers(1, 2)), draw(st.integers(1, 3))
    k = np.array(draw(st.lists(num, min_size=m, max_size=m)))
    A = np.array(draw(st.lists(st.lists(num, min_size=m, max_size=m), min_size=q, max_size=q)))
    b = np.array(draw(st.lists(num, min_size=q, max_size=q)))
    half = np.array(draw(st.lists(st.floats(0.1, 2.0), min_size=m, max_size=m)))
    if draw(st.booleans()):
        j = draw(st.integers(0, q - 1))
        b[j] = np.abs(A[j]) @ half + draw(st.floats(0.01, 3.0))
    e = np.array(draw(st.lists(scales, min_size=q, max_size=q)), dtype=np.float64)
    e[~A.any(1)] = 0.0  # a zero row has no direction: scaling it scales its violation, another problem
    return (k, A, b, -half, half), 10.0 ** e


def run(backend: str, k, A, b, lb, ub) -> tuple[np.ndarray, int] | None:
    """``(u, status)`` of one backend on one QP (default policy), ``None`` where it does not take the shape."""
    q, m = A.shape
    if backend in TORCH:
        if backend == "closed-form" and q != 1:
            return None
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)[None]  # noqa: E731
        res = hocbf.make_solver(backend)(QPProblem(t(k), t(A), t(b), t(lb), t(ub)))
        return res.u[0].numpy(), int(res.status[0])
    if backend == "c-dense":
        u, status, _ = dense_qp.solve(k[None], A[None], b[None], lb[None], ub[None])
        return u[0], int(status[0])
    if backend in ("c-row", "py-row") and q == 1:
        if backend == "py-row":
            u, status, _ = fused.solve_row(list(k), list(A[0]), float(b[0]), list(lb), list(ub), 0.0)
            return np.array(u), int(status)
        data = [np.ascontiguousarray(x, dtype=np.float64) for x in (k, A[0], b, lb, ub)]
        u, slack, status = np.empty(m), np.empty(1), np.empty(1)
        _lib().row_batch(1, m, *(x.ctypes.data for x in data), 0.0, u.ctypes.data, slack.ctypes.data,
                         status.ctypes.data)
        return u, int(status[0])
    if backend in ("c-scalar", "py-scalar") and m == 1:
        if backend == "py-scalar":
            u, status, _ = fused.solve_scalar(float(k[0]), list(A[:, 0]), list(b), float(lb[0]), float(ub[0]), 0.0)
            return np.array(u), int(status)
        data = [np.ascontiguousarray(x, dtype=np.float64) for x in (k, A[:, 0], b, lb, ub)]
        u, slack, status = np.empty(1), np.empty(q), np.empty(1)
        _lib().scalar_batch(1, q, *(x.ctypes.data for x in data), 0.0, u.ctypes.data, slack.ctypes.data,
                            status.ctypes.data)
        return u, int(status[0])
    return None


@pytest.mark.parametrize("backend", TORCH + C)
@FUZZ
@given(problems())
def test_a_scaled_row_is_the_same_constraint(backend, drawn):
    """Scaled rows: the status where it is clear, and ``u`` the unscaled problem's (1e-6), on every backend."""
    (k, A, b, lb, ub), S = drawn
    base = run(backend, k, A, b, lb, ub)
    if base is None:
        return
    scaled = run(backend, k, A * S[:, None], b * S, lb, ub)
    assert scaled is not None
    u, status = scaled
    assert np.isfinite(u).all() and (u >= lb - 1e-9).all() and (u <= ub + 1e-9).all()
    norm = np.linalg.norm(A, axis=1)
    clear_ok = solve(k, A, b + CLEAR * np.where(norm > 0, norm, 1.0), lb, ub) is not None
    clear_bad = np.linalg.norm(least_violations(k, A, b, lb, ub)) > 1e-4
    if clear_ok or clear_bad:
        assert status == base[1] == (OPTIMAL if clear_ok else 1), (status, base, S)
        np.testing.assert_allclose(u, base[0], atol=1e-6, rtol=0)
        if clear_ok:
            assert (A @ u - b).min() >= -1e-7 * (1 + np.abs(b).max())  # the constraint as given, unscaled
    event(f"{'feasible' if clear_ok else 'infeasible' if clear_bad else 'borderline'}")


def test_row_norms_are_scaled_at_the_extremes():
    """``row_norms`` of ``S·(3, 4)`` is ``5 S`` from ``S = 1e-300`` to ``1e300`` (the plain sum of squares is inf or 0)."""
    for e in (-300, -200, -160, -100, 0, 100, 154, 200, 300):
        S = 10.0 ** e
        A = torch.tensor([[[3.0 * S, 4.0 * S], [0.0, 0.0]]], dtype=torch.float64)
        norm = row_norms(A)
        assert float(norm[0, 0]) == pytest.approx(5 * S, rel=1e-15), e
        assert float(norm[0, 1]) == 1.0
