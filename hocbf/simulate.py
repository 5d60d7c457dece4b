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
from .qp import OPTIMAL
from .residual import observe_histories, start_histories
from .system import System, check_batch

Policy = Callable[[Tensor, Tensor], Tensor]


@dataclass
class Trajectory:
    """A batch of rollouts: ``t: (T+1,)``, ``x: (B, T+1, n)``, ``u: (B, T, m)``,
    ``h: (B, T+1, q)`` (or ``None``), per state ``safe, reached_goal: (B,)`` bool,
    ``min_h: (B,)``, ``steps, infeasible: (B,)`` int; ``tol`` is the safety tolerance; ``h_names``
    names the q columns of ``h`` (a vector barrier gives several: ``box[x_max]``)."""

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
    h_names: tuple[str, ...] = ()

    @property
    def batch(self) -> int:
        return self.x.shape[0]

    @property
    def safe_rate(self) -> float:
        return float(self.safe.double().mean())

    def safe_within(self, tol: float) -> Tensor:
        """``min h >= −tol`` per state: ``(B,)`` bool."""
        return self.min_h >= -tol


@dataclass
class Recorder:
    """The buffers a batched rollout fills: ``xs: (B, T+1, n)``, ``us: (B, T, m)``, ``hs: (B, T+1, q)``
    (``None`` without barriers), per state ``active, reached: (B,)`` bool, ``n_steps, infeasible: (B,)``
    int and ``min_h: (B,)`` (updated in place)."""

    xs: Tensor
    us: Tensor
    hs: Tensor | None
    active: Tensor
    reached: Tensor
    n_steps: Tensor
    infeasible: Tensor
    min_h: Tensor

    @classmethod
    def start(cls, x: Tensor, steps: int, m: int, q: int) -> Recorder:
        """Empty buffers for ``steps`` steps from ``x: (B, n)`` (recorded as the first state)."""
        (B, n), dtype = x.shape, x.dtype
        rec = cls(torch.empty(B, steps + 1, n, dtype=dtype), torch.zeros(B, steps, m, dtype=dtype),
                  torch.empty(B, steps + 1, q, dtype=dtype) if q else None, torch.ones(B, dtype=torch.bool),
                  torch.zeros(B, dtype=torch.bool), torch.zeros(B, dtype=torch.long), torch.zeros(B, dtype=torch.long),
                  torch.full((B,), float("inf"), dtype=dtype))
        rec.xs[:, 0] = x
        return rec

    def observe(self, k: int, x: Tensor, t: Tensor, barriers: Sequence[Barrier],
                goal: Callable[[Tensor], Tensor] | None, stop_on_goal: bool) -> None:
        """Record step ``k`` at the states ``x: (B, n)``: the barriers' rows, ``min h`` and the goal."""
        if barriers:
            h = barrier_values(barriers, x, t)
            self.hs[:, k] = h
            self.min_h.copy_(torch.where(self.active, torch.minimum(self.min_h, h.min(1).values), self.min_h))
        if goal is not None:
            self.reached |= goal(x) & self.active
            if stop_on_goal:
                self.active &= ~self.reached

    def trajectory(self, t0: float, dt: float, T: int, tol: float, h_names: Sequence[str] = ()) -> Trajectory:
        """The `Trajectory` of the first ``T`` steps (``h_names``: the columns of ``h``)."""
        B, dtype = self.xs.shape[0], self.xs.dtype
        barriers = self.hs is not None
        min_h = self.min_h if barriers else torch.full((B,), float("nan"), dtype=dtype)
        return Trajectory(
            t=t0 + dt * torch.arange(T + 1, dtype=dtype), x=self.xs[:, : T + 1], u=self.us[:, :T],
            h=self.hs[:, : T + 1] if barriers else None,
            safe=min_h >= -tol if barriers else torch.ones(B, dtype=torch.bool), min_h=min_h,
            reached_goal=self.reached, steps=self.n_steps, infeasible=self.infeasible, tol=tol, h_names=tuple(h_names))


def barrier_values(barriers: Sequence[Barrier], x: Tensor, t: Tensor) -> Tensor:
    """Every barrier's rows at ``x: (B, n)`` side by side: ``(B, q)`` (a vector barrier gives several)."""
    return torch.cat([bar.h(x, t).reshape(x.shape[0], -1) for bar in barriers], 1)


def barrier_names(barriers: Sequence[Barrier], x: Tensor, t: Tensor) -> list[str]:
    """The names of the columns of `barrier_values` (one call of each ``h`` at ``x``)."""
    names = []
    for bar in barriers:
        h = bar.h(x, t)
        names += bar.row_names(h.shape[1] if h.dim() == 2 else None)
    return names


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
    B = x0.shape[0]
    dtype = x0.dtype
    filt = policy if hasattr(policy, "filter") and hasattr(policy, "cbfs") else None
    if barriers is None and filt is not None:
        barriers = [cbf.barrier for cbf in filt.cbfs]
    barriers = list(barriers or [])
    fused = _fused_step(filt, system, dt, x0, barriers)
    if fused is not None:
        return fused.simulate(system, x0, dt, steps, t0, barriers, goal, stop_on_goal, tol, check_start)
    x = x0.clone()
    t = torch.full((B,), float(t0), dtype=dtype)
    if filt is not None and check_start:
        filt.check_start(x, t)
    names = barrier_names(barriers, x, t) if barriers else []
    rec = Recorder.start(x, steps, system.control_dim, len(names))
    xs, us, active, n_steps, infeasible = rec.xs, rec.us, rec.active, rec.n_steps, rec.infeasible
    start_histories(policy, x)
    T = steps
    for k in range(steps + 1):
        rec.observe(k, x, t, barriers, goal, stop_on_goal)
        if k == steps or not bool(active.any()):
            T = k
            break
        if filt is not None:
            result = filt.filter(x, t)
            u = result.u
            infeasible += ((result.status != OPTIMAL) & active).long()
        else:
            u = policy(x, t)
        observe_histories(policy, x, u)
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
    return rec.trajectory(t0, dt, T, tol, names)


def _fused_step(filt, system: System, dt: float, x0: Tensor, barriers: list[Barrier]) -> FusedRollout | None:
    """A filter's fused filter + RK4 step when it applies (its own barriers, float64), else ``None``."""
    make = getattr(filt, "fused_step", None)
    if make is None or x0.dtype != torch.float64 or x0.device.type != "cpu":
        return None
    if any(getattr(res, "history", 0) for res in filt.residuals if res is not None):
        return None  # a residual with a history: the step loop keeps it (the fused rollout has no place for it)
    if [id(b) for b in barriers] != [id(cbf.barrier) for cbf in filt.cbfs]:
        return None
    return make(system, dt)
