"""The QP backends agree with each other, report infeasibility and apply the policies."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import Tensor

from hocbf.errors import ConfigError, InfeasibleError, SolverError
from hocbf.qp import OPTIMAL, RELAXED, QPBackend, QPProblem, QPResult
from hocbf_plugins.active_set import ActiveSetQP
from hocbf_plugins.closed_form import ClosedFormQP
from hocbf_plugins.daqp_backend import DaqpQP
from hocbf_plugins.piqp_backend import PiqpQP
from hocbf_plugins.qpsolvers_backend import QpsolversQP

#: qpsolvers keeps PIQP's own defaults, which are about 1e-6 off on near-degenerate QPs
TIGHT_PIQP = {"eps_abs": 1e-10, "eps_rel": 1e-11, "eps_duality_gap_abs": 1e-12, "eps_duality_gap_rel": 1e-13}


def _general(**kw) -> list[QPBackend]:
    """Every backend that takes several constraints."""
    return [ActiveSetQP(**kw), DaqpQP(**kw), PiqpQP(**kw), QpsolversQP("piqp", **kw, **TIGHT_PIQP)]


def _all(**kw) -> list[QPBackend]:
    """Every backend."""
    return [ClosedFormQP(**kw), *_general(**kw)]


def _feasible(B: int, m: int, q: int, box: bool, seed: int) -> QPProblem:
    """Random QPs with a strictly feasible point ``u*`` (inside the box), most of them active."""
    g = torch.Generator().manual_seed(seed)
    k = 2 * torch.randn(B, m, generator=g, dtype=torch.float64)
    A = torch.randn(B, q, m, generator=g, dtype=torch.float64)
    lb = -0.5 - torch.rand(B, m, generator=g, dtype=torch.float64) if box else None
    ub = 0.5 + torch.rand(B, m, generator=g, dtype=torch.float64) if box else None
    u_star = 0.8 * torch.rand(B, m, generator=g, dtype=torch.float64) - 0.4
    b = (A @ u_star[..., None])[..., 0] - 0.5 * torch.rand(B, q, generator=g, dtype=torch.float64)
    return QPProblem(u_nom=k, A=A, b=b, lb=lb, ub=ub)


def _assert_feasible(problem: QPProblem, result: QPResult, tol: float = 1e-8) -> None:
    """Every state reported OPTIMAL satisfies its constraints and box."""
    ok = result.status == OPTIMAL
    u = result.u[ok]
    assert ((problem.A[ok] @ u[..., None])[..., 0] - problem.b[ok]).min() >= -tol
    if problem.lb is not None:
        assert (u - problem.lb[ok]).min() >= -tol
    if problem.ub is not None:
        assert (problem.ub[ok] - u).min() >= -tol


def _assert_same(result: QPResult, reference: QPResult, tol: float) -> None:
    assert torch.equal(result.status, reference.status)
    torch.testing.assert_close(result.u, reference.u, atol=tol, rtol=0)
    torch.testing.assert_close(result.violation, reference.violation, atol=tol, rtol=0)


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("box", [False, True])
def test_single_constraint_backends_agree(m: int, box: bool) -> None:
    problem = _feasible(200, m, 1, box, seed=m + 10 * box)
    reference = ClosedFormQP()(problem)
    assert reference.infeasible == 0
    assert reference.u.dtype == torch.float64 and reference.violation.shape == (200, 1)
    for backend in _all():
        result = backend(problem)
        assert result.status.dtype == torch.int64, backend
        _assert_same(result, reference, 1e-7)
        _assert_feasible(problem, result)


@pytest.mark.parametrize("m", [1, 2])
def test_three_constraints_with_box_agree(m: int) -> None:
    problem = _feasible(200, m, 3, True, seed=100 + m)
    reference = DaqpQP()(problem)
    assert reference.infeasible == 0
    for backend in _general():
        result = backend(problem)
        _assert_same(result, reference, 1e-7)
        _assert_feasible(problem, result)


def test_closed_form_handles_zero_coefficients_and_partial_boxes() -> None:
    problem = _feasible(100, 3, 1, True, seed=7)
    problem.A[::3, 0, 1] = 0.0
    problem.A[1, 0] = 0.0
    problem.b[1] = -1.0  # 0 >= -1: inactive
    problem.lb = None
    result = ClosedFormQP()(problem)
    _assert_same(result, DaqpQP()(problem), 1e-7)
    torch.testing.assert_close(result.u[1], torch.minimum(problem.u_nom[1], problem.ub[1]), atol=0, rtol=0)


def test_closed_form_keeps_dtype() -> None:
    problem = _feasible(50, 2, 1, True, seed=3)
    single = QPProblem(*(t.float() for t in (problem.u_nom, problem.A, problem.b, problem.lb, problem.ub)))
    result = ClosedFormQP()(single)
    assert result.u.dtype == torch.float32 and result.violation.dtype == torch.float32
    torch.testing.assert_close(result.u.double(), ClosedFormQP()(problem).u, atol=1e-5, rtol=0)


@pytest.mark.parametrize("box", [False, True])
def test_torch_backends_give_finite_equal_gradients(box: bool) -> None:
    problem = _feasible(40, 2, 1, box, seed=8)
    problem.A[::4, 0, 0] = 0.0
    inputs = [t.requires_grad_() for t in (problem.u_nom, problem.A, problem.b)]
    grads = []
    for backend in (ClosedFormQP(), ActiveSetQP()):
        result = backend(problem)
        grads.append(torch.autograd.grad(result.u.sum(), inputs))
    for closed_form, active_set in zip(*grads):
        assert torch.isfinite(closed_form).all()
        torch.testing.assert_close(closed_form, active_set, atol=1e-9, rtol=0)


def _infeasible_single() -> tuple[QPProblem, Tensor]:
    """Feasible and infeasible one-constraint QPs with a box, and which are infeasible."""
    problem = _feasible(60, 2, 1, True, seed=5)
    bad = torch.arange(60) % 3 == 0
    # b above the best corner of the box: max a·u = Σ max(a_i lb_i, a_i ub_i)
    best = torch.maximum(problem.A[:, 0] * problem.lb, problem.A[:, 0] * problem.ub).sum(1)
    problem.b[bad, 0] = best[bad] + 0.1 + torch.rand(int(bad.sum()), dtype=torch.float64)
    return problem, bad


def _infeasible_several() -> tuple[QPProblem, Tensor]:
    """Feasible and infeasible three-constraint QPs with a box, and which are infeasible."""
    problem = _feasible(40, 2, 3, True, seed=6)
    bad = torch.arange(40) % 4 == 1
    # rows 0 and 1 ask for a·u >= 0.3 and a·u <= -0.3
    problem.A[bad, 1] = -problem.A[bad, 0]
    problem.b[bad, 0] = 0.3
    problem.b[bad, 1] = 0.3
    return problem, bad


@pytest.mark.parametrize("case", [_infeasible_single, _infeasible_several])
def test_infeasible_states_are_reported_and_relaxed_alike(case) -> None:
    problem, bad = case()
    backends = _all() if problem.num_constraints == 1 else _general()
    results = [backend(problem) for backend in backends]
    for backend, result in zip(backends, results):
        assert result.infeasible == int(bad.sum()), backend
        assert torch.equal(result.status, torch.where(bad, RELAXED, OPTIMAL))
        assert (result.violation[~bad] == 0).all() and (result.violation[bad].amax(1) > 0).all()
        _assert_feasible(problem, result)
        # the box stays hard in the relaxed QP
        assert ((result.u >= problem.lb - 1e-8) & (result.u <= problem.ub + 1e-8)).all()
        _assert_same(result, results[0], 1e-5)


def test_relaxed_zero_constraint_without_box_keeps_the_nominal_control() -> None:
    k = torch.tensor([[1.0, -2.0]], dtype=torch.float64)
    A, b = torch.zeros(1, 1, 2, dtype=torch.float64), torch.tensor([[0.5]], dtype=torch.float64)
    problem = QPProblem(u_nom=k, A=A, b=b)
    for backend in _all():
        result = backend(problem)
        assert result.status.tolist() == [RELAXED], backend
        torch.testing.assert_close(result.u, k, atol=1e-7, rtol=0)
        torch.testing.assert_close(result.violation, problem.b, atol=1e-7, rtol=0)


def test_policy_raise_raises_on_infeasible_states() -> None:
    problem, _ = _infeasible_single()
    for backend in _all(policy="raise"):
        with pytest.raises(InfeasibleError, match="infeasible"):
            backend(problem)


def test_empty_batch() -> None:
    problem = _feasible(0, 2, 1, True, seed=0)
    for backend in _all():
        result = backend(problem)
        assert result.u.shape == (0, 2) and result.status.shape == (0,) and result.infeasible == 0


def test_closed_form_refuses_two_constraints() -> None:
    with pytest.raises(ConfigError, match="at most 1 constraint"):
        ClosedFormQP()(_feasible(4, 2, 2, True, seed=0))


def test_active_set_takes_many_rows_and_controls() -> None:
    problem = _feasible(50, 5, 10, True, seed=0)
    result = ActiveSetQP()(problem)
    assert result.infeasible == 0
    _assert_same(result, DaqpQP()(problem), 1e-8)


@pytest.mark.parametrize("cls", [ClosedFormQP, ActiveSetQP, DaqpQP, PiqpQP, QpsolversQP])
def test_bad_policy_or_slack_weight_is_a_config_error(cls: type[QPBackend]) -> None:
    with pytest.raises(ConfigError, match="policy"):
        cls(policy="ignore")
    with pytest.raises(ConfigError, match="slack_weight"):
        cls(slack_weight=0.0)


def test_unknown_solver_or_setting_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="piqp"):
        QpsolversQP(solver="no-such-solver")
    with pytest.raises(ConfigError, match="eps_abs"):
        PiqpQP(eps_absolute=1e-9)
    with pytest.raises(ConfigError, match="primal_tol"):
        DaqpQP(primal_tolerance=1e-9)


def test_relax_builds_the_relaxed_qp_in_u_and_s() -> None:
    from hocbf.relax import relax

    problem = _feasible(5, 2, 3, True, seed=1)
    qp = relax(problem, 1e6).numpy()
    assert qp.P.shape == (5, 5) and qp.G.shape == (5, 3, 5) and qp.lb.shape == qp.ub.shape == (5, 5)
    u = problem.u_nom.numpy()
    s = (problem.b - (problem.A @ problem.u_nom[..., None])[..., 0]).clamp_min(0).numpy()  # the least slack at u
    for i in range(5):
        x = np.r_[u[i], s[i]]
        assert (qp.G[i] @ x <= qp.h[i] + 1e-12).all() and (x[2:] >= qp.lb[i, 2:]).all()
        assert 0.5 * x @ qp.P @ x + qp.q[i] @ x == pytest.approx(0.5 * (u[i] @ u[i]) - u[i] @ u[i] + 5e5 * s[i] @ s[i])


def test_a_solver_that_fails_a_relaxed_qp_raises_a_solver_error() -> None:
    problem = _feasible(4, 2, 3, True, seed=0)
    problem.b[:] += 50.0  # infeasible everywhere: the relaxed QP must be solved
    with pytest.raises(SolverError, match="relaxed QP"):
        DaqpQP(iter_limit=1)(problem)


def test_make_passes_an_error_raised_inside_a_plugin_through() -> None:
    import hocbf
    from hocbf.registry import unregister

    class Broken(ClosedFormQP):
        def __init__(self, policy: str = "least-violation") -> None:
            raise TypeError("a bug inside the plugin")

    hocbf.register("solvers", "broken-test", Broken)
    try:
        with pytest.raises(TypeError, match="a bug inside") as err:
            hocbf.make_solver("broken-test")
        assert not isinstance(err.value, ConfigError)
        with pytest.raises(ConfigError, match="broken-test"):  # a call that does not fit the signature
            hocbf.make_solver("broken-test", weight=2.0)
    finally:
        unregister("solvers", "broken-test")
