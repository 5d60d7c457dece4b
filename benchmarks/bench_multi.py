"""Target 3: several constraints + the input box (experiment 2: two circles, an ellipse, |ω| <= 1).

Target: <= 15 us per state, single and batched with no Python loop over states, equal to the
daqp/piqp answers; the baseline is the autodiff filter with daqp (the backend a user picks here).
"""
from __future__ import annotations

import numpy as np
import pytest
from problems import EXP2_NUMPY, experiment2_filter, numpy_qpsolvers_step, states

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
