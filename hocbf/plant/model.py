"""The ``model`` plant: a `System` with parameters, RK4 with zero-order hold (what studies ran before plants)."""
from __future__ import annotations

import torch
from torch import Tensor

from ..registry import make_system
from ..simulate import rk4_step
from ..system import System, check_batch
from .base import Plant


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
