"""The HOCBF constants as run-time parameters (issue 25): ``c`` or ``K`` given as tensors are read at every call
(the generated code too), set by ``update``, and differentiable, so that they can be learned."""
from __future__ import annotations

import pytest
import torch

from hocbf import HOCBF, ConfigError, SafetyFilter, ShapeError, make_barrier, make_controller, make_system

EPS = 1e-6


def setting():
    system = make_system("unicycle")
    bar = make_barrier("moving-circle", center=(0.0, 0.0), velocity=(0.0, 0.0), radius=1.0)
    ctrl = make_controller("go-to-goal", system=system, goal=(2.5, 0.3), k=0.5)
    g = torch.Generator().manual_seed(0)
    n = 300
    x = torch.cat([-3.5 + 2 * torch.rand(n, 1, generator=g, dtype=torch.float64),
                   -1 + 2 * torch.rand(n, 1, generator=g, dtype=torch.float64),
                   -0.8 + 1.6 * torch.rand(n, 1, generator=g, dtype=torch.float64)], 1)
    return system, bar, ctrl, x, torch.zeros(n, dtype=torch.float64)


@pytest.mark.parametrize("kind, value", [("K", (1.0, 6.0)), ("c", (0.5, 0.1))])
def test_a_gradient_of_u_reaches_the_constants_and_equals_finite_differences(kind, value):
    system, bar, ctrl, x, t = setting()
    p = torch.tensor(value, dtype=torch.float64, requires_grad=True)
    cbf = HOCBF.exponential(bar, system, p) if kind == "K" else HOCBF(bar, system, c=p)
    filt = SafetyFilter(system, [cbf], ctrl)
    key = f"moving-circle.{kind}"
    assert key in filt.runtime_params()
    text = filt.describe()
    assert f"{key}, go-to-goal.goal read at each call" in text and "generated VJP (C)" in text
    res = filt.filter(x, t)
    grad, = torch.autograd.grad(res.u.square().sum(), p)
    fd = torch.zeros(2, dtype=torch.float64)
    for i in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[i] = EPS
        with torch.no_grad():
            hi = filt.filter(x, t, params={key: p.detach() + e}).u.square().sum()
            lo = filt.filter(x, t, params={key: p.detach() - e}).u.square().sum()
        fd[i] = (hi - lo) / (2 * EPS)
    assert float(fd.abs().max()) > 1e-2  # the row binds: u depends on the constants
    torch.testing.assert_close(grad, fd, rtol=1e-6, atol=1e-8 * float(fd.abs().max()))
    slow, = torch.autograd.grad(SafetyFilter(system, [cbf], ctrl, fast=False).filter(x, t).u.square().sum(), p)
    torch.testing.assert_close(grad, slow, rtol=1e-9, atol=1e-12)


def test_the_ecbf_row_of_a_tensor_k_equals_the_chain_of_its_poles():
    system, bar, ctrl, x, t = setting()
    chain = SafetyFilter(system, [HOCBF.exponential(bar, system, (1.0, 6.0))], ctrl, fast=False)
    tensor = SafetyFilter(system, [HOCBF.exponential(bar, system, torch.tensor([1.0, 6.0], dtype=torch.float64))],
                          ctrl, fast=False)
    with torch.no_grad():
        a0, b0, _ = chain.constraints(x, t)
        a1, b1, _ = tensor.constraints(x, t)
    torch.testing.assert_close(a1, a0, rtol=0, atol=0)
    torch.testing.assert_close(b1, b0, rtol=1e-12, atol=1e-12 * float(b0.abs().max()))


def test_an_updated_constant_changes_u_without_a_retrace_and_training_moves_it():
    system, bar, ctrl, x, t = setting()
    K = torch.tensor([1.0, 6.0], dtype=torch.float64, requires_grad=True)
    filt = SafetyFilter(system, [HOCBF.exponential(bar, system, K)], ctrl)
    with torch.no_grad():
        before = filt.filter(x, t).u.clone()
        traces = filt.compiled().traces
        filt.update({"moving-circle.K": (2.0, 3.0)})
        after = filt.filter(x, t).u
        assert filt.compiled().traces == traces  # read from the kernel's input p
        assert float((after - before).abs().max()) > 1e-2
        slow = SafetyFilter(system, filt.cbfs, ctrl, fast=False).filter(x, t).u
        torch.testing.assert_close(after, slow, rtol=0, atol=1e-12)
    K = torch.tensor([1.0, 6.0], dtype=torch.float64, requires_grad=True)
    filt = SafetyFilter(system, [HOCBF.exponential(bar, system, K)], ctrl)
    opt = torch.optim.SGD([K], lr=1e-3)
    goal = torch.zeros(len(x), 1, dtype=torch.float64)
    losses = []
    for _ in range(5):  # the optimizer steps the user's tensor in place; the filter reads it at each call
        opt.zero_grad()
        loss = (filt.filter(x, t).u - goal).square().mean()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0]
    assert not torch.equal(K.detach(), torch.tensor([1.0, 6.0], dtype=torch.float64))


def test_constants_of_the_wrong_shape_are_named_errors():
    system, bar, _, _, _ = setting()
    with pytest.raises(ConfigError, match=r"HOCBF constants c of moving-circle must be a float tensor of shape \(\) "
                                          r"or \(2,\)"):
        HOCBF(bar, system, c=torch.ones(3, dtype=torch.float64))
    with pytest.raises(ConfigError, match="ECBF gain K of moving-circle must be a 1-D float tensor"):
        HOCBF.exponential(bar, system, torch.tensor([1, 6]))
    with pytest.raises(ConfigError, match="has 3 entries but moving-circle has relative degree 2"):
        HOCBF.exponential(bar, system, torch.tensor([1.0, 3.0, 3.0], dtype=torch.float64))
    filt = SafetyFilter(system, [HOCBF(bar, system, c=torch.ones(2, dtype=torch.float64))], None)
    with pytest.raises(ShapeError, match="moving-circle.c"):
        filt.update({"moving-circle.c": (1.0, 2.0, 3.0)})


def test_a_class_k_power_given_as_a_tensor_is_a_differentiable_run_time_parameter():
    from hocbf import Power

    system, bar, ctrl, x, t = setting()
    p = torch.tensor(1.5, dtype=torch.float64, requires_grad=True)
    filt = SafetyFilter(system, [HOCBF(bar, system, alphas=[Power(p), "linear"], c=[0.5, 0.1])], ctrl)
    key = "moving-circle.alpha1.p"
    assert key in filt.runtime_params() and "generated VJP (C)" in filt.describe()
    grad, = torch.autograd.grad(filt(x, t).square().sum(), p)
    with torch.no_grad():
        hi = filt(x, t, params={key: 1.5 + EPS}).square().sum()
        lo = filt(x, t, params={key: 1.5 - EPS}).square().sum()
        traces = filt.compiled().traces
        filt.update({key: 2.0})
        moved = filt(x, t)
        assert filt.compiled().traces == traces  # read from the kernel's input p, no retrace
        want = SafetyFilter(system, [HOCBF(bar, system, alphas=[Power(2.0), "linear"], c=[0.5, 0.1])], ctrl,
                            fast=False)(x, t)
    fd = (hi - lo) / (2 * EPS)
    assert abs(float(fd)) > 1.0
    torch.testing.assert_close(grad, fd, rtol=1e-6, atol=0.0)
    torch.testing.assert_close(moved, want, rtol=0, atol=1e-12)
    with pytest.raises(ConfigError, match="class-K power p must be a number >= 1"):
        Power(torch.tensor([1.0, 2.0], dtype=torch.float64))
    with pytest.raises(ConfigError, match="class-K power p must be a number >= 1"):
        Power(torch.tensor(0.5, dtype=torch.float64))
