"""hocbf against cbfpy in one process, interleaved: cbfpy's own examples and problems of the catalogue.

    pip install -e ".[bench]"   # cbfpy 0.1 (JAX), elastiqp
    python benchmarks/peers.py [--batch 10000] [--rounds 3] [--calls 2000] [--json out.json]

Each problem is written as its users write it in each library (`peer_problems.py`); that the two state the same
problem is checked first: cbfpy with elastiqp at a tight tolerance (1e-8) must equal hocbf's ``u`` on its
feasible states. Then, per round, every method is timed on the same states in turn: hocbf's default filter
(``SafetyFilter(system, cbfs, controller)``: ``step`` for one numpy state, ``filter`` for a batch), cbfpy with
its default backend (qpax, tolerance 1e-3) and with elastiqp (tolerance 1e-6, as its examples set it); one state
is ``numpy → u as numpy`` (cbfpy: the faster of ``np.asarray(jit(step)(z))`` and ``jit(step)(z)`` on a
device array, ``block_until_ready``), a batch is ``jit(vmap(step))`` on a device
array. The best round is reported. Errors are against an independent solve: quadprog on the rows of hocbf's
autodiff filter (``fast=False``), on the states it solves as feasible, relative to ``1 + max |u|``.
Everything runs on one thread (torch, the kernels, XLA's Eigen and BLAS), as cbfpy recommends on CPU.
"""
from __future__ import annotations

import os

os.environ.setdefault("JAX_ENABLE_X64", "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hocbf import SafetyFilter  # noqa: E402
from peer_problems import PEERS  # noqa: E402
from problems import quadprog_u  # noqa: E402

BACKENDS = {"cbfpy-qpax": ("qpax", 1e-3), "cbfpy-elastiqp": ("elastiqp", 1e-6)}


def _per_call(fn, calls: int) -> float:
    """Seconds per call of ``fn()``, the median of 5 runs of ``calls // 5`` calls."""
    n = max(1, calls // 5)
    runs = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - start) / n)
    return statistics.median(runs)


def reference(filt: SafetyFilter, x: torch.Tensor, t: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """quadprog's ``u: (B, m)`` on the autodiff filter's rows, and where it is feasible there (and solved)."""
    exact = SafetyFilter(filt.system, filt.cbfs, filt.controller, fast=False)
    res = exact.filter(x, t)
    m = filt.system.control_dim
    bounds = filt.system.control_bounds
    big = 1e3 * (1.0 + float(res.u_nominal.abs().max()))
    lb, ub = (np.full(m, -big), np.full(m, big)) if bounds is None else (np.asarray(v, dtype=np.float64) for v in bounds)
    ref, ok = quadprog_u(res, lb, ub)
    return ref, ok & (res.status.numpy() == 0)


def error(u: np.ndarray, ref: np.ndarray, feasible: np.ndarray) -> float:
    return float((np.abs(u - ref).max(1) / (1.0 + np.abs(ref).max()))[feasible].max(initial=0.0))


def measure(name: str, build, batch: int, rounds: int, calls: int) -> dict:
    import jax

    filt, states, cbfpy_step = build()
    x, t = states(batch, 0)
    x1 = [x[i].numpy().copy() for i in range(64)]
    start = time.perf_counter()
    filt.filter(x[:1], t[:1])
    setup = {"hocbf": time.perf_counter() - start}
    ref, feasible = reference(filt, x[:1000], t[:1000])
    row = {"problem": name, "rows": len(filt.row_names), "inputs": filt.system.control_dim, "states": len(x),
           "feasible_of_1000": int(feasible.sum()), "describe": filt.describe()}
    one, batched = {}, {}
    u_h = filt.filter(x[:1000], t[:1000]).u.numpy()
    u_step = np.stack([filt.step(x[i].numpy()) for i in range(200)])
    row["error"] = {"hocbf": error(u_h, ref, feasible), "hocbf-step": error(u_step, ref[:200], feasible[:200])}
    # the two libraries state the same problem: cbfpy + elastiqp at 1e-8 equals hocbf where feasible
    tight = jax.vmap(cbfpy_step("elastiqp", 1e-8))
    row["same_problem"] = error(np.asarray(tight(x[:1000].numpy())), u_h, feasible)
    peers = {}
    for peer, (backend, tol) in BACKENDS.items():
        start = time.perf_counter()
        single = cbfpy_step(backend, tol)
        np.asarray(single(x1[0]))
        vmapped = jax.jit(jax.vmap(single))
        zj = jax.device_put(x.numpy())
        vmapped(zj).block_until_ready()
        setup[peer] = time.perf_counter() - start
        peers[peer] = (single, vmapped, zj)
        row["error"][peer] = error(np.asarray(vmapped(zj))[:1000], ref, feasible)
    z1 = [jax.device_put(z) for z in x1]
    k = iter(range(10**9))
    for _ in range(rounds):  # interleaved: every method once per round, on the same states
        one.setdefault("hocbf", []).append(_per_call(lambda: filt.step(x1[next(k) % 64]), calls))
        one.setdefault("hocbf filter()", []).append(
            _per_call(lambda: filt.filter(x[:1], t[:1]), calls))
        batched.setdefault("hocbf", []).append(_per_call(lambda: filt.filter(x, t), 5) / len(x))
        for peer, (single, vmapped, zj) in peers.items():
            one.setdefault(peer, []).append(_per_call(lambda: np.asarray(single(x1[next(k) % 64])), calls))
            one.setdefault(f"{peer} on device", []).append(  # the state already a JAX array, u left on device
                _per_call(lambda: single(z1[next(k) % 64]).block_until_ready(), calls))
            batched.setdefault(peer, []).append(_per_call(lambda: vmapped(zj).block_until_ready(), 5) / len(x))
    row["one_state_us"] = {key: 1e6 * min(v) for key, v in one.items()}
    for peer in BACKENDS:  # the peer's faster way in
        row["one_state_us"][peer] = min(row["one_state_us"][peer], row["one_state_us"].pop(f"{peer} on device"))
    row["batched_us_per_state"] = {key: 1e6 * min(v) for key, v in batched.items()}
    row["setup_s"] = setup
    return row


def table(rows: list[dict]) -> str:
    lines = ["| problem | rows × inputs | one state: hocbf `step` µs | cbfpy-elastiqp µs | ratio | cbfpy-qpax µs "
             "| batched: hocbf µs/state | ÷ by cbfpy-elastiqp | ÷ by cbfpy-qpax | error: hocbf | cbfpy-elastiqp "
             "| cbfpy-qpax |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        o, b, e = r["one_state_us"], r["batched_us_per_state"], r["error"]
        lines.append(
            f"| {r['problem']} | {r['rows']} × {r['inputs']} | {o['hocbf']:.1f} | {o['cbfpy-elastiqp']:.1f} "
            f"| {o['hocbf'] / o['cbfpy-elastiqp']:.2f} | {o['cbfpy-qpax']:.1f} | {b['hocbf']:.3f} "
            f"| {b['cbfpy-elastiqp'] / b['hocbf']:.0f}× | {b['cbfpy-qpax'] / b['hocbf']:.0f}× "
            f"| {e['hocbf']:.0e} | {e['cbfpy-elastiqp']:.0e} | {e['cbfpy-qpax']:.0e} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10_000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--json", default=None, help="write every figure here")
    parser.add_argument("--only", default=None, help="problems whose name contains this")
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    rows = []
    first = next(iter(PEERS.values()))
    measure("warm-up", first, 1000, 1, 200)  # the first measurement in a process runs slow: discarded
    for name, build in PEERS.items():
        if args.only and args.only not in name:
            continue
        row = measure(name, build, args.batch, args.rounds, args.calls)
        rows.append(row)
        print(f"{name}: one state {row['one_state_us']}, batched {row['batched_us_per_state']}, "
              f"errors {row['error']}, same problem {row['same_problem']:.1e}, set-up {row['setup_s']}", flush=True)
    print()
    print(table(rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
