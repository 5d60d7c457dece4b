"""Gradients through the generated filter (issue 25): the generated VJP of the rows and the QP's adjoint.

A default filter asked for a gradient runs its generated kernel forward and `hocbf.fastpath.backward`
backward. Its gradients must equal central finite differences on random feasible states with every
active-set size from 0 to m, equal the autodiff filter's on any state (relaxed ones included), and the C
adjoint must equal its torch form on random QPs, degenerate ones included.
"""
from __future__ import annotations

import pytest
import torch

from hocbf import HOCBF, SafetyFilter, make_barrier, make_controller, make_system
from hocbf.fastpath.backward import TIGHT, c_qp_adjoint, qp_adjoint
from hocbf.learning import MLPResidual

EPS = 1e-6


def discs_filter(centers, fast: bool | str = "auto") -> SafetyFilter:
    """The planar point (two inputs, box ±1) among discs of radius 0.4: one row per disc, the dense QP."""
    system = make_system("double-integrator")
    cbfs = [HOCBF.exponential(make_barrier("circle", center=c, radius=0.4), system, (1.0, 3.0)) for c in centers]
    ctrl = make_controller("pd", system=system, goal=(2.5, 2.5), kp=0.8, kd=1.0)
    return SafetyFilter(system, cbfs, ctrl, fast=fast)


def random_states(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.cat([-1.6 + 4.0 * torch.rand(n, 2, generator=g, dtype=torch.float64),
                   -0.5 + 1.5 * torch.rand(n, 2, generator=g, dtype=torch.float64)], 1)
    return x, torch.zeros(n, dtype=torch.float64)


def active_sizes(res, box: float = 1.0) -> torch.Tensor:
    """How many rows and box faces are tight at each state's ``u`` (relative to their scale)."""
    au = (res.a @ res.u[..., None])[..., 0]
    rows = (au - res.b).abs() <= 1e3 * TIGHT * ((res.a.abs() @ res.u.abs()[..., None])[..., 0] + res.b.abs())
    faces = (res.u.abs() - box).abs() <= 1e-12
    return rows.sum(1) + faces.sum(1)


def jacobian_and_fd(filt: SafetyFilter, x: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``∂u/∂x: (B, m, n)`` by the filter's backward and by central differences, and the states whose QP keeps
    its active set (and status) within ±EPS of every coordinate (the derivative exists there)."""
    B, n = x.shape
    xg = x.clone().requires_grad_(True)
    u = filt.filter(xg, t).u
    m = u.shape[1]
    jac = torch.stack([torch.autograd.grad(u[:, j].sum(), xg, retain_graph=True)[0] for j in range(m)], 1)
    fd = torch.zeros(B, m, n, dtype=torch.float64)
    with torch.no_grad():
        base = filt.filter(x, t)
        size, status = active_sizes(base), base.status
        same = torch.ones(B, dtype=torch.bool)
        for i in range(n):
            e = torch.zeros_like(x)
            e[:, i] = EPS
            hi, lo = filt.filter(x + e, t), filt.filter(x - e, t)
            fd[:, :, i] = (hi.u - lo.u) / (2 * EPS)
            for r in (hi, lo):
                same &= (active_sizes(r) == size) & (r.status == status)
    return jac, fd, same


def test_fast_gradients_equal_finite_differences_for_every_active_set_size():
    filt = discs_filter([(0.0, 0.0), (0.8, 0.1), (-0.3, 0.9)])
    assert "generated VJP (C)" in filt.describe()
    x, t = random_states(3000, seed=0)
    with torch.no_grad():
        res = filt.filter(x, t)
    size = active_sizes(res)
    feasible = res.status == 0
    picked = torch.cat([torch.nonzero(feasible & (size == s)).flatten()[:40] for s in range(3)])
    for s in range(3):  # m = 2: every active-set size 0, 1, 2 is drawn
        assert int((size[picked] == s).sum()) >= 10, s
    x, t = x[picked], t[picked]
    jac, fd, same = jacobian_and_fd(filt, x, t)
    assert int(same.sum()) >= 60
    scale = fd[same].abs().amax((1, 2), keepdim=True).clamp_min(1e-3)
    err = ((jac[same] - fd[same]).abs() / scale).amax()
    assert err < 1e-6, float(err)
    assert float(fd.abs().max()) > 0.1  # the rows move u


def test_fast_gradients_equal_the_autodiff_filter_s_on_every_state_relaxed_ones_included():
    centers = [(0.0, 0.0), (0.8, 0.1), (-0.3, 0.9)]
    fast, slow = discs_filter(centers), discs_filter(centers, fast=False)
    x, t = random_states(2000, seed=1)
    with torch.no_grad():
        status = fast.filter(x, t).status
    assert int((status != 0).sum()) >= 20  # relaxed states are part of the batch
    w = torch.randn(len(x), 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    grads = []
    for filt in (fast, slow):
        xg = x.clone().requires_grad_(True)
        res = filt.filter(xg, t)
        (res.u * w).sum().backward()
        grads.append(xg.grad)
    assert torch.isfinite(grads[0]).all()
    # relative to the gradients' scale. On relaxed states the autodiff filter differentiates its ε-regularized
    # stage 1 (ρ = 1e8), off by about 1/ρ times the violation's gradient; at a box vertex the fast path's
    # gradient is the exact 0 and autodiff's that artefact (up to 1e-5 of the scale here)
    err = (grads[0] - grads[1]).abs().amax(1) / grads[1].abs().max()
    assert float(err[status == 0].max()) < 1e-8
    assert float(err[status != 0].max()) < 1e-5


def test_the_rows_keep_their_graph_on_the_fast_path():
    filt = discs_filter([(0.0, 0.0), (0.8, 0.1)])
    x, t = random_states(64, seed=3)
    xg = x.clone().requires_grad_(True)
    res = filt.filter(xg, t)
    for name in ("u", "a", "b", "h"):
        assert getattr(res, name).requires_grad, name
    gh, = torch.autograd.grad(res.h.sum(), xg)  # h = |p − c|² − r²: ∂h/∂p = 2(p − c)
    want = sum(2 * (x[:, :2] - torch.tensor(c, dtype=torch.float64)) for c in ((0.0, 0.0), (0.8, 0.1)))
    torch.testing.assert_close(gh[:, :2], want, rtol=1e-12, atol=1e-12)
    assert float(gh[:, 2:].abs().max()) == 0.0


def test_the_c_adjoint_equals_its_torch_form_on_random_qps_degenerate_ones_included():
    g = torch.Generator().manual_seed(4)
    B, q, m = 500, 5, 3
    A = torch.randn(B, q, m, generator=g, dtype=torch.float64)
    A[:50, 1] = A[:50, 0]  # duplicate rows
    k = 2 * torch.randn(B, m, generator=g, dtype=torch.float64)
    lb, ub = -torch.ones(m, dtype=torch.float64), torch.ones(m, dtype=torch.float64)
    # u: the exact solution, from the active-set backend
    from hocbf import QPProblem, make_solver
    k[100:200] = k[100:200].clamp(-0.9, 0.9)
    b = torch.randn(B, q, generator=g, dtype=torch.float64) - 0.5
    b[100:200] = -10.0
    b[100:200, 0] = (A[100:200, 0] * k[100:200]).sum(1)  # k on row 0's boundary: tight with multiplier 0
    sol = make_solver("active-set")(QPProblem(k, A, b, lb.expand(B, m), ub.expand(B, m)))
    ok = sol.status == 0
    u, k, A, b = sol.u[ok], k[ok], A[ok], b[ok]
    v = torch.randn(len(u), m, generator=g, dtype=torch.float64)
    want = qp_adjoint(u, k, A, b, lb.expand(len(u), m), ub.expand(len(u), m), v)
    got = c_qp_adjoint(u, k, A, b, lb, ub, v)
    for w_, g_ in zip(want, got):
        assert torch.isfinite(g_).all()
        torch.testing.assert_close(g_, w_, rtol=1e-9, atol=1e-10)
    weak = torch.arange(B)[ok] >= 100
    weak &= torch.arange(B)[ok] < 200
    assert int(weak.sum()) == 100
    # a weakly active row is left out (the one-sided gradient in which it stays inactive): u = k moves with k
    torch.testing.assert_close(got[0][weak], v[weak], rtol=0, atol=1e-12)
    assert float(got[2][weak].abs().max()) == 0.0


def test_qp_adjoint_equals_finite_differences_of_the_exact_solve():
    from hocbf import QPProblem, make_solver

    solve = make_solver("active-set")
    g = torch.Generator().manual_seed(5)
    B, q, m = 200, 4, 3
    A = torch.randn(B, q, m, generator=g, dtype=torch.float64)
    k = torch.randn(B, m, generator=g, dtype=torch.float64)
    b = torch.randn(B, q, generator=g, dtype=torch.float64)
    lb, ub = -1.5 * torch.ones(B, m, dtype=torch.float64), 1.5 * torch.ones(B, m, dtype=torch.float64)
    sol = solve(QPProblem(k, A, b, lb, ub))
    ok = sol.status == 0  # the adjoint is the optimal states' (relaxed ones: the backend's relaxed solve)
    assert int(ok.sum()) >= 0.6 * B
    A, k, b, lb, ub, u = A[ok], k[ok], b[ok], lb[ok], ub[ok], sol.u[ok]
    B = len(u)
    v = torch.randn(B, m, generator=g, dtype=torch.float64)
    gk, gA, gb = qp_adjoint(u, k, A, b, lb, ub, v)
    loss = lambda k_, A_, b_: (solve(QPProblem(k_, A_, b_, lb, ub)).u * v).sum(1)  # noqa: E731 - per state
    checked = 0
    for which, grad in ((0, gk), (2, gb)):
        args = [k, A, b]
        for i in range(args[which].shape[1]):
            e = torch.zeros_like(args[which])
            e[:, i] = EPS
            hi = loss(*[a + e if j == which else a for j, a in enumerate(args)])
            lo = loss(*[a - e if j == which else a for j, a in enumerate(args)])
            fd = (hi - lo) / (2 * EPS)
            smooth = (fd - grad[:, i]).abs() < 1e-3  # a state whose active set changes within ±EPS is a kink
            assert int(smooth.sum()) >= 0.9 * B
            torch.testing.assert_close(grad[smooth, i], fd[smooth], rtol=1e-6, atol=1e-7)
            checked += int(smooth.sum())
    assert checked > 0
    assert float(gA.abs().max()) > 0


def test_a_learned_residual_s_filter_differentiates_through_the_residual_on_the_fast_path():
    torch.manual_seed(0)
    system = make_system("unicycle")
    bar = make_barrier("moving-circle", center=(0.0, 0.0), velocity=(0.0, 0.0), radius=1.0)
    ctrl = make_controller("go-to-goal", system=system, goal=(2.5, 0.3), k=0.5)
    residual = MLPResidual(2, 1, in_dim=3, hidden=(8,), dtype="float64").requires_grad_(False)  # frozen
    cbfs = [HOCBF.exponential(bar, system, (1.0, 6.0))]
    fast = SafetyFilter(system, cbfs, ctrl).with_residuals([residual])
    slow = SafetyFilter(system, cbfs, ctrl, fast=False).with_residuals([residual])
    assert "generated VJP" in fast.describe()
    g = torch.Generator().manual_seed(6)
    x = torch.cat([-3.5 + 2 * torch.rand(300, 1, generator=g, dtype=torch.float64),
                   -1 + 2 * torch.rand(300, 1, generator=g, dtype=torch.float64),
                   -0.8 + 1.6 * torch.rand(300, 1, generator=g, dtype=torch.float64)], 1)
    t = torch.zeros(300, dtype=torch.float64)
    grads = []
    for filt in (fast, slow):
        xg = x.clone().requires_grad_(True)
        grads.append(torch.autograd.grad(filt.filter(xg, t).u.sum(), xg)[0])
    assert float(grads[1].abs().max()) > 0.1
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradcheck_and_float32_through_the_default_filter(dtype):
    filt = discs_filter([(0.0, 0.0), (0.8, 0.1)])
    x, t = random_states(400, seed=7)
    with torch.no_grad():
        res = filt.filter(x, t)
    size = active_sizes(res)
    pick = torch.cat([torch.nonzero((res.status == 0) & (size == s)).flatten()[:2] for s in range(3)])
    x, t = x[pick], t[pick]
    if dtype is torch.float64:
        assert torch.autograd.gradcheck(lambda v: filt.filter(v, t).u, (x.clone().requires_grad_(True),))
    else:  # float32 runs the autodiff filter (solved in float64): the gradient is there, to float32's digits
        xg = x.to(dtype).requires_grad_(True)
        g32, = torch.autograd.grad(filt.filter(xg, t.to(dtype)).u.sum(), xg)
        xg = x.clone().requires_grad_(True)
        g64, = torch.autograd.grad(filt.filter(xg, t).u.sum(), xg)
        torch.testing.assert_close(g32.double(), g64, rtol=1e-3, atol=1e-4)


def test_a_fused_qp_differentiates_whatever_the_backend_daqp_picked_by_auto():
    pytest.importorskip("daqp")
    centers = [(-1.2 + 0.6 * i, -1.0 + 0.7 * j) for i in range(5) for j in range(3)][:13]
    filt = discs_filter(centers)  # 13 rows, 2 inputs and the box: too many active sets, auto picks daqp
    assert filt.solver.name == "daqp"
    assert "fused in generated code" in filt.describe() and "generated VJP (C)" in filt.describe()
    system = filt.system
    slow = SafetyFilter(system, filt.cbfs, filt.controller, solver="active-set", fast=False)
    x, t = random_states(300, seed=8)
    with torch.no_grad():
        status = filt.filter(x, t).status
    assert int((status != 0).sum()) >= 5 and int((status == 0).sum()) >= 100
    grads = []
    for f in (filt, slow):
        xg = x.clone().requires_grad_(True)
        grads.append(torch.autograd.grad(f.filter(xg, t).u.sum(), xg)[0])
    scale = grads[1].abs().amax().clamp_min(1e-12)
    assert float((grads[0] - grads[1]).abs().max() / scale) < 1e-8


def test_relaxed_states_with_one_input_on_a_face_move_with_the_state_and_vertices_do_not():
    filt = discs_filter([(0.0, 0.0), (0.8, 0.1), (-0.3, 0.9)])
    x, t = random_states(4000, seed=9)
    with torch.no_grad():
        res = filt.filter(x, t)
    on_face = (res.u.abs() - 1.0).abs() <= 1e-12
    relaxed = res.status != 0
    one = relaxed & (on_face.sum(1) == 1) & (res.u.abs() < 0.99).any(1)
    vertex = relaxed & on_face.all(1)
    assert int(one.sum()) >= 10 and int(vertex.sum()) >= 10
    for pick, moves in ((one, True), (vertex, False)):
        xs, ts = x[pick][:20], t[pick][:20]
        jac, fd, same = jacobian_and_fd(filt, xs, ts)
        assert int(same.sum()) >= 10
        torch.testing.assert_close(jac[same], fd[same], rtol=1e-6, atol=1e-6 * float(fd.abs().max().clamp_min(1.0)))
        assert (float(fd[same].abs().max()) > 1e-2) is moves  # a face's free input moves; a vertex stays
