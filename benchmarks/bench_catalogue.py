"""The user-style catalogue (benchmarks/catalogue.py): which path each default filter takes, set-up time, and the
default filter against the autodiff filter (``fast=False``) in one process, interleaved, one state and batched.

    python benchmarks/bench_catalogue.py [--batch 1000] [--repeat 5]
"""
from __future__ import annotations

import argparse
import statistics
import time
import warnings

import torch

from hocbf import SafetyFilter

from catalogue import CATALOGUE, path_taken


def _time(fn, repeat: int) -> float:
    """Median seconds of ``fn()`` over ``repeat`` calls."""
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    print("| problem | rows x inputs | path | set-up s | one state: default µs | autodiff µs | ratio "
          f"| B={args.batch}: default µs/state | autodiff µs/state | ratio |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, build in CATALOGUE.items():
        fast, states = build()
        slow = SafetyFilter(fast.system, fast.cbfs, fast.controller, fast=False)
        x, t = states(args.batch, seed=5)
        x1, t1 = x[:1].clone(), t[:1].clone()
        start = time.perf_counter()
        fast.filter(x1, t1)
        setup = time.perf_counter() - start
        path = path_taken(fast)
        res = fast.filter(x, t)
        q, m = res.a.shape[1:]
        one_f, one_s, bat_f, bat_s = [], [], [], []
        for _ in range(args.repeat):  # interleaved: the load is shared by both
            one_f.append(_time(lambda: fast.filter(x1, t1), 50))
            one_s.append(_time(lambda: slow.filter(x1, t1), 3))
            bat_f.append(_time(lambda: fast.filter(x, t), 3) / args.batch)
            bat_s.append(_time(lambda: slow.filter(x, t), 1) / args.batch)
        of, os_, bf, bs = (statistics.median(v) * 1e6 for v in (one_f, one_s, bat_f, bat_s))
        print(f"| {name} | {q} x {m} | {'generated' if path == 'generated' else 'autodiff'} | {setup:.2f} "
              f"| {of:.1f} | {os_:.0f} | {os_ / of:.0f}x | {bf:.2f} | {bs:.1f} | {bs / bf:.0f}x |", flush=True)


if __name__ == "__main__":
    main()
