"""Target 1: one state, full filter step (controller + Lie derivatives + QP), unicycle + circle ECBF.

Target: <= 25 us per step with the fast path, exact to 1e-9, set-up under 2 s; the baseline is
the autodiff filter; exactness is measured on 200 states of `exactness_states`, 3/4 of them with the QP active
inside the box (each JSON row counts them: ``states_active_inside`` …); side by side, a numpy + qpsolvers user and cbfpy (when installed).
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from problems import (cbfpy_filter, cbfpy_reason, default_filter, exactness_counts, exactness_states,
                      numpy_qpsolvers_step, peer_errors, states, unicycle_filter)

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
    xs, ts = exactness_states(200, 1)
    err = float((torch.cat([fast(xs[i:i + 1], ts[i:i + 1]) for i in range(200)])[:, 0].numpy() - _exact(xs)).__abs__().max())
    x, t = states(1)
    benchmark.group = GROUP
    benchmark.extra_info = {"states": 1, "target": TARGET, "max_error_vs_autodiff": err, "backend": backend,
                            **exactness_counts(xs)}
    benchmark(fast, x, t)


def test_single_default(benchmark):
    """The default filter (``solver="auto"``, ``fast="auto"``): what a new user gets."""
    filt = default_filter()
    xs, ts = exactness_states(200, 1)
    err = float((torch.cat([filt(xs[i:i + 1], ts[i:i + 1]) for i in range(200)])[:, 0].numpy() - _exact(xs)).__abs__().max())
    x, t = states(1)
    benchmark.group = GROUP
    benchmark.extra_info = {"states": 1, "target": {"max_us_per_state": 12}, "max_error_vs_autodiff": err,
                            "describe": filt.describe(), **exactness_counts(xs)}
    benchmark(filt, x, t)


def test_single_step(benchmark):
    """The default filter's ``step``: one numpy state in, ``u`` as numpy out (a control loop's tick)."""
    filt = default_filter()
    xs, ts = exactness_states(200, 1)
    got = np.stack([filt.step(xs[i].numpy()) for i in range(200)])[:, 0]
    z = states(1)[0][0].numpy()
    benchmark.group = GROUP
    benchmark.extra_info = {"states": 1, "target": {"max_us_per_state": 5},
                            "max_error_vs_autodiff": float(np.abs(got - _exact(xs)).max()), **exactness_counts(xs)}
    benchmark(filt.step, z)


def test_single_numpy_qpsolvers(benchmark):
    xs, _ = exactness_states(200, 1)
    got = np.array([numpy_qpsolvers_step(x)[0] for x in xs.numpy()])
    x = states(1)[0][0].numpy()
    benchmark.group = GROUP
    benchmark.extra_info = {"states": 1, "peer": "numpy + qpsolvers (daqp), hand-derived Lie derivatives",
                            **peer_errors(got, xs)}
    benchmark(numpy_qpsolvers_step, x)


def test_single_cbfpy(benchmark):
    reason = cbfpy_reason()
    if reason:
        pytest.skip(reason)
    step, batched = cbfpy_filter()
    xs, _ = exactness_states(200, 1)
    got = np.asarray(batched(xs.numpy()))[:, 0]
    z = states(1)[0][0].numpy()
    step(z).block_until_ready()
    benchmark.group = GROUP
    benchmark.extra_info = {"states": 1, "peer": "cbfpy 0.1 (JAX jit, qpax, solver_tol 1e-3)",
                            **peer_errors(got, xs)}
    benchmark(lambda: step(z).block_until_ready())


class _Cache:
    """A fresh kernel cache folder for one set-up measurement (and the in-process library table)."""

    def __init__(self) -> None:
        self.saved = (os.environ.get("HOCBF_CACHE_DIR"), cbuild._loaded)

    def __enter__(self) -> str:
        self.folder = tempfile.mkdtemp(prefix="hocbf-bench-")
        os.environ["HOCBF_CACHE_DIR"], cbuild._loaded = self.folder, {}
        return self.folder

    def __exit__(self, *exc) -> None:
        env, cbuild._loaded = self.saved
        os.environ.pop("HOCBF_CACHE_DIR") if env is None else os.environ.__setitem__("HOCBF_CACHE_DIR", env)
        shutil.rmtree(self.folder, ignore_errors=True)


@pytest.mark.parametrize("cache", ["cold", "warm"])
def test_setup_fast(benchmark, cache):
    """From a built `SafetyFilter` to its first fast step: trace, codegen, (cold) gcc, load, validate, call."""
    x, t = states(1)
    with _Cache():
        if cache == "warm":
            compile_filter(unicycle_filter())  # the library is on disk now

        def fresh():
            cbuild._loaded = {}
            return (unicycle_filter(),), {}

        def first_call(filt):
            if cache == "cold":
                for lib in Path(os.environ["HOCBF_CACHE_DIR"]).glob("*.so"):
                    lib.unlink()
            compile_filter(filt)(x, t)

        benchmark.group = "1-setup"
        benchmark.extra_info = {"states": 1, "target": {"max_seconds": 2.0}, "cache": cache}
        benchmark.pedantic(first_call, setup=fresh, rounds=3, iterations=1)


def test_setup_autodiff(benchmark):
    x, t = states(1)

    def fresh():
        return (unicycle_filter(),), {}

    benchmark.group = "1-setup"
    benchmark.extra_info = {"states": 1, "baseline": True, "note": "the autodiff filter's first call"}
    benchmark.pedantic(lambda filt: filt(x, t), setup=fresh, rounds=3, iterations=1)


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
