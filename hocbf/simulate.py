"""`simulate`: the model plant's rollout, batched fixed-step RK4 with zero-order-hold control."""
from __future__ import annotations

from collections.abc import Callable, Sequence

from torch import Tensor

from .barrier import Barrier
from .plant.model import ModelPlant, rk4_step
from .plant.rollout import (Differentiable, Policy, Recorder, Trajectory, barrier_names, barrier_values,
                            check_differentiable, check_steps, simulate_plant)
from .system import System, check_batch

__all__ = ["Policy", "Recorder", "Trajectory", "barrier_names", "barrier_values", "rk4_step", "simulate"]


def simulate(system: System, policy: Policy, x0: Tensor, dt: float, steps: int, t0: float = 0.0,
             barriers: Sequence[Barrier] | None = None, goal: Callable[[Tensor], Tensor] | None = None,
             stop_on_goal: bool = False, tol: float = 0.0, check_start: bool = True,
             differentiable: Differentiable = False) -> Trajectory:
    """Roll ``policy`` out on ``system`` (the real one) from ``x0: (B, n)`` for ``steps`` steps.

    `simulate_plant` on ``ModelPlant(system)``: ``policy`` is any ``(x, t) → u``; a `SafetyFilter`'s QP statuses
    are counted per state, and a filter whose accelerator offers a fused step (the default fast path) runs the
    filter, the RK4 step and the bookkeeping as generated code, with the same results. ``barriers`` default to
    the filter's. With ``stop_on_goal`` a state freezes once ``goal(x)`` holds, and the loop ends when every
    state has. A state that turns NaN/inf raises `NonFiniteError` naming it. ``differentiable=True`` keeps the
    autograd graph through the steps (`simulate_plant`): gradients of the states with respect to ``x0``, the
    filter's run-time parameters and a residual's weights, for policy gradients through the safety filter; its
    memory grows linearly with ``steps``. ``differentiable="checkpoint"`` gives the same numbers and gradients
    with a graph that keeps one state every ``⌈√steps⌉`` steps and runs each such segment again in the backward
    pass (`hocbf.plant.recompute`), for about one more forward pass of compute; a policy must then be a function
    of ``(x, t)`` (`simulate_plant` says what it needs).
    """
    check_batch(system, x0, what="x0")
    check_steps("simulate", dt, steps)
    check_differentiable("simulate", differentiable)
    return simulate_plant(ModelPlant(system), policy, x0, dt, steps, t0, barriers, goal, stop_on_goal, tol,
                          check_start, on_nonfinite="raise", differentiable=differentiable).of_states()
