"""A planar double integrator with mass and linear drag: state ``(px, py, vx, vy)``, control ``(ax, ay)``."""
from __future__ import annotations

import torch
from torch import Tensor

from hocbf import System


class DoubleIntegrator(System):
    """``ṗ = v``, ``v̇ = (F − drag·v)/mass`` with the force ``F = u`` (two inputs, MIMO)."""

    state_dim = 4
    control_dim = 2
    defaults = {"mass": 1.0, "drag": 0.0}
    control_bounds = ((-1.0, -1.0), (1.0, 1.0))
    #: axis text of the figures (``state_names``, the columns `hocbf fit` reads, stay x0..x3)
    state_labels = ("px", "py", "vx", "vy")
    state_units, time_unit = ("m", "m", "m/s", "m/s"), "s"

    def f(self, x: Tensor, t: Tensor) -> Tensor:
        v = x[:, 2:]
        return torch.cat([v, -self.drag / self.mass * v], dim=-1)

    def g(self, x: Tensor, t: Tensor) -> Tensor:
        B = x.shape[0]
        eye = torch.eye(2, dtype=x.dtype, device=x.device).expand(B, 2, 2)
        return torch.cat([torch.zeros_like(eye), eye / self.mass], dim=1)
