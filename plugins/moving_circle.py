"""A circular obstacle moving at constant velocity: ``h = ‖p − (center + velocity·t)‖² − radius²``."""
from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor

from hocbf import Barrier, ConfigError

from ._position import as_number, as_position, as_vector


class MovingCircle(Barrier):
    """A time-varying barrier: the disc's ``center`` is where it is at ``t = 0``.

    ``center`` and ``velocity`` are run-time parameters (``SafetyFilter.update({"moving-circle.center":
    ...})``): a measured obstacle state changes them between calls without retracing.
    """

    runtime_params = ("center", "velocity")

    def __init__(self, center: Sequence[float] = (0.0, 0.0), velocity: Sequence[float] = (0.0, 0.0),
                 radius: float = 1.0, position: Sequence[int] = (0, 1)) -> None:
        super().__init__()
        self.position = as_position("moving-circle", position)
        self.center = as_vector("moving-circle", "center", center, len(self.position))
        self.velocity = as_vector("moving-circle", "velocity", velocity, len(self.position))
        radius = as_number("moving-circle", "radius", radius)
        if not radius > 0:
            raise ConfigError(f"moving-circle radius must be > 0, got {radius!r}")
        self.radius = float(radius)

    def center_at(self, t: Tensor) -> Tensor:
        """The obstacle's center at times ``t: (B,)``: ``(B, d)``."""
        return self.center.to(t) + t[:, None] * self.velocity.to(t)

    def h(self, x: Tensor, t: Tensor) -> Tensor:
        d = x[:, self.position] - self.center_at(t)
        return (d * d).sum(-1) - self.radius**2

    def __repr__(self) -> str:
        return (f"MovingCircle(center={self.center.tolist()}, velocity={self.velocity.tolist()}, "
                f"radius={self.radius:g})")
