"""Exploration noise on the nominal control while collecting training rollouts."""
from __future__ import annotations

import torch
from torch import Tensor

from hocbf.controller import Controller


class ExplorationNoise(Controller):
    """``k(x, t) + scale·N(0, std²)`` per state and step, from a seeded generator (decorrelates ``Δ`` and
    ``Σ·u``); ``scale: (m,)`` puts ``std`` in each input's units (`input_scale`), ``None``: as it is."""

    def __init__(self, controller: Controller, std: float, generator: torch.Generator,
                 scale: Tensor | None = None) -> None:
        self.controller, self.std, self.generator, self.scale = controller, float(std), generator, scale

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        u = self.controller(x, t)
        if self.std == 0:
            return u
        noise = torch.randn(u.shape, generator=self.generator, dtype=u.dtype)
        if self.scale is not None:
            noise = noise * self.scale.to(noise)
        return u + self.std * noise.to(u.device)

    @property
    def name(self) -> str:
        return f"{self.controller.name}+noise({self.std:g})"


def input_scale(system: object) -> Tensor | None:
    """Each input's half-range ``(u_max − u_min)/2`` from ``system``'s box, ``(m,)``; ``None`` without a finite
    box (the noise is then in the inputs' own units). A thrust of 0-20 N and a torque of ±1 N·m get noise
    on their own scales; a box of ±1 leaves it as it is."""
    bounds = getattr(system, "bounds", None)
    box = bounds(torch.zeros(1, system.control_dim, dtype=torch.float64)) if callable(bounds) else None
    if box is None:
        return None
    half = ((box[1] - box[0]) / 2).reshape(-1).to(torch.float64)
    return half if bool(torch.isfinite(half).all()) and bool((half > 0).all()) else None
