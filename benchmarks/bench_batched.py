"""Target 2: a batched filter step, B = 1e4 and 1e5 (float64).

Targets: >= 1e7 state-steps/s with the fast path, >= 2e6 with plain autodiff (the baseline);
side by side, cbfpy's vmap and (B = 1e4) a numpy + qpsolvers loop.
"""
from __future__ import annotations

import numpy as np
import pytest
from problems import (cbfpy_filter, cbfpy_reason, default_filter, numpy_qpsolvers_step, peer_errors, states,
                      unicycle_filter)

from hocbf.fastpath import compile_filter, compiler

SIZES = [10_000, 100_000]


@pytest.mark.parametrize("B", SIZES)
def test_batched_autodiff(benchmark, B):
    filt = unicycle_filter()
    x, t = states(B)
    benchmark.group = f"2-batched-B{B:.0e}"
    benchmark.extra_info = {"baseline": True, "states": B, "target": {"min_rate": 2e6}}
    benchmark(filt, x, t)


@pytest.mark.parametrize("B", SIZES)
def test_batched_fast(benchmark, B):
    if compiler() is None:
        pytest.skip("no C compiler: the batched fast path falls back to autodiff")
    filt = unicycle_filter()
    fast = compile_filter(filt)
    x, t = states(B)
    err = float((fast(x, t) - filt(x, t)).abs().max())
    benchmark.group = f"2-batched-B{B:.0e}"
    benchmark.extra_info = {"states": B, "target": {"min_rate": 1e7}, "max_error_vs_autodiff": err}
    benchmark(fast, x, t)


@pytest.mark.parametrize("B", SIZES)
def test_batched_default(benchmark, B):
    """The default filter (``solver="auto"``, ``fast="auto"``): what a new user gets."""
    filt = default_filter()
    x, t = states(B)
    err = float((filt(x, t) - unicycle_filter()(x, t)).abs().max())
    benchmark.group = f"2-batched-B{B:.0e}"
    benchmark.extra_info = {"states": B, "target": {"min_rate": 1e7}, "max_error_vs_autodiff": err,
                            "describe": filt.describe()}
    benchmark(filt, x, t)


@pytest.mark.parametrize("B", SIZES)
def test_batched_cbfpy(benchmark, B):
    reason = cbfpy_reason()
    if reason:
        pytest.skip(reason)
    _, batched = cbfpy_filter()
    x, t = states(B)
    z = x.numpy()
    got = np.asarray(batched(z).block_until_ready())[:, 0]
    benchmark.group = f"2-batched-B{B:.0e}"
    benchmark.extra_info = {"states": B, "peer": "cbfpy 0.1 jit(vmap)",
                            **peer_errors(got, x)}
    benchmark.pedantic(lambda: batched(z).block_until_ready(), rounds=5, iterations=1, warmup_rounds=1)


def test_batched_numpy_qpsolvers(benchmark):
    B = SIZES[0]
    z = states(B)[0].numpy()
    benchmark.group = f"2-batched-B{B:.0e}"
    benchmark.extra_info = {"states": B, "peer": "numpy + qpsolvers (daqp), a Python loop over states"}
    benchmark.pedantic(lambda: [numpy_qpsolvers_step(x) for x in z], rounds=3, iterations=1)
