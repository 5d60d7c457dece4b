"""Barriers of relative degree >= 3 written with torch's norms: torch 2.13 cannot take the gradient of a second-order
forward derivative of ``linalg.vector_norm``, so the jet runs them as ``sqrt(Σ x²)`` (`hocbf.jet.NormAsSqrt`)."""
from __future__ import annotations

import pytest
import torch

import hocbf
from hocbf import HOCBF, SafetyFilter
from hocbf.jet import NormAsSqrt

F64 = torch.float64
CENTER = torch.tensor([1.0, 0.5], dtype=F64)


class Triple(hocbf.System):
    """A planar triple integrator: ``p''' = u``, state ``(p, ṗ, p̈)``."""

    state_dim, control_dim = 6, 2
    control_bounds = ((-5.0, -5.0), (5.0, 5.0))

    def f(self, x, t):
        out = torch.zeros_like(x)  # in-place writes into a fresh buffer, as users write f
        out[:, :4] = x[:, 2:]
        return out

    def g(self, x, t):
        G = torch.zeros(x.shape[0], 6, 2, dtype=x.dtype)
        G[:, 4:, :] = torch.eye(2, dtype=x.dtype)
        return G


def pillar(norm):
    """``h = ‖p − c‖ − 0.4`` with the norm written as ``norm(d)``."""
    return type("Pillar", (hocbf.Barrier,), {"h": lambda self, x, t: norm(x[:, :2] - CENTER) - 0.4})()


NORMS = {"linalg.norm": lambda d: torch.linalg.norm(d, dim=1), "vector_norm": lambda d: torch.linalg.vector_norm(d, dim=1),
         "Tensor.norm": lambda d: d.norm(dim=1), "torch.norm": lambda d: torch.norm(d, p=2, dim=1)}
BY_HAND = lambda d: (d * d).sum(1).sqrt()  # noqa: E731


def _states(n: int = 400, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 6, generator=gen, dtype=F64)
    x[:, :2] = 2.0 * x[:, :2] + CENTER
    return x, torch.zeros(n, dtype=F64)


@pytest.mark.parametrize("name", list(NORMS))
def test_a_third_order_barrier_with_a_torch_norm_has_the_rows_of_the_hand_written_one(name):
    system = Triple()
    cbf = HOCBF.exponential(pillar(NORMS[name]), system, K=[1.0, 3.0, 3.0])
    assert cbf.relative_degree == 3
    ref = HOCBF.exponential(pillar(BY_HAND), system, K=[1.0, 3.0, 3.0])
    x, t = _states()
    (a, b), (a_ref, b_ref) = cbf.constraint(x, t), ref.constraint(x, t)
    torch.testing.assert_close(a, a_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(b, b_ref, rtol=1e-12, atol=1e-12)


def test_the_default_filter_takes_the_fast_path_and_equals_autodiff():
    system = Triple()
    cbfs = [HOCBF.exponential(pillar(NORMS["linalg.norm"]), system, K=[1.0, 3.0, 3.0])]
    goal = torch.tensor([3.0, 2.0], dtype=F64)
    controller = lambda x, t: (2.0 * (goal - x[:, :2]) - 3.0 * x[:, 2:4] - 3.0 * x[:, 4:]).clamp(-5, 5)  # noqa: E731
    fast = SafetyFilter(system, cbfs, controller)
    x, t = _states(2000, 1)
    res = fast.filter(x, t)
    assert "generated C" in fast.describe()
    exact = SafetyFilter(system, cbfs, controller, fast=False).filter(x, t)
    ok = (res.status == 0) & (exact.status == 0)
    assert ok.sum() > 1000 and (res.u != res.u_nominal).any()
    torch.testing.assert_close(res.u[ok], exact.u[ok], rtol=0, atol=1e-9 * (1 + float(exact.u.abs().max())))


def test_the_norm_of_zero_has_zero_derivatives_and_other_orders_are_left_alone():
    d = torch.zeros(3, 2, dtype=F64, requires_grad=True)
    with NormAsSqrt():
        r = torch.linalg.norm(d, dim=1)
    (grad,) = torch.autograd.grad(r.sum(), d)
    assert (r == 0).all() and (grad == 0).all()
    M = torch.tensor([[3.0, 0.0], [0.0, 4.0]], dtype=F64)
    with NormAsSqrt():
        assert float(torch.linalg.norm(M, ord=2)) == 4.0  # the spectral norm is not a sum of squares
        assert float(torch.linalg.norm(M)) == 5.0  # Frobenius
        assert float(torch.linalg.vector_norm(M[0], ord=1)) == 3.0
