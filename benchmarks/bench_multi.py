"""Several constraints: experiment 2 (target 3), and the default filter on issue 10's problems.

Target 3 (experiment 2: two circles, an ellipse, |ω| <= 1): <= 15 us per state, single and batched
with no Python loop over states, equal to the daqp/piqp answers; the baseline is the autodiff filter
with daqp (the backend a user picks here).

Issue 10 (groups ``10-<problem>-B<size>``): the DEFAULT filter ``SafetyFilter(system, cbfs, controller)``
on a 3-D double integrator in a box (6 rows, 3 inputs), the same with a moving sphere (7), the joint
limits of a single integrator (6, 3 inputs), adaptive cruise control in newtons (1 row) and the
unicycle + circle, at one state and batched (B = 1e4); cbfpy side by side where it is installed.
Targets: unicycle one state <= 12 us and >= 1e7 state-steps/s batched; several rows <= 0.5x cbfpy's
one-state time (the issue's cbfpy figures: 39-95 us, so <= 19.5 us) and >= 10x its batched
throughput (cbfpy 5-12 us/state, so >= 2e6 state-steps/s).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from problems import (EXP2_NUMPY, MULTI, cbfpy_multi, cbfpy_reason, default_filter, experiment2_filter,
                      numpy_qpsolvers_step, relative_error_vs_quadprog, states)

from hocbf.fastpath import compile_filter

TARGET = {"max_us_per_state": 15}


@pytest.mark.parametrize("B", [1, 10_000])
def test_multi_autodiff_daqp(benchmark, B):
    filt = experiment2_filter("daqp")
    x, t = states(B, 2)
    benchmark.group = f"3-multi-B{B}"
    benchmark.extra_info = {"baseline": True, "states": B}
    if B == 1:
        benchmark(filt, x, t)
    else:
        benchmark.pedantic(filt, args=(x, t), rounds=3, iterations=1)


@pytest.mark.parametrize("B", [1, 10_000])
def test_multi_autodiff_active_set(benchmark, B):
    filt = experiment2_filter("active-set")
    x, t = states(B, 2)
    benchmark.group = f"3-multi-B{B}"
    benchmark.extra_info = {"states": B, "note": "autodiff + the batched torch active-set backend"}
    benchmark(filt, x, t)


@pytest.mark.parametrize("B", [1, 10_000])
def test_multi_fast(benchmark, B):
    fast = compile_filter(experiment2_filter("daqp"))
    x, t = states(B, 2)
    errors = {s: float((fast(x[:2000], t[:2000]) - experiment2_filter(s)(x[:2000], t[:2000])).abs().max())
              for s in ("daqp", "piqp", "active-set")}
    benchmark.group = f"3-multi-B{B}"
    benchmark.extra_info = {"states": B, "target": TARGET, "fused_qp": fast._compiled.spec.qp,
                            **{f"max_error_vs_{s}": e for s, e in errors.items()}}
    benchmark(fast, x, t)


def test_multi_numpy_qpsolvers(benchmark):
    x = states(1, 2)[0][0].numpy()
    benchmark.group = "3-multi-B1"
    benchmark.extra_info = {"states": 1, "peer": "numpy + qpsolvers (daqp), hand-derived rows"}
    benchmark(numpy_qpsolvers_step, x, EXP2_NUMPY)
    np.testing.assert_allclose(numpy_qpsolvers_step(x, EXP2_NUMPY),
                               experiment2_filter("daqp")(*states(1, 2)).numpy()[0], atol=1e-6)


# issue 10: the default filter ------------------------------------------------------------------

DEFAULTS = {**MULTI, "unicycle": (lambda **kw: default_filter(), lambda B, s=0: states(B, s))}
#: the issue's targets per problem: one state, and batched
TARGETS = {name: ({"max_us_per_state": 12}, {"min_rate": 1e7}) if name == "unicycle" else
           ({"max_us_per_state": 19.5}, {"min_rate": 2e6}) for name in DEFAULTS}


def _default(name: str, B: int):
    """The default filter of ``name`` set up (past its autodiff warm-up), and ``B`` states."""
    make, sample = DEFAULTS[name]
    filt = make()
    x, t = sample(B, 11)
    for _ in range(3):
        filt(x[:1], t[:1])
    assert filt.compiled() is not None and filt.compiled().active, filt.describe()
    assert "QP: fused in generated code" in filt.describe(), filt.describe()
    return filt, x, t


@pytest.mark.parametrize("B", [1, 10_000])
@pytest.mark.parametrize("name", list(DEFAULTS))
def test_default(benchmark, name, B):
    """``SafetyFilter(system, cbfs, controller)(x, t)``: what a new user gets."""
    filt, x, t = _default(name, B)
    xs, ts = DEFAULTS[name][1](2000, 12)
    res = filt.compiled().run(xs, ts)
    benchmark.group = f"10-{name}-B{B}"
    benchmark.extra_info = {"states": B, "target": TARGETS[name][B > 1], "describe": filt.describe(),
                            "rows": int(res.a.shape[1]), "relaxed_states_of_2000": int((res.status != 0).sum()),
                            "max_rel_error_vs_quadprog_feasible": relative_error_vs_quadprog(filt, xs, ts)}
    benchmark(filt, x, t)


@pytest.mark.parametrize("B", [1, 10_000])
@pytest.mark.parametrize("name", [n for n in DEFAULTS if n != "unicycle"])
def test_default_cbfpy(benchmark, name, B):
    """cbfpy 0.1 (jit, and jit(vmap) batched) on the same problem (the unicycle's is in bench_single/batched)."""
    reason = cbfpy_reason()
    if reason:
        pytest.skip(reason)
    fns, why = cbfpy_multi(name)
    if fns is None:
        pytest.skip(why)
    single, batched = fns
    x, _ = DEFAULTS[name][1](B, 11)
    z = x.numpy()
    benchmark.group = f"10-{name}-B{B}"
    benchmark.extra_info = {"states": B, "baseline": True, "peer": "cbfpy 0.1"}
    if B == 1:
        single(z[0]).block_until_ready()
        benchmark(lambda: single(z[0]).block_until_ready())
    else:
        benchmark.pedantic(lambda: batched(z).block_until_ready(), rounds=5, iterations=1, warmup_rounds=1)


@pytest.mark.parametrize("name", ["box3d", "joints"])
def test_default_autodiff_active_set(benchmark, name):
    """The same filter with ``fast=False`` (autodiff + the batched torch active set), B = 1e4: the GPU path's CPU cost."""
    make, sample = DEFAULTS[name]
    filt = make(fast=False)
    x, t = sample(10_000, 11)
    benchmark.group = f"10-{name}-B10000"
    benchmark.extra_info = {"states": 10_000, "note": "fast=False: autodiff + torch active-set"}
    benchmark.pedantic(filt, args=(x, t), rounds=3, iterations=1)


@pytest.mark.parametrize("status", ["feasible", "relaxed"])
@pytest.mark.parametrize("name", ["box3d", "box3d-obstacle"])
def test_default_by_status(benchmark, name, status):
    """The default filter on only the feasible, or only the relaxed (least-violation), of B = 1e4 states."""
    filt, x, t = _default(name, 10_000)
    keep = (filt.filter(x, t).status != 0) == (status == "relaxed")
    xs, ts = x[keep].contiguous(), t[keep].contiguous()
    benchmark.group = f"10-{name}-by-status"
    benchmark.extra_info = {"states": int(keep.sum()), "status": status}
    benchmark(filt, xs, ts)
