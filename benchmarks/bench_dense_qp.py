"""The C dense QP (Goldfarb–Idnani) per state against daqp and quadprog, m = 3 controls, 6 and 8 rows + box.

Problems like a 3-D double integrator kept in a box with an obstacle: random rows with a strictly feasible
point inside the box, most of them active. ``C`` is timed through its ctypes batch entry (B = 1 includes
the ctypes call, about 1-2 µs); daqp and quadprog are called state by state from Python, as their
Python APIs allow; the torch ``active-set`` backend batched. Every solver's answer is checked to 1e-9.
"""
from __future__ import annotations

import ctypes

import numpy as np
import pytest
import torch

from hocbf.fastpath import dense_qp
from hocbf.qp import QPProblem

daqp = pytest.importorskip("daqp")
quadprog = pytest.importorskip("quadprog")


def _problems(B: int, q: int, m: int = 3, seed: int = 0) -> tuple[np.ndarray, ...]:
    """``k, A, b, lb, ub`` of B feasible QPs."""
    rng = np.random.default_rng(seed)
    k, A = 2 * rng.normal(size=(B, m)), rng.normal(size=(B, q, m))
    lb, ub = -1 - rng.random((B, m)), 1 + rng.random((B, m))
    u_star = 0.8 * rng.random((B, m)) - 0.4
    b = (A @ u_star[..., None])[..., 0] - 0.5 * rng.random((B, q))
    return k, A, b, lb, ub


def _c_solver(k, A, b, lb, ub):
    """A closure solving the batch with the C dense QP (arrays bound once) and its outputs."""
    B, q, m = A.shape
    lib = dense_qp.build_batch()
    u, viol, status = np.empty((B, m)), np.empty((B, q)), np.empty(B, dtype=np.int64)
    args = [ctypes.c_int64(B), m, q, *(x.ctypes.data for x in (k, A, b, lb, ub)), 0, 1e6,
            u.ctypes.data, viol.ctypes.data, status.ctypes.data]
    keep = (viol, status)  # the C writes there: they must outlive this frame

    def run() -> None:
        lib.hocbf_dense_qp_batch(*args)
        assert keep
    return run, u


def _quadprog_loop(k, A, b, lb, ub):
    m = k.shape[1]
    eye = np.eye(m)
    Cs = [np.vstack([A[i], eye, -eye]).T.copy() for i in range(len(k))]
    rhs = [np.concatenate([b[i], lb[i], -ub[i]]) for i in range(len(k))]
    out = np.empty_like(k)

    def run():
        for i in range(len(k)):
            out[i] = quadprog.solve_qp(eye, k[i], Cs[i], rhs[i], 0)[0]
    return run, out


def _daqp_loop(k, A, b, lb, ub):
    B, q, m = A.shape
    H = np.eye(m)
    lower = np.concatenate([lb, b], 1)
    upper = np.concatenate([ub, np.full((B, q), np.inf)], 1)
    sense = np.zeros(m + q, dtype=np.int32)
    out = np.empty_like(k)

    def run():
        for i in range(B):
            out[i] = daqp.solve(H, -k[i], A[i], upper[i], lower[i], sense, primal_tol=1e-9)[0]
    return run, out


SOLVERS = {"c-dense-qp": _c_solver, "daqp": _daqp_loop, "quadprog": _quadprog_loop}


@pytest.mark.parametrize("q", [6, 8])
@pytest.mark.parametrize("B", [1, 10_000])
@pytest.mark.parametrize("solver", list(SOLVERS))
def test_dense_qp(benchmark, solver, B, q):
    data = [np.ascontiguousarray(x) for x in _problems(B, q)]
    run, out = SOLVERS[solver](*data)
    benchmark.group = f"dense-qp-q{q}-B{B}"
    benchmark.extra_info = {"states": B, "baseline": solver == "daqp"}
    if B == 1:
        benchmark(run)
    else:
        benchmark.pedantic(run, rounds=3, iterations=1)
    reference, _, _ = dense_qp.solve(*data)
    np.testing.assert_allclose(out, reference, atol=1e-9 * (1 + np.abs(reference).max()))


@pytest.mark.parametrize("q", [6, 8])
def test_dense_qp_torch_active_set(benchmark, q):
    from hocbf_plugins.active_set import ActiveSetQP
    data = _problems(10_000, q)
    problem = QPProblem(*(torch.as_tensor(x) for x in data))
    solver = ActiveSetQP()
    benchmark.group = f"dense-qp-q{q}-B10000"
    benchmark.extra_info = {"states": 10_000}
    result = benchmark.pedantic(solver, args=(problem,), rounds=2, iterations=1)
    np.testing.assert_allclose(result.u.numpy(), dense_qp.solve(*data)[0], atol=1e-9 * (1 + np.abs(data[0]).max()))
