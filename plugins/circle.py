"""A circular obstacle: ``h = ‖p − center‖² − radius²``."""
from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor

from hocbf import Barrier, ConfigError

from ._position import as_number, as_position, as_vector


class Circle(Barrier):
    """Stay outside the disc (ball) of ``radius`` around ``center``; ``position`` picks the state entries.

    ``center`` is a run-time parameter (``SafetyFilter.update({"circle.center": ...})``).
    """

    runtime_params = ("center",)

    def __init__(self, center: Sequence[float] = (0.0, 0.0), radius: float = 1.0,
                 position: Sequence[int] = (0, 1)) -> None:
        super().__init__()
        self.position = as_position("circle", position)
        self.center = as_vector("circle", "center", center, len(self.position))
        radius = as_number("circle", "radius", radius)
        if not radius > 0:
            raise ConfigError(f"circle radius must be > 0, got {radius!r}")
        self.radius = float(radius)

    def h(self, x: Tensor, t: Tensor) -> Tensor:
        d = x[:, self.position] - self.center.to(x)
        return (d * d).sum(-1) - self.radius**2

    def __repr__(self) -> str:
        return f"Circle(center={self.center.tolist()}, radius={self.radius:g})"
