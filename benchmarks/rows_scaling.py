"""Cost of the default filter against its rows and inputs (issue 23): ``python benchmarks/rows_scaling.py``.

The family: an ``m``-input double integrator (``ṗ = v, v̇ = u``, ``|u_i| <= 1``) kept inside ``q`` half-spaces
``h_j = 1 − a_j·p`` (random unit normals, ECBF ``K = [1, 2]``), a PD controller to a goal outside them, so that
many rows bind and some states are infeasible. For each ``(q, m)`` it builds the DEFAULT
``SafetyFilter(system, cbfs, controller)`` and prints what runs (``describe``), the cost per state batched
(``B = 10⁴``) and for one state (median of repeats, microseconds), and the largest difference of ``u`` from the
autodiff filter with quadprog-exact daqp on the same states, relative to the box.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hocbf import HOCBF, Barrier, Controller, SafetyFilter, System

torch.set_default_dtype(torch.float64)


class PointN(System):
    """``ṗ = v``, ``v̇ = u``: state ``(p (m), v (m))``, ``u ∈ [-1, 1]^m``."""

    def __init__(self, m: int) -> None:
        self.state_dim, self.control_dim = 2 * m, m
        self.control_bounds = ((-1.0,) * m, (1.0,) * m)
        self.m = m

    def f(self, x, t):
        return torch.cat([x[:, self.m:], torch.zeros_like(x[:, self.m:])], dim=-1)

    def g(self, x, t):
        eye = torch.eye(self.m, dtype=x.dtype).expand(x.shape[0], self.m, self.m)
        return torch.cat([torch.zeros_like(eye), eye], dim=1)


class HalfSpace(Barrier):
    """``h = 1 − a·p``: the side of a plane at distance 1 from the origin."""

    def __init__(self, a: np.ndarray) -> None:
        self.a = torch.tensor(a)

    def h(self, x, t):
        return 1.0 - x[:, : self.a.numel()] @ self.a


class ToGoal(Controller):
    """``u = (goal − p) − 1.5 v``."""

    def __init__(self, goal: torch.Tensor) -> None:
        self.goal = goal

    def __call__(self, x, t):
        m = self.goal.numel()
        return (self.goal - x[:, :m]) - 1.5 * x[:, m:]


def family(q: int, m: int, solver: str = "auto", fast="auto") -> SafetyFilter:
    """The default filter on ``q`` half-spaces around an ``m``-input double integrator."""
    rng = np.random.default_rng(q * 100 + m)
    normals = rng.normal(size=(q, m))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    system = PointN(m)
    cbfs = [HOCBF.exponential(HalfSpace(a), system, K=[1.0, 2.0]) for a in normals]
    return SafetyFilter(system, cbfs, ToGoal(torch.full((m,), 3.0)), solver=solver, fast=fast)


def states(B: int, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``B`` states with ``|p| <= 0.9`` and ``|v| <= 0.5``: inside every half-space."""
    gen = torch.Generator().manual_seed(0)
    p = torch.randn(B, m, generator=gen)
    p *= 0.9 * torch.rand(B, 1, generator=gen) ** (1 / m) / p.norm(dim=1, keepdim=True)
    v = 0.5 * (2 * torch.rand(B, m, generator=gen) - 1)
    return torch.cat([p, v], 1), torch.zeros(B)


def per_state_us(filt: SafetyFilter, x: torch.Tensor, t: torch.Tensor, repeats: int) -> float:
    """Median seconds of ``filt.filter(x, t)`` over ``repeats`` calls, per state, in µs."""
    filt.filter(x, t)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        filt.filter(x, t)
        times.append(time.perf_counter() - start)
    return 1e6 * float(np.median(times)) / x.shape[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, nargs="+", default=[1, 2, 4, 8, 16, 24, 40])
    parser.add_argument("--inputs", type=int, nargs="+", default=[1, 2, 4, 8, 12])
    parser.add_argument("--batch", type=int, default=10_000)
    args = parser.parse_args()
    print("| rows q | inputs m | engine | batched µs/state | one state µs | relaxed states | max |Δu| vs autodiff |")
    print("| ---: | ---: | --- | ---: | ---: | ---: | ---: |")
    for q in args.rows:
        for m in args.inputs:
            filt = family(q, m)
            x, t = states(args.batch, m)
            batched = per_state_us(filt, x, t, 5)
            one = per_state_us(filt, x[:1], t[:1], 200)
            res = filt.filter(x[:2000], t[:2000])
            ref = family(q, m, solver="daqp", fast=False).filter(x[:2000], t[:2000])
            du = float((res.u - ref.u).abs().max())
            step = filt.compiled()
            qp = step._compiled.spec.qp if step.active else None
            engine = {"dense": "C, dense QP", "row": "C, closed form", "scalar": "C, closed form"}.get(
                qp, f"C rows, {filt.solver.name} per state" if step.active else "autodiff")
            relaxed = int((res.status != 0).sum())
            print(f"| {q} | {m} | {engine} | {batched:.3g} | {one:.3g} | {relaxed}/2000 | {du:.1e} |", flush=True)


if __name__ == "__main__":
    main()
