"""Goal regions: ``reached(x) → (B,)`` bool."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


class BoxGoal:
    """The square (box) ``|p − center|_∞ <= half_width`` on the ``position`` entries of the state."""

    def __init__(self, center: Sequence[float], half_width: float | Sequence[float],
                 position: Sequence[int] = (0, 1)) -> None:
        self.center = torch.as_tensor(center, dtype=torch.float64)
        self.half_width = torch.as_tensor(half_width, dtype=torch.float64).expand_as(self.center)
        self.position = list(position)

    def reached(self, x: Tensor) -> Tensor:
        """Whether each state ``x: (B, n)`` is inside: ``(B,)`` bool."""
        p = x[:, self.position]
        return ((p - self.center.to(p)).abs() <= self.half_width.to(p)).all(dim=1)

    __call__ = reached

    def __repr__(self) -> str:
        return f"BoxGoal(center={self.center.tolist()}, half_width={self.half_width.tolist()})"
