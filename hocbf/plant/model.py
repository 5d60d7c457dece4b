"""The ``model`` plant: a `System` with parameters, RK4 with zero-order hold (what studies ran before plants)."""
from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from ..registry import make_system
from ..system import System, check_batch
from .base import Plant

if TYPE_CHECKING:
    from ..barrier import Barrier
    from ..accelerator import FusedRollout


def rk4_step(system: System, x: Tensor, t: Tensor, u: Tensor, dt: float) -> Tensor:
    """One RK4 step of ``x' = f + g u`` with ``u`` held: ``(B, n)``."""
    k1 = system.dynamics(x, t, u)
    k2 = system.dynamics(x + 0.5 * dt * k1, t + 0.5 * dt, u)
    k3 = system.dynamics(x + 0.5 * dt * k2, t + 0.5 * dt, u)
    k4 = system.dynamics(x + dt * k3, t + dt, u)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)




class ModelPlant(Plant):
    """``system`` (a `System`, or a ``hocbf.systems`` plugin name with ``params``) integrated by `rk4_step`."""

    def __init__(self, system: System | str = "unicycle", params: dict[str, float] | None = None,
                 seed: int = 0) -> None:
        self.system = make_system(system, **(params or {})) if isinstance(system, str) else (
            system.with_params(**params) if params else system)
        self.state_dim, self.control_dim, self.seed = self.system.state_dim, self.system.control_dim, seed
        self._x: Tensor | None = None
        self._t: Tensor | None = None

    def reset(self, x0: Tensor, t0: float = 0.0) -> Tensor:
        """``(B, n)``: exact measurement."""
        check_batch(self.system, x0, what="x0")
        self._x, self._t = x0.clone(), torch.full((x0.shape[0],), float(t0), dtype=x0.dtype)
        return self._x

    def step(self, u: Tensor, dt: float) -> Tensor:
        """One RK4 step: ``(B, n)``."""
        self._x = rk4_step(self.system, self._x, self._t, u, dt)
        self._t = self._t + dt
        return self._x

    def disturb(self, dx: Tensor) -> None:
        self._x = self._x + dx

    def fused_rollout(self, policy: Any, x0: Tensor, dt: float, barriers: Sequence[Barrier]) -> FusedRollout | None:
        """The filter's fused filter + RK4 loop on this system (its accelerator's), where one applies: a filter
        with a fused step, rolled out against its own barriers, float64 on the CPU, no residual with a history,
        and this class's `step` (a subclass that changes it integrates something else)."""
        make = getattr(policy, "fused_step", None)
        if make is None or type(self).step is not ModelPlant.step or x0.dtype != torch.float64 or not x0.is_cpu:
            return None
        if any(getattr(res, "history", 0) for res in policy.residuals if res is not None):
            return None  # a residual with a history: the step loop keeps it (the fused loop has no place for it)
        if [id(b) for b in barriers] != [id(cbf.barrier) for cbf in policy.cbfs]:
            return None
        return make(self.system, dt)

    @property
    def state(self) -> Tensor:
        return self._x

    @property
    def t(self) -> Tensor:
        return self._t

    @property
    def model(self) -> System:
        return self.system

    @property
    def name(self) -> str:
        return getattr(self, "plugin_name", f"model({self.system.name})")
