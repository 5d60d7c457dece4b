"""The cost of a gradient through the default filter, on the user-style catalogue (issue 25).

For every problem of `catalogue.CATALOGUE` (16 systems and barriers written as users write them) at a batch
of ``B`` states: how the gradient runs (`SafetyFilter.describe`), the generated forward without a graph, the
forward that keeps one, the backward of ``(u · w).sum()`` with respect to ``x``, and the same forward and
backward through the autodiff filter (``fast=False``); the fast gradient's error relative to the largest
autodiff gradient; and the backward's cost on the batch's feasible states alone (a relaxed state's gradient
comes from the torch backend's relaxed solve).
Interleaved, best of ``--repeat``, single-threaded.

    python benchmarks/backward_cost.py [--batch 10000] [--repeat 5] [--only name,...]
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from catalogue import CATALOGUE  # noqa: E402

from hocbf import SafetyFilter  # noqa: E402
from hocbf.fastpath.backward import torch_backend  # noqa: E402


def best(fn, repeat: int) -> float:
    """The least wall time of ``fn()`` over ``repeat`` calls, in ms."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * min(times)


def measure(name: str, B: int, repeat: int) -> dict[str, object]:
    """One problem's row."""
    filt, states = CATALOGUE[name]()
    # the autodiff reference needs a torch backend (a numpy one, daqp, gives no gradient there)
    slow = SafetyFilter(filt.system, filt.cbfs, filt.controller, torch_backend(filt.solver), filt.residuals,
                        fast=False)
    x, t = states(B, seed=0)
    w = torch.randn(B, filt.system.control_dim, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        text = filt.describe()
    how = text.split("gradients (")[1].split("): ", 1)[1]
    path = "generated VJP + adjoint" if how.startswith("rows: generated VJP") else (
        "torch VJP + adjoint" if how.startswith("rows: VJP in torch") else "autodiff")
    grads = {}

    def forward(f):
        with torch.no_grad():
            f.filter(x, t)

    def both(f, key) -> tuple[float, float]:
        """The forward with a graph and the backward, in ms; the gradient kept under ``key``."""
        xg = x.clone().requires_grad_(True)
        start = time.perf_counter()
        res = f.filter(xg, t)
        middle = time.perf_counter()
        (res.u * w).sum().backward()
        grads[key] = xg.grad
        return 1e3 * (middle - start), 1e3 * (time.perf_counter() - middle)

    forward(filt), both(filt, "fast"), both(slow, "slow")
    fwd = best(lambda: forward(filt), repeat)
    runs = [both(filt, "fast") for _ in range(repeat)]
    graph, backward = min(r[0] for r in runs), min(r[1] for r in runs)
    slow_total = min(sum(both(slow, "slow")) for _ in range(max(1, repeat // 2)))
    g_fast, g_slow = grads["fast"], grads["slow"]
    err = float((g_fast - g_slow).abs().max() / g_slow.abs().max().clamp_min(1e-300))  # relative to the gradients' scale
    with torch.no_grad():
        optimal = filt.filter(x, t).status == 0
    # the same on the feasible states alone (a relaxed state's gradient is the torch backend's relaxed solve)
    x, t, w = x[optimal], t[optimal], w[optimal]
    fwd_ok = best(lambda: forward(filt), repeat)
    back_ok = min(both(filt, "fast")[1] for _ in range(repeat))
    return {"problem": name, "gradients": path, "relaxed": 1 - float(optimal.double().mean()), "forward_ms": fwd,
            "forward_graph_ms": graph, "backward_ms": backward, "backward_over_forward": backward / fwd,
            "feasible_backward_over_forward": back_ok / fwd_ok, "autodiff_total_ms": slow_total,
            "speedup": slow_total / (graph + backward), "error_vs_autodiff": err}


def main(argv: list[str] | None = None) -> list[dict[str, object]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=10_000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--only", default="", help="comma-separated problem names (default: all)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    names = [n for n in CATALOGUE if not args.only or n in args.only.split(",")]
    rows = []
    print("| problem | gradients | relaxed states | forward (ms) | backward (ms) | backward ÷ forward | the same, "
          "feasible states only | fwd+bwd, autodiff (ms) | speed-up | gradient error vs autodiff |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in names:
        row = measure(name, args.batch, args.repeat)
        rows.append(row)
        print(f"| {name} | {row['gradients']} | {row['relaxed']:.0%} | {row['forward_ms']:.2f} | "
              f"{row['backward_ms']:.2f} | {row['backward_over_forward']:.1f}× | "
              f"{row['feasible_backward_over_forward']:.1f}× | {row['autodiff_total_ms']:.0f} | "
              f"{row['speedup']:.0f}× | {row['error_vs_autodiff']:.1e} |", flush=True)
    return rows


if __name__ == "__main__":
    main()
