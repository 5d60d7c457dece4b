"""Batched fixed-step RK4 simulation with zero-order-hold control."""
from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .barrier import Barrier
from .compiled import FusedRollout
from .errors import ConfigError, NonFiniteError
from .qp import INFEASIBLE
from .system import System, check_batch

Policy = Callable[[Tensor, Tensor], Tensor]


@dataclass
class Trajectory:
    """A batch of rollouts: ``t: (T+1,)``, ``x: (B, T+1, n)``, ``u: (B, T, m)``,
    ``h: (B, T+1, q)`` (or ``None``), per state ``safe, reached_goal: (B,)`` bool,
    ``min_h: (B,)``, ``steps, infeasible: (B,)`` int; ``tol`` is the safety tolerance."""

    t: Tensor
    x: Tensor
    u: Tensor
    h: Tensor | None
    safe: Tensor
    min_h: Tensor
    reached_goal: Tensor
    steps: Tensor
    infeasible: Tensor
    tol: float = 0.0

    @property
    def batch(self) -> int:
        return self.x.shape[0]

    @property
    def safe_rate(self) -> float:
        return float(self.safe.double().mean())

    def safe_within(self, tol: float) -> Tensor:
        """``min h >= −tol`` per state: ``(B,)`` bool."""
        return self.min_h >= -tol


def rk4_step(system: System, x: Tensor, t: Tensor, u: Tensor, dt: float) -> Tensor:
    """One RK4 step of ``x' = f + g u`` with ``u`` held: ``(B, n)``."""
    k1 = system.dynamics(x, t, u)
    k2 = system.dynamics(x + 0.5 * dt * k1, t + 0.5 * dt, u)
    k3 = system.dynamics(x + 0.5 * dt * k2, t + 0.5 * dt, u)
    k4 = system.dynamics(x + dt * k3, t + dt, u)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def simulate(system: System, policy: Policy, x0: Tensor, dt: float, steps: int, t0: float = 0.0,
             barriers: Sequence[Barrier] | None = None, goal: Callable[[Tensor], Tensor] | None = None,
             stop_on_goal: bool = False, tol: float = 0.0, check_start: bool = True) -> Trajectory:
    """Roll ``policy`` out on ``system`` (the real one) from ``x0: (B, n)`` for ``steps`` steps.

    ``policy`` is any ``(x, t) → u``; a `SafetyFilter`'s QP statuses are counted per state. A filter
    whose accelerator offers a fused step (`hocbf.compiled.FusedRollout`: the default fast path)
    runs the filter, the RK4 step and the bookkeeping as generated code, with the same results.
    ``barriers`` default to the filter's. With ``stop_on_goal`` a state freezes once
    ``goal(x)`` holds, and the loop ends when every state has.
    """
    check_batch(system, x0, what="x0")
    if not 0 < dt < math.inf or isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 0:
        raise ConfigError(f"simulate needs a time step dt > 0 and an integer steps >= 0, got dt={dt!r}, steps={steps!r}")
    B, n = x0.shape
    dtype = x0.dtype
    filt = policy if hasattr(policy, "filter") and hasattr(policy, "cbfs") else None
    if barriers is None and filt is not None:
        barriers = [cbf.barrier for cbf in filt.cbfs]
    barriers = list(barriers or [])
    fused = _fused_step(filt, system, dt, x0, barriers)
    if fused is not None:
        return fused.simulate(system, x0, dt, steps, t0, barriers, goal, stop_on_goal, tol, check_start)
    m = system.control_dim
    xs = torch.empty(B, steps + 1, n, dtype=dtype)
    us = torch.zeros(B, steps, m, dtype=dtype)
    hs = torch.empty(B, steps + 1, len(barriers), dtype=dtype) if barriers else None
    x = x0.clone()
    t = torch.full((B,), float(t0), dtype=dtype)
    if filt is not None and check_start:
        filt.check_start(x, t)
    active = torch.ones(B, dtype=torch.bool)
    reached = torch.zeros(B, dtype=torch.bool)
    n_steps = torch.zeros(B, dtype=torch.long)
    infeasible = torch.zeros(B, dtype=torch.long)
    min_h = torch.full((B,), float("inf"), dtype=dtype)
    xs[:, 0] = x
    T = steps
    for k in range(steps + 1):
        if barriers:
            h = torch.stack([bar.h(x, t) for bar in barriers], dim=1)
            hs[:, k] = h
            min_h = torch.where(active, torch.minimum(min_h, h.min(1).values), min_h)
        if goal is not None:
            reached |= goal(x) & active
            if stop_on_goal:
                active &= ~reached
        if k == steps or not bool(active.any()):
            T = k
            break
        if filt is not None:
            result = filt.filter(x, t)
            u = result.u
            infeasible += ((result.status == INFEASIBLE) & active).long()
        else:
            u = policy(x, t)
        x_next = rk4_step(system, x, t, u, dt)
        if not bool(torch.isfinite(x_next).all()):
            bad = int(torch.nonzero(~torch.isfinite(x_next).all(1))[0])
            raise NonFiniteError(f"simulation of {system.name} became NaN/inf at step {k}, state {bad} "
                                 f"(x = {x[bad].tolist()}, u = {u[bad].tolist()}): check f, g and the policy")
        x = torch.where(active[:, None], x_next, x)
        n_steps += active.long()
        us[:, k] = torch.where(active[:, None], u, us[:, k])
        t = t + dt
        xs[:, k + 1] = x
    if not barriers:
        min_h = torch.full((B,), float("nan"), dtype=dtype)
    return Trajectory(
        t=t0 + dt * torch.arange(T + 1, dtype=dtype), x=xs[:, : T + 1], u=us[:, :T],
        h=hs[:, : T + 1] if hs is not None else None, safe=min_h >= -tol if barriers else torch.ones(B, dtype=torch.bool),
        min_h=min_h, reached_goal=reached, steps=n_steps, infeasible=infeasible, tol=tol)


def _fused_step(filt, system: System, dt: float, x0: Tensor, barriers: list[Barrier]) -> FusedRollout | None:
    """A filter's fused filter + RK4 step when it applies (its own barriers, float64), else ``None``."""
    make = getattr(filt, "fused_step", None)
    if make is None or x0.dtype != torch.float64 or x0.device.type != "cpu":
        return None
    if [id(b) for b in barriers] != [id(cbf.barrier) for cbf in filt.cbfs]:
        return None
    return make(system, dt)
