"""Exploration noise on the nominal control while collecting training rollouts."""
from __future__ import annotations

import torch
from torch import Tensor

from hocbf.controller import Controller


class ExplorationNoise(Controller):
    """``k(x, t) + N(0, std²)`` per state and step, from a seeded generator (decorrelates ``Δ`` and ``Σ·u``)."""

    def __init__(self, controller: Controller, std: float, generator: torch.Generator) -> None:
        self.controller, self.std, self.generator = controller, float(std), generator

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        u = self.controller(x, t)
        if self.std == 0:
            return u
        noise = torch.randn(u.shape, generator=self.generator, dtype=u.dtype)
        return u + self.std * noise.to(u.device)

    @property
    def name(self) -> str:
        return f"{self.controller.name}+noise({self.std:g})"
