"""`hocbf.qp_layer` (issue 25): the filter's QP as a batched, exact, differentiable layer (dense C QP forward, the
adjoint on its active set backward), against quadprog, the torch active-set backend's autograd and finite
differences; relaxed states and bad input."""
from __future__ import annotations

import pytest
import torch

from hocbf import ConfigError, QPProblem, ShapeError, make_solver, qp_layer
from reference_qp import solve_batch

EPS = 1e-6


def random_qps(B: int, q: int, m: int, seed: int, shift: float = -0.5):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, q, m, generator=g, dtype=torch.float64)
    k = 2 * torch.randn(B, m, generator=g, dtype=torch.float64)
    b = torch.randn(B, q, generator=g, dtype=torch.float64) + shift
    lb, ub = -torch.ones(m, dtype=torch.float64), torch.ones(m, dtype=torch.float64)
    return k, A, b, lb, ub


@pytest.mark.parametrize("q, m", [(1, 1), (4, 2), (8, 4), (16, 8)])
def test_qp_layer_equals_quadprog_and_its_gradients_equal_the_torch_backend_s(q, m):
    k, A, b, lb, ub = random_qps(300, q, m, seed=q)
    ref, solved = solve_batch(k.numpy(), A.numpy(), b.numpy(), lb.numpy(), ub.numpy())
    assert solved.sum() >= 100
    leaves = [t.clone().requires_grad_(True) for t in (k, A, b)]
    u = qp_layer(*leaves, lb, ub)
    solved = torch.from_numpy(solved)
    torch.testing.assert_close(u.detach()[solved], torch.from_numpy(ref)[solved], rtol=0, atol=1e-9)
    w = torch.randn(300, m, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    grads = torch.autograd.grad((u * w).sum(), leaves)
    twins = [t.clone().requires_grad_(True) for t in (k, A, b)]
    v = make_solver("active-set")(QPProblem(twins[0], twins[1], twins[2], lb.expand(300, m), ub.expand(300, m))).u
    want = torch.autograd.grad((v * w).sum(), twins)
    for got, exp in zip(grads, want):  # relaxed states included: both give the relaxed problem's gradient
        scale = 1 + exp.abs().reshape(300, -1).amax(1).reshape(-1, *[1] * (exp.dim() - 1))  # |w| ~ 1: the loss's
        assert float(((got - exp).abs() / scale).max()) < 1e-8  # at a box vertex: 0 against the ε-stage's 3e-9


def test_qp_layer_gradients_equal_central_differences():
    k, A, b, lb, ub = random_qps(200, 6, 3, seed=5, shift=-1.0)
    with torch.no_grad():
        u = qp_layer(k, A, b, lb, ub)
    w = torch.randn(200, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    kg = k.clone().requires_grad_(True)
    bg = b.clone().requires_grad_(True)
    gk, gb = torch.autograd.grad((qp_layer(kg, A, bg, lb, ub) * w).sum(), (kg, bg))
    for value, grad, which in ((k, gk, 0), (b, gb, 2)):
        for i in range(value.shape[1]):
            e = torch.zeros_like(value)
            e[:, i] = EPS
            args = [k, A, b]
            hi = qp_layer(*[a + e if j == which else a for j, a in enumerate(args)], lb, ub)
            lo = qp_layer(*[a - e if j == which else a for j, a in enumerate(args)], lb, ub)
            fd = ((hi - lo) * w).sum(1) / (2 * EPS)
            smooth = (fd - grad[:, i]).abs() < 1e-3  # a state whose active set changes within ±EPS is a kink
            assert int(smooth.sum()) >= 195
            torch.testing.assert_close(grad[smooth, i], fd[smooth], rtol=1e-6, atol=1e-8)
    assert float(u.abs().max()) <= 1.0 + 1e-12


def test_qp_layer_bad_input_is_named():
    k, A, b, lb, ub = random_qps(4, 2, 2, seed=0)
    with pytest.raises(ShapeError, match=r"qp_layer takes k: \(B, m\), A: \(B, q, m\), b: \(B, q\)"):
        qp_layer(k, A, b[:, :1])
    with pytest.raises(ShapeError, match=r"qp_layer ub must be a tensor of shape \(4, 2\) or \(2,\)"):
        qp_layer(k, A, b, lb, torch.ones(3, dtype=torch.float64))
    with pytest.raises(ConfigError, match="no gradient for lb"):
        qp_layer(k, A, b, lb.clone().requires_grad_(True), ub)
    u = qp_layer(k.float(), A.float(), b.float())  # float32 in, float32 out; no box
    assert u.dtype is torch.float32
