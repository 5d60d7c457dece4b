"""Gradients of the filtered input (issue 25): nothing that requires grad is silently detached.

``u*`` is differentiated with respect to the state, the nominal input, run-time parameters (an obstacle's
centre, the controller's goal) and a learned residual's weights, and each gradient equals central finite
differences on states where a row is active; a numpy backend asked for a gradient is a named error.
"""
from __future__ import annotations

import pytest
import torch

from hocbf import HOCBF, ConfigError, SafetyFilter, make_barrier, make_controller, make_solver, make_system
from hocbf.learning import MLPResidual

EPS = 1e-6


def unicycle_filter(solver: str = "auto", residual: MLPResidual | None = None) -> SafetyFilter:
    system = make_system("unicycle")
    bar = make_barrier("moving-circle", center=(0.0, 0.0), velocity=(0.0, 0.0), radius=1.0)
    ctrl = make_controller("go-to-goal", system=system, goal=(2.5, 0.3), k=0.5)
    filt = SafetyFilter(system, [HOCBF.exponential(bar, system, (1.0, 6.0))], ctrl, solver=solver)
    return filt if residual is None else filt.with_residuals([residual])


def two_circles_filter() -> SafetyFilter:
    """The planar point (two inputs) between two discs, with the torch active-set backend: two rows."""
    system = make_system("double-integrator")
    bars = [make_barrier("circle", center=c, radius=0.5) for c in ((0.0, 0.0), (0.9, 0.2))]
    cbfs = [HOCBF.exponential(b, system, (1.0, 3.0)) for b in bars]
    ctrl = make_controller("pd", system=system, goal=(2.5, 2.5), kp=0.5, kd=1.0)
    return SafetyFilter(system, cbfs, ctrl, solver=make_solver("active-set"))


def point_states(n: int, low: float, span: float, speed: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` planar-point states: positions in ``[low, low + span]²``, velocities in ``[0, speed]²`` (seeded)."""
    g = torch.Generator().manual_seed(1)
    x = torch.cat([low + span * torch.rand(n, 2, generator=g, dtype=torch.float64),
                   speed * torch.rand(n, 2, generator=g, dtype=torch.float64)], 1)
    return x, torch.zeros(n, dtype=torch.float64)


def active_states(filt: SafetyFilter, n: int = 400, binds: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """States in front of the obstacle where the row binds (``binds``; else where it does not) and the QP is
    feasible with ``u`` inside its box."""
    g = torch.Generator().manual_seed(0)
    x = torch.cat([-3.5 + 2 * torch.rand(n, 1, generator=g, dtype=torch.float64),
                   -1 + 2 * torch.rand(n, 1, generator=g, dtype=torch.float64),
                   -0.8 + 1.6 * torch.rand(n, 1, generator=g, dtype=torch.float64)], 1)
    with torch.no_grad():
        res = filt.filter(x, torch.zeros(n, dtype=torch.float64))
    moved = (res.u - res.u_nominal).abs().amax(1) > 1e-3
    keep = (res.status == 0) & (moved if binds else ~moved) & (res.u.abs().amax(1) < 0.99)
    assert int(keep.sum()) >= 4
    return x[keep], torch.zeros(int(keep.sum()), dtype=torch.float64)


def central(f, value: torch.Tensor) -> torch.Tensor:
    """Central differences of the scalar ``f(value)`` per entry of ``value``."""
    out = torch.zeros_like(value)
    flat = out.view(-1)
    for i in range(value.numel()):
        e = torch.zeros_like(value).view(-1)
        e[i] = EPS
        e = e.view_as(value)
        flat[i] = (f(value + e) - f(value - e)) / (2 * EPS)
    return out


def test_gradient_with_respect_to_run_time_parameters_equals_finite_differences():
    filt = unicycle_filter()
    # the obstacle's centre moves u where its row binds; the goal moves u where the row does not (u = k)
    for key, value, binds in (("moving-circle.center", (0.05, -0.02), True), ("go-to-goal.goal", (2.5, 0.3), False)):
        x, t = active_states(filt, binds=binds)
        p = torch.tensor(value, dtype=torch.float64, requires_grad=True)
        u = filt.filter(x, t, params={key: p}).u
        assert u.requires_grad, key
        grad, = torch.autograd.grad(u.square().sum(), p)
        with torch.no_grad():
            fd = central(lambda v: filt.filter(x, t, params={key: v}).u.square().sum(), p.detach())
        assert fd.abs().max() > 1e-3, key  # the row binds: u depends on it
        torch.testing.assert_close(grad, fd, rtol=1e-6, atol=1e-8 * float(fd.abs().max()))
    # stored with update: the same
    center = torch.tensor((0.05, -0.02), dtype=torch.float64, requires_grad=True)
    filt.update({"moving-circle.center": center})
    assert filt.filter(x, t).u.requires_grad


def test_gradient_with_respect_to_the_state_and_the_nominal_input_equals_finite_differences():
    filt = unicycle_filter()
    x, t = active_states(filt)
    xg = x.clone().requires_grad_(True)
    grad, = torch.autograd.grad(filt.filter(xg, t).u.sum(), xg)
    with torch.no_grad():
        fd = central(lambda v: filt.filter(v, t).u.sum(), x)
    torch.testing.assert_close(grad, fd, rtol=1e-6, atol=1e-8 * float(fd.abs().max()))
    with torch.no_grad():
        k = filt.filter(x, t).u_nominal
    kg = k.clone().requires_grad_(True)
    grad, = torch.autograd.grad(filt.filter(x, t, u_nominal=kg).u.sum(), kg)
    with torch.no_grad():
        fd = central(lambda v: filt.filter(x, t, u_nominal=v).u.sum(), k)
    torch.testing.assert_close(grad, fd, rtol=1e-6, atol=1e-9)


def test_gradient_with_respect_to_a_residual_s_weights_equals_finite_differences():
    torch.manual_seed(0)
    residual = MLPResidual(2, 1, in_dim=3, hidden=(8,), dtype="float64")
    filt = unicycle_filter(residual=residual)
    x, t = active_states(filt)
    weight = residual.net[0].weight if hasattr(residual, "net") else next(residual.parameters())
    assert weight.requires_grad
    grad, = torch.autograd.grad(filt.filter(x, t).u.sum(), weight)
    row = weight[0]  # the first hidden unit's weights (each entry costs two autodiff calls)
    with torch.no_grad():
        base = row.detach().clone()

        def f(v):
            row.copy_(v)
            return filt.filter(x, t).u.sum()
        fd = central(f, base)
        row.copy_(base)
    assert fd.abs().max() > 1e-6
    torch.testing.assert_close(grad[0], fd, rtol=1e-5, atol=1e-7 * float(fd.abs().max()))
    # a model frozen by its owner is a constant: the generated path may run, u has no graph
    residual.requires_grad_(False)
    assert not filt.filter(x, t).u.requires_grad


def test_gradcheck_through_the_multi_row_active_set_qp():
    filt = two_circles_filter()
    x, t = point_states(400, -2.0, 1.5)
    with torch.no_grad():
        res = filt.filter(x, t)
    rows_bind = ((res.a @ res.u[..., None])[..., 0] - res.b).abs() < 1e-9
    both = (res.status == 0) & rows_bind.all(1) & (res.u.abs().amax(1) < 0.99)
    one = (res.status == 0) & (rows_bind.sum(1) == 1) & (res.u.abs().amax(1) < 0.99)
    assert both.any() and one.any()  # active sets of size 2 and 1 (of m = 2)
    x = torch.cat([x[both][:2], x[one][:2]])
    t = t[: len(x)]
    assert torch.autograd.gradcheck(lambda v: filt.filter(v, t).u, (x.clone().requires_grad_(True),))


def test_a_numpy_backend_asked_for_a_gradient_is_a_named_error():
    pytest.importorskip("daqp")
    filt = unicycle_filter(solver="daqp")
    assert "gradients (where x, u_nominal, a run-time parameter or a residual's weight requires grad): none: " \
           "backend 'daqp' is numpy" in filt.describe()
    fast = unicycle_filter().describe()
    assert "gradients (" in fast and "rows: generated VJP (C); QP: the fused QP's adjoint on its active set" in fast
    slow = SafetyFilter(make_system("unicycle"), unicycle_filter().cbfs, None, fast=False).describe()
    assert "autodiff through backend 'closed-form'" in slow
    x, t = active_states(filt)
    with pytest.raises(ConfigError, match=r"x requires grad.*'daqp'.*active-set"):
        filt.filter(x.clone().requires_grad_(True), t)
    center = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    with pytest.raises(ConfigError, match=r"moving-circle.center requires grad"):
        filt.filter(x, t, params={"moving-circle.center": center})
    with torch.no_grad():  # no gradient asked: it runs
        filt.filter(x.clone().requires_grad_(True), t)


def test_on_relaxed_states_the_gradient_is_the_least_violation_solution_s():
    filt = two_circles_filter()
    x, t = point_states(4000, -1.5, 2.5, speed=2.0)
    with torch.no_grad():
        res = filt.filter(x, t)
    relaxed = (res.status == 1) & (res.u.abs() < 0.99).any(1)  # an input off its bound: u moves with x
    x = x[relaxed][:6]
    t = t[: len(x)]
    xg = x.clone().requires_grad_(True)
    grad, = torch.autograd.grad(filt.filter(xg, t).u.sum(), xg)
    with torch.no_grad():
        fd = central(lambda v: filt.filter(v, t).u.sum(), x)
    assert fd.abs().max() > 0.1
    torch.testing.assert_close(grad, fd, rtol=1e-6, atol=1e-8 * float(fd.abs().max()))


def test_a_differentiable_rollout_gives_the_gradient_of_the_final_state():
    from hocbf import simulate

    filt = unicycle_filter()
    real = make_system("unicycle", u=0.7)
    x0 = torch.tensor([[-1.9, 0.25, 0.05], [-1.8, -0.35, 0.1]], dtype=torch.float64)  # the row binds on the way

    def final(x0, center=None):
        if center is not None:
            filt.update({"moving-circle.center": center})
        return simulate(real, filt, x0, 0.2, 15, differentiable=True).x[:, -1].sum()

    with torch.no_grad():
        plain = simulate(real, filt, x0, 0.2, 15)
    assert not plain.x.requires_grad  # a plain rollout is data
    traj = simulate(real, filt, x0.clone().requires_grad_(True), 0.2, 15, differentiable=True)
    torch.testing.assert_close(traj.x.detach(), plain.x, rtol=0, atol=1e-12)  # the same rollout, kept graph
    assert (traj.infeasible == 0).all() and (traj.u.detach() - traj.u.detach().clamp(-0.99, 0.99)).abs().max() == 0
    xg = x0.clone().requires_grad_(True)
    grad, = torch.autograd.grad(final(xg), xg)
    fd = central(lambda v: final(v).detach(), x0)
    torch.testing.assert_close(grad, fd, rtol=1e-5, atol=1e-8 * float(fd.abs().max()))
    center = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    grad, = torch.autograd.grad(final(x0, center), center)
    fd = central(lambda v: final(x0, v).detach(), torch.zeros(2, dtype=torch.float64))
    assert fd.abs().max() > 1e-3  # the obstacle steered the rollout
    torch.testing.assert_close(grad, fd, rtol=1e-5, atol=1e-8 * float(fd.abs().max()))


def test_duplicate_rows_give_the_one_row_gradient_never_nan():
    system = make_system("double-integrator")
    ctrl = make_controller("pd", system=system, goal=(2.5, 2.5), kp=0.5, kd=1.0)
    disc = lambda: HOCBF.exponential(make_barrier("circle", center=(0.0, 0.0), radius=0.5), system,  # noqa: E731
                                     (1.0, 3.0))
    twice = SafetyFilter(system, [disc(), disc()], ctrl, solver=make_solver("active-set"))  # linearly dependent
    once = SafetyFilter(system, [disc()], ctrl, solver=make_solver("active-set"))
    x, t = point_states(400, -1.5, 1.2)
    with torch.no_grad():
        res = twice.filter(x, t)
    binds = (((res.a @ res.u[..., None])[..., 0] - res.b).abs() < 1e-9).all(1) & (res.status == 0)
    x, t = x[binds][:8], t[:8]
    assert len(x) == 8
    grads = []
    for filt in (twice, once):
        xg = x.clone().requires_grad_(True)
        grads.append(torch.autograd.grad(filt.filter(xg, t).u.sum(), xg)[0])
    assert torch.isfinite(grads[0]).all()
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-9, atol=1e-12)
