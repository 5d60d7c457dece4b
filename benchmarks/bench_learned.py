"""Learned filters and run-time parameters: the set-up of a fused learned filter, and a parameter change.

* `test_setup_learned`: experiment 3's filter with its 2×200 MLP residual, from the built filter to its
  first fast step (trace, codegen, gcc when cold, load, validate, call). Target: <= 1 s cold.
* `test_update_and_filter`: a measured obstacle moves (`SafetyFilter.update`), then B = 1000 states
  are filtered: no retrace; the baseline is the autodiff filter doing the same.

Run with ``--benchmark-timer=time.process_time`` on a shared machine (CPU time); ``load`` is recorded.
"""
from __future__ import annotations

import os

import pytest
import torch
from bench_single import _Cache
from problems import experiment3, states

from hocbf.fastpath import cbuild, compile_filter


@pytest.mark.parametrize("cache", ["cold", "warm"])
def test_setup_learned(benchmark, cache):
    x, t = states(1)
    with _Cache():
        if cache == "warm":
            compile_filter(experiment3(learned=True)[0])  # the library is on disk now

        def fresh():
            cbuild._loaded = {}
            return (experiment3(learned=True)[0],), {}

        def first_call(filt):
            if cache == "cold":
                for lib in __import__("pathlib").Path(os.environ["HOCBF_CACHE_DIR"]).glob("*.so"):
                    lib.unlink()
            fast = compile_filter(filt)
            assert fast._compiled.spec.networks  # the network is in the kernel
            fast(x, t)

        benchmark.group = "learned-setup"
        benchmark.extra_info = {"states": 1, "target": {"max_seconds": 1.0}, "cache": cache,
                                "load": os.getloadavg()[0]}
        benchmark.pedantic(first_call, setup=fresh, rounds=3, iterations=1)


@pytest.mark.parametrize("fast", [False, True], ids=["autodiff", "fast"])
def test_update_and_filter(benchmark, fast):
    filt = experiment3(fast=fast)[0]
    x, t = states(1000)
    filt.filter(x, t)
    g = torch.Generator().manual_seed(0)

    def moved():
        filt.update({"moving-circle.center": torch.rand(2, generator=g, dtype=torch.float64) - 2.0})
        return filt.filter(x, t)

    moved()
    benchmark.group = "params-update"
    benchmark.extra_info = {"states": 1000, "baseline": not fast, "load": os.getloadavg()[0]}
    benchmark(moved)
    if fast:
        assert filt.compiled().traces == 1
