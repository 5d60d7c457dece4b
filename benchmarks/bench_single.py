"""Target 1: one state, full filter step (controller + Lie derivatives + QP), unicycle + circle ECBF.

Target: <= 25 us per step with the fast path, exact to 1e-9, set-up under 2 s; the baseline is
the autodiff filter; side by side, a numpy + qpsolvers user and cbfpy (when installed).
"""
from __future__ import annotations

import shutil
import tempfile
import time

import numpy as np
import pytest
import torch
from problems import cbfpy_filter, cbfpy_reason, numpy_qpsolvers_step, states, unicycle_filter

from hocbf.fastpath import cbuild, compile_filter, compiler

GROUP = "1-single-state"
TARGET = {"max_us_per_state": 25}


def _exact(x: torch.Tensor) -> np.ndarray:
    return unicycle_filter()(x, torch.zeros(len(x), dtype=torch.float64)).numpy()[:, 0]


def test_single_autodiff(benchmark):
    filt = unicycle_filter()
    x, t = states(1)
    benchmark.group, benchmark.extra_info = GROUP, {"baseline": True, "states": 1}
    benchmark(filt, x, t)


@pytest.mark.parametrize("backend", ["c", "python"])
def test_single_fast(benchmark, backend):
    if backend == "c" and compiler() is None:
        pytest.skip("no C compiler")
    fast = compile_filter(unicycle_filter(), backend=backend)
    xs, ts = states(200, 1)
    err = float((torch.cat([fast(xs[i:i + 1], ts[i:i + 1]) for i in range(200)])[:, 0].numpy() - _exact(xs)).__abs__().max())
    x, t = states(1)
    benchmark.group = GROUP
    benchmark.extra_info = {"states": 1, "target": TARGET, "max_error_vs_autodiff": err, "backend": backend}
    benchmark(fast, x, t)


def test_single_numpy_qpsolvers(benchmark):
    xs, _ = states(200, 1)
    got = np.array([numpy_qpsolvers_step(x)[0] for x in xs.numpy()])
    x = states(1)[0][0].numpy()
    benchmark.group = GROUP
    benchmark.extra_info = {"states": 1, "peer": "numpy + qpsolvers (daqp), hand-derived Lie derivatives",
                            "max_error_vs_autodiff": float(np.abs(got - _exact(xs)).max())}
    benchmark(numpy_qpsolvers_step, x)


def test_single_cbfpy(benchmark):
    reason = cbfpy_reason()
    if reason:
        pytest.skip(reason)
    step, batched = cbfpy_filter()
    xs, _ = states(200, 1)
    got = np.asarray(batched(xs.numpy()))[:, 0]
    z = states(1)[0][0].numpy()
    step(z).block_until_ready()
    benchmark.group = GROUP
    benchmark.extra_info = {"states": 1, "peer": "cbfpy 0.1 (JAX jit, qpax, solver_tol 1e-3)",
                            "max_error_vs_autodiff": float(np.abs(got - _exact(xs)).max())}
    benchmark(lambda: step(z).block_until_ready())


def _setup(cold: bool) -> float:
    """Seconds from a new filter to its first filtered state (cold: an empty kernel cache)."""
    cache = tempfile.mkdtemp(prefix="hocbf-bench-")
    old, cbuild._loaded = cbuild._loaded, {}
    import os

    saved = os.environ.get("HOCBF_CACHE_DIR")
    os.environ["HOCBF_CACHE_DIR"] = cache
    try:
        if not cold:
            compile_filter(unicycle_filter())
            cbuild._loaded = {}
        x, t = states(1)
        start = time.perf_counter()
        compile_filter(unicycle_filter())(x, t)
        return time.perf_counter() - start
    finally:
        cbuild._loaded = old
        if saved is None:
            os.environ.pop("HOCBF_CACHE_DIR")
        else:
            os.environ["HOCBF_CACHE_DIR"] = saved
        shutil.rmtree(cache, ignore_errors=True)


@pytest.mark.parametrize("cache", ["cold", "warm"])
def test_setup_fast(benchmark, cache):
    benchmark.group = "1-setup"
    benchmark.extra_info = {"states": 1, "target": {"max_seconds": 2.0}, "cache": cache,
                            "note": "HOCBF construction excluded; trace + codegen + (cold) gcc + validation + first call"}
    benchmark.pedantic(_setup, args=(cache == "cold",), rounds=3, iterations=1)


def test_setup_autodiff(benchmark):
    x, t = states(1)

    def first_call():
        filt = unicycle_filter()
        return filt(x, t)

    benchmark.group = "1-setup"
    benchmark.extra_info = {"states": 1, "baseline": True, "note": "filter construction + first call"}
    benchmark.pedantic(first_call, rounds=3, iterations=1)


def test_setup_cbfpy(benchmark):
    reason = cbfpy_reason()
    if reason:
        pytest.skip(reason)
    z = states(1)[0][0].numpy()

    def first_call():
        step, _ = cbfpy_filter()
        return step(z).block_until_ready()

    benchmark.group = "1-setup"
    benchmark.extra_info = {"states": 1, "peer": "cbfpy: config + jit compile + first call"}
    benchmark.pedantic(first_call, rounds=2, iterations=1)
