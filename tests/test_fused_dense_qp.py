"""The default filter on several rows and inputs: the exact dense QP fused in the generated C kernel.

The problems of ``benchmarks/problems.py``: a 3-D double integrator kept in a box by 6 scalar
barriers of relative degree 2 (3 inputs), the same with a moving sphere (7 rows), the joint limits
of a 3-joint single integrator (6 rows). Feasible states equal quadprog to 1e-8 relative; infeasible
ones are flagged as the torch backend flags them, with the same ``u`` and violations (least-violation).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hocbf import HOCBF, SafetyFilter, simulate
from hocbf.errors import InfeasibleError
from hocbf.fastpath import compiler, dense_qp
from hocbf.qp import OPTIMAL, RELAXED

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from problems import MULTI, PD3, DoubleIntegrator3D, Face, box3d_filter, box_states, quadprog_u  # noqa: E402

pytestmark = pytest.mark.skipif(compiler() is None, reason="no C compiler: the dense QP is fused in C only")
ROWS = {"box3d": 6, "box3d-obstacle": 7, "joints": 6}
#: how far to push the sample states outside the safe set so that some QPs are infeasible
OUTSIDE = {"box3d": 1.4, "box3d-obstacle": 1.4, "joints": 2.0}


def fused(filt: SafetyFilter, x: torch.Tensor, t: torch.Tensor):
    """The default filter's generated step on ``x, t`` (not autodiff), after checking the dense QP runs in it."""
    step = filt.compiled()
    assert step is not None and step.active
    assert step._compiled.spec.qp == "dense" and step._compiled.c is not None
    assert "QP: fused in generated code (the exact dense QP" in filt.describe()
    res = step.run(x, t)
    assert res is not None
    return res


@pytest.mark.parametrize("name", list(ROWS))
def test_default_filter_fuses_the_dense_qp_and_equals_quadprog(name):
    make, states = MULTI[name]
    filt = make()
    x, t = states(300, 1)
    res = fused(filt, x, t)
    assert res.a.shape[1] == ROWS[name] and filt.solver.name == "active-set"
    lb, ub = (np.asarray(v, dtype=np.float64) for v in filt.system.control_bounds)
    ref, ok = quadprog_u(res, lb, ub)
    u, status = res.u.numpy(), res.status.numpy()
    feasible = status == OPTIMAL
    assert feasible.sum() > 50
    # quadprog solves every state we call feasible, to 1e-8 relative
    assert ok[feasible].all()
    np.testing.assert_allclose(u[feasible], ref[feasible], rtol=0, atol=1e-8 * (1 + np.abs(ref[feasible]).max()))
    assert (res.slack.numpy()[feasible] == 0).all()
    # and where we relax, quadprog fails or its u misses a row (its tolerance is looser)
    miss = (res.a.numpy() @ ref[..., None])[..., 0] - res.b.numpy()
    assert ((~ok) | (miss.min(1) < -1e-9))[~feasible].all()


@pytest.mark.parametrize("name", list(ROWS))
@pytest.mark.parametrize("policy", ["least-violation", "slack"])
def test_statuses_and_violations_equal_the_backend(name, policy):
    make, states = MULTI[name]
    x, t = states(200, 2)
    x = x * OUTSIDE[name]  # many states outside the safe set: relaxed QPs
    got = fused(make(policy=policy), x, t)
    want = make(policy=policy, fast=False).filter(x, t)
    relaxed = want.status == RELAXED
    assert 0 < int(relaxed.sum()) < len(x)
    assert torch.equal(got.status, want.status)
    for field in ("u", "slack", "a", "b", "h"):
        torch.testing.assert_close(getattr(got, field), getattr(want, field), atol=1e-9, rtol=1e-9, msg=field)
    assert (got.slack[relaxed].amax(1) > 0).all() and (got.slack[~relaxed] == 0).all()


def test_raise_policy_raises_as_the_backend():
    x, t = box_states(100, 6, 3)
    filt = box3d_filter(policy="raise")
    auto = box3d_filter()
    bad = auto.filter(x, t).status != OPTIMAL
    assert bad.any() and not bad.all()
    with pytest.raises(InfeasibleError, match="infeasible"):
        fused(filt, x, t)
    with pytest.raises(InfeasibleError, match="infeasible"):
        box3d_filter(policy="raise", fast=False).filter(x, t)
    good = fused(filt, x[~bad], t[~bad])  # no infeasible state: no error, same u as the backend
    torch.testing.assert_close(good.u, auto.filter(x[~bad], t[~bad]).u, atol=1e-12, rtol=0)


def test_fused_rollout_runs_the_dense_qp_and_equals_autodiff():
    filt, ref = box3d_filter(obstacle=True), box3d_filter(obstacle=True, fast=False)
    x0 = box_states(64, 6, 4, spread=0.5)[0]
    fused(filt, x0, torch.zeros(64, dtype=torch.float64))
    assert filt.fused_step(filt.system, 0.05) is not None
    got, want = (simulate(f.system, f, x0, 0.05, 40, check_start=False) for f in (filt, ref))
    for field in ("x", "u", "h", "min_h"):
        torch.testing.assert_close(getattr(got, field), getattr(want, field), atol=1e-8, rtol=1e-8, msg=field)
    assert torch.equal(got.infeasible, want.infeasible)


def faces(halves) -> SafetyFilter:
    """The 3-D box of `box3d_filter` with one nested box of faces per half-width: ``6·len(halves)`` rows."""
    system = DoubleIntegrator3D()
    cbfs = [HOCBF.exponential(Face(i, s, h), system, K=[1.0, 2.0]) for h in halves for i in range(3) for s in (1, -1)]
    return SafetyFilter(system, cbfs, PD3())


def test_too_many_active_sets_for_active_set_still_fuse_the_exact_dense_qp():
    filt = faces((1.0, 1.3))  # 12 rows: 3³·2¹² active sets, so solver='auto' picks daqp for autodiff
    assert filt.solver.name == "daqp"
    x, t = box_states(200, 6, 5)
    res = fused(filt, x, t)
    assert "daqp" in filt.describe()
    lb, ub = -np.ones(3), np.ones(3)
    ref, ok = quadprog_u(res, lb, ub)
    feasible = res.status.numpy() == OPTIMAL
    assert feasible.sum() > 50 and ok[feasible].all()
    np.testing.assert_allclose(res.u.numpy()[feasible], ref[feasible], rtol=0, atol=1e-8 * 3)


def test_too_big_for_the_dense_qp_falls_back_to_the_named_backend():
    halves = tuple(1.0 + 0.1 * i for i in range(dense_qp.MAXQ // 6 + 1))  # 6 rows per box: more than MAXQ
    filt = faces(halves)
    x, t = box_states(40, 6, 6)
    step = filt.compiled()
    assert step.active and step._compiled.spec.qp is None
    res = step.run(x, t)
    text = filt.describe()
    assert "rows: generated C" in text and f"exceed the fused dense QP's q <= {dense_qp.MAXQ}" in text and "'daqp'" in text
    want = faces(halves)
    want.fast = False
    torch.testing.assert_close(res.u, want.filter(x, t).u, atol=1e-12, rtol=0)
