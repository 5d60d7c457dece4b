"""Target 4: a rollout of experiment 3 under the filter, 50 starts x 1000 steps, integration included.

Target: >= 5e5 state-steps/s end to end; the baseline is `simulate` with the autodiff filter.
Nominal filter, and the learned one (an untrained 2x200 MLP residual: the same cost as a trained one).
"""
from __future__ import annotations

import pytest
import torch
from problems import GOAL, experiment3, starts

from hocbf import simulate
from hocbf.fastpath import set_threads

N, STEPS, DT = 50, 1000, 0.2
TARGET = {"min_rate": 5e5}


def _rollout(filt, real, x0):
    with torch.no_grad():
        return simulate(real, filt, x0, DT, STEPS, goal=GOAL, stop_on_goal=False, check_start=False)


@pytest.mark.parametrize("learned", [False, True], ids=["nominal", "learned"])
@pytest.mark.parametrize("fast", [False, True], ids=["autodiff", "fast"])
def test_rollout(benchmark, fast, learned):
    filt, real = experiment3(fast=fast, learned=learned)
    x0 = starts(N)
    _rollout(filt, real, x0)  # set-up (trace, compile) outside the timing
    benchmark.group = "4-rollout-exp3" + ("-learned" if learned else "")
    benchmark.extra_info = {"states": N * STEPS, "baseline": not fast, "target": TARGET if fast else None}
    if fast:
        ref = _rollout(experiment3(learned=learned)[0], real, x0)
        benchmark.extra_info["max_state_error_vs_autodiff"] = float((_rollout(filt, real, x0).x - ref.x).abs().max())
    benchmark.pedantic(_rollout, args=(filt, real, x0), rounds=5 if fast else 2, iterations=1)


def test_rollout_ensemble(benchmark):
    """The learned rollout with the default ensemble of 5 networks of hidden/√5 widths (its margin is their
    spread; members and spread fused into the kernel); target: at most 2x the single fused network's rollout."""
    filt, real = experiment3(fast=True, learned=True, members=5)
    x0 = starts(N)
    _rollout(filt, real, x0)
    benchmark.group = "4-rollout-exp3-learned"
    benchmark.extra_info = {"states": N * STEPS, "members": 5}
    benchmark.pedantic(_rollout, args=(filt, real, x0), rounds=3, iterations=1)


@pytest.mark.parametrize("threads", [2])
def test_rollout_learned_threads(benchmark, threads):
    """The learned rollout with the kernel's loop on ``threads`` threads (`hocbf.fastpath.set_threads`;
    50 states = 4 tiles): wall clock only means something where the cores are free."""
    filt, real = experiment3(fast=True, learned=True)
    x0 = starts(N)
    ref = _rollout(filt, real, x0)
    set_threads(threads)
    try:
        got = _rollout(filt, real, x0)
        benchmark.group = "4-rollout-exp3-learned"
        benchmark.extra_info = {"states": N * STEPS, "threads": threads, "target": TARGET,
                                "max_state_error_vs_one_thread": float((got.x - ref.x).abs().max())}
        benchmark.pedantic(_rollout, args=(filt, real, x0), rounds=5, iterations=1)
    finally:
        set_threads(1)
