"""Property tests of the QP backends against quadprog (an independent dual active-set solver): the same status
(feasible or not) where the answer is clear, the same ``u`` where feasible, the least violation where not."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_qp import box_margin, least_violations, slack_solve, solve

import hocbf
from hocbf.qp import OPTIMAL, RELAXED, QPProblem

# rows scaled like 1e-98 make "the" solution ill-posed (any u violates them by ~1e-98): keep entries 0 or >= 1e-3
num = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False).filter(lambda v: v == 0 or abs(v) >= 1e-3)
#: a QP whose rows can all be tightened by this (row-normalized) and stay feasible is clearly feasible; one whose
#: least violation exceeds it is clearly infeasible; in between, either status is right
CLEAR = 1e-7


@st.composite
def problems(draw, max_q: int, infeasible: bool = False):
    """``m <= 2`` controls, up to ``max_q`` rows, a box; ``infeasible``: one row asks for more than the box gives."""
    m = draw(st.integers(1, 2))
    q = draw(st.integers(1, max_q))
    k = np.array(draw(st.lists(num, min_size=m, max_size=m)))
    A = np.array(draw(st.lists(st.lists(num, min_size=m, max_size=m), min_size=q, max_size=q)))
    b = np.array(draw(st.lists(num, min_size=q, max_size=q)))
    half = np.array(draw(st.lists(st.floats(0.1, 2.0), min_size=m, max_size=m)))
    if infeasible:
        j = draw(st.integers(0, q - 1))
        b[j] = np.abs(A[j]) @ half + draw(st.floats(0.01, 3.0))
    return k, A, b, -half, half


def as_problem(k, A, b, lb, ub) -> QPProblem:
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)[None]  # noqa: E731
    return QPProblem(t(k), t(A), t(b), t(lb), t(ub))


def row_norms(A: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(A, axis=1)
    return np.where(norm > 0, norm, 1.0)


def clearly_feasible(k, A, b, lb, ub) -> bool:
    """quadprog solves the QP with every row tightened by `CLEAR` (row-normalized)."""
    return solve(k, A, b + CLEAR * row_norms(A), lb, ub) is not None


@settings(max_examples=80, deadline=None)
@given(st.one_of(problems(max_q=1), problems(max_q=1, infeasible=True)))
def test_closed_form_equals_quadprog(prob):
    """Feasible: OPTIMAL and quadprog's ``u``; infeasible: RELAXED and the box corner that *maximizes* ``a·u`` on
    the nonzero ``a_i`` (least violation), ``clip(k)`` on the others."""
    k, A, b, lb, ub = prob
    res = hocbf.make_solver("closed-form")(as_problem(*prob))
    u, status = res.u[0].numpy(), int(res.status[0])
    assert (u >= lb).all() and (u <= ub).all()
    margin = box_margin(A[0], b[0], lb, ub) / row_norms(A)[0]  # exact: max a·u − b over the box
    if margin > CLEAR:
        assert status == OPTIMAL
        ref = solve(*prob)
        assert ref is not None
        np.testing.assert_allclose(u, ref, atol=1e-7)
    elif margin < -CLEAR:
        assert status == RELAXED
        a = A[0]
        corner = np.where(a > 0, ub, np.where(a < 0, lb, np.clip(k, lb, ub)))
        np.testing.assert_allclose(u, corner, atol=1e-9)
        assert float(res.violation[0, 0]) == pytest.approx(-margin * row_norms(A)[0], rel=1e-9, abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.one_of(problems(max_q=3), problems(max_q=3, infeasible=True)))
@pytest.mark.parametrize("solver", ["daqp", "piqp", "active-set"])
def test_general_backends_equal_quadprog_and_satisfy_constraints(solver, prob):
    """The status quadprog implies where it is clear; feasible: quadprog's ``u``; infeasible: no more
    (row-normalized) violation than quadprog's least-violation relaxation."""
    k, A, b, lb, ub = prob
    res = hocbf.make_solver(solver)(as_problem(*prob))
    u, status = res.u[0].numpy(), int(res.status[0])
    assert (u - lb).min() >= -1e-9 and (ub - u).min() >= -1e-9  # the box stays hard under every policy
    least = np.linalg.norm(least_violations(*prob))
    if clearly_feasible(*prob):
        assert status == OPTIMAL
    elif least > 1e-4:  # the eps of the reference leaves O(1e-6) on a feasible QP
        assert status == RELAXED
    if status == OPTIMAL:
        assert (A @ u - b).min() >= -1e-7
        ref = solve(*prob)
        if ref is not None:
            np.testing.assert_allclose(u, ref, atol=1e-5)
    else:
        viol = np.maximum(b - A @ u, 0.0) / row_norms(A)
        assert np.linalg.norm(viol) <= least + 1e-6 * (1 + least)


def test_closed_form_feasibility_is_exact_to_the_problems_scale():
    """A row the box meets by 1e-9 (relative) is feasible, one it misses by 1e-6 is not, at every scale of ``a, b``."""
    for scale in (1e-3, 1.0, 1e6):
        for b, want in ((1 - 1e-9, OPTIMAL), (1 + 1e-6, RELAXED)):
            prob = (np.array([0.0]), np.array([[scale]]), np.array([scale * b]), np.array([-1.0]), np.array([1.0]))
            res = hocbf.make_solver("closed-form")(as_problem(*prob))
            assert int(res.status[0]) == want, (scale, b)
            assert float(res.u[0, 0]) == pytest.approx(min(b, 1.0), abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(problems(max_q=1, infeasible=True))
@pytest.mark.parametrize("solver", ["closed-form", "active-set"])
def test_slack_policy_equals_quadprogs_relaxed_qp(solver, prob):
    """``policy="slack"``: ``min ½‖u − k‖² + ½ρ s²`` with ``a_n·u + s >= b_n``, ``s >= 0`` and the box (ρ = 1e3)."""
    k, A, b, lb, ub = prob
    rho = 1e3
    res = hocbf.make_solver(solver, policy="slack", slack_weight=rho)(as_problem(*prob))
    ref = slack_solve(k, A, b, lb, ub, rho)
    assert int(res.status[0]) == RELAXED
    np.testing.assert_allclose(res.u[0].numpy(), ref, atol=1e-7)
