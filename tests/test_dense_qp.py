"""The C dense QP and the torch active set against quadprog; least-violation on cruise control in SI units."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_qp import least_violations
from reference_qp import solve as quadprog_solve

from hocbf.fastpath import cbuild, dense_qp
from hocbf.qp import OPTIMAL, RELAXED, QPProblem
from hocbf_plugins.active_set import ActiveSetQP
from hocbf_plugins.closed_form import ClosedFormQP
from hocbf_plugins.daqp_backend import DaqpQP
from hocbf_plugins.piqp_backend import PiqpQP

pytestmark = pytest.mark.skipif(cbuild.compiler() is None, reason="no C compiler")
# a tiny entry becomes 0 (mapped, not filtered: a 40 x 12 problem would fail hypothesis' filter health check)
num = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False).map(lambda v: v if abs(v) >= 1e-2 else 0.0)


@st.composite
def problems(draw, infeasible: bool = False):
    """Up to MAXQ rows and MAXM controls with a box; some rows zero, duplicated or parallel to another."""
    m, q = draw(st.integers(1, dense_qp.MAXM)), draw(st.integers(1, dense_qp.MAXQ))
    vec = lambda n: np.array(draw(st.lists(num, min_size=n, max_size=n)))  # noqa: E731
    k, b = vec(m), vec(q)
    A = np.stack([vec(m) for _ in range(q)])
    for j in range(q):
        kind = draw(st.sampled_from(["random"] * 4 + ["zero", "duplicate", "parallel", "singleton"]))
        i = draw(st.integers(0, q - 1))
        if kind == "zero":
            A[j] = 0.0
            b[j] = -abs(b[j])  # 0 >= b <= 0: redundant
        elif kind == "duplicate":
            A[j], b[j] = A[i], b[i]
        elif kind == "singleton":  # a bound on one input: presolved into the box
            at, a = draw(st.integers(0, m - 1)), A[j, draw(st.integers(0, m - 1))]
            A[j] = 0.0
            A[j, at] = a if a != 0 else draw(st.sampled_from([-2.0, -1.0, 0.5, 1.0]))
        elif kind == "parallel":
            c = draw(st.sampled_from([0.5, 2.0, -1.0, -3.0]))
            A[j], b[j] = c * A[i], c * b[i] - (abs(c) * draw(st.floats(0.0, 1.0)) if c < 0 else 0.0)
    half = np.array(draw(st.lists(st.floats(0.1, 2.0), min_size=m, max_size=m)))
    if infeasible:  # a row asking for more than the box allows, or 0 >= b > 0
        j = draw(st.integers(0, q - 1))
        if draw(st.booleans()) or not A[j].any():
            A[j], b[j] = 0.0, draw(st.floats(0.01, 3.0))
        else:
            b[j] = np.abs(A[j]) @ half + draw(st.floats(0.01, 3.0))
    return k, A, b, -half, half


def _c_and_torch(prob, policy="least-violation"):
    """``(u, status, viol)`` of the C dense QP and of the torch active set, one state."""
    k, A, b, lb, ub = (a[None] for a in prob)
    u, status, viol = dense_qp.solve(k, A, b, lb, ub, policy)
    res = ActiveSetQP(policy=policy)(QPProblem(*(torch.as_tensor(a) for a in (k, A, b, lb, ub))))
    return (u[0], int(status[0]), viol[0]), (res.u[0].numpy(), int(res.status[0]), res.violation[0].numpy())


@settings(max_examples=300, deadline=None)
@given(problems())
def test_dense_qp_and_active_set_equal_quadprog(prob):
    k, A, b, lb, ub = prob
    ref = quadprog_solve(*prob)
    for u, status, viol in _c_and_torch(prob):
        if ref is not None and (A @ ref - b).min() >= -1e-12:
            assert status == OPTIMAL
            np.testing.assert_allclose(u, ref, atol=1e-9 * (1 + np.abs(ref).max()), rtol=0)
            assert (viol == 0).all()
        elif ref is None:
            # quadprog found it infeasible: so do we, unless u meets every row (quadprog's tolerance)
            assert status == RELAXED or (A @ u - b).min() >= -1e-9
        assert (u >= lb - 1e-12).all() and (u <= ub + 1e-12).all()
        if status == RELAXED:
            np.testing.assert_allclose(viol, np.maximum(b - A @ u, 0.0), atol=1e-12)


@settings(max_examples=150, deadline=None)
@given(problems(infeasible=True))
def test_infeasible_problems_are_relaxed_to_the_least_violation(prob):
    k, A, b, lb, ub = prob
    norm = np.linalg.norm(A, axis=1)
    norm[norm == 0] = 1.0
    best = np.linalg.norm(least_violations(*prob))
    for u, status, viol in _c_and_torch(prob):
        assert status == RELAXED
        assert (u >= lb - 1e-12).all() and (u <= ub + 1e-12).all()
        # no more row-normalized violation than quadprog's near-lexicographic solution
        assert np.linalg.norm(viol / norm) <= best + 1e-6 * (1 + best)
    (u_c, _, _), (u_t, _, _) = _c_and_torch(prob)
    np.testing.assert_allclose(u_c, u_t, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(problems(infeasible=True))
def test_policies_slack_and_raise_in_c(prob):
    k, A, b, lb, ub = (a[None] for a in prob)
    u, status, viol = dense_qp.solve(k, A, b, lb, ub, "raise")
    assert status[0] == 2  # INFEASIBLE: no relaxed solution accepted
    u, status, viol = dense_qp.solve(k, A, b, lb, ub, "slack", rho=1e6)
    res = ActiveSetQP(policy="slack")(QPProblem(*(torch.as_tensor(a) for a in (k, A, b, lb, ub))))
    assert status[0] == RELAXED
    np.testing.assert_allclose(u, res.u.numpy(), atol=1e-6)


def test_rows_bounding_one_input_are_bounds():
    """Joint limits: every row bounds one input, so u is k clamped to the tightened box; two rows that
    contradict each other (u_0 >= 1 and u_0 <= -1 from rows scaled by 4 and 0.5) leave the box empty:
    relaxed to the least row-normalized violation, u_0 = 0 halfway."""
    A = np.array([[2.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, -3.0], [0.0, 0.0, 1.0]])
    b = np.array([1.0, -2.0, -0.25, -1.5, -4.0])  # 0.5 <= u_0 <= 2, u_1 >= -0.5, u_2 <= 0.5 (and >= -4)
    lb, ub = np.full(3, -1.0), np.array([1.5, 1.0, 1.0])
    for k in ([0.0, -2.0, 2.0], [3.0, 0.3, -5.0], [1.0, 0.0, 0.0]):
        k = np.array(k)
        u, status, viol = dense_qp.solve(k[None], A[None], b[None], lb[None], ub[None])
        assert status[0] == OPTIMAL and (viol == 0).all()
        np.testing.assert_array_equal(u[0], np.clip(k, [0.5, -0.5, -1.0], [1.5, 1.0, 0.5]))
        np.testing.assert_allclose(u[0], quadprog_solve(k, A, b, lb, ub), atol=1e-12)
    A2, b2 = np.array([[4.0, 0.0], [-0.5, 0.0], [0.0, 1.0]]), np.array([4.0, 0.5, 0.25])
    u, status, viol = dense_qp.solve(np.array([[0.7, 0.0]]), A2[None], b2[None], -np.full((1, 2), 3.0),
                                     np.full((1, 2), 3.0))
    assert status[0] == RELAXED
    np.testing.assert_allclose(u[0], [0.0, 0.25], atol=1e-7)
    np.testing.assert_allclose(viol[0], [4.0, 0.5, 0.0], atol=1e-6)


def test_dense_qp_batch_equals_one_by_one_and_refuses_too_many_rows():
    rng = np.random.default_rng(0)
    B, m, q = 500, 3, 8
    k, A, b = rng.normal(size=(B, m)), rng.normal(size=(B, q, m)), 0.3 * rng.normal(size=(B, q))
    lb, ub = -np.ones((B, m)), np.ones((B, m))
    u, status, viol = dense_qp.solve(k, A, b, lb, ub)
    assert 0 < (status == RELAXED).sum() < B
    for i in range(0, B, 50):
        one = dense_qp.solve(k[i:i + 1], A[i:i + 1], b[i:i + 1], lb[i:i + 1], ub[i:i + 1])
        assert np.array_equal(one[0][0], u[i]) and one[1][0] == status[i]
    # an unbounded side of the box: +-inf
    u_inf, status_inf, _ = dense_qp.solve(k, A, b, np.full((B, m), -np.inf), ub)
    assert (status_inf <= status).all()
    with pytest.raises(ValueError, match=f"q <= {dense_qp.MAXQ}"):
        dense_qp.solve(k, np.zeros((B, dense_qp.MAXQ + 1, m)), np.zeros((B, dense_qp.MAXQ + 1)), lb, ub)


# adaptive cruise control in SI units (Ames et al. 2014): x = (D, v, v0), u the wheel force in N
MASS, G, T_H, ALPHA = 1650.0, 9.81, 1.8, 1.0
F0, F1, F2 = 0.1, 5.0, 0.25  # rolling resistance F_r = f0 + f1 v + f2 v² (N)


def _cruise_problems() -> tuple[QPProblem, torch.Tensor]:
    """One QP per state of a grid; ``h = D − T_H v``, row ``a u >= b`` of ``ḣ + α h >= 0``; which brake beyond capacity."""
    D, v, v0 = torch.meshgrid(torch.linspace(5.0, 100.0, 20, dtype=torch.float64),
                              torch.linspace(10.0, 35.0, 16, dtype=torch.float64),
                              torch.linspace(10.0, 25.0, 4, dtype=torch.float64), indexing="ij")
    D, v, v0 = D.flatten(), v.flatten(), v0.flatten()
    Fr = F0 + F1 * v + F2 * v**2
    h = D - T_H * v
    a = torch.full_like(v, -T_H / MASS)  # ḣ = v0 − v − T_H (u − F_r)/M
    b = -(v0 - v + T_H * Fr / MASS + ALPHA * h)
    k = (Fr - MASS * 0.5 * (v - 22.0)).clamp(-1e4, 1e4)  # cruise at 22 m/s
    lb = torch.full_like(v, -0.3 * MASS * G)[:, None]
    ub = -lb
    beyond = a * lb[:, 0] < b  # even full braking misses the row
    return QPProblem(k[:, None], a[:, None, None], b[:, None], lb, ub), beyond


def test_least_violation_brakes_fully_on_cruise_control_in_newtons():
    problem, beyond = _cruise_problems()
    n = int(beyond.sum())
    assert 50 < n < len(beyond) - 50
    # full braking: u = lb to 1e-9 relative (a few ulps of 4856 N)
    full = lambda u: ((u[:, 0] - problem.lb[:, 0]).abs() <= 1e-9 * problem.lb[:, 0].abs()) & beyond  # noqa: E731
    args = [t.numpy() for t in (problem.u_nom, problem.A, problem.b, problem.lb, problem.ub)]
    u_c, status_c, _ = dense_qp.solve(*args)
    assert int(full(torch.as_tensor(u_c)).sum()) == n and ((status_c == RELAXED) == beyond.numpy()).all()
    for backend in (ClosedFormQP(), ActiveSetQP(), DaqpQP(), PiqpQP()):
        res = backend(problem)
        assert torch.equal(res.status == RELAXED, beyond), backend
        torch.testing.assert_close(res.u[beyond], problem.lb[beyond], atol=1e-6, rtol=0)
    exact = int(full(ClosedFormQP()(problem).u).sum())
    # the old policy: slack of weight 1e6 on the raw rows (N and m/s), unit-dependent
    old = ClosedFormQP(policy="slack").solve(problem, 1e6).u
    old_full = int(full(old).sum())
    print(f"cruise control: {n} states beyond braking capacity; least-violation brakes fully on {exact}, "
          f"raw slack rho=1e6 on {old_full}, accelerates on {int(((old[:, 0] > 0) & beyond).sum())}")
    assert exact == n and old_full < n


def _fused_lib():
    """The fused closed forms of `hocbf.fastpath.closed_form` compiled with a batched wrapper."""
    import ctypes

    from hocbf.fastpath import closed_form as fused
    from hocbf.fastpath.program import C_PRELUDE
    wrap = r"""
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
    lib = cbuild.build("\n".join([C_PRELUDE, fused.C_SOURCE, wrap]))
    for f in (lib.row_batch, lib.scalar_batch):
        f.argtypes = [ctypes.c_int64, ctypes.c_int] + [ctypes.c_void_p] * 5 + [ctypes.c_double] + [ctypes.c_void_p] * 3
    return lib, fused


@pytest.mark.parametrize("policy, rho", [("least-violation", 0.0), ("slack", 1e6)])
def test_fused_closed_forms_apply_the_policies(policy, rho):
    lib, fused = _fused_lib()
    rng = np.random.default_rng(3)
    B, m, q = 400, 3, 5
    k, a, b = 2 * rng.normal(size=(B, m)), rng.normal(size=(B, m)) * rng.choice([1e-3, 1.0, 1e3], (B, 1)), rng.normal(size=B)
    a[::7, 1] = 0.0
    lb, ub = -rng.uniform(0.5, 2, (B, m)), rng.uniform(0.5, 2, (B, m))
    b += np.abs(a) @ np.ones(m) * rng.choice([0.0, 1.5], B)  # about half beyond the box
    u, slack, status = np.empty((B, m)), np.empty(B), np.empty(B)
    lib.row_batch(B, m, *(x.ctypes.data for x in (k, a, b, lb, ub)), rho, u.ctypes.data, slack.ctypes.data,
                  status.ctypes.data)
    ref = ClosedFormQP(policy=policy)(QPProblem(*(torch.as_tensor(x) for x in (k, a[:, None], b[:, None], lb, ub))))
    assert 50 < (status == 1).sum() < B - 50
    np.testing.assert_array_equal(status, ref.status.numpy())
    np.testing.assert_allclose(u, ref.u.numpy(), atol=1e-9 * (1 + np.abs(u).max()), rtol=0)
    np.testing.assert_allclose(slack, ref.violation[:, 0].numpy(), atol=1e-9 * (1 + np.abs(b).max()), rtol=0)
    for i in range(0, B, 37):
        py = fused.solve_row(k[i], a[i], b[i], lb[i], ub[i], rho)
        np.testing.assert_allclose(py[0], u[i], atol=1e-12, rtol=1e-12)
    # one control, q rows: the unique least violation in 1-D, or the slack QP, as the C dense QP
    k1, a1, b1 = k[:, :1], rng.normal(size=(B, q)) * rng.choice([1e-2, 1.0, 1e2], (B, q)), rng.normal(size=(B, q))
    a1[::5, 0] = 0.0
    u1, s1, st1 = np.empty(B), np.empty((B, q)), np.empty(B)
    inputs = [np.ascontiguousarray(x) for x in (k1, a1, b1, lb[:, 0], ub[:, 0])]  # alive during the call
    lib.scalar_batch(B, q, *(x.ctypes.data for x in inputs), rho, u1.ctypes.data, s1.ctypes.data, st1.ctypes.data)
    u_d, st_d, v_d = dense_qp.solve(k1, a1[..., None], b1, lb[:, :1], ub[:, :1], policy, rho)
    assert 50 < (st1 == 1).sum() < B - 50
    np.testing.assert_array_equal(st1, st_d)
    np.testing.assert_allclose(u1, u_d[:, 0], atol=1e-7, rtol=0)
    # the dense QP's stage 1 is regularized by ε = 1e-8: u to ~1e-8, raw violations to ~1e-8 |a|
    assert (np.abs(s1 - v_d) <= 1e-7 * (1 + np.abs(a1))).all()
    for i in range(0, B, 37):
        py = fused.solve_scalar(k1[i, 0], a1[i], b1[i], lb[i, 0], ub[i, 0], rho)
        np.testing.assert_allclose(py[0][0], u1[i], atol=1e-12, rtol=1e-12)


# the fast relaxed path (one-row certificate, PDAS stage 1, warm-started stage 2) against Goldfarb-Idnani alone
_GI_ONLY = {"int status = infeasible ? 2 : hocbf_dense_hard(": "int status = hocbf_dense_hard(",
            "int pdas = hocbf_dense_pdas(m, q, An, bn, lb, ub, k, eps, u, bs, V, 0);": "int pdas = 3;"}


def _gi_only_solve(k, A, b, lb, ub, policy="least-violation", rho=1e6):
    """`dense_qp.solve` compiled with every relaxed-path shortcut taken out: each stage a cold GI solve."""
    source = dense_qp.BATCH_C
    for old, new in _GI_ONLY.items():
        assert source.count(old) == 1, old
        source = source.replace(old, new)
    with pytest.MonkeyPatch.context() as mp:  # the shortcuts taken out are unused functions: no -Werror here
        mp.delenv("HOCBF_CFLAGS_STRICT", raising=False)
        lib = cbuild.build(source)
    fn = lib.hocbf_dense_qp_batch
    fn.restype, fn.argtypes = dense_qp.build_batch().hocbf_dense_qp_batch.restype, dense_qp.build_batch().hocbf_dense_qp_batch.argtypes
    k, A, b, lb, ub = (np.ascontiguousarray(a[None], dtype=np.float64) for a in (k, A, b, lb, ub))
    q, m = A.shape[1:]
    u, viol, status = np.empty((1, m)), np.empty((1, q)), np.empty(1, dtype=np.int64)
    assert fn(1, m, q, *(a.ctypes.data for a in (k, A, b, lb, ub)), dense_qp.POLICY_CODES[policy], rho,
              u.ctypes.data, viol.ctypes.data, status.ctypes.data) < 0
    return u[0], int(status[0]), viol[0]


@st.composite
def jointly_infeasible(draw):
    """Rows each feasible in the box alone, infeasible together: ``a·u >= β`` and ``a·u <= β − δ``, among others."""
    k, A, b, lb, ub = draw(problems())
    m = len(k)
    a = np.array(draw(st.lists(num, min_size=m, max_size=m)))
    if not a.any():
        a[0] = 1.0
    beta = draw(st.floats(-0.9, 0.9)) * (np.abs(a) @ ub)
    delta = draw(st.floats(1e-3, 1.0))
    return k, np.vstack([A[:14], a, -a]), np.r_[b[:14], beta, delta - beta], lb, ub


@st.composite
def axis_rows(draw):
    """Rows along the axes (a box of its own, as a double integrator's position limits give): ``±c u_i >= b``,
    some beyond the input box, so a row and a face of the box are parallel at the answer."""
    m = draw(st.integers(1, 4))
    rows, b = [], []
    for i in range(m):
        for sign in (1.0, -1.0):
            rows.append(sign * draw(st.sampled_from([1.0, 0.5, 2.0])) * np.eye(m)[i])
            b.append(draw(st.floats(-3.0, 3.0)))
    k = np.array(draw(st.lists(num, min_size=m, max_size=m)))
    half = np.array(draw(st.lists(st.floats(0.1, 2.0), min_size=m, max_size=m)))
    return k, np.array(rows), np.array(b), -half, half


@settings(max_examples=300, deadline=None)
@given(st.one_of(problems(), problems(infeasible=True), jointly_infeasible(), axis_rows()))
def test_fast_relaxed_path_equals_goldfarb_idnani_alone(prob):
    for policy in ("least-violation", "slack"):
        want = _gi_only_solve(*prob, policy=policy)
        u, status, viol = (a[0] for a in dense_qp.solve(*(a[None] for a in prob), policy=policy))
        assert status == want[1]
        scale = 1 + np.abs(want[0]).max()
        if status == OPTIMAL:
            np.testing.assert_allclose(u, want[0], atol=1e-12 * scale, rtol=0)
            continue
        # relaxed: never more violation (GI's stage 1 leaves an O(ε²) error, PDAS's one rounding), u as
        # close as the validation's floor on relaxed states
        norm = np.linalg.norm(prob[1], axis=1)
        norm[norm == 0] = 1.0
        assert np.linalg.norm(viol / norm) <= np.linalg.norm(want[2] / norm) + 1e-12 * (1 + np.abs(prob[2]).max())
        np.testing.assert_allclose(u, want[0], atol=1e-6 * scale, rtol=0)
