"""The fast path against the autodiff filter it is generated from (equal to 1e-10)."""
from __future__ import annotations

import math
import warnings

import pytest
import torch
from conftest import paper_starts

import hocbf
from hocbf import HOCBF, BoxGoal, Cubic, FunctionClassK, Power, Remainder, ResidualModel, SafetyFilter, simulate
from hocbf.errors import ConfigError, InfeasibleError, NonFiniteError
from hocbf.fastpath import FastPathWarning, compile_filter, compiler
from hocbf.fastpath.codegen import py_kernel
from hocbf.fastpath.trace import trace

BACKENDS = ["c", "python"] if compiler() is not None else ["python"]
FIELDS = ("u", "u_nominal", "a", "b", "h", "status")
GOAL = BoxGoal((2.5, 2.5), 0.25)


@pytest.fixture(autouse=True)
def kernel_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "kernels"))


def heading_filter(system, barrier, K=(1, 6), solver="closed-form", fast=False, **kw):
    """The filter (autodiff unless ``fast``: the reference the fast path is compared with)."""
    cbf = HOCBF.exponential(barrier, system, K=list(K))
    ctrl = hocbf.make_controller("go-to-goal", system=system, goal=(2.5, 2.5))
    return SafetyFilter(system, [cbf], ctrl, solver=solver, fast=fast, **kw)


def states(n, B, seed=0, scale=2.0):
    g = torch.Generator().manual_seed(seed)
    return scale * torch.randn(B, n, generator=g, dtype=torch.float64), 5 * torch.rand(B, generator=g, dtype=torch.float64)


def assert_same(got, want, tol=1e-10, fields=FIELDS):
    for name in fields:
        g, w = getattr(got, name), getattr(want, name)
        assert g.shape == w.shape, name
        torch.testing.assert_close(g.double(), w.double(), atol=tol, rtol=tol, msg=name)


def check(filt, B=40, seed=0, backend="c", tol=1e-10, fields=FIELDS):
    fast = compile_filter(filt, backend=backend)
    assert fast.active
    n = filt.system.state_dim
    for b in (1, B):
        x, t = states(n, b, seed)
        assert_same(fast.filter(x, t), filt.filter(x, t), tol, fields)
        torch.testing.assert_close(fast(x, t), filt(x, t), atol=tol, rtol=tol)
    return fast


@pytest.mark.parametrize("backend", BACKENDS)
def test_unicycle_circle(unicycle, circle, backend):
    filt = heading_filter(unicycle, circle)
    fast = check(filt, backend=backend)
    x, t = states(3, 30, 1)
    for got, want in zip(fast.constraints(x, t), filt.constraints(x, t)):
        torch.testing.assert_close(got, want, atol=1e-10, rtol=1e-10)
    assert fast.setup_seconds < 30


@pytest.mark.parametrize("backend", BACKENDS)
def test_moving_circle_time_varying(unicycle, backend):
    bar = hocbf.make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.02), radius=0.5)
    check(heading_filter(unicycle, bar), backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("bounds", ["default", None])
def test_double_integrator_mimo(backend, bounds):
    sys = hocbf.make_system("double-integrator", mass=2.0, drag=0.3, control_bounds=bounds)
    bar = hocbf.make_barrier("circle", center=(0.5, -0.5), radius=1.0)
    check(heading_filter(sys, bar, K=(2, 3)), backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("alphas", [[Cubic(), "linear"], [Power(2.0), FunctionClassK(lambda s: s + torch.tanh(s), "s+tanh")]])
def test_nonlinear_class_k_chain(unicycle, circle, backend, alphas):
    cbf = HOCBF(circle, unicycle, alphas=alphas, c=[0.8, 1.7])
    ctrl = hocbf.make_controller("go-to-goal", system=unicycle)
    check(SafetyFilter(unicycle, [cbf], ctrl, fast=False), backend=backend)


def experiment2(unicycle, solver):
    bars = [hocbf.make_barrier("circle", center=(-2.0, 1.0), radius=0.5),
            hocbf.make_barrier("circle", center=(1.0, 1.0), radius=1.0),
            hocbf.make_barrier("ellipse", center=(-1.0, -1.0), axes=(1.0, 0.5))]
    cbfs = [HOCBF.exponential(b, unicycle, K=[1, 6]) for b in bars]
    return SafetyFilter(unicycle, cbfs, hocbf.make_controller("go-to-goal", system=unicycle), solver=solver, fast=False)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("solver,tol", [("daqp", 1e-7), ("piqp", 1e-7)])
def test_several_barriers_and_box(unicycle, backend, solver, tol):
    filt = experiment2(unicycle, solver)
    fast = check(filt, B=60, backend=backend, tol=tol)
    assert fast._compiled.spec.qp == "scalar"


def test_several_barriers_against_active_set(unicycle):
    from hocbf_plugins import active_set
    filt = experiment2(unicycle, active_set.ActiveSetQP())
    check(filt, B=200, backend=BACKENDS[0], tol=1e-10)


def test_several_barriers_infeasible_slack(unicycle):
    tight = unicycle.with_params()
    tight.control_bounds = ((-0.01,), (0.01,))
    filt = experiment2(tight, "daqp")
    fast = compile_filter(filt)
    x, t = states(3, 200, 3, scale=1.5)
    got, want = fast.filter(x, t), filt.filter(x, t)
    assert int(want.status.sum()) > 0
    assert_same(got, want, tol=1e-6, fields=("u", "status"))
    torch.testing.assert_close(got.slack, want.slack, atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(compiler() is None, reason="no C compiler")
def test_mimo_several_barriers_fuse_the_dense_qp_in_c_only():
    sys = hocbf.make_system("double-integrator")
    cbfs = [HOCBF.exponential(hocbf.make_barrier("circle", center=c, radius=0.5), sys, K=[2, 3])
            for c in ((0.5, -0.5), (-1.0, 1.0))]
    filt = SafetyFilter(sys, cbfs, hocbf.make_controller("go-to-goal", system=sys), solver="daqp", fast=False)
    fast = check(filt, backend="c", tol=1e-10)
    assert fast._compiled.spec.qp == "dense"
    assert compile_filter(filt, qp="solver")._compiled.spec.qp is None
    assert compile_filter(filt, backend="python")._kernels[False].spec.qp is None
    with pytest.raises(ConfigError, match="fused in C only"):
        compile_filter(filt, qp="fused", backend="python")


def test_closed_form_with_several_barriers_is_refused_when_built(unicycle):
    with pytest.raises(ConfigError, match="at most 1"):
        experiment2(unicycle, "closed-form")


class AffineResidual(ResidualModel):
    """A fixed, state-dependent remainder (with a margin) to exercise every correction."""

    def forward(self, x, t):
        r, m = self.relative_degree, self.control_dim
        delta = torch.stack([0.1 * (j + 1) * torch.sin(x[:, 0] + t) for j in range(r)], 1)
        sigma = 0.05 * torch.cos(x[:, :1]).expand(-1, m)
        return Remainder(delta, sigma, margin=0.01 * x[:, 1] ** 2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_residual_corrections(unicycle, circle, backend):
    filt = heading_filter(unicycle, circle)
    filt = filt.with_residuals([AffineResidual(2, 1)])
    check(filt, backend=backend)
    filt_zero = heading_filter(unicycle, circle).with_residuals([hocbf.ZeroResidual(2, 1)])
    check(filt_zero, backend=backend)


def test_with_params_retraces(unicycle, circle):
    filt = heading_filter(unicycle, circle)
    fast = compile_filter(filt)
    x, t = states(3, 20, 5)
    before = fast.filter(x, t).b.clone()
    filt.system = unicycle.with_params(u=0.7)  # a new system: the stamp changes, the trace is redone
    filt.cbfs = [HOCBF.exponential(circle, filt.system, K=[1, 6])]
    after = fast.filter(x, t)
    assert float((after.b - before).abs().max()) > 1e-3
    assert_same(after, filt.filter(x, t))
    other = compile_filter(heading_filter(unicycle.with_params(r=0.07), circle))
    assert_same(other.filter(x, t), other.source.filter(x, t))


def test_safety_filter_fast_option(unicycle, circle):
    slow = heading_filter(unicycle, circle)
    fast = heading_filter(unicycle, circle, fast=True)
    x, t = states(3, 25, 2)
    assert_same(fast.filter(x, t), slow.filter(x, t))
    torch.testing.assert_close(fast(x, t), slow(x, t), atol=1e-10, rtol=0)
    assert fast.with_residuals([None]).fast
    assert "fast=True" in repr(fast)


def test_float32_and_grad_fall_back(unicycle, circle):
    filt = heading_filter(unicycle, circle)
    fast = compile_filter(filt)
    x, t = states(3, 10)
    assert_same(fast.filter(x.float(), t.float()), filt.filter(x.float(), t.float()), tol=1e-6)


def test_untraceable_barrier_falls_back_with_a_warning(unicycle):
    class Special(hocbf.Barrier):
        def h(self, x, t):  # lgamma has no scalar rule (nor a decomposition)
            return x[:, 0] ** 2 + x[:, 1] ** 2 - 1 + 0.01 * torch.lgamma(2 + x[:, 0] ** 2)

    filt = heading_filter(unicycle, Special())
    with pytest.warns(FastPathWarning, match="autodiff filter runs instead"):
        fast = compile_filter(filt)
    assert not fast.active
    x, t = states(3, 8)
    assert_same(fast.filter(x, t), filt.filter(x, t), tol=0)


def test_raise_policy_and_infeasible_status(unicycle):
    tight = unicycle.with_params()
    tight.control_bounds = ((-0.01,), (0.01,))
    circle = hocbf.make_barrier("circle", center=(0, 0), radius=1.5)
    x, t = states(3, 100, 4, scale=1.5)
    slack = heading_filter(tight, circle)
    got, want = compile_filter(slack).filter(x, t), slack.filter(x, t)
    assert int(want.status.sum()) > 0
    assert_same(got, want, fields=FIELDS)
    torch.testing.assert_close(got.slack, want.slack, atol=1e-10, rtol=1e-10)
    strict = heading_filter(tight, circle, policy="raise")
    with pytest.raises(InfeasibleError, match="infeasible"):
        compile_filter(strict).filter(x, t)


def test_non_finite_constraint_is_named_as_by_autodiff(unicycle):
    class Sqrt(hocbf.Barrier):
        def h(self, x, t):
            return torch.sqrt(x[:, 0]) + x[:, 1] ** 2 - 1  # NaN for x < 0

    filt = SafetyFilter(unicycle, [HOCBF(Sqrt(), unicycle, relative_degree=2, samples=(torch.ones(4, 3, dtype=torch.float64), torch.zeros(4, dtype=torch.float64)))],
                        hocbf.make_controller("go-to-goal", system=unicycle), fast=False)
    fast = compile_filter(filt, validate=False)
    x = torch.tensor([[1.0, 0.5, 0.1], [-1.0, 0.5, 0.1]], dtype=torch.float64)
    t = torch.zeros(2, dtype=torch.float64)
    with pytest.raises(NonFiniteError, match="NaN"):
        fast.filter(x, t)


class NoisyHeading(hocbf.Controller):
    """The heading controller plus seeded noise: random, so it cannot be traced."""

    def __init__(self, system, seed):
        self.base = hocbf.make_controller("go-to-goal", system=system)
        self.gen = torch.Generator().manual_seed(seed)

    def __call__(self, x, t):
        return self.base(x, t) + 0.3 * torch.randn(x.shape[0], 1, generator=self.gen, dtype=x.dtype)


def test_untraceable_controller_runs_in_torch(unicycle, circle):
    cbf = HOCBF.exponential(circle, unicycle, K=[1, 6])
    filt = SafetyFilter(unicycle, [cbf], NoisyHeading(unicycle, 3), fast=False)
    fast = compile_filter(SafetyFilter(unicycle, [cbf], NoisyHeading(unicycle, 3)))
    assert fast.active and fast._compiled.torch_controller  # validated without drawing from the generator
    x, t = states(3, 30, 6)
    assert_same(fast.filter(x, t), filt.filter(x, t))
    x0 = paper_starts(8)
    filt.controller.gen.manual_seed(5), fast.controller.gen.manual_seed(5)
    assert_same_trajectory(simulate(unicycle, fast, x0, dt=0.2, steps=100), simulate(unicycle, filt, x0, dt=0.2, steps=100))


# rollouts ------------------------------------------------------------------------------------

def assert_same_trajectory(got, want, tol=1e-9):
    assert got.x.shape == want.x.shape
    for name in ("x", "u", "h", "min_h", "t"):
        torch.testing.assert_close(getattr(got, name), getattr(want, name), atol=tol, rtol=tol, msg=name)
    for name in ("safe", "reached_goal", "steps", "infeasible"):
        assert torch.equal(getattr(got, name), getattr(want, name)), name


@pytest.mark.parametrize("stop_on_goal", [True, False])
def test_rollout_equals_autodiff(unicycle, circle, stop_on_goal):
    filt = heading_filter(unicycle, circle)
    fast = heading_filter(unicycle, circle, fast=True)
    real = unicycle.with_params(u=0.7)
    x0 = paper_starts(20)
    kw = dict(dt=0.2, steps=300, goal=GOAL, stop_on_goal=stop_on_goal)
    want = simulate(real, filt, x0, **kw)
    got = simulate(real, fast, x0, **kw)
    assert_same_trajectory(got, want)
    assert fast.fused_step(real, 0.2) is not None
    other = unicycle.with_params(u=0.5)  # another real system: another trace
    assert_same_trajectory(simulate(other, fast, x0, **kw), simulate(other, filt, x0, **kw))


def test_rollout_moving_obstacle_residual_and_custom_goal(unicycle):
    bar = hocbf.make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.0), radius=0.5)
    res = [AffineResidual(2, 1)]
    filt = heading_filter(unicycle, bar).with_residuals(res)
    fast = heading_filter(unicycle, bar, fast=True).with_residuals(res)
    x0 = paper_starts(10)
    kw = dict(dt=0.2, steps=200, goal=lambda x: (x[:, :2] - 2.5).norm(dim=1) < 0.3, stop_on_goal=True)
    assert_same_trajectory(simulate(unicycle, fast, x0, **kw), simulate(unicycle, filt, x0, **kw))


def test_rollout_infeasible_counts_and_raise(unicycle):
    tight = unicycle.with_params()
    tight.control_bounds = ((-0.01,), (0.01,))
    circle = hocbf.make_barrier("circle", center=(0, 0), radius=1.5)
    x0 = paper_starts(10)
    want = simulate(tight, heading_filter(tight, circle), x0, dt=0.2, steps=200)
    got = simulate(tight, heading_filter(tight, circle, fast=True), x0, dt=0.2, steps=200)
    assert int(want.infeasible.sum()) > 0
    assert_same_trajectory(got, want)
    with pytest.raises(InfeasibleError, match="infeasible"):
        simulate(tight, heading_filter(tight, circle, policy="raise", fast=True), x0, dt=0.2, steps=200)


def test_rollout_nan_dynamics_named(unicycle, circle):
    class Broken(type(unicycle)):
        def f(self, x, t):
            return super().f(x, t) / (x[:, :1] > -2.05).to(x.dtype)  # inf once x <= -2.05

    x0 = torch.tensor([[-2.0, 2.0, 0.0], [-2.0, -2.0, math.pi]], dtype=torch.float64)
    for filt in (heading_filter(unicycle, circle), heading_filter(unicycle, circle, fast=True)):
        with pytest.raises(NonFiniteError, match="NaN/inf at step 2, state 1"):
            simulate(Broken(), filt, x0, dt=0.2, steps=50)


# the scalar tracer on its own ----------------------------------------------------------------

def many_ops(x, t):
    p = x[:, :2]
    q = torch.stack([torch.sin(x[:, 2]) * torch.exp(-t), torch.tanh(x[:, 0]) + torch.sigmoid(x[:, 1])], 1)
    M = torch.tensor([[1.0, 2.0], [-0.5, 3.0]], dtype=x.dtype)
    r = torch.einsum("bi,ij,bj->b", p, M, q) + (p @ M).pow(2).sum(1).sqrt()
    s = torch.where(x[:, 0] > 0, torch.atan2(x[:, 1], x[:, 0]), torch.remainder(x[:, 2], 1.3))
    c = torch.cat([p.clamp(-0.5, 0.7), torch.abs(q[:, :1]), x[:, [2, 0]]], 1).amax(1)
    return (torch.stack([r, s, c, torch.log1p(x[:, 0] ** 2) * torch.cos(x[:, 1] * t)], 1),)


def test_tracer_matches_torch_on_many_ops():
    traced = trace(many_ops, {"x": 3, "t": 0}, ["y"])
    from hocbf.fastpath.program import PY_NAMESPACE, emit_body

    lines, exprs = emit_body(traced.program, traced.outputs["y"], "py", lambda name, j: f"{name}{j}")
    ns = dict(PY_NAMESPACE)
    exec("def k(x0, x1, x2, t0):\n    " + "\n    ".join(lines) + f"\n    return ({', '.join(exprs)},)", ns)
    x, t = states(3, 50, 9)
    want = many_ops(x, t)[0]
    got = torch.tensor([ns["k"](*x[i].tolist(), float(t[i])) for i in range(50)], dtype=torch.float64)
    torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-12)


def test_a_repeated_divisor_is_inverted_once():
    """``x/r``, ``ẋ/r`` and ``(x·ẋ)/r`` share one ``1/r`` (the chain rule of a norm); a lone divisor stays a
    division; the values are those of torch to an ulp or two, with IEEE infinities where ``r = 0``."""
    def normed(x, t):
        r = x.norm(dim=1)
        return (torch.stack([x[:, 0] / r, x[:, 1] / r, (x[:, 0] * x[:, 1]) / r, x[:, 2] / (1.0 + x[:, 0] ** 2)], 1),)

    traced = trace(normed, {"x": 3, "t": 0}, ["y"])
    from hocbf.fastpath.program import PY_NAMESPACE, emit_body

    lines, exprs = emit_body(traced.program, traced.outputs["y"], "c", lambda name, j: f"{name}[{j}]")
    source = "\n".join(lines)
    assert source.count("(1.0 / ") == 1 and source.count(" / ") == 2  # the inverse, and the lone division
    lines, exprs = emit_body(traced.program, traced.outputs["y"], "py", lambda name, j: f"{name}{j}")
    ns = dict(PY_NAMESPACE)
    exec("def k(x0, x1, x2):\n    " + "\n    ".join(lines) + f"\n    return ({', '.join(exprs)},)", ns)
    x, _ = states(3, 200, 4)
    got = torch.tensor([ns["k"](*row) for row in x.tolist()], dtype=torch.float64)
    torch.testing.assert_close(got, normed(x, None)[0], atol=0, rtol=5e-16)  # two ulps
    import numpy as np  # the IEEE cases of a product by the inverse are the division's
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.array([0.0, -0.0, np.inf, 2.0])
        a = np.array([1.0, 1.0, 1.0, np.inf])
        np.testing.assert_array_equal(a * (1.0 / r), a / r)


def test_kernel_cache_on_disk(unicycle, circle, tmp_path, monkeypatch):
    from hocbf.fastpath import cbuild

    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(cbuild, "_loaded", {})
    if compiler() is None:
        pytest.skip("no C compiler")
    compile_filter(heading_filter(unicycle, circle))
    (lib,) = tmp_path.glob("k*.so")
    stamp = lib.stat().st_mtime_ns
    monkeypatch.setattr(cbuild, "_loaded", {})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        compile_filter(heading_filter(unicycle, circle))
    assert [p.stat().st_mtime_ns for p in tmp_path.glob("k*.so")] == [stamp]  # loaded, not rebuilt
    compile_filter(heading_filter(unicycle.with_params(u=0.7), circle))
    assert len(list(tmp_path.glob("k*.so"))) == 2  # other constants, another library


def test_python_kernel_source_is_readable(unicycle, circle):
    fast = compile_filter(heading_filter(unicycle, circle), backend="python")
    run = py_kernel(fast._compiled.spec, fast._compiled.step)
    # the circle's center and the goal are run-time parameters: the kernel reads them as p0..p3
    assert "_atan2" in run.source and "def kernel(x0, x1, x2, t0, p0, p1, p2, p3)" in run.source
