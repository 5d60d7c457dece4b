"""Where one state's time goes: `SafetyFilter.step` and `SafetyFilter.filter` on the paper's problem, part by part.

    python benchmarks/step_breakdown.py [--calls 20000]

Each line times one part alone (best of 7 runs of ``--calls`` calls, one thread), in the order a call runs it;
the parts of a path add up to about its total (the rest is Python's call overhead between them).
"""
from __future__ import annotations

import argparse
import timeit

import numpy as np
import torch

from hocbf.params import PARAMS_LOCK
from problems import default_filter, states


def _locked() -> None:
    with PARAMS_LOCK:
        pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    filt = default_filter()
    x, t = states(1)
    z, out = x[0].numpy().copy(), np.zeros(1)
    filt.step(z)
    filt(x, t)
    fast = filt.compiled()
    tick = fast._ticks[False]
    kernel = tick.kernel

    def best(fn) -> float:
        return min(timeit.repeat(fn, number=args.calls, repeat=7)) / args.calls * 1e6

    parts = [
        ("step(x, t): the whole call", lambda: filt.step(z, 0.0)),
        ("step(x, t, out=u): the whole call", lambda: filt.step(z, 0.0, out=out)),
        ("  the lock (PARAMS_LOCK)", _locked),
        ("  is the kernel current (FastFilter._current)", lambda: fast._current(kernel)),
        ("  x into the kernel's buffer", lambda: tick.x.__setitem__(slice(None), z)),
        ("  the run-time parameters' vector", lambda: kernel.params.vector()),
        ("  the C call (ctypes, the kernel itself)", lambda: tick._fn(*tick._args)),
        ("  u out (a copy)", lambda: tick._u.copy()),
        ("filter(x, t).u: the whole call", lambda: filt.filter(x, t).u),
        ("  wants_grad", lambda: filt.wants_grad(x, None)),
        ("  is the kernel current", lambda: fast._ensure(False)),
        ("  checks of x and t (shape, dtype, device)", lambda: fast._eligible(x, t)),
        ("  an output tensor (torch.empty)", lambda: torch.empty(1, kernel.width, dtype=torch.float64)),
        ("  u as a view of it (a torch slice)", lambda: torch.empty(1, kernel.width, dtype=torch.float64)[:, 4:5]),
    ]
    print("| part | µs |\n| --- | ---: |")
    for name, fn in parts:
        print(f"| {name} | {best(fn):.2f} |")


if __name__ == "__main__":
    main()
