"""Plant steps per second (issue 11): 50 robots, ``dt = 0.2``, a step and a read of the true state (what
`simulate_plant` does per step), no controller.

* ``plant-model``: the ``model`` plant (the unicycle's RK4) bare (the baseline), and with measurement noise, a
  2-step delay, and both. Target: noise + delay cost <= 10% over the bare plant.
* ``plant-mujoco``: the ``mujoco-unicycle`` robot (``timestep = 0.02``: 10 engine steps per ``dt``) bare and with
  noise + delay (the same 10% target); the bare robot >= 1e4 robot-steps/s (the MuJoCo studies' ~0.3 M
  robot-steps in well under half of their 3-minute budget).

Each wrapped benchmark also records ``overhead_vs_bare``: the bare and the wrapped plant timed in alternation,
the best of several rounds each; the 10% targets are judged on it (on a shared machine, separate benchmarks
drift more than 10% apart). The rate target is for one unshared core.
"""
from __future__ import annotations

import time

import pytest
import torch
from problems import starts

from hocbf import make_system
from hocbf.plant import ModelPlant, wrap

B, DT = 50, 0.2
STEPS = {"model": 200, "mujoco": 40}
WRAPPERS = {"bare": {}, "noise": {"noise_std": 0.01}, "delay": {"delay": 2},
            "noise+delay": {"noise_std": 0.01, "delay": 2}}
#: wrapped plants: at most 10% slower than bare, timed in alternation with it (``overhead_vs_bare``)
OVERHEAD = {"max_overhead": 0.10}


def base(kind: str):
    if kind == "model":
        return ModelPlant(make_system("unicycle", u=0.7))
    pytest.importorskip("mujoco")
    from hocbf_plugins.mujoco_unicycle import MujocoUnicycle

    return MujocoUnicycle(u=0.7, timestep=0.02, obstacles=[{"center": [-2.0, 0.0], "radius": 0.5,
                                                            "velocity": [0.06, 0.0]}])


def drive(plant, x0: torch.Tensor, u: torch.Tensor, steps: int) -> torch.Tensor:
    """``steps`` plant steps from ``x0``, the true state read after each (as `simulate_plant` does)."""
    plant.reset(x0)
    for _ in range(steps):
        plant.step(u, DT)
        x = plant.state
    return x


def overhead(bare, wrapped, x0: torch.Tensor, u: torch.Tensor, steps: int, rounds: int = 7) -> float:
    """``wrapped``'s time over ``bare``'s, minus 1: each the best of ``rounds``, timed in alternation."""
    best = {"bare": float("inf"), "wrapped": float("inf")}
    for _ in range(rounds):
        for name, plant in (("bare", bare), ("wrapped", wrapped)):
            start = time.perf_counter()
            drive(plant, x0, u, steps)
            best[name] = min(best[name], time.perf_counter() - start)
    return best["wrapped"] / best["bare"] - 1.0


@pytest.mark.parametrize("wrappers", list(WRAPPERS), ids=list(WRAPPERS))
@pytest.mark.parametrize("kind", ["model", "mujoco"])
def test_plant_steps(benchmark, kind, wrappers):
    if kind == "mujoco" and wrappers in ("noise", "delay"):
        pytest.skip("the robot is measured bare and with both wrappers")
    steps, x0 = STEPS[kind], starts(B)
    u = torch.full((B, 1), 0.3, dtype=torch.float64)
    plant = wrap(base(kind), **WRAPPERS[wrappers])
    drive(plant, x0, u, 2)  # warm-up outside the timing
    bare = wrappers == "bare"
    benchmark.group = f"plant-{kind}"
    target = ({"min_rate": 1e4} if kind == "mujoco" else None) if bare else OVERHEAD
    benchmark.extra_info = {"states": B * steps, "baseline": bare, "target": target, "robots": B, "dt": DT,
                            "plant_steps_per_s": None}
    if not bare:
        benchmark.extra_info["overhead_vs_bare"] = overhead(base(kind), plant, x0, u, steps)
    benchmark.pedantic(drive, args=(plant, x0, u, steps), rounds=5 if kind == "model" else 3, iterations=1)
    benchmark.extra_info["plant_steps_per_s"] = steps / benchmark.stats.stats.median  # batched steps of all B
