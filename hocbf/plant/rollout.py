"""`simulate_plant`: a policy rolled out on a `Plant`, fed its measurements, judged on its true states."""
from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from ..barrier import Barrier
from ..errors import ConfigError, ShapeError
from ..qp import OPTIMAL
from ..residual import observe_histories, start_histories
from ..simulate import Policy, Recorder, Trajectory, barrier_names, barrier_values
from .base import Plant


@dataclass
class PlantTrajectory(Trajectory):
    """A `Trajectory` of true states plus what the policy saw: ``y: (B, T+1, n)`` measured states, ``h_y``
    the barriers at them (or ``None``) and ``nonfinite: (B,)`` bool, rollouts the plant lost (NaN) partway."""

    y: Tensor | None = None
    h_y: Tensor | None = None
    nonfinite: Tensor | None = None

    def measured(self) -> Trajectory:
        """The same rollouts as the controller measured them (what learning may use)."""
        return replace(self, x=self.y, h=self.h_y)


def simulate_plant(plant: Plant, policy: Policy, x0: Tensor, dt: float, steps: int, t0: float = 0.0,
                   barriers: Sequence[Barrier] | None = None, goal: Callable[[Tensor], Tensor] | None = None,
                   stop_on_goal: bool = False, tol: float = 0.0, check_start: bool = True) -> PlantTrajectory:
    """`hocbf.simulate` on a `Plant`: ``policy(y, t)`` on the measurements, safety and the goal on the true state.

    A rollout whose plant state turns NaN/inf is frozen at its last finite state and marked in ``nonfinite``;
    the others go on. With a bare ``model`` plant and a policy without a fused step this gives `simulate`'s
    numbers bit for bit.
    """
    if not isinstance(x0, Tensor) or x0.ndim != 2 or x0.shape[1] != plant.state_dim:
        raise ShapeError(f"x0 must be a float tensor of shape (B, {plant.state_dim}) for plant {plant.name!r}")
    if not 0 < dt < math.inf or isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 0:
        raise ConfigError(f"simulate_plant needs dt > 0 and an integer steps >= 0, got dt={dt!r}, steps={steps!r}")
    filt = policy if hasattr(policy, "filter") and hasattr(policy, "cbfs") else None
    if barriers is None and filt is not None:
        barriers = [cbf.barrier for cbf in filt.cbfs]
    barriers = list(barriers or [])
    y = plant.reset(x0, t0)
    x, t = plant.state.clone(), plant.t.clone()
    if filt is not None and check_start:
        filt.check_start(y, t)
    names = barrier_names(barriers, x, t) if barriers else []
    rec = Recorder.start(x, steps, plant.control_dim, len(names))
    ys = rec.xs.clone()
    ys[:, 0] = y
    hs_y = rec.hs.clone() if rec.hs is not None else None
    bad = torch.zeros(x0.shape[0], dtype=torch.bool)
    start_histories(policy, y)
    active, T = rec.active, steps
    for k in range(steps + 1):
        rec.observe(k, x, t, barriers, goal, stop_on_goal)
        if barriers:
            hs_y[:, k] = barrier_values(barriers, y, t)
        if k == steps or not bool(active.any()):
            T = k
            break
        if filt is not None:
            result = filt.filter(y, t)
            u = result.u
            rec.infeasible += ((result.status != OPTIMAL) & active).long()
        else:
            u = policy(y, t)
        observe_histories(policy, y, u)
        y_next = plant.step(u, dt)
        x_next = plant.state
        lost = active & ~(torch.isfinite(x_next).all(1) & torch.isfinite(y_next).all(1))
        bad |= lost
        active &= ~lost
        x = torch.where(active[:, None], x_next, x)
        y = torch.where(active[:, None], y_next, y)
        rec.n_steps += active.long()
        rec.us[:, k] = torch.where(active[:, None], u, rec.us[:, k])
        t = t + dt
        rec.xs[:, k + 1], ys[:, k + 1] = x, y
    traj = rec.trajectory(t0, dt, T, tol, names)
    return PlantTrajectory(**vars(traj), y=ys[:, : T + 1], h_y=None if hs_y is None else hs_y[:, : T + 1],
                           nonfinite=bad)
