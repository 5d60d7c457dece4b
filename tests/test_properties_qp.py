"""Property tests of the QP backends against quadprog (an independent dual active-set solver)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import hocbf
from hocbf.qp import OPTIMAL, QPProblem

quadprog = pytest.importorskip("quadprog")
# rows scaled like 1e-98 make "the" solution ill-posed (any u violates them by ~1e-98): keep entries 0 or >= 1e-3
num = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False).filter(lambda v: v == 0 or abs(v) >= 1e-3)


def quadprog_solve(k: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray | None:
    """``argmin ½‖u − k‖² s.t. A u >= b, lb <= u <= ub`` with quadprog, or None when infeasible."""
    m = len(k)
    C = np.vstack([A, np.eye(m), -np.eye(m)]).T
    rhs = np.concatenate([b, lb, -ub])
    try:
        return quadprog.solve_qp(np.eye(m), k, C, rhs, 0)[0]
    except ValueError:  # "constraints are inconsistent, no solution"
        return None


@st.composite
def problems(draw, max_q: int):
    m = draw(st.integers(1, 2))
    q = draw(st.integers(1, max_q))
    k = np.array(draw(st.lists(num, min_size=m, max_size=m)))
    A = np.array(draw(st.lists(st.lists(num, min_size=m, max_size=m), min_size=q, max_size=q)))
    b = np.array(draw(st.lists(num, min_size=q, max_size=q)))
    half = np.array(draw(st.lists(st.floats(0.1, 2.0), min_size=m, max_size=m)))
    return k, A, b, -half, half


def as_problem(k, A, b, lb, ub) -> QPProblem:
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)[None]  # noqa: E731
    return QPProblem(t(k), t(A), t(b), t(lb), t(ub))


@settings(max_examples=60, deadline=None)
@given(problems(max_q=1))
def test_closed_form_equals_quadprog(prob):
    ref = quadprog_solve(*prob)
    res = hocbf.make_solver("closed-form")(as_problem(*prob))
    if ref is None:
        assert int(res.status[0]) != OPTIMAL
        return
    if int(res.status[0]) == OPTIMAL:  # quadprog may accept a point infeasible by ~1e-12
        np.testing.assert_allclose(res.u[0].numpy(), ref, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(problems(max_q=3))
@pytest.mark.parametrize("solver", ["daqp", "piqp", "active-set"])
def test_general_backends_equal_quadprog_and_satisfy_constraints(solver, prob):
    k, A, b, lb, ub = prob
    ref = quadprog_solve(*prob)
    res = hocbf.make_solver(solver)(as_problem(*prob))
    u = res.u[0].numpy()
    if int(res.status[0]) == OPTIMAL:
        assert (A @ u - b).min() >= -1e-7 and (u - lb).min() >= -1e-9 and (ub - u).min() >= -1e-9
        if ref is not None:
            np.testing.assert_allclose(u, ref, atol=1e-5)
    else:
        # reported infeasible: quadprog must not find a point that clearly satisfies everything
        assert ref is None or (A @ ref - b).min() < 1e-6
        assert (u - lb).min() >= -1e-9 and (ub - u).min() >= -1e-9  # the box stays hard under slack
