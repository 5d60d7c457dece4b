"""The autodiff jet alone (`HOCBF.jet`) and the set-up of a `HOCBF` (checks + relative-degree detection).

Problems: the unicycle + circle ECBF (r = 2, one control) and the double integrator + circle (r = 2,
two controls), at B = 1, 1e4 and 1e5 float64 states, and B = 1e4 float32. The baseline of each group
is the unicycle's jet; the figures before and after issue 16 (vmap → batched jets) are in
docs/performance.md.
"""
from __future__ import annotations

import pytest
import torch
from problems import K, states

import hocbf
from hocbf import HOCBF

SIZES = [1, 10_000, 100_000]


def _cbf(name: str) -> HOCBF:
    if name == "unicycle":
        system, bar = hocbf.make_system("unicycle"), hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5)
    else:
        system = hocbf.make_system("double-integrator", mass=2.0, drag=0.3)
        bar = hocbf.make_barrier("circle", center=(0.5, -0.5), radius=1.0)
    return HOCBF.exponential(bar, system, K=K)


def _states(name: str, B: int, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    x, t = states(B)
    if name != "unicycle":  # (x, y, vx, vy)
        x = torch.cat([x[:, :2], torch.cos(x[:, 2:]), torch.sin(x[:, 2:])], dim=1)
    return x.to(dtype), t.to(dtype)


@pytest.mark.parametrize("B", SIZES)
@pytest.mark.parametrize("name", ["unicycle", "double-integrator"])
def test_jet(benchmark, name, B):
    cbf = _cbf(name)
    x, t = _states(name, B)
    benchmark.group = f"jet-B{B:.0e}"
    benchmark.extra_info = {"states": B, "baseline": name == "unicycle", "system": name}
    benchmark(cbf.jet, x, t)


def test_jet_float32(benchmark):
    cbf = _cbf("unicycle")
    x, t = _states("unicycle", 10_000, torch.float32)
    benchmark.group = "jet-float32-B1e+04"
    benchmark.extra_info = {"states": 10_000, "baseline": True, "dtype": "float32"}
    benchmark(cbf.jet, x, t)


@pytest.mark.parametrize("name", ["unicycle", "double-integrator"])
def test_setup(benchmark, name):
    """`HOCBF.exponential`: the checks of f, g, h on 64 sample states and the relative-degree detection."""
    benchmark.group = "jet-setup"
    benchmark.extra_info = {"states": 1, "baseline": name == "unicycle"}
    benchmark.pedantic(_cbf, args=(name,), rounds=5, iterations=1, warmup_rounds=1)
